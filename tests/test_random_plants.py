"""Recursive feasibility under unbounded noise on random plants (not only the thesis' examples)."""

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.sim import Scenario, monte_carlo


def _random_plant(seed: int):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    A = rng.normal(size=(n, n))
    A *= 1.15 / max(abs(np.linalg.eigvals(A)))            # open-loop unstable
    B = rng.normal(size=(n, 1))
    return sm.LinearSystem(A, B), n


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("variant", ["fixed", "optimised"])
def test_no_infeasible_step_under_student_t_noise(seed, variant):
    system, n = _random_plant(seed)
    if not system.is_stabilisable():
        pytest.skip("random plant not stabilisable")
    noise = sm.make_noise("student-t", 0.01 * np.eye(n), df=3.5)          # unbounded, heavy tails
    cons = sm.box_constraints("state", -np.ones(n), np.ones(n), 0.2, n) + sm.box_constraints("input", [-4.0], [4.0], 0.1, 1)
    design = sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5, variant=variant, tightening="cantelli")
    ctrl = sm.FixedGainPSMPC if variant == "fixed" else sm.OptimisedGainPSMPC
    from functools import partial

    steps = 400 if variant == "fixed" else 40
    scenario = Scenario(system, noise, tuple(cons), partial(ctrl, design), np.zeros(n), steps, np.eye(n), np.eye(1))
    res = monte_carlo(scenario, 3, seed=seed, workers=1)
    tot = res.totals()
    assert tot["infeasible"] == 0
    assert tot["fallback"] == 0
    for row in res.constraint_rows():
        assert row["violation_rate"] <= row["p"]          # Cantelli is distribution-free
