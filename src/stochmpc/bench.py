"""``stochmpc bench``: per-step latency of our controllers beside a cvxpy formulation of the same problem.

The reference is the same step written in cvxpy with parameters (compiled once, DPP): the
reset QP S1 (OSQP if installed, else Clarabel) and, at the steps where our controller needed
it, S2 (the same QP for ``psmpc-fixed``; the SDP through ``Problem.solve`` for ``psmpc``). The
floor is one bare DAQP update + solve on prebuilt data, timed right after each of our steps.
Timing is measured here, never in a pass/fail test.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from .cases import builtin_case
from .cases.runner import run_case, scenario_for
from .sim.closed_loop import noise_sequence, simulate


def _thesis_seconds(method: str, case_name: str):
    """The thesis' MATLAB time per step (Tables 4.1-4.2), from the case's [[reference]] tables."""
    return next((r.step_time_s for r in builtin_case(case_name).reference if r.method == method), None)


def _closed_loop_times(scenario, steps: int, seed: int = 0) -> np.ndarray:
    """Step times (s) of one closed loop of ``steps`` steps (the simulator's own timing)."""
    return simulate(dataclasses.replace(scenario, steps=steps), np.random.SeedSequence(seed)).step_times


def cvxpy_reset_problem(design, constraints_from: int = 0, rebuild: bool = False):
    """The S1 problem of ``design`` in cvxpy; returns (solve(x), problem).

    Compiled once with the parameter x_t (DPP), or, with ``rebuild``, written anew with x_t as a
    constant at every call (what most users write first).
    """
    import cvxpy as cp

    if rebuild:
        def solve_rebuilt(state):
            fresh, _ = cvxpy_reset_problem(design, constraints_from)
            return fresh(state)

        return solve_rebuilt, None
    d = design
    x0 = cp.Parameter(d.n)
    u = cp.Variable((d.N, d.m))
    x = cp.Variable((d.N + 1, d.n))
    cons, cost = [x[0] == x0], 0
    for k in range(d.N):
        cons.append(x[k + 1] == d.A @ x[k] + d.B @ u[k])
        if k >= 1 and len(d.state_rows):
            cons.append(d.state_rows @ x[k] <= d.state_rhs[min(k, d.state_rhs.shape[0] - 1)])
        if len(d.input_rows):
            cons.append(d.input_rows @ u[k] <= d.input_rhs[min(k, d.input_rhs.shape[0] - 1)])
        cost += cp.quad_form(x[k], d.Q) + cp.quad_form(u[k], d.R)
    cost += cp.quad_form(x[d.N], d.S)
    if len(d.terminal_h):
        cons.append(d.terminal_H @ x[d.N] <= d.terminal_h)
    prob = cp.Problem(cp.Minimize(cost), cons)
    solver = "OSQP" if "OSQP" in cp.installed_solvers() else "CLARABEL"

    def solve(state):
        x0.value = state
        prob.solve(solver=solver, warm_start=True)
        return u.value[0] if u.value is not None else None

    return solve, prob


def _replay(scenario, steps: int, seed: int = 0):
    """Run our controller once; return the states it saw and, per step, the S2 parameters if S2 was solved."""
    ctrl = scenario.controller_factory()
    w = noise_sequence(scenario.noise, np.random.SeedSequence(seed), steps)
    x, visited = scenario.x0.copy(), []
    for t in range(steps):
        s2 = None
        if ctrl._prev is not None:
            cand = ctrl._shifted_candidate()
            s1 = ctrl._solve_reset(x, t)
            if s1 is None or s1.cost > cand.cost:
                s2 = (cand, t)
        visited.append((x.copy(), s2))
        x = scenario.system.step(x, ctrl.step(x), w[t])
    return ctrl, visited


def _reference_times(design, scenario, steps: int, rebuild: bool = False) -> np.ndarray:
    """The same step written in cvxpy: S1 as a cvxpy QP, S2 (if needed) via ``Problem.solve``."""
    solve_s1, _ = cvxpy_reset_problem(design, rebuild=rebuild)
    ctrl, visited = _replay(scenario, steps)
    solve_s1(visited[0][0])
    shared = getattr(ctrl, "_s2", None)      # psmpc's S2 SDP in this thread (fixed gains have none)
    sdp = None if shared is None else shared.problem
    out = []
    for x, s2 in visited:
        t0 = time.perf_counter()
        solve_s1(x)
        if s2 is not None:
            cand, t = s2
            if sdp is not None:
                shared.xbar0.value, shared.X0.value = cand.xbar0, 0.5 * (cand.X0 + cand.X0.T)
                sdp.solve(solver="CLARABEL")
            else:
                solve_s1(cand.xbar0)   # fixed gains: S2 is the same QP from another vector
        out.append(time.perf_counter() - t0)
    return np.array(out)


def _latency_with_floor(scenario, steps: int, seed: int):
    """Per-step times (s) of our step and, on the same states, of the bare solver.

    The floor is one DAQP ``update`` + ``solve`` of the S1 QP on prebuilt data, through DAQP's own
    Python interface, with no check, no bookkeeping and no plan: the cost of a step that calls the
    solver once. It runs on a second controller's workspace (ours keeps its warm start) right after
    each of our steps, so both see the same machine state.
    """
    ctrl = scenario.controller_factory()
    probe = scenario.controller_factory()
    w = noise_sequence(scenario.noise, np.random.SeedSequence(seed), steps)
    x, ours, floor = scenario.x0.copy(), [], []
    clock = time.perf_counter
    ctrl.reset()
    for t in range(steps):
        t0 = clock()
        u = ctrl.step(x)
        ours.append(clock() - t0)
        f, b = probe._F @ x, probe._rhs(x, 0, 10**9)
        if not probe._qp._ready:
            probe._qp.solve(f, b)                      # DAQP's setup, once
        if probe._qp._ready:
            model = probe._qp._model
            t0 = clock()
            model.update(f=f, bupper=b)
            model.solve()
            floor.append(clock() - t0)
        x = scenario.system.step(x, u, w[t])
    return np.array(ours), np.array(floor)


def _solves_per_step(scenario, steps: int, runs: int = 5) -> dict:
    """QP solutions per on-line step (S1 always; S2 when S1 does not beat the shifted plan), and how
    many of them DAQP computed (the rest came from a critical region)."""
    solver = hits = 0
    for seed in range(runs):
        ctrl = scenario.controller_factory()
        x = scenario.x0.copy()
        w = noise_sequence(scenario.noise, np.random.SeedSequence(seed).spawn(1)[0], steps)
        ctrl.reset()
        for t in range(steps):
            x = scenario.system.step(x, ctrl.step(x), w[t])
        solver += sum(getattr(ctrl, name).calls for name in ("_qp", "_qp_predict") if hasattr(ctrl, name))
        hits += getattr(ctrl, "region_hits", 0)
    return {"qp_solves_per_step": (solver + hits) / (runs * steps), "solver_calls_per_step": solver / (runs * steps)}


def dompc_nominal(case):
    """The case's nominal MPC written in do-mpc (what a user would write): returns step(x) -> u.

    Same horizon, weights (Q, R, terminal S = the LQ cost-to-go), hard input constraints and
    state constraints softened with an l1-type penalty, solved by do-mpc's default IPOPT.
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import casadi as ca
        import do_mpc
    try:
        ca.GlobalOptions.setNumpyMode(-1)   # do-mpc relies on casadi's legacy numpy behaviour; keep it quiet
    except AttributeError:
        pass
    from .model import lqr_gain

    s, c = case.system, case.controller
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", shape=(s.n, 1))
    u = model.set_variable("_u", "u", shape=(s.m, 1))
    model.set_rhs("x", ca.DM(s.A) @ x + ca.DM(s.B) @ u)
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = c.horizon
    mpc.settings.t_step = 1.0
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    _, S = lqr_gain(s.A, s.B, c.Q, c.R)
    mpc.set_objective(mterm=x.T @ ca.DM(S) @ x, lterm=x.T @ ca.DM(c.Q) @ x + u.T @ ca.DM(c.R) @ u)
    mpc.set_rterm(u=0.0)
    for i, con in enumerate(case.constraints):
        if con.kind == "input":
            mpc.set_nl_cons(f"u{i}", ca.DM(con.a).T @ u, ub=con.b)
        else:
            g = con.on_state(s)
            mpc.set_nl_cons(f"x{i}", ca.DM(g).T @ x, ub=con.b, soft_constraint=True, penalty_term_cons=1e4)
    mpc.setup()
    mpc.x0 = case.simulation.x0.reshape(-1, 1)
    mpc.set_initial_guess()

    def step(state):
        return np.asarray(mpc.make_step(np.asarray(state, dtype=float).reshape(-1, 1))).ravel()

    return step


def _dompc_times(case_name: str, steps: int) -> np.ndarray | None:
    try:
        step = dompc_nominal(builtin_case(case_name))
    except ImportError:
        return None
    _, scenario = scenario_for(builtin_case(case_name), "nominal")
    w = noise_sequence(scenario.noise, np.random.SeedSequence(0).spawn(1)[0], steps)
    x, times = scenario.x0.copy(), []
    for t in range(steps):
        t0 = time.perf_counter()
        u = step(x)
        times.append(time.perf_counter() - t0)
        x = scenario.system.step(x, u, w[t])
    return np.array(times[1:])          # the first call includes CasADi's JIT-free setup


def memory_benchmark(runs_list=(1000, 10000), method: str = "psmpc-fixed", case_name: str = "academic") -> list:
    """Peak Python heap (tracemalloc) of an in-process campaign without trajectories, per run count."""
    import tracemalloc

    from .cases.runner import run_case

    out = []
    for runs in runs_list:
        tracemalloc.start()
        t0 = time.perf_counter()
        run_case(builtin_case(case_name), method, runs=runs, workers=1)
        seconds = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out.append({"runs": runs, "peak_MB": peak / 2**20, "seconds": seconds})
    return out


def throughput_benchmark(workers_list=(1, 2), runs: int = 2000, method: str = "psmpc-fixed",
                         case_name: str = "academic", dask: bool = True) -> list:
    """Monte Carlo runs per second on local worker processes and, if installed, a local Dask cluster.

    ``overhead`` is the share of the wall time not spent simulating: 1 - (in-process time / workers) / wall.
    """
    from .cases.runner import run_case

    case = builtin_case(case_name)
    run_case(case, method, runs=20, workers=1)                       # warm up: imports, caches
    t0 = time.perf_counter()
    run_case(case, method, runs=runs, workers=1)
    serial = time.perf_counter() - t0
    out = []
    for w in workers_list:
        t0 = time.perf_counter()
        res = run_case(case, method, runs=runs, workers=w).result
        seconds = time.perf_counter() - t0
        out.append({"executor": "local processes" if w > 1 else "in-process", "workers": w, "runs": runs,
                    "seconds": seconds, "runs_per_s": runs / seconds, "batches": res.batches,
                    "overhead": max(0.0, 1 - serial / w / seconds)})
    if dask:
        try:
            import distributed
        except ImportError:
            return out
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      dashboard_address=":0") as cluster, distributed.Client(cluster) as client:
            client.wait_for_workers(2)
            run_case(case, method, runs=20, executor=client)          # warm the workers (imports, design)
            t0 = time.perf_counter()
            res = run_case(case, method, runs=runs, executor=client).result
            seconds = time.perf_counter() - t0
        out.append({"executor": "dask LocalCluster", "workers": 2, "runs": runs, "seconds": seconds,
                    "runs_per_s": runs / seconds, "batches": res.batches, "overhead": max(0.0, 1 - serial / 2 / seconds)})
    return out


def batch_benchmark(runs: int = 20000, method: str = "psmpc-fixed", case_name: str = "academic",
                    warm_up: int = 20, alone_runs: int | None = None) -> dict:
    """Closed-loop steps per second on one core, runs stepped together (the default ``--batch``) and one at a
    time (``--batch 1``) right after it, in this process, on the same design; and whether the two documents agree
    apart from times. The Monte Carlo alone is timed (the design, the same for both, is left out).

    ``alone_runs``: one at a time is timed on that many runs only (the building's take seconds each), and the
    documents compared are those of these runs both ways; the batched rate is that of all ``runs``.
    """
    from .sim.batch import default_batch
    from .sim.montecarlo import monte_carlo

    _, scenario = scenario_for(builtin_case(case_name), method)
    batch = default_batch(scenario)
    monte_carlo(scenario, warm_up, 0, workers=1, batch=batch)        # warm up: imports, regions, caches
    few = runs if alone_runs is None else min(runs, alone_runs)
    seconds, docs = {}, {}
    for label, b, n in (("batched", batch, runs), ("one_at_a_time", 1, few)):
        t0 = time.perf_counter()
        res = monte_carlo(scenario, n, 0, workers=1, batch=b)
        seconds[label] = time.perf_counter() - t0
        if n == few:
            doc = res.document(case_name, method)
            docs[label] = json.loads(json.dumps({k: v for k, v in doc.items() if k != "step_time_ms"}))
    if "batched" not in docs:                   # the same runs both ways, for the comparison
        doc = monte_carlo(scenario, few, 0, workers=1, batch=batch).document(case_name, method)
        docs["batched"] = json.loads(json.dumps({k: v for k, v in doc.items() if k != "step_time_ms"}))
    out = {"case": case_name, "method": method, "runs": runs, "runs_one_at_a_time": few, "steps": scenario.steps,
           "batch": min(batch, runs),
           "steps_per_second_batched": runs * scenario.steps / seconds["batched"],
           "steps_per_second_one_at_a_time": few * scenario.steps / seconds["one_at_a_time"],
           "counts_identical": _same_counts(docs["batched"], docs["one_at_a_time"]),
           "identical_apart_from_times": docs["batched"] == docs["one_at_a_time"]}
    out["ratio"] = out["steps_per_second_batched"] / out["steps_per_second_one_at_a_time"]
    try:
        out["load_average"] = list(os.getloadavg())
    except OSError:  # pragma: no cover - platforms without it
        out["load_average"] = None
    return out


def _print_batch(batch: dict, out) -> None:
    alone = batch.get("runs_one_at_a_time", batch["runs"])
    out(f"batched closed loops ({batch['case']}, {batch['method']}, {batch['runs']} runs, one core): "
        f"{batch['steps_per_second_batched']:.0f} steps/s with --batch {batch['batch']}, "
        f"{batch['steps_per_second_one_at_a_time']:.0f} with --batch 1"
        + (f" ({alone} runs)" if alone != batch["runs"] else "") + f": {batch['ratio']:.1f}x; documents "
        + (f"of {alone} runs " if alone != batch["runs"] else "")
        + ("identical apart from times" if batch["identical_apart_from_times"] else
           "equal in counts and strategies, costs to round-off" if batch["counts_identical"] else "DIFFERENT")
        + (f" (load average {batch['load_average'][0]:.1f})" if batch["load_average"] else ""))


def psmpc_of_benchmark(steps: int = 25, seeds: int = 2, case_name: str = "of-double-integrator") -> dict:
    """psmpc-of per step before (``solver="legacy"``: no regulariser, unscaled SDP with M, cvxpy's compiled path,
    up to 3 convex-concave iterations) and after (the default fast path) on the same states, interleaved.

    A closed loop of the fast controller records each step's controller state and measurement; at every such
    state both controllers are put in it and timed on the same step, in alternating order. Returns the medians
    (ms), their ratio and the SDP solves per step of each.
    """
    import copy

    from .control.output_feedback import OptimisedOutputFeedbackPSMPC

    case = builtin_case(case_name)
    design, scenario = scenario_for(case, "psmpc-of")
    state = ("t", "_x_hat", "_S11_pred", "_prev", "_M_guess")
    ctrls = {label: OptimisedOutputFeedbackPSMPC(design, case.simulation.x0, solver=label)
             for label in ("legacy", "fast")}
    times = {label: [] for label in ctrls}
    solves = dict.fromkeys(ctrls, 0)
    clock = time.perf_counter
    for seed in range(seeds):
        w, v, _ = _noise_of(scenario, seed)
        for label, c in ctrls.items():
            solves[label] += c.sdp_solves
            c.reset()
        driver = ctrls["fast"]
        x = scenario.x0.copy()
        for t in range(steps):
            saved = {name: copy.deepcopy(getattr(driver, name)) for name in state}
            y = design.C @ x + v[t]
            order = ("legacy", "fast") if t % 2 == 0 else ("fast", "legacy")
            u = None
            for label in order:
                c = ctrls[label]
                for name in state:
                    setattr(c, name, copy.deepcopy(saved[name]))
                t0 = clock()
                out = c.step(y)
                times[label].append(clock() - t0)
                if label == "fast":
                    u = out
            x = scenario.system.step(x, u, w[t])
    n = seeds * steps
    for label, c in ctrls.items():
        solves[label] += c.sdp_solves
    out = {"case": case_name, "steps": n,
           **{f"{label}_ms": _stats(np.array(v)) for label, v in times.items()},
           **{f"{label}_sdp_solves_per_step": solves[label] / n for label in ctrls}}
    out["ratio"] = out["legacy_ms"]["median_ms"] / out["fast_ms"]["median_ms"]
    return out


def _noise_of(scenario, seed: int):
    """(w, v, rng) of run ``seed`` as the simulator draws them (process noise, then measurement noise)."""
    from .sim.closed_loop import noise_sequences

    return noise_sequences(scenario, np.random.SeedSequence(seed))


def _same_counts(a: dict, b: dict) -> bool:
    """Counts and strategies equal (costs may differ in the last digits: sums grouped differently)."""
    keys = ("infeasible_steps", "fallback_steps", "strategy_counts", "saturated_steps")
    rows = [[{k: r[k] for k in ("violations", "counted", "violation_rate_by_step", "worst_step")} for r in d["constraints"]]
            for d in (a, b)]
    return all(a.get(k) == b.get(k) for k in keys) and rows[0] == rows[1]


def _stats(t: np.ndarray) -> dict:
    return {"median_ms": float(np.median(t) * 1e3), "p95_ms": float(np.percentile(t, 95) * 1e3), "samples": int(t.size)}


def run_bench(json_path=None, quick: bool = False,
              parts=("latency", "peers", "memory", "throughput", "batch", "batch-building", "scaling",
                     "scaling-network", "tracking", "fleets", "psmpc-of"),
              out=print) -> dict:
    """Measure and print; write JSON to ``json_path`` if given.

    ``parts`` selects the sections (the report runs latency, peers and scaling); ``out`` prints a line.
    """
    print = out or (lambda *_: None)  # noqa: A001 - every line of this function goes to ``out``
    entries = []
    compared = (("psmpc-fixed", "academic", 20), ("psmpc-fixed", "double-integrator", 50),
                ("psmpc", "double-integrator", 50))
    for method, case_name, steps in (compared if "latency" in parts else ()):
        case = builtin_case(case_name)
        design, scenario = scenario_for(case, method)
        reps = 5 if quick else 25
        pairs = [_latency_with_floor(scenario, steps, seed) for seed in range(reps)]
        ours, floor = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
        ref = np.concatenate([_reference_times(design, scenario, steps) for _ in range(1 if quick else 3)])
        rebuilt = _reference_times(design, scenario, min(steps, 10), rebuild=True) if method == "psmpc-fixed" else None
        entry = {"method": method, "case": case_name, "ours": _stats(ours), "cvxpy_compiled_once": _stats(ref),
                 "cvxpy_rebuilt_each_step": None if rebuilt is None else _stats(rebuilt),
                 "solver_floor_daqp_s1": _stats(floor),
                 "speedup_vs_cvxpy": float(np.median(ref) / np.median(ours)),
                 "ratio_to_floor": float(np.median(ours) / np.median(floor)),
                 **_solves_per_step(scenario, steps),
                 "thesis_s": _thesis_seconds(method, case_name)}
        if method == "psmpc-fixed":          # the same, with every QP on DAQP
            plain_case = dataclasses.replace(case, controller=dataclasses.replace(case.controller,
                                                                                  explicit_regions=False))
            _, plain_scenario = scenario_for(plain_case, method)
            pairs = [_latency_with_floor(plain_scenario, steps, seed) for seed in range(reps)]
            plain, plain_floor = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
            entry["ours_without_regions"] = _stats(plain)
            entry["ratio_to_floor_without_regions"] = float(np.median(plain) / np.median(plain_floor))
        entries.append(entry)
        print(f"{method:12s} {case_name:18s} ours {entry['ours']['median_ms']:8.4f} ms (p95 "
              f"{entry['ours']['p95_ms']:7.4f}) | cvxpy compiled once {entry['cvxpy_compiled_once']['median_ms']:8.3f} ms"
              f" -> {entry['speedup_vs_cvxpy']:5.1f}x | DAQP floor {entry['solver_floor_daqp_s1']['median_ms']:.4f} ms"
              f" ({entry['ratio_to_floor']:.1f}x; {entry['qp_solves_per_step']:.2f} QP solutions, "
              f"{entry['solver_calls_per_step']:.2f} solver calls per step)"
              + (f" | without regions {entry['ours_without_regions']['median_ms']:.4f} ms "
                 f"({entry['ratio_to_floor_without_regions']:.1f}x)" if "ours_without_regions" in entry else "")
              + (f" | rebuilt each step {entry['cvxpy_rebuilt_each_step']['median_ms']:.1f} ms"
                 if entry["cvxpy_rebuilt_each_step"] else "")
              + (f" | thesis {entry['thesis_s'] * 1e3:.0f} ms" if entry["thesis_s"] else ""))
    alone = (("nominal", "academic", 20, 25), ("robust", "academic", 20, 25), ("tsmpc", "academic", 20, 25),
             ("avsmpc", "academic", 20, 25), ("ssmpc", "academic", 20, 10),
             ("psmpc-fixed", "four-room", 100, 5), ("nominal", "four-room", 100, 5), ("tsmpc", "four-room", 100, 5),
             ("avsmpc", "four-room", 100, 5), ("ssmpc", "four-room", 10, 1),
             ("psmpc-fixed", "building", 72, 2), ("avsmpc", "building", 72, 2), ("nominal", "building", 72, 1),
             ("psmpc-of-fixed", "of-double-integrator", 25, 25), ("psmpc-of", "of-double-integrator", 25, 2),
             ("ifsmpc", "academic", 20, 25), ("rismpc", "academic", 20, 25), ("ifsmpc", "double-integrator", 50, 25),
             ("rismpc", "double-integrator", 50, 25), ("ifsmpc", "building", 72, 2), ("rismpc", "building", 72, 2))
    for method, case_name, steps, reps in (alone if "latency" in parts else ()):
        _, scenario = scenario_for(builtin_case(case_name), method)
        ours = np.concatenate([_closed_loop_times(scenario, steps, seed) for seed in range(2 if quick else reps)])
        entry = {"method": method, "case": case_name, "ours": _stats(ours), "cvxpy_compiled_once": None,
                 "cvxpy_rebuilt_each_step": None, "solver_floor_daqp_s1": None, "speedup_vs_cvxpy": None,
                 "ratio_to_floor": None, "thesis_s": _thesis_seconds(method, case_name)}
        entries.append(entry)
        print(f"{method:14s} {case_name:20s} ours {entry['ours']['median_ms']:8.3f} ms (p95 {entry['ours']['p95_ms']:7.3f})"
              + (f" | thesis {entry['thesis_s'] * 1e3:.0f} ms" if entry["thesis_s"] else ""))
    peers = []
    for case_name in (("academic", "four-room") if "peers" in parts else ()):
        dm = _dompc_times(case_name, 12 if quick else 40)
        ours_nom = [e for e in entries if e["method"] == "nominal" and e["case"] == case_name]
        ours_fix = [e for e in entries if e["method"] == "psmpc-fixed" and e["case"] == case_name]
        if dm is None:
            print("do-mpc not installed: pip install 'stochmpc[bench]' to compare against it")
            break
        row = {"case": case_name, "do_mpc_nominal": _stats(dm)}
        for label, found in (("nominal", ours_nom), ("psmpc-fixed", ours_fix)):
            if found:
                row[f"speedup_{label}_vs_do_mpc"] = float(np.median(dm) * 1e3 / found[0]["ours"]["median_ms"])
        peers.append(row)
        print(f"do-mpc nominal {case_name:12s} {row['do_mpc_nominal']['median_ms']:8.3f} ms | ours nominal "
              f"{row.get('speedup_nominal_vs_do_mpc', float('nan')):5.1f}x faster | psmpc-fixed "
              f"{row.get('speedup_psmpc-fixed_vs_do_mpc', float('nan')):5.1f}x faster")
    memory = memory_benchmark((500, 5000) if quick else (1000, 10000)) if "memory" in parts else []
    for m in memory:
        print(f"memory: {m['runs']:6d} runs without trajectories, peak {m['peak_MB']:.2f} MB ({m['seconds']:.1f} s)")
    throughput = throughput_benchmark((1, 2), 400 if quick else 2000) if "throughput" in parts else []
    for t in throughput:
        print(f"throughput: {t['executor']:18s} {t['workers']} worker(s) {t['runs_per_s']:8.1f} runs/s "
              f"({t['batches']} batches, {100 * t['overhead']:.0f} % not simulating)")
    batch = batch_benchmark(2000 if quick else 20000) if "batch" in parts else None
    if batch is not None:
        _print_batch(batch, print)
    # the building: a weather preview and time-varying bounds, one day of 15-minute steps per run
    batch_building = (batch_benchmark(64 if quick else 604, case_name="building", warm_up=2,
                                      alone_runs=3 if quick else 10)
                      if "batch-building" in parts else None)
    if batch_building is not None:
        _print_batch(batch_building, print)
    scaling = None
    if "scaling" in parts:
        from .scaling import scaling_study

        scaling = scaling_study(quick=quick, progress=print)
        for axis, methods in scaling.items():
            for method, res in methods.items():
                print(f"scaling exponent of {method:12s} in {axis}: {res['exponent']:.2f}")
    network = None
    if "scaling-network" in parts:
        from .experiments.chapter6 import network_scaling

        network = network_scaling(quick=quick, compare_M=1024)
        for M, d, a, n, p in zip(network["M"], network["design_s"], network["agent_step_ms"], network["network_step_ms"],
                                 network["network_step_ms_per_agent"]):
            print(f"dpsmpc chain M = {M:5d}: design {d:7.2f} s, agent step {1e3 * a:7.1f} us, network step {n:8.2f} ms "
                  f"stacked, {p:8.2f} ms agents one by one")
        c = network["stacked_vs_per_agent"]
        for path, label in (("stacked", "stacked"), ("per_agent", "one by one")):
            print(f"dpsmpc {c['M']}-agent chain, agents {label:10s}: network step {c[f'network_step_ms_{path}']:8.3f} ms, "
                  f"four-tank {c[f'four_tank_step_ms_{path}']:6.3f} ms: ratio {c[f'ratio_{path}']:7.1f}x "
                  f"({c['runs']} runs x {c['steps']} steps each, interleaved)")
        print(f"dpsmpc {c['M']}-agent chain: stacking {c['speedup']:.1f}x faster, records "
              + ("identical" if c["records_identical"] else "DIFFERENT"))
        for M, d, st in zip(network["central"]["M"], network["central"]["design_s"], network["central"]["step_ms"]):
            print(f"psmpc-fixed (centralised) M = {M:5d}: design {d:7.2f} s, step {1e3 * st:7.1f} us")
        print(f"dpsmpc slopes in M: design {network['design_s_slope']:.2f}, agent step {network['agent_step_ms_slope']:.2f}")
    tracking = None
    if "tracking" in parts:
        from .experiments.chapter7 import tracking_bench

        tracking = tracking_bench(quick=quick)
        for name, r in tracking.items():
            print(f"dpc {name:20s} agent step {1e3 * r['agent_step_ms_median']:6.1f} us (p95 "
                  f"{1e3 * r['agent_step_ms_p95']:6.1f}), network step {1e3 * r['network_step_ms_median']:6.1f} us"
                  + (f" | centralised tracking MPC of the collective system {1e3 * r['centralised_step_ms_median']:6.1f}"
                     " us" if "centralised_step_ms_median" in r else ""))
    fleets = None
    if "fleets" in parts:
        from .experiments.orca import SWIRL, fleet_bench

        fleets = fleet_bench(quick=quick)
        for r in fleets:
            if "case" in r:
                print(f"dpsmpc-tracking {r['case']:15s}: agent step {1e3 * r['agent_step_ms_median']:6.1f} us (p95 "
                      f"{1e3 * r['agent_step_ms_p95']:6.1f})")
                continue
            print(f"{r['robots']}-robot circle swap, {r['runs']} runs on the same draws: collisions along the "
                  "continuous path (fraction of runs, 95% CI) | every robot at its goal: runs, median time | runs "
                  "deadlocked | step (every robot, one tau)")
            for label, x in (("dpsmpc-tracking", r["ours"]), (f"dpsmpc-tracking swirl {SWIRL:g}", r["ours_swirl"])):
                if x is not None:
                    print(f"  {label:44s} {_fleet_line(x)} (peak speed {x['peak_speed']:.1f} m/s)")
            o = r["orca"]
            if o is None:
                print("  ORCA: pip install 'stochmpc[bench]' (pyrvo)")
                continue
            b = o["best"]
            label = f"ORCA best: +{b['margin_m']:.2g} m, horizon {b['time_horizon_s']:g} s, |v| <= {o['max_speed']:g}"
            print(f"  {label:44s} {_fleet_line(b)} (library {b['library_step_ms_median']:.3f} ms)")
            for x in o["sweep"]:
                label = f"ORCA radius +{x['margin_m']:.2f} m, horizon {x['time_horizon_s']:g} s"
                print(f"    {label:42s} {_fleet_line(x)}")
        # the general case of §8.1-8.2: linear coupling chance constraints (platoon-4)
        doc_p = run_case(builtin_case("platoon-4"), "dpsmpc-tracking", runs=1 if quick else 4, workers=1).document
        platoon = {"agent_step_ms_median": doc_p["agent_step_time_ms"]["median"],
                   "network_step_ms_median": doc_p["network_step_time_ms"]["median"],
                   "message_floats_per_step": doc_p["message_floats_per_step"]}
        fleets.append({"case": "platoon-4", **platoon})
        print(f"dpsmpc-tracking platoon-4 (coupling rows (8.3c)): agent step {1e3 * platoon['agent_step_ms_median']:6.1f}"
              f" us, network step {platoon['network_step_ms_median']:6.2f} ms, "
              f"{platoon['message_floats_per_step']:.0f} numbers per step")
    psmpc_of = psmpc_of_benchmark(steps=10 if quick else 25, seeds=1 if quick else 2) if "psmpc-of" in parts else None
    if psmpc_of is not None:
        print(f"psmpc-of {psmpc_of['case']} ({psmpc_of['steps']} steps, same states, interleaved): before "
              f"{psmpc_of['legacy_ms']['median_ms']:.1f} ms ({psmpc_of['legacy_sdp_solves_per_step']:.2f} SDPs per step), "
              f"after {psmpc_of['fast_ms']['median_ms']:.1f} ms ({psmpc_of['fast_sdp_solves_per_step']:.2f}): "
              f"{psmpc_of['ratio']:.1f}x")
    doc = {"machine": platform.machine(), "python": platform.python_version(), "entries": entries,
           "peers": peers, "memory": memory, "throughput": throughput, "batch": batch, "batch_building": batch_building,
           "scaling": scaling, "scaling_network": network, "tracking": tracking, "fleets": fleets, "psmpc_of": psmpc_of}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(doc, indent=2))
    return doc


def _fleet_line(x: dict) -> str:
    """One side-by-side row of the fleet comparison (``experiments.orca``)."""
    lo, hi = x["runs_with_any_collision_ci95"]
    t = x["time_all_at_goal_s_median"]
    return (f"{x['runs_with_any_collision']:.2f} [{lo:.2f}, {hi:.2f}] | {x['all_goals_reached']:.2f}, "
            f"{'-' if t is None else f'{t:.0f} s':>5s} | {x['runs_with_deadlock']:2d} | {x['step_ms_median']:7.2f} ms")
