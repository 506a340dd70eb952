"""Run a method on a case: design once, Monte Carlo on identical noise draws, the result document."""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from .._checks import MAX_RUNS, MAX_STEPS, InputError, as_int
from ..control.base import InfeasibleStart
from ..sim import MonteCarloResult, Scenario, monte_carlo
from ..sim.network import NetworkScenario
from .methods import get_method
from .spec import CENTRAL_LIMIT, Case

_collectors: list[list] = []


@contextmanager
def collecting_documents():
    """Every result document made by ``run_case`` while the block runs, in order (what a report audits)."""
    bucket: list[dict] = []
    _collectors.append(bucket)
    try:
        yield bucket
    finally:
        _collectors.remove(bucket)


@dataclass
class CaseRun:
    """A finished campaign: the design, the raw Monte Carlo result and the contract's document."""

    case: Case
    method: str
    design: object
    result: MonteCarloResult
    document: dict


def scenario_for(case: Case, method: str, steps: int | None = None, actors=None):
    """(design, Scenario) of ``method`` on ``case`` (a NetworkScenario for distributed methods)."""
    m = get_method(method, "--method")
    case = case.for_method(method)
    sim = case.simulation
    steps = sim.steps if steps is None else as_int("--steps", steps, minimum=1, maximum=MAX_STEPS)
    if (case.tracking is None) != (m.family not in ("tracking", "fleet")):
        raise InputError("--method", f"{method} does not run on case {case.name!r}: tracking cases ([tracking], "
                         "[robots]) are run by dpc or dpsmpc-tracking, and those run only on them")
    if m.family == "fleet":
        if case.tracking.fleet is None:
            return tracking_scenario(case, m, steps, actors)          # the general case of §8.1-8.2
        return fleet_scenario(case, m, steps, actors)
    if m.family == "tracking":
        if case.tracking.fleet is not None and np.any(case.tracking.fleet["W"]):
            raise InputError("--method", "dpc is robust against the couplings only; this case has noise "
                             "(robots.noise): use dpsmpc-tracking")
        return tracking_scenario(case, m, steps, actors)
    if m.family == "network":
        return network_scenario(case, m, steps, actors)
    if case.network is not None and not case.constraints:
        raise InputError("--method", f"{method} would control the collective system ({case.system.n} states) from "
                         f"one place; network cases carry the centralised problem up to {CENTRAL_LIMIT} states")
    if actors is not None:
        raise InputError("--agents-on-dask", f"{method} is not a distributed method: it has no agents")
    design, factory = m.build(case)
    if case.preview is not None and steps + case.controller.horizon > case.preview.length:
        raise InputError("--steps", f"the case's preview covers {case.preview.length - case.controller.horizon} "
                         "closed-loop steps")
    # hard actuator limits ([[constraints]] hard = true): the plant receives the input clipped to them, whatever
    # the method asked for, unless [simulation] saturate = false
    scenario = Scenario(case.system, case.noise, case.constraints, factory, sim.x0, steps,
                        case.controller.Q, case.controller.R, sim.constraints_from, case.measurement_noise,
                        case.preview, input_limits=case.input_limits)
    return design, scenario


def network_scenario(case: Case, m, steps: int, actors=None):
    """(design, NetworkScenario) of a distributed method on a network case."""
    import scipy.sparse as sp

    design, factories = m.build(case)
    net = case.network.network
    cons, owner = [], []
    for i, a in enumerate(net.agents):
        for c in a.constraints:
            cons.append(dataclasses.replace(c, name=f"{a.name}: {c.name}"))
            owner.append(i)
    sc = NetworkScenario(net, factories, case.network.x0, steps, sp.block_diag(case.network.Q, format="csr"),
                         sp.block_diag(case.network.R, format="csr"), tuple(cons), tuple(owner),
                         case.simulation.constraints_from, net.collective_noise(), actors)
    return design, sc


def tracking_scenario(case: Case, m, steps: int, actors=None):
    """(design, TrackingScenario) of dpc on a tracking case; the nearest feasible set-points (7.39) from the design."""
    from ..sim.tracking import TrackingScenario

    design, factories = m.build(case)
    spec = case.tracking
    st = spec.stochastic
    if st is None:
        nearest = tuple(tuple((k, a.nearest_feasible(y)) for k, y in sps)
                        for a, sps in zip(design.agents, spec.setpoints))
    else:
        nearest = tuple(spec.setpoints)         # Chapter 8: the goals themselves (no Y_i sets)
    sc = TrackingScenario(spec.network, factories, spec.x0, steps, spec.setpoints, nearest, spec.plant, spec.tau,
                          spec.substeps, spec.heading0, spec.v_min, spec.goal_tolerance, spec.deadlock_window,
                          spec.deadlock_motion, case.simulation.constraints_from, actors, spec.area,
                          tuple(st["W"]) if st else (), (st["p_state"], st["p_input"]) if st else (0.0, 0.0))
    return design, sc


def fleet_scenario(case: Case, m, steps: int, actors=None):
    """(design, FleetScenario) of dpsmpc-tracking on a [robots] case."""
    from ..sim.fleet import FleetScenario

    design, factories = m.build(case)
    spec = case.tracking
    fo = spec.fleet
    a0 = spec.network.agents[0]
    obs = fo["obstacles"]
    sc = FleetScenario(tuple(spec.network.names), factories, spec.x0, steps, spec.setpoints, a0.A, a0.B,
                       tuple(fo["W"] for _ in spec.network.agents), np.array(fo["radii"]),
                       np.array([c for c, _ in obs]).reshape(-1, 2), np.array([r for _, r in obs]),
                       fo["p_pair"], fo["p_obstacle"], fo["p_input"], fo["u_max"], spec.plant, spec.tau,
                       spec.substeps, spec.heading0, spec.v_min, fo["comm_range"], fo["message_loss"],
                       spec.goal_tolerance, spec.deadlock_window, spec.deadlock_motion,
                       case.simulation.constraints_from, actors, spec.area)
    return design, sc


def run_case(case: Case, method: str | None = None, *, runs: int | None = None, steps: int | None = None,
             seed: int | None = None, workers: int | None = None, executor=None, progress: bool = False,
             keep_trajectories: int = 0, agents_on_dask=None) -> CaseRun:
    """Closed-loop Monte Carlo of one method on one case (``stochmpc run``).

    ``agents_on_dask``: a Dask client; every agent of a distributed method runs as its own actor there
    (the runs themselves then go one after the other in this process).
    """
    import time

    method = method or case.controller.method
    t0 = time.perf_counter()
    design, scenario = scenario_for(case, method, steps, agents_on_dask)
    design_s = time.perf_counter() - t0
    _check_start(scenario, circle=isinstance(case.raw.get("robots"), dict) and "circle" in case.raw["robots"])
    if agents_on_dask is not None:
        workers, executor = 1, None
    runs = case.simulation.runs if runs is None else as_int("--runs", runs, minimum=1, maximum=MAX_RUNS)
    seed = case.simulation.seed if seed is None else as_int("--seed", seed, minimum=0)
    result = monte_carlo(scenario, runs, seed, workers=workers, executor=executor, progress=progress,
                         keep_trajectories=keep_trajectories)
    family = get_method(method).family
    doc = result.document(case.name, method, strategies=family in ("psmpc", "network", "fleet"), softened=family == "nominal")
    if case.tracking is not None and family == "fleet" and case.tracking.fleet is not None:
        doc.update(fleet_fields(result, design, design_s))
        for row, c in zip(doc["constraints"], scenario.constraints):
            if c.agent is not None:
                row["agent"] = scenario.names[c.agent]
        for row, (i, j) in zip([r for r in doc["constraints"] if r["kind"] == "coupling"], scenario.pairs):
            row["agents"] = [scenario.names[i], scenario.names[j]]
    elif case.tracking is not None:
        doc.update(tracking_fields(case, result, design, design_s))
        if family == "tracking":
            doc["strategy_counts"] = None          # dpc has one initialisation
        net = case.tracking.network
        members = [sorted(r) for r, _, _ in net.coupling_constraints] + [list(p) for p in net.collision_pairs]
        k = 0
        for row, c in zip(doc["constraints"], scenario.constraints):
            if c.agent is not None:
                row["agent"] = net.names[c.agent]
            else:
                row["agents"] = [net.names[j] for j in members[k]]
                k += 1
    elif case.building is not None:
        doc["building"] = building_fields(case, result)
    elif case.network is not None:
        extra, agent_of = network_fields(case, result, design, family, design_s)
        doc.update(extra)
        for row, name in zip(doc["constraints"], agent_of):
            row["agent"] = name
    if case.tracking is None and case.network is None and any(case.constraint_hard):
        for row, hard in zip(doc["constraints"], case.constraint_hard):
            row["hard"] = hard              # an applied input never violates a hard row when saturate is on
    for bucket in _collectors:
        bucket.append(doc)
    return CaseRun(case, method, design, result, doc)


def building_fields(case: Case, result: MonteCarloResult) -> dict:
    """Heating energy (kWh) and comfort violation (frequency and kelvin-hours) per run, with 95 % intervals over
    the independent runs (a building engineer's two numbers)."""
    info = case.building
    hours = info["step_hours"]
    comfort = info["comfort_rows"]
    energy = result.input_abs_sum * hours                       # kW over each step, all zones: kWh per run
    kh = result.excess[:, comfort].sum(axis=1) * hours if result.excess is not None else np.full(result.runs, np.nan)
    rows = result.constraint_rows()
    counted = sum(rows[i]["counted"] for i in comfort)
    violated = sum(rows[i]["violations"] for i in comfort)
    # a zone violates its band at a step when either of its two rows does; the rows cannot both be violated
    freq = violated / (counted / 2) if counted else float("nan")
    per_run = (result.violated[:, comfort].sum(axis=1) / (counted / 2 / result.runs)
               if result.violated is not None and counted else np.full(result.runs, np.nan))
    return {"heating_energy_kwh": _mean_ci(energy), "comfort_violation_kelvin_hours": _mean_ci(kh),
            "comfort_violation_frequency": freq, "comfort_violation_frequency_per_run": _mean_ci(per_run),
            "step_hours": hours, "days": result.scenario.steps * hours / 24,
            "energy_note": "sum over zones and steps of |u| (kW) times the step length, u as applied (clipped to the "
                           "heaters' hard limits 0 <= u <= u_max when saturate is on, so no cooling)",
            # per heater: the fraction of (run, step) pairs at which the plant got the input clipped to its limits
            "saturated_step_fraction": ((result.saturated / (result.runs * result.scenario.steps)).tolist()
                                        if result.saturated is not None else None)}


def _mean_ci(v: np.ndarray) -> dict:
    v = np.asarray(v, dtype=float)
    n = v.size
    mean = float(v.mean())
    from scipy.stats import t as student

    half = float(student.ppf(0.975, n - 1) * v.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return {"mean": mean, "ci95": [mean - half, mean + half], "runs": int(n)}


def network_fields(case: Case, result: MonteCarloResult, design, family: str, design_s: float) -> dict:
    """The fields a network run adds to the result document (contract §6); also labels every constraint row."""
    net = case.network.network
    owner = result.scenario.constraint_owner if family == "network" else case.constraint_agent
    steps = result.runs * result.scenario.steps

    def times(hist, maximum):
        if hist is None or int(hist.sum()) == 0:
            return None
        return {"median": 1e3 * result.step_time_quantile(0.5, hist), "p95": 1e3 * result.step_time_quantile(0.95, hist),
                "max": 1e3 * maximum}

    distributed = family == "network"
    out = {"agents": net.names, "collisions": None, "goal_reached": None,
           "agent_step_time_ms": times(result.agent_time_hist, result.agent_time_max) if distributed else None,
           "network_step_time_ms": times(result.time_hist, result.time_max),
           "messages_per_step": result.messages / steps if distributed else None,
           "message_floats_per_step": result.message_floats / steps if distributed else None,
           "design_time_s": design_s,
           "theorem3": ({"trace_Xss": design.trace_Xss, "gain": design.gain, "variance_weights": design.variance_weights,
                         "nominal_set_scale": design.nominal_set_scale} if distributed else None)}
    return out, [net.names[i] for i in owner]


def tracking_fields(case: Case, result: MonteCarloResult, design, design_s: float) -> dict:
    """What a tracking run adds to the document (contract §6): goals, collisions, deadlocks, traffic, the design."""
    from ..sim.stats import clopper_pearson

    net = case.tracking.network
    sc = result.scenario
    steps = result.runs * sc.steps
    extras = [e for e in result.extras if e is not None]
    names = net.names
    out = {"agents": names}
    pairs = net.collision_pairs
    if pairs:
        from ..sim.closed_loop import counted_from
        from ..sim.stats import step_statistics

        rows = []
        first_of = counted_from(sc)
        row0 = len(sc.constraints) - len(pairs)           # the collision rows close the constraint list
        for k, (i, j) in enumerate(pairs):
            hits = sum(bool(e["pair_collided"][k]) for e in extras)
            lo, hi = clopper_pearson(hits, len(extras))
            st = step_statistics(result.violation_counts[row0 + k], result.runs, 0.0, int(first_of[row0 + k]))
            rows.append({"between": [names[i], names[j]], "p": 0.0, "collision_rate": hits / len(extras),
                         "collision_rate_ci95": [lo, hi], "min_distance": min(e["pair_min"][k] for e in extras),
                         "worst_step": st["worst_step"], "holds": st["holds"]})
        out["collisions"] = rows
    else:
        out["collisions"] = None
    out["goal_reached"] = {n: sum(e["goal_reached"][i] for e in extras) / len(extras) for i, n in enumerate(names)}
    times = [[e["time_to_goal_s"][i] for e in extras] for i in range(len(names))]
    out["time_to_goal_s"] = {n: (None if any(t is None for t in ts) else max(ts)) for n, ts in zip(names, times)}
    dead = [dict(d, run=r) for r, e in enumerate(extras) for d in e["deadlocks"]]
    out["deadlocks"] = {"runs_with_deadlock": sum(any(not d["resolved"] for d in e["deadlocks"]) for e in extras),
                        "runs_with_stall": sum(bool(e["deadlocks"]) for e in extras), "events": dead[:20]}

    def quant(hist, maximum):
        if hist is None or int(hist.sum()) == 0:
            return None
        return {"median": 1e3 * result.step_time_quantile(0.5, hist), "p95": 1e3 * result.step_time_quantile(0.95, hist),
                "max": 1e3 * maximum}

    out["agent_step_time_ms"] = quant(result.agent_time_hist, result.agent_time_max)
    out["network_step_time_ms"] = quant(result.time_hist, result.time_max)
    out["messages_per_step"] = result.messages / steps
    out["message_floats_per_step"] = result.message_floats / steps
    out["design_time_s"] = design_s
    out["setpoints"] = [{"agent": names[i], "from_step": k, "setpoint": list(y),
                         "nearest_feasible": np.asarray(f).tolist()}
                        for i, (sps, near) in enumerate(zip(sc.setpoints, sc.nearest)) for (k, y), (_, f) in zip(sps, near)]
    if not hasattr(design, "gain"):             # Chapter 8 (general case): the fixed-gain design
        out["design"] = {"trace_Xbar": design.trace_Xbar}
        return out
    out["design"] = {"gain": design.gain, "rho_A_BK": design.rho_F, "rho_F_ii_max": design.rho_F_local,
                     "rho_F_chi": design.rho_chi, "Z_share_of_coupling_error": design.small_gain,
                     "Y": {a.name: [a.y_lower.tolist(), a.y_upper.tolist()] for a in design.agents},
                     "pair_margin": {a.name: a.pair_margin.tolist() for a in design.agents if a.pair_margin.size}}
    return out


def fleet_fields(result: MonteCarloResult, design, design_s: float) -> dict:
    """Contract §6 fields of a fleet run: collision rates with intervals per robot pair and robot-obstacle pair."""
    from ..sim.stats import clopper_pearson

    sc = result.scenario
    extras = [e for e in result.extras if e is not None]
    runs = len(extras)
    names = list(sc.names)
    rows = []

    from ..sim.closed_loop import counted_from
    from ..sim.stats import step_statistics

    first_of = counted_from(sc)
    M, P, H = len(names), len(sc.pairs), len(sc.obstacle_radii)
    at_samples = np.zeros((M + P + M * H, sc.steps), dtype=np.int64)     # per row and step: runs hit at the samples
    for e in extras:
        for k, t in e.get("pair_hit_steps_at_samples", ()):
            at_samples[M + k, t] += 1
        for i, h, t in e.get("obstacle_hit_steps_at_samples", ()):
            at_samples[M + P + i * H + h, t] += 1

    def worst(counts, p, row):
        st = step_statistics(counts, runs, p, int(first_of[row]))
        if st["worst_step"] is not None:       # step t is the sample interval [t tau, (t + 1) tau]
            t = st["worst_step"]["step"]
            st["worst_step"]["interval_s"] = [t * sc.tau, (t + 1) * sc.tau]
        return st

    def entry(between, p, row, hits, hits_s, gaps, gaps_s):
        # collision_rate: runs with a collision along the continuous path (linear model: the closed-form ZOH
        # minimum per sample interval; unicycle: every integration step); the constraint row `row` counts, per
        # sample interval, the runs in collision on it: its worst step is what the per-step p bounds
        lo, hi = clopper_pearson(hits, runs)
        st = worst(result.violation_counts[row], p, row)
        return {"between": between, "p": p, "collision_rate": hits / runs, "collision_rate_ci95": [lo, hi],
                "collision_rate_at_samples": hits_s / runs,
                "collision_rate_at_samples_ci95": list(clopper_pearson(hits_s, runs)),
                "worst_step": st["worst_step"], "holds": st["holds"],
                "worst_step_at_samples": worst(at_samples[row], p, row)["worst_step"],
                "min_distance": float(min(gaps)), "min_distance_at_samples": float(min(gaps_s))}

    for k, (i, j) in enumerate(sc.pairs):
        rows.append(entry([names[i], names[j]], sc.p_pair, M + k, sum(bool(e["pair_collided"][k]) for e in extras),
                          sum(bool(e["pair_collided_at_samples"][k]) for e in extras),
                          [e["pair_min"][k] for e in extras], [e["pair_min_at_samples"][k] for e in extras]))
    for i, n in enumerate(names):
        for h in range(H):
            rows.append(entry([n, f"obstacle {h + 1}"], sc.p_obstacle, M + P + i * H + h,
                              sum(bool(e["obstacle_collided"][i][h]) for e in extras),
                              sum(bool(e["obstacle_collided_at_samples"][i][h]) for e in extras),
                              [e["obstacle_min"][i][h] for e in extras],
                              [e["obstacle_min_at_samples"][i][h] for e in extras]))
    steps = result.runs * sc.steps

    def quant(hist, maximum):
        if hist is None or int(hist.sum()) == 0:
            return None
        return {"median": 1e3 * result.step_time_quantile(0.5, hist), "p95": 1e3 * result.step_time_quantile(0.95, hist),
                "max": 1e3 * maximum}

    any_collision = sum(any(e["pair_collided"]) or any(any(r) for r in e["obstacle_collided"]) for e in extras)
    any_s = sum(any(e["pair_collided_at_samples"]) or any(any(r) for r in e["obstacle_collided_at_samples"])
                for e in extras)
    lo, hi = clopper_pearson(any_collision, runs)
    dead = [dict(d, run=r) for r, e in enumerate(extras) for d in e["deadlocks"]]
    return {"agents": names, "collisions": rows,
            "runs_with_any_collision": {"rate": any_collision / runs, "ci95": [lo, hi]},
            "runs_with_any_collision_at_samples": {"rate": any_s / runs, "ci95": list(clopper_pearson(any_s, runs))},
            "goal_reached": {n: sum(e["goal_reached"][i] for e in extras) / runs for i, n in enumerate(names)},
            "all_goals_reached": sum(all(e["goal_reached"]) for e in extras) / runs,
            "time_to_goal_s": {n: (None if any(e["time_to_goal_s"][i] is None for e in extras)
                                   else max(e["time_to_goal_s"][i] for e in extras)) for i, n in enumerate(names)},
            "deadlocks": {"runs_with_deadlock": sum(any(not d["resolved"] for d in e["deadlocks"]) for e in extras),
                          "runs_with_stall": sum(bool(e["deadlocks"]) for e in extras), "events": dead[:20]},
            "agent_step_time_ms": quant(result.agent_time_hist, result.agent_time_max),
            "network_step_time_ms": quant(result.time_hist, result.time_max),
            "messages_per_step": result.messages / steps, "message_floats_per_step": result.message_floats / steps,
            "design_time_s": design_s,
            "design": {"trace_Xbar": design.trace_Xbar, "faces": int(design.agents[0].faces.shape[0]),
                       "lambda": design.agents[0].lam, "comm_range": sc.comm_range, "message_loss": sc.message_loss,
                       "plant": sc.plant, "tau": sc.tau}}


def _check_start_network(scenario) -> None:
    from ..sim.network import InProcessAgents, Router

    agents = InProcessAgents(scenario.agent_factories)
    net = scenario.network
    inboxes = Router([net.influenced(j) for j in range(net.M)]).route(agents.initial_outboxes())
    for a, x, inbox in zip(agents.agents, net.split(scenario.x0), inboxes):
        try:
            a.step(x, inbox)
        except InfeasibleStart as err:
            raise InputError("simulation.x0", str(err).split(": ", 1)[-1]) from None


def compare_case(case: Case, methods: list[str], **kwargs) -> list[CaseRun]:
    """``stochmpc compare``: every method on the same seeds, hence the same noise draws."""
    if not methods:
        raise InputError("--methods", "give at least one method")
    for m in methods:
        get_method(m, "--methods")
    return [run_case(case, m, **kwargs) for m in methods]


def reference_rows(case: Case, runs: list[CaseRun]) -> list[dict]:
    """Ours beside the case's ``[[reference]]`` values (e.g. the thesis' Tables 4.1-4.2)."""
    by_method = {r.method: r for r in runs}
    out = []
    for ref in case.reference:
        run = by_method.get(ref.method)
        ours_v = ours_t = None
        if run is not None:
            cons = run.document["constraints"]
            if ref.at_step is not None:
                ours_v = sum(cons[i]["violation_rate_by_step"][ref.at_step] for i in ref.constraints
                             if ref.at_step < len(cons[i]["violation_rate_by_step"]))
            else:
                ours_v = sum(cons[i]["violation_rate"] for i in ref.constraints)
            st = run.document["step_time_ms"]
            ours_t = st["median"] / 1e3 if st else None
        what = "violation" + (f" at t = {ref.at_step}" if ref.at_step is not None else " (all steps)")
        names = " or ".join(case.constraints[i].name for i in ref.constraints)
        out.append({"method": ref.method, "quantity": f"{what} of {names}", "ours": ours_v,
                    "thesis": ref.violation, "ours_step_time_s": ours_t, "thesis_step_time_s": ref.step_time_s,
                    "source": ref.source})
    return out


def _check_start(scenario, circle: bool = False) -> None:
    """Fail early, as a user error, when the problem is infeasible at x0 (``circle``: a [robots.circle] fleet)."""
    from ..sim.fleet import FleetScenario
    from ..sim.tracking import TrackingScenario, check_start

    if isinstance(scenario, TrackingScenario):
        return check_start(scenario)
    if isinstance(scenario, FleetScenario):
        from .tracking import check_fleet_start

        return check_fleet_start(scenario, circle)      # the first step with the initial plans heard
    if isinstance(scenario, NetworkScenario):
        return _check_start_network(scenario)
    ctrl = scenario.controller_factory()
    first = scenario.x0 if getattr(ctrl, "measures", "state") == "state" else scenario.system.C @ scenario.x0
    try:
        ctrl.step(first)
    except InfeasibleStart as err:
        raise InputError("simulation.x0", str(err).split(": ", 1)[-1]) from None
