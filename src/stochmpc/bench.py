"""``stochmpc bench``: per-step latency of our controllers beside a cvxpy formulation of the same problem.

For ``psmpc-fixed`` the reference is the reset problem S1 written in cvxpy with parameters
(compiled once, DPP) and solved by the same QP solver family (OSQP via cvxpy if available,
else Clarabel); for ``psmpc`` it is the full S1 + S2 step with S1 also in cvxpy. Timing is
measured here, never in a pass/fail test.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

from .cases import builtin_case
from .cases.runner import scenario_for
from .sim.closed_loop import noise_sequence

THESIS_S = {("psmpc-fixed", "academic"): 0.076}


def _closed_loop_times(scenario, steps: int, seed: int = 0) -> np.ndarray:
    """Step times (s) of one closed loop of ``steps`` steps."""
    ctrl = scenario.controller_factory()
    w = noise_sequence(scenario.noise, np.random.SeedSequence(seed), steps)
    x, times = scenario.x0.copy(), []
    for t in range(steps):
        t0 = time.perf_counter()
        u = ctrl.step(x)
        times.append(time.perf_counter() - t0)
        x = scenario.system.step(x, u, w[t])
    return np.array(times)


def cvxpy_reset_problem(design, constraints_from: int = 0):
    """The S1 problem of ``design`` in cvxpy (parameter x_t), compiled once; returns (solve(x), problem)."""
    import cvxpy as cp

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


def _reference_times(design, states: np.ndarray) -> np.ndarray:
    solve, _ = cvxpy_reset_problem(design)
    solve(states[0])  # compile
    out = []
    for s in states:
        t0 = time.perf_counter()
        solve(s)
        out.append(time.perf_counter() - t0)
    return np.array(out)


def _states_visited(scenario, steps: int) -> np.ndarray:
    ctrl = scenario.controller_factory()
    w = noise_sequence(scenario.noise, np.random.SeedSequence(0), steps)
    x, xs = scenario.x0.copy(), []
    for t in range(steps):
        xs.append(x.copy())
        x = scenario.system.step(x, ctrl.step(x), w[t])
    return np.array(xs)


def _stats(t: np.ndarray) -> dict:
    return {"median_ms": float(np.median(t) * 1e3), "p95_ms": float(np.percentile(t, 95) * 1e3), "samples": int(t.size)}


def run_bench(json_path=None, quick: bool = False) -> dict:
    """Measure and print; write JSON to ``json_path`` if given."""
    entries = []
    for method, case_name, steps in (("psmpc-fixed", "academic", 20), ("psmpc-fixed", "double-integrator", 50),
                                     ("psmpc", "double-integrator", 50)):
        case = builtin_case(case_name)
        design, scenario = scenario_for(case, method)
        reps = 5 if quick else 25
        ours = np.concatenate([_closed_loop_times(scenario, steps, seed) for seed in range(reps)])
        states = _states_visited(scenario, steps)
        ref = np.concatenate([_reference_times(design, states) for _ in range(1 if quick else 3)])
        entry = {"method": method, "case": case_name, "ours": _stats(ours), "cvxpy_s1_compiled_once": _stats(ref),
                 "speedup_median": float(np.median(ref) / np.median(ours)),
                 "thesis_s": THESIS_S.get((method, case_name))}
        entries.append(entry)
        print(f"{method:12s} {case_name:18s} ours median {entry['ours']['median_ms']:8.3f} ms  p95 "
              f"{entry['ours']['p95_ms']:8.3f} ms | cvxpy (S1, compiled once) median "
              f"{entry['cvxpy_s1_compiled_once']['median_ms']:8.3f} ms | ratio {entry['speedup_median']:6.1f}x"
              + (f" | thesis {entry['thesis_s'] * 1e3:.0f} ms" if entry["thesis_s"] else ""))
    doc = {"machine": platform.machine(), "python": platform.python_version(), "entries": entries}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(doc, indent=2))
    return doc
