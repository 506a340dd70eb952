"""Batched closed loops with a preview (issue 24): the building's psmpc-fixed, the document the same whatever B."""

import json
from functools import partial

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


def _random_preview_scenario(seed):
    """A small random plant under psmpc-fixed with a random preview (offsets, bound changes of every row): the draws
    of the fuzzing that tried this stepper (2-4 states, both reset policies, constraints_from 0-3, hard input limits
    in half of them; x0 shrunk until S1 exists there)."""
    r = np.random.default_rng(seed)
    n, m = int(r.integers(2, 5)), int(r.integers(1, 3))
    A = r.normal(size=(n, n))
    A *= r.uniform(0.7, 1.15) / max(abs(np.linalg.eigvals(A)))
    plant = sm.LinearSystem(A=A, B=r.normal(size=(n, m)))
    noise = sm.make_noise("gaussian", cov=np.eye(n) * r.uniform(0.02, 0.3) ** 2)
    cons = [sm.ChanceConstraint("state", a=r.normal(size=n), b=float(r.uniform(0.3, 1.5)), p=float(r.uniform(0.05, 0.3)))
            for _ in range(int(r.integers(1, 4)))]
    if r.random() < 0.8:
        umax = r.uniform(0.3, 2.0, size=m)
        cons += sm.box_constraints("input", lower=-umax, upper=umax, p=float(r.uniform(0.02, 0.2)))
    N, steps = int(r.integers(3, 8)), int(r.integers(15, 40))
    T = steps + N + 2
    offset = r.normal(size=(T, n)) * r.uniform(0, 0.3) * (r.random(size=(T, 1)) < 0.7)
    delta = np.zeros((T, len(cons)))
    mask = r.random(size=(T, len(cons))) < 0.4
    delta[mask] = r.normal(size=mask.sum()) * r.uniform(0.05, 0.6)
    if r.random() < 0.5:
        delta = np.cumsum(delta * 0.3, axis=0)
    preview = sm.Preview(offset, delta)
    design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=float(r.uniform(0.1, 2)), N=N,
                             terminal_set=bool(r.random() < 0.3), terminal_inputs=bool(r.random() < 0.5))
    first = int(r.integers(0, 4)) if r.random() < 0.5 else 0
    policy = "cost" if r.random() < 0.5 else "feasible"
    factory = partial(sm.FixedGainPSMPC, design, constraints_from=first, preview=preview, reset_policy=policy)
    limits = None
    if r.random() < 0.5:
        u = r.uniform(0.2, 1.5, size=m)
        limits = (-u, u)
    x0 = r.normal(size=n) * r.uniform(0.1, 1.5)
    for _ in range(4):
        try:
            factory().step(x0)
            break
        except sm.InfeasibleStart:
            x0 = x0 * 0.3
    return sm.Scenario(plant, noise, tuple(cons), factory, x0=x0, steps=steps, Q=np.eye(n), R=np.eye(m),
                       constraints_from=first, preview=preview, input_limits=limits)


def _same_records(alone, together):
    for a, b in zip(alone, together, strict=True):
        assert a.counts == b.counts
        assert np.array_equal(a.violations, b.violations)
        assert np.array_equal(a.strategy_steps, b.strategy_steps)
        assert (a.saturated is None) == (b.saturated is None)
        assert a.saturated is None or np.array_equal(a.saturated, b.saturated)
        np.testing.assert_allclose(b.x, a.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(b.excess, a.excess, rtol=1e-9, atol=1e-9)
        assert b.cost == pytest.approx(a.cost, rel=1e-9)


# seed 11: reset_policy "cost", constraints_from 2, hard input limits; seed 29: "feasible", constraints_from 3, four
# states. In both, S1 is often infeasible and S2 fails (no terminal set: the shifted plan violates a row), so the
# fallback is taken through the scalar step with the loop's state loaded, and the loops after it go on from the
# shifted plan; S2 succeeds at other steps
@pytest.mark.parametrize("seed", [11, 29])
def test_random_preview_records_match_one_at_a_time(seed):
    sc = _random_preview_scenario(seed)
    assert sc.constraints_from > 0 and isinstance(batched_controller(sc.controller_factory, 2), BatchedPreviewPSMPC)
    seeds = [run_seed(seed, k) for k in range(8)]
    alone = [sm.simulate(sc, s, keep_trajectory=True) for s in seeds]
    for B in (3, 8):
        together = [r for s in range(0, 8, B) for r in simulate_batch(sc, seeds[s:s + B], [True] * len(seeds[s:s + B]))]
        _same_records(alone, together)
    total = {k: sum(a.counts[k] for a in alone) for k in alone[0].counts}
    assert total["fallback"] > 0                                   # S2 failed: the fallback path ran
    assert total["predict"] > total["fallback"] and total["reset"] > 0   # S2 solved, and S1, at other steps
    if sc.input_limits is not None:
        assert sum(a.saturated.sum() for a in alone) > 0           # the plant got clipped inputs


# Found by fuzzing: with DAQP's default primal tolerance (10^-6) its answer to a QP depended on where it started (the
# loop's own last active set one at a time, another loop's in the batched stepper's shared workspace): seed 1209
# (runs 3-5, t = 10): the scalar path's S2 stopped 9.4e-7 outside a row, 2.9e-5 away from the optimum the batched
# region gives exactly; seed 290 (runs 6-7, t = 4): an S2 infeasible by 1.4e-7 was "optimal" for the loop's fresh
# workspace and "infeasible" for the shared one (a fallback more, batched). ParametricQP now asks DAQP for 10^-9
# (control.qp.PRIMAL_TOL, the regions' tolerance), and both paths agree whatever the start.
@pytest.mark.parametrize("seed,runs", [(1209, (3, 4, 5)), (290, (6, 7))])
def test_random_preview_solver_tolerance(seed, runs):
    sc = _random_preview_scenario(seed)
    seeds = [run_seed(seed, k) for k in runs]
    _same_records([sm.simulate(sc, s, keep_trajectory=True) for s in seeds],
                  simulate_batch(sc, seeds, [True] * len(seeds)))
