"""Batched closed loops with a preview (issue 24): the building's psmpc-fixed, the document the same whatever B."""

import json

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases.runner import run_case, scenario_for
from stochmpc.control.batched import BatchedPreviewPSMPC, batched_controller
from stochmpc.sim.batch import batch_supported, process_noise, simulate_batch
from stochmpc.sim.montecarlo import run_seed
from test_batch import COSTS, TIMES, _variant

# sums of products the batched path groups differently: to round-off (1e-9 relative), like test_batch's COSTS;
# the building block's energy and kelvin-hours are such sums, its violation frequencies are counts (exact)
ROUND_OFF = set(COSTS) | {"heating_energy_kwh", "comfort_violation_kelvin_hours"}

RUNS, STEPS = 16, 40          # 40 steps of 20 min: the evening's comfort bounds and the night's relaxation (4.18)


@pytest.fixture(scope="module")
def building():
    return sm.builtin_case("building")


def _compare(a, b, path="", loose=False):
    """Equal apart from times: exactly, but for the ROUND_OFF fields (and everything under them)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k not in TIMES:
                _compare(a[k], b[k], f"{path}.{k}", loose or k in ROUND_OFF)
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{path}[{i}]", loose)
    elif loose and isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), (path, a, b)
    else:
        assert a == b, (path, a, b)


def test_preview_scenario_is_batched(building):
    _, sc = scenario_for(building, "psmpc-fixed", steps=STEPS)
    assert sc.preview is not None
    assert batch_supported(sc)
    stepper = batched_controller(sc.controller_factory, 4)
    assert isinstance(stepper, BatchedPreviewPSMPC)
    # the other batched methods still refuse a preview: one at a time (and the CLI says so)
    _, tube = scenario_for(building, "tsmpc", steps=STEPS)
    assert batched_controller(tube.controller_factory, 4) is None and not batch_supported(tube)


@pytest.mark.parametrize("policy", ["feasible", "cost"])
def test_building_documents_identical_whatever_batch(building, policy):
    # "feasible" (the case's): S1 whenever it exists; "cost" (§3.2.4 as in the thesis): S1 only where it is not
    # dearer than the shifted candidate, so the candidate's cost with the preview is compared per loop too
    case = building if policy == "feasible" else _variant("building", controller__reset_policy=policy)
    docs = {B: run_case(case, "psmpc-fixed", runs=RUNS, steps=STEPS, seed=2, workers=1, batch=B).document
            for B in (1, 5, RUNS)}
    for B in (5, RUNS):
        _compare(docs[1], docs[B])
    json.dumps(docs[5])
    counts = docs[1]["strategy_counts"]
    assert counts["reset"] + counts["predict"] == RUNS * STEPS
    assert counts["predict"] > 0                 # S2 is exercised (the measurement violates a bound: no S1)
    assert any(c["violation_rate"] > 0 for c in docs[1]["constraints"])       # violations are counted


def test_building_records_match_one_at_a_time(building):
    _, sc = scenario_for(building, "psmpc-fixed", steps=30)
    seeds = [run_seed(4, k) for k in range(12)]
    alone = [sm.simulate(sc, s, keep_trajectory=True) for s in seeds]
    together = simulate_batch(sc, seeds, [True] * len(seeds))
    for a, b in zip(alone, together):
        assert a.counts == b.counts
        assert np.array_equal(a.violations, b.violations)
        assert np.array_equal(a.strategy_steps, b.strategy_steps)
        assert np.array_equal(a.saturated, b.saturated)
        np.testing.assert_allclose(b.x, a.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(b.excess, a.excess, rtol=1e-9, atol=1e-9)
        assert b.cost == pytest.approx(a.cost, rel=1e-9)


def test_preview_stepper_answers_from_regions(building):
    # loops in lockstep share the preview: most QPs are answered by a region met in the same step, and the
    # strategies are per loop (S1 where the measurement admits it, S2 where it violates a bound now)
    _, sc = scenario_for(building, "psmpc-fixed", steps=30)
    B, sys, pv = 24, sc.system, sc.preview
    W = process_noise(sc, [run_seed(1, k) for k in range(B)])
    stepper = batched_controller(sc.controller_factory, B)
    X = np.tile(np.asarray(sc.x0, dtype=float), (B, 1))
    seen = []
    for t in range(sc.steps):
        U = np.clip(stepper.step(X), *sc.input_limits)
        seen.append(stepper.strategy.copy())
        X = X @ sys.A.T + U @ sys.B.T + W[:, t] @ sys.Bw.T + pv.offset[t]
    seen = np.array(seen)
    # region hits against what is not shared: solver calls, fruitless products and whole scalar steps
    assert stepper.region_hits > stepper.misses + stepper.scalar_steps
    assert (seen == 1).any() and (seen == 2).any()
