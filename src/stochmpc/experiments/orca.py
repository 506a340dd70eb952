"""ORCA (the RVO2 library through ``pyrvo``) on the fleet circle swaps, like for like beside dpsmpc-tracking.

What is matched with ``dpsmpc-tracking`` on ``fleet-swap-n``:

- the robots: the same starts, goals and true radii; collisions are judged on the true radii (ORCA plans with
  its radius plus a margin, which a robotics user would tune: the margin and ORCA's time horizon are swept and
  the best pair reported);
- the noise: run k draws w from ``SeedSequence(seed, spawn_key=(k,))`` exactly as ``simulate_fleet`` does, and
  at every sample (every tau) w jumps each robot's position and velocity as in (8.1) with B_w = I;
- the clock: the same tau, steps, goal tolerance and deadlock definition (``goals_reached``: an output that moves
  less than ``deadlock_motion`` for ``deadlock_window`` samples while off its goal);
- the acceleration: our input is the acceleration, |u|_inf <= u_max (a chance constraint, p_input). ORCA has no
  acceleration limit; ``limit_acceleration`` wraps it: the new velocity ORCA computes in a substep of length dt
  is clipped to |v_new - v_prev|_inf <= u_max dt (a hard limit, stricter than our chance constraint) and the
  position update is redone with the clipped velocity. The preferred velocity brakes in time for that limit
  (speed towards the goal at most sqrt(2 u_max d));
- the speed: our robots have no speed limit, ORCA needs one; it gets at least the peak speed our robots reach on
  the same case and draws (measured, ``ours_swap``);
- the information: every robot of ours hears every other (all-to-all); ORCA's neighbour distance and count
  cover the whole fleet;
- collisions along the continuous path: within a substep ORCA's velocity is constant, so a pair's distance is
  ||c0 + c1 s|| and its minimum is exact (``path_min_distance`` with c2 = 0); the noise jump is checked at the
  sample it lands on.

Not matched (cannot be): ORCA decides every tau / substeps (a faster loop than our one decision per tau); its
velocity is piecewise constant, ours piecewise linear (held acceleration); its acceleration limit is hard, ours
holds with probability 1 - p_input per step; it is centralised in one library call, so its step time is one
process stepping every robot, against our network step (every agent's optimisation, one after the other).
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from ..cases import builtin_case, builtin_table, case_from_dict
from ..cases.runner import run_case
from ..sim.collisions import path_min_distance
from ..sim.montecarlo import run_seed
from ..sim.stats import clopper_pearson
from ..sim.tracking import goals_reached

ORCA_MARGINS = (0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0)     # m added to ORCA's radius, the swept margin
TIME_HORIZON = 5.0                                       # s, ORCA's time horizon (agents) unless swept
TIME_HORIZONS = (5.0, 10.0)                              # s, swept with the margin (10: RVO2's Circle example)


def swap_setup(n: int) -> SimpleNamespace:
    """What both methods share on ``fleet-swap-n``: starts, goals, radii, noise, clock, limits, deadlock rule."""
    case = case_from_dict(builtin_table(f"fleet-swap-{n}"))
    spec = case.tracking
    fo = spec.fleet
    M = spec.network.M
    return SimpleNamespace(
        name=f"fleet-swap-{n}", M=M, starts=spec.x0.reshape(M, 4)[:, [0, 2]].copy(),
        goals=np.array([s[-1][1] for s in spec.setpoints], dtype=float), radii=np.asarray(fo["radii"], dtype=float),
        W=np.asarray(fo["W"], dtype=float), u_max=float(fo["u_max"]), tau=float(spec.tau), steps=case.simulation.steps,
        goal_tolerance=spec.goal_tolerance, deadlock_window=spec.deadlock_window, deadlock_motion=spec.deadlock_motion,
        setpoints=tuple(spec.setpoints), nearest=tuple(spec.setpoints))


def noise_draws(setup: SimpleNamespace, seed: int, k: int) -> np.ndarray:
    """(steps, M, 4) the w of run k, drawn as ``simulate_fleet`` draws it (first thing from the run's generator)."""
    rng = np.random.default_rng(run_seed(seed, k))
    L = np.linalg.cholesky(setup.W + 1e-15 * np.eye(len(setup.W)))
    return np.stack([rng.standard_normal((setup.steps, len(L))) @ L.T for _ in range(setup.M)], axis=1)


def limit_acceleration(v_prev: np.ndarray, v_new: np.ndarray, a_max: float, dt: float) -> np.ndarray:
    """The velocity that follows ``v_new`` as far as |v - v_prev|_inf <= a_max dt allows (per robot, per axis)."""
    return v_prev + np.clip(v_new - v_prev, -a_max * dt, a_max * dt)


def preferred_velocity(pos: np.ndarray, goals: np.ndarray, max_speed: float, a_max: float | None,
                       dt: float) -> np.ndarray:
    """Towards the goal at the largest speed that can still stop there: min(max_speed, sqrt(2 a d), d / dt).

    ``a`` is the deceleration the box |a|_inf <= a_max allows along the direction e to the goal, a_max / |e|_inf
    (from a_max on an axis to sqrt(2) a_max on a diagonal, as our robots' input box allows).
    """
    d = goals - pos
    dist = np.linalg.norm(d, axis=1)
    speed = np.minimum(max_speed, dist / dt)
    if a_max is not None:
        e_inf = np.max(np.abs(d), axis=1) / np.maximum(dist, 1e-12)
        speed = np.minimum(speed, np.sqrt(2.0 * a_max / np.maximum(e_inf, 1e-12) * dist))
    return np.where(dist[:, None] > 1e-9, d / np.maximum(dist, 1e-12)[:, None] * speed[:, None], 0.0)


def substep_gaps(P0: np.ndarray, V: np.ndarray, dt: float, radii: np.ndarray) -> np.ndarray:
    """(K, pairs) smallest centre distance minus the radii sum of every pair along straight substeps.

    ``P0``: (K, M, 2) positions at the start of K substeps, ``V``: (K, M, 2) the (constant) velocity held in each.
    """
    i, j = np.triu_indices(P0.shape[1], 1)
    c0 = P0[:, i] - P0[:, j]
    c1 = V[:, i] - V[:, j]
    return path_min_distance(c0, c1, np.zeros_like(c0), dt) - (radii[i] + radii[j])


def orca_run(setup: SimpleNamespace, w: np.ndarray, margin: float = 0.0, max_speed: float = 3.0,
             substeps: int = 4, accel_limit: bool = True, time_horizon: float = TIME_HORIZON) -> dict:
    """One closed loop of ORCA on the swap with the noise ``w`` (see the module docstring)."""
    import pyrvo

    M, tau, steps = setup.M, setup.tau, setup.steps
    dt = tau / substeps
    a_max = setup.u_max if accel_limit else None
    reach = 4.0 * float(np.max(np.linalg.norm(setup.starts - setup.goals, axis=1))) + 1.0   # the whole fleet
    sim = pyrvo.RVOSimulator(dt, reach, max(M - 1, 1), time_horizon, time_horizon,
                             float(setup.radii.max()) + margin, float(max_speed))
    for p, r in zip(setup.starts, setup.radii):
        a = sim.add_agent((float(p[0]), float(p[1])))
        sim.set_agent_radius(a, float(r) + margin)
    P = setup.starts.copy()
    V = np.zeros((M, 2))
    P0s = np.zeros((steps, substeps, M, 2))
    Vs = np.zeros((steps, substeps, M, 2))
    y = np.zeros((steps + 1, M, 2))
    y[0] = P
    step_t = np.zeros(steps)
    lib_t = np.zeros(steps)
    peak_dv = 0.0
    clock = time.perf_counter
    for s in range(steps):
        t0 = clock()
        lib = 0.0
        for q in range(substeps):
            pref = preferred_velocity(P, setup.goals, max_speed, a_max, dt)
            for i in range(M):
                sim.set_agent_pref_velocity(i, (float(pref[i, 0]), float(pref[i, 1])))
            t1 = clock()
            sim.do_step()
            lib += clock() - t1
            v_new = np.array([[v.x, v.y] for v in (sim.get_agent_velocity(i) for i in range(M))])
            v = limit_acceleration(V, v_new, a_max, dt) if a_max is not None else v_new
            peak_dv = max(peak_dv, float(np.max(np.abs(v - V))))
            P0s[s, q], Vs[s, q] = P, v
            P = P + v * dt                                  # the position update, redone with the limited velocity
            V = v
            if a_max is not None:
                for i in range(M):
                    sim.set_agent_velocity(i, (float(V[i, 0]), float(V[i, 1])))
                    sim.set_agent_position(i, (float(P[i, 0]), float(P[i, 1])))
        step_t[s] = clock() - t0
        lib_t[s] = lib
        P = P + w[s][:, [0, 2]]                             # the noise jump at the sample, as in (8.1)
        V = V + w[s][:, [1, 3]]
        for i in range(M):
            sim.set_agent_position(i, (float(P[i, 0]), float(P[i, 1])))
            sim.set_agent_velocity(i, (float(V[i, 0]), float(V[i, 1])))
        y[s + 1] = P
    path = substep_gaps(P0s.reshape(-1, M, 2), Vs.reshape(-1, M, 2), dt, setup.radii)      # (steps*substeps, pairs)
    i, j = np.triu_indices(M, 1)
    samples = np.linalg.norm(y[1:, i] - y[1:, j], axis=2) - (setup.radii[i] + setup.radii[j])
    path_min = min(float(path.min()), float(samples.min()))   # the jump lands on a sample
    goals = goals_reached(setup, y.reshape(steps + 1, 2 * M), [str(k) for k in range(M)], np.arange(0, 2 * M + 1, 2))
    done = None if not all(goals["goal_reached"]) else max(goals["time_to_goal_s"])
    return {"collided": path_min < 0, "collided_at_samples": bool(samples.min() < 0), "min_gap": path_min,
            "time_all_at_goal_s": done, "deadlock": any(not d["resolved"] for d in goals["deadlocks"]),
            "stall": bool(goals["deadlocks"]), "step_s": step_t, "library_step_s": lib_t,
            "peak_speed": float(np.max(np.linalg.norm(Vs, axis=-1))), "peak_dv_inf": peak_dv}


def _summary(runs: list[dict]) -> dict:
    R = len(runs)
    hits = sum(r["collided"] for r in runs)
    reached = [r["time_all_at_goal_s"] for r in runs if r["time_all_at_goal_s"] is not None]
    return {"runs": R, "runs_with_any_collision": hits / R, "runs_with_any_collision_ci95": list(clopper_pearson(hits, R)),
            "runs_with_any_collision_at_samples": sum(r["collided_at_samples"] for r in runs) / R,
            "min_gap_m": min(r["min_gap"] for r in runs),
            "all_goals_reached": len(reached) / R,
            "time_all_at_goal_s_median": float(np.median(reached)) if reached else None,
            "runs_with_deadlock": sum(r["deadlock"] for r in runs), "runs_with_stall": sum(r["stall"] for r in runs),
            "step_ms_median": 1e3 * float(np.median(np.concatenate([r["step_s"] for r in runs]))),
            "library_step_ms_median": 1e3 * float(np.median(np.concatenate([r["library_step_s"] for r in runs]))),
            "peak_speed": max(r["peak_speed"] for r in runs), "peak_dv_inf": max(r["peak_dv_inf"] for r in runs)}


def orca_swap(n: int, runs: int = 5, seed: int = 0, max_speed: float = 3.0, substeps: int = 4, margin: float = 0.0,
              accel_limit: bool = True, time_horizon: float = TIME_HORIZON, steps: int | None = None) -> dict | None:
    """ORCA on ``fleet-swap-n``, ``runs`` runs on the dpsmpc-tracking draws; None when pyrvo is not installed.

    Collisions: the fraction of runs with one along the continuous path (and its Clopper-Pearson interval), and
    at the samples only; time until every robot is at its goal (median over the runs that get there, and the
    fraction that do); runs with an unresolved deadlock; the step time (every robot, one tau), whole and in RVO2.
    ``steps``: other than the case's, as ``--steps`` (the draws are then those ``simulate_fleet`` makes for it).
    """
    try:
        import pyrvo  # noqa: F401
    except ImportError:
        return None
    setup = swap_setup(n)
    if steps is not None:
        setup.steps = int(steps)
    out = [orca_run(setup, noise_draws(setup, seed, k), margin, max_speed, substeps, accel_limit, time_horizon)
           for k in range(runs)]
    return {"robots": n, "margin_m": margin, "max_speed": max_speed, "substeps": substeps,
            "accel_limit": setup.u_max if accel_limit else None, "time_horizon_s": time_horizon, **_summary(out)}


def _rank(r: dict) -> tuple:
    """Fewest runs with a collision, then most runs with every robot at its goal, then the fastest."""
    t = r["time_all_at_goal_s_median"]
    return (r["runs_with_any_collision"], -r["all_goals_reached"], np.inf if t is None else t, r["margin_m"],
            r["time_horizon_s"])


def orca_sweep(n: int, runs: int = 5, seed: int = 0, margins=ORCA_MARGINS, max_speed: float = 3.0,
               substeps: int = 4, accel_limit: bool = True, time_horizons=TIME_HORIZONS,
               steps: int | None = None) -> dict | None:
    """ORCA's radius margin (and time horizon) swept on the same draws; ``best`` is what a user would pick
    (``_rank``: fewest runs with a collision, then most runs at every goal, then the fastest).

    Keys: robots, runs, max_speed, margins, time_horizons, sweep (one ``orca_swap`` row per margin and horizon),
    best, best_margin_m, best_time_horizon_s. None when pyrvo is not installed.
    """
    sweep = [orca_swap(n, runs, seed, max_speed, substeps, m, accel_limit, h, steps)
             for h in time_horizons for m in margins]
    if sweep and sweep[0] is None:
        return None
    best = min(sweep, key=_rank)
    return {"robots": n, "runs": runs, "max_speed": max_speed, "margins": list(margins),
            "time_horizons": list(time_horizons), "sweep": sweep, "best": best, "best_margin_m": best["margin_m"],
            "best_time_horizon_s": best["time_horizon_s"]}


def ours_swap(n: int, runs: int = 5, seed: int = 0, workers: int | None = 1, swirl: float | None = None) -> dict:
    """dpsmpc-tracking on ``fleet-swap-n`` in the same terms as ``orca_swap``, from its result document and runs.

    ``swirl``: ``robots.swirl`` (degrees, the right-hand rule); None runs the case as shipped (the thesis' aim).
    ``peak_speed``: the largest |v| at the samples over every robot and run (our robots have no speed limit).
    """
    if swirl is None:
        case = builtin_case(f"fleet-swap-{n}")
    else:
        t = builtin_table(f"fleet-swap-{n}")
        t["robots"]["swirl"] = float(swirl)
        case = case_from_dict(t)
    res = run_case(case, "dpsmpc-tracking", runs=runs, seed=seed, workers=workers, keep_trajectories=runs)
    doc = res.document
    M = len(doc["agents"])
    extras = [e for e in res.result.extras if e is not None]
    done = [max(e["time_to_goal_s"]) if all(e["goal_reached"]) else None for e in extras]
    reached = [d for d in done if d is not None]
    x = np.array([r.x.reshape(-1, M, 4) for r in res.result.records])             # (runs, steps + 1, M, 4)
    u = np.array([r.u for r in res.result.records])                                # (runs, steps, 2 M)
    anyc = doc["runs_with_any_collision"]
    at_samples = doc.get("runs_with_any_collision_at_samples")
    inputs = [c for c in doc["constraints"] if c.get("kind") == "input"]
    worst_u = [c["worst_step"]["rate"] for c in inputs if c.get("worst_step")]
    return {"robots": n, "runs": runs, "swirl_deg": swirl, "runs_with_any_collision": anyc["rate"],
            "runs_with_any_collision_ci95": anyc["ci95"],
            "runs_with_any_collision_at_samples": None if at_samples is None else at_samples["rate"],
            "collisions_counted": "continuous path" if at_samples is not None else "samples",
            "all_goals_reached": doc["all_goals_reached"],
            "time_all_at_goal_s_median": float(np.median(reached)) if reached else None,
            "runs_with_deadlock": doc["deadlocks"]["runs_with_deadlock"],
            "runs_with_stall": doc["deadlocks"]["runs_with_stall"],
            "step_ms_median": doc["network_step_time_ms"]["median"],
            "agent_step_ms_median": doc["agent_step_time_ms"]["median"],
            "peak_speed": float(np.max(np.hypot(x[..., 1], x[..., 3]))),
            "peak_accel_inf": float(np.max(np.abs(u))),
            "steps_with_accel_above_u_max": float(np.mean(np.abs(u).reshape(*u.shape[:2], M, 2).max(axis=3)
                                                           > swap_setup(n).u_max + 1e-9)),
            "input_violation_rate": max(c["violation_rate"] for c in inputs) if inputs else None,
            "input_worst_step_rate": max(worst_u) if worst_u else None}


SWIRL = 30.0          # robots.swirl of our tuned variant (the right-hand rule that clears the 16/32 jams)


def fleet_comparison(n: int, runs: int, seed: int = 0, margins=ORCA_MARGINS, swirl: float | None = SWIRL,
                     workers: int | None = 1, substeps: int = 4, time_horizons=TIME_HORIZONS) -> dict:
    """One fleet size side by side on the same draws: dpsmpc-tracking as shipped (and with ``robots.swirl``
    unless None) and ORCA with its radius margin swept (None when pyrvo is missing).

    ORCA's max speed is the peak speed our robots reach here (every variant), rounded up to 0.5 m/s.
    """
    ours = ours_swap(n, runs, seed, workers)
    tuned = None if swirl is None else ours_swap(n, runs, seed, workers, swirl=swirl)
    peak = max(ours["peak_speed"], tuned["peak_speed"] if tuned else 0.0)
    vmax = float(np.ceil(2.0 * peak) / 2.0)
    orca = orca_sweep(n, runs, seed, margins, max_speed=vmax, substeps=substeps, time_horizons=time_horizons)
    return {"robots": n, "runs": runs, "seed": seed, "orca_max_speed": vmax, "ours": ours, "ours_swirl": tuned,
            "orca": orca}


def fleet_bench(quick: bool = False) -> list[dict]:
    """``stochmpc bench`` part 'fleets': dpsmpc-tracking on the thesis' robot cases, then ``fleet_comparison`` on
    the circle swaps: 8, 16, 32 robots with 10, 4, 4 runs, ours as shipped and with swirl 30, ORCA's margins
    ``ORCA_MARGINS`` x horizons ``TIME_HORIZONS``; quick: 8 robots, 2 runs, margins 0 and 0.3 m at a 5 s horizon,
    no swirl variant. The thesis' aim deadlocks the 16/32 swaps, so the swirl rows are our tuned counterpart of
    ORCA's best margin."""
    out = []
    for name in ("robot-obstacle", "robots-swap"):           # the thesis' own cases: one and two robots
        doc = run_case(builtin_case(name), "dpsmpc-tracking", runs=2 if quick else 10, workers=1).document
        out.append({"case": name, "agent_step_ms_median": doc["agent_step_time_ms"]["median"],
                    "agent_step_ms_p95": doc["agent_step_time_ms"]["p95"],
                    "network_step_ms_median": doc["network_step_time_ms"]["median"]})
    for n in ((8,) if quick else (8, 16, 32)):
        runs = 2 if quick else (10 if n <= 8 else 4)
        cmp = fleet_comparison(n, runs, margins=(0.0, 0.3) if quick else ORCA_MARGINS, swirl=None if quick else SWIRL,
                               workers=1 if quick else None, time_horizons=(TIME_HORIZON,) if quick else TIME_HORIZONS)
        ours = cmp["ours"]
        net = ours["step_ms_median"]
        out.append({"robots": n, "runs": runs, "agent_step_ms_median": ours["agent_step_ms_median"],
                    "network_step_ms_median": net, "real_time_factor": 1e3 / net,
                    "runs_with_any_collision": ours["runs_with_any_collision"],
                    "all_goals_reached": ours["all_goals_reached"], "runs_with_deadlock": ours["runs_with_deadlock"],
                    **{k: cmp[k] for k in ("orca_max_speed", "ours", "ours_swirl", "orca")}})
    return out
