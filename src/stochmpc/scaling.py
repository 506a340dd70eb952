"""How the on-line step grows with the horizon N and the state dimension n (``stochmpc bench``, the report).

``psmpc-fixed`` is measured with every QP on DAQP (the condensed formulation's cost) and, as
``psmpc-fixed-regions``, as it runs by default, answering from critical regions where it can.
Plants are random but reproducible: A = rho Q' D Q scaled to spectral radius 1.02 (mildly
unstable), B with m = max(1, n // 4) random columns, B_w = I, Gaussian noise W = 0.01 I, box
chance constraints |x_i| <= 5 (p = 0.2) and |u_j| <= 2 (p = 0.1), x0 drawn inside the box. Each
point is the median step time of one closed loop; the exponent is the slope of log time
against log size over the larger half of the points. These are measurements, never asserted.
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial

import numpy as np

from .constraints import box_constraints
from .control.psmpc import FixedGainPSMPC, OptimisedGainPSMPC, SparseFixedGainPSMPC
from .control.scenario import ScenarioMPC
from .design.psmpc import design_psmpc
from .design.scenario import design_scenario
from .model import LinearSystem
from .noise import make_noise
from .sim.closed_loop import Scenario, simulate

FULL = {"N": {"psmpc-fixed": [5, 10, 20, 50, 100, 200], "psmpc-fixed-regions": [5, 10, 20, 50, 100, 200],
              "psmpc-fixed-sparse": [5, 10, 20, 50, 100, 200], "psmpc": [5, 10, 20, 40], "ssmpc": [5, 10, 15]},
        "n": {"psmpc-fixed": [2, 5, 10, 20, 50, 100], "psmpc-fixed-regions": [2, 5, 10, 20, 50, 100],
              "psmpc-fixed-sparse": [2, 5, 10, 20, 50, 100], "psmpc": [2, 4, 8], "ssmpc": [2, 4, 8]}}
QUICK = {"N": {"psmpc-fixed": [5, 20, 50], "psmpc-fixed-regions": [5, 20, 50], "psmpc-fixed-sparse": [5, 20, 50],
               "psmpc": [5, 10], "ssmpc": [5, 10]},
         "n": {"psmpc-fixed": [2, 10, 20], "psmpc-fixed-regions": [2, 10, 20], "psmpc-fixed-sparse": [2, 10, 20],
               "psmpc": [2, 4], "ssmpc": [2, 4]}}
# steps per closed loop: the region variant's median needs enough steps past the first solves
STEPS = {"psmpc-fixed-regions": 60}


def random_plant(n: int, seed: int = 0):
    """(system, noise, constraints, x0) of the scaling study."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, n]))
    m = max(1, n // 4)
    Qo, _ = np.linalg.qr(rng.normal(size=(n, n)))
    A = Qo @ np.diag(rng.uniform(0.5, 1.0, n)) @ Qo.T + 0.1 * rng.normal(size=(n, n)) / np.sqrt(n)
    A *= 1.02 / max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m)) / np.sqrt(n)
    system = LinearSystem(A, B, np.eye(n))
    noise = make_noise("gaussian", 0.01 * np.eye(n))
    cons = box_constraints("state", -5 * np.ones(n), 5 * np.ones(n), 0.2, n)
    cons += box_constraints("input", -2 * np.ones(m), 2 * np.ones(m), 0.1, m)
    x0 = rng.uniform(-4.0, 4.0, n)               # far enough out that constraints are active early on
    return system, noise, cons, x0


def _controller(method: str, system, noise, cons, N: int, terminal: bool):
    if method.startswith("psmpc-fixed"):
        d = design_psmpc(system, noise, cons, 1.0, 1.0, N, terminal_set=terminal)
        if method == "psmpc-fixed-sparse":
            return partial(SparseFixedGainPSMPC, d)
        # "psmpc-fixed": every QP on DAQP, the formulation's own cost; "-regions": the default controller
        return partial(FixedGainPSMPC, d, explicit_regions=method == "psmpc-fixed-regions")
    if method == "psmpc":
        d = design_psmpc(system, noise, cons, 1.0, 1.0, N, variant="optimised", terminal_set=terminal)
        return partial(OptimisedGainPSMPC, d)
    d = design_scenario(system, noise, cons, 1.0, 1.0, N, confidence=1e-3)
    return partial(ScenarioMPC, d)


def step_time(method: str, n: int, N: int, steps: int | None = None) -> float:
    """Median on-line step time (s) of ``method`` on the random plant of size n with horizon N."""
    steps = steps or STEPS.get(method, 12)
    system, noise, cons, x0 = random_plant(n)
    factory = _controller(method, system, noise, cons, N, terminal=n <= 10)
    sc = Scenario(system, noise, tuple(cons), factory, x0, steps, np.eye(n), np.eye(system.m))
    rec = simulate(dataclasses.replace(sc), np.random.SeedSequence(0))
    return float(np.median(rec.step_times[1:]))


def exponent(sizes, times) -> float:
    """Slope of log(time) against log(size) over the larger half of the points."""
    sizes, times = np.asarray(sizes, float), np.asarray(times, float)
    half = max(2, len(sizes) // 2 + len(sizes) % 2)
    return float(np.polyfit(np.log(sizes[-half:]), np.log(times[-half:]), 1)[0])


def scaling_study(quick: bool = False, progress=print) -> dict:
    """{"N": {method: {"sizes", "seconds", "exponent"}}, "n": {...}} at n = 4 (N sweep) and N = 10 (n sweep)."""
    grid = QUICK if quick else FULL
    out = {"N": {}, "n": {}}
    for axis in ("N", "n"):
        for method, sizes in grid[axis].items():
            secs = []
            for size in sizes:
                t0 = time.perf_counter()
                secs.append(step_time(method, 4 if axis == "N" else size, size if axis == "N" else 10))
                if progress:
                    progress(f"scaling {method:12s} {axis} = {size:4d}: {secs[-1] * 1e3:9.3f} ms per step "
                             f"({time.perf_counter() - t0:.1f} s with design)")
            out[axis][method] = {"sizes": sizes, "seconds": secs, "exponent": exponent(sizes, secs)}
    return out
