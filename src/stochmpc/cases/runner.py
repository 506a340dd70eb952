"""Run a method on a case: design once, Monte Carlo on identical noise draws, the result document."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .._checks import MAX_RUNS, MAX_STEPS, InputError, as_int
from ..control.base import InfeasibleStart
from ..sim import MonteCarloResult, Scenario, monte_carlo
from ..sim.network import NetworkScenario
from .methods import get_method
from .spec import CENTRAL_LIMIT, Case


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
    if (case.tracking is None) != (m.family != "tracking"):
        raise InputError("--method", f"{method} does not run on case {case.name!r}: tracking cases ([tracking], "
                         "[robots]) are run by dpc, and dpc runs only on them")
    if m.family == "tracking":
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
    scenario = Scenario(case.system, case.noise, case.constraints, factory, sim.x0, steps,
                        case.controller.Q, case.controller.R, sim.constraints_from, case.measurement_noise,
                        case.preview)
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
    nearest = tuple(tuple((k, a.nearest_feasible(y)) for k, y in sps) for a, sps in zip(design.agents, spec.setpoints))
    sc = TrackingScenario(spec.network, factories, spec.x0, steps, spec.setpoints, nearest, spec.plant, spec.tau,
                          spec.substeps, spec.heading0, spec.v_min, spec.goal_tolerance, spec.deadlock_window,
                          spec.deadlock_motion, case.simulation.constraints_from, actors, spec.area)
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
    _check_start(scenario)
    if agents_on_dask is not None:
        workers, executor = 1, None
    runs = case.simulation.runs if runs is None else as_int("--runs", runs, minimum=1, maximum=MAX_RUNS)
    seed = case.simulation.seed if seed is None else as_int("--seed", seed, minimum=0)
    result = monte_carlo(scenario, runs, seed, workers=workers, executor=executor, progress=progress,
                         keep_trajectories=keep_trajectories)
    family = get_method(method).family
    doc = result.document(case.name, method, strategies=family in ("psmpc", "network"), softened=family == "nominal")
    if case.tracking is not None:
        doc.update(tracking_fields(case, result, design, design_s))
        doc["strategy_counts"] = None
        net = case.tracking.network
        members = [sorted(r) for r, _, _ in net.coupling_constraints] + [list(p) for p in net.collision_pairs]
        k = 0
        for row, c in zip(doc["constraints"], scenario.constraints):
            if c.agent is not None:
                row["agent"] = net.names[c.agent]
            else:
                row["agents"] = [net.names[j] for j in members[k]]
                k += 1
    elif case.network is not None:
        extra, agent_of = network_fields(case, result, design, family, design_s)
        doc.update(extra)
        for row, name in zip(doc["constraints"], agent_of):
            row["agent"] = name
    return CaseRun(case, method, design, result, doc)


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
        rows = []
        for k, (i, j) in enumerate(pairs):
            hits = sum(bool(e["pair_collided"][k]) for e in extras)
            lo, hi = clopper_pearson(hits, len(extras))
            rows.append({"between": [names[i], names[j]], "p": 0.0, "collision_rate": hits / len(extras),
                         "collision_rate_ci95": [lo, hi], "min_distance": min(e["pair_min"][k] for e in extras)})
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
    out["design"] = {"gain": design.gain, "rho_A_BK": design.rho_F, "rho_F_ii_max": design.rho_F_local,
                     "rho_F_chi": design.rho_chi, "Z_share_of_coupling_error": design.small_gain,
                     "Y": {a.name: [a.y_lower.tolist(), a.y_upper.tolist()] for a in design.agents},
                     "pair_margin": {a.name: a.pair_margin.tolist() for a in design.agents if a.pair_margin.size}}
    return out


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


def _check_start(scenario) -> None:
    """Fail early, as a user error, when the problem is infeasible at x0."""
    from ..sim.tracking import TrackingScenario, check_start

    if isinstance(scenario, TrackingScenario):
        return check_start(scenario)
    if isinstance(scenario, NetworkScenario):
        return _check_start_network(scenario)
    ctrl = scenario.controller_factory()
    first = scenario.x0 if getattr(ctrl, "measures", "state") == "state" else scenario.system.C @ scenario.x0
    try:
        ctrl.step(first)
    except InfeasibleStart as err:
        raise InputError("simulation.x0", str(err).split(": ", 1)[-1]) from None
