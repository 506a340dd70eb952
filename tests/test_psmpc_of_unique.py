"""psmpc-of (issue 24 item 3): one optimum per SDP, and the fast path's plans are the reference's.

The S1/S2 SDPs of OptimisedOutputFeedbackPSMPC carry the strictly convex term REGULARISER * sum ||Z_k / z||^2
and M at its least feasible value, so their optimum is unique. The reference solves the same problem through
cvxpy's Problem.solve at tolerances 1e-9 (``solver="reference"``); the fast path (the default) solves it on
Clarabel directly from cvxpy's parametric program, one convex-concave iteration when M_lin is already a fixed
point. Timing is not tested here (``stochmpc bench --parts psmpc-of``).
"""

import copy
import dataclasses

import numpy as np
import pytest

import stochmpc as sm
import stochmpc.control.output_feedback as of
from stochmpc._checks import InputError
from stochmpc.cases.runner import scenario_for
from stochmpc.sim.closed_loop import noise_sequences

STATE = ("t", "_x_hat", "_S11_pred", "_prev", "_M_guess")
ZERO = np.zeros((2, 2))


@pytest.fixture(scope="module")
def of_case():
    case = sm.builtin_case("of-double-integrator")
    design, scenario = scenario_for(case, "psmpc-of")
    return case, design, scenario


def _controller(of_case, solver="fast", **options):
    case, design, _ = of_case
    c = of.OptimisedOutputFeedbackPSMPC(design, case.simulation.x0, solver=solver)
    if options:
        c.REFERENCE_OPTIONS = dict(c.REFERENCE_OPTIONS, **options)
    return c


def _rel(a, b) -> float:
    return max(float(np.abs(x - y).max() / max(np.abs(y).max(), 1e-300)) for x, y in zip(a, b))


def test_fast_steps_equal_the_reference_along_a_closed_loop(of_case):
    case, design, scenario = of_case
    fast, ref = _controller(of_case), _controller(of_case, "reference")
    assert all(p["direct"] not in (None, False) for p in fast._problems.values())     # the direct path ran
    w, v, _ = noise_sequences(scenario, np.random.SeedSequence(3))
    x = case.simulation.x0.copy()
    for t in range(8):
        for name in STATE:                          # the reference steps from the fast controller's state
            setattr(ref, name, copy.deepcopy(getattr(fast, name)))
        y = design.C @ x + v[t]
        u_ref, u = ref.step(y), fast.step(y)
        assert fast.info.strategy == ref.info.strategy and not fast.info.fallback
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-6)                        # the applied input
        np.testing.assert_allclose(fast._prev["ubar"], ref._prev["ubar"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(fast._prev["K"], ref._prev["K"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(fast.x_hat, ref.x_hat, rtol=0, atol=1e-6)           # (5.4) with L_0
        x = scenario.system.step(x, u, w[t])


def test_fast_s1_and_s2_plans_equal_the_reference(of_case):
    case, design, _ = of_case
    fast, ref = _controller(of_case), _controller(of_case, "reference")
    for x0 in ([5.0, -1.5], [3.0, -1.0], [0.2, 0.1], [-4.0, 1.5]):
        x0 = np.array(x0)
        a = fast._solve(x0, fast._S11_pred, ZERO, 0, "reset")
        b = ref._solve(x0, ref._S11_pred, ZERO, 0, "reset")
        np.testing.assert_allclose(a["ubar"], b["ubar"], rtol=0, atol=1e-6)
        assert abs(a["cost"] - b["cost"]) <= 1e-6 * max(1.0, abs(b["cost"]))
    fast.step(design.C @ case.simulation.x0)
    cand = fast._candidate()
    for c in (fast, ref):
        c._M_guess = copy.deepcopy(fast._M_guess)
    a = fast._solve(cand["xbar0"], cand["S11"], cand["S22"], 1, "predict")          # S2, gains K_k optimised
    b = ref._solve(cand["xbar0"], cand["S11"], cand["S22"], 1, "predict")
    np.testing.assert_allclose(a["ubar"], b["ubar"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a["K"], b["K"], rtol=0, atol=1e-6)


def test_fast_path_without_the_direct_solve_falls_back_to_cvxpy(of_case, monkeypatch):
    """If cvxpy's internals are not what the direct path expects, the same problem goes through solve_compiled."""
    monkeypatch.setattr(of.OptimisedOutputFeedbackPSMPC, "_compile_direct",
                        lambda self, prob: prob.update(direct=False))
    case, design, _ = of_case
    own = dataclasses.replace(design)          # a design no controller has built its problems for yet
    fallback = of.OptimisedOutputFeedbackPSMPC(own, case.simulation.x0)
    assert all(p["direct"] is False for p in fallback._problems.values())
    ref = _controller(of_case, "reference")
    x0 = np.array([3.0, -1.0])
    a = fallback._solve(x0, fallback._S11_pred, ZERO, 0, "reset")
    b = ref._solve(x0, ref._S11_pred, ZERO, 0, "reset")
    np.testing.assert_allclose(a["ubar"], b["ubar"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("x0", [[5.0, -1.5], [3.0, -1.0], [0.2, 0.1]])
def test_the_optimum_is_unique_across_solver_settings(of_case, x0):
    x0 = np.array(x0)
    base = _controller(of_case, "reference")
    b = base._solve(x0, base._S11_pred, ZERO, 0, "reset")
    for options in ({"chordal_decomposition_enable": True}, {"iterative_refinement_enable": True},
                    {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}, {"equilibrate_enable": True}):
        c = _controller(of_case, "reference", **options)
        a = c._solve(x0, c._S11_pred, ZERO, 0, "reset")
        # measured: Z within 3e-5, M within 6e-5 (relative), u_bar within 5e-6. That spread is Clarabel's accuracy
        # at 1e-9 (1e-9 against 1e-10 alone gives 1.5e-5, and it stays there for eps up to 1e-1); without the
        # term it is 2e-4 (next test)
        assert _rel(a["Z"], b["Z"]) <= 5e-5 and _rel(a["M"], b["M"]) <= 1e-4, options
        np.testing.assert_allclose(a["ubar"], b["ubar"], rtol=0, atol=1e-5)


def test_without_the_term_z_is_not_determined(of_case, monkeypatch):
    """Two settings disagree on Z by 2e-4 when the strictly convex term is off (above the bound of the last test)."""
    monkeypatch.setattr(of, "REGULARISER", 0.0)
    x0 = np.array([5.0, -1.5])
    a, b = (_controller(of_case, "reference", chordal_decomposition_enable=chordal) for chordal in (False, True))
    za = a._solve(x0, a._S11_pred, ZERO, 0, "reset")["Z"]
    zb = b._solve(x0, b._S11_pred, ZERO, 0, "reset")["Z"]
    assert _rel(za, zb) > 1e-4


def test_solver_option_and_legacy_path(of_case):
    case, design, _ = of_case
    with pytest.raises(InputError, match="solver"):
        of.OptimisedOutputFeedbackPSMPC(design, case.simulation.x0, solver="quick")
    legacy, fast = _controller(of_case, "legacy"), _controller(of_case)
    _, _, scenario = of_case
    w, v, _ = noise_sequences(scenario, np.random.SeedSequence(1))
    x = case.simulation.x0.copy()
    for t in range(6):
        y = design.C @ x + v[t]
        u_legacy, u = legacy.step(y), fast.step(y)
        if t == 0:      # the unregularised plan is not determined beyond ~1e-5; the regularised one is near it
            np.testing.assert_allclose(u, u_legacy, rtol=0, atol=1e-2)
        x = scenario.system.step(x, u, w[t])
    # the warm start and the fixed-point stop: one SDP per S1 after the first steps, against two or three
    assert legacy.sdp_solves >= 12 and fast.sdp_solves < legacy.sdp_solves


# today's controller (solver="legacy", before the regulariser), 20 runs of the case, seed 0, measured once:
# every row 0 violations of 500 counted steps, run-clustered interval [0, 0.0083]; per-run cost mean 48.525,
# 95 % interval of the mean (t, 19 degrees of freedom) [47.30, 49.75]; reset/predict 445/55, no fallback.
# The fast path on the same runs: 0, 1 (u <= 1), 0 violations; cost mean 48.489; 445/55; no fallback.
LEGACY_VIOLATION_CI = (0.0, 0.0083)
LEGACY_COST_CI = (47.30, 49.75)


@pytest.mark.slow
def test_closed_loop_statistics_within_todays_intervals(of_case):
    from stochmpc.sim.montecarlo import monte_carlo

    case, design, scenario = of_case
    res = monte_carlo(dataclasses.replace(scenario, controller_factory=lambda: _controller(of_case)), 20, 0,
                      workers=1)
    doc = res.document(case.name, "psmpc-of")
    assert doc["infeasible_steps"] == 0 and doc["fallback_steps"] == 0
    for row in doc["constraints"]:
        assert row["violation_rate"] <= LEGACY_VIOLATION_CI[1]                 # ours inside today's interval
    lo, hi = LEGACY_COST_CI
    assert lo <= float(np.mean(res.cost)) <= hi


def test_controllers_of_one_design_share_the_sdps_and_give_a_fresh_ones_numbers(of_case):
    """The two SDPs are built and compiled once per design (not per run): a controller whose problems other
    controllers have solved at other states steps exactly as one on a copy of the design (its own problems)."""
    case, design, scenario = of_case
    used = _controller(of_case)
    w, v, _ = noise_sequences(scenario, np.random.SeedSequence(11))
    x = case.simulation.x0 + np.array([0.7, -0.4])
    for t in range(3):
        x = scenario.system.step(x, used.step(design.C @ x + v[t]), w[t])
    shared = _controller(of_case)
    fresh = of.OptimisedOutputFeedbackPSMPC(dataclasses.replace(design), case.simulation.x0)
    assert shared._problems is used._problems and fresh._problems is not used._problems
    w, v, _ = noise_sequences(scenario, np.random.SeedSequence(12))
    x = case.simulation.x0.copy()
    for t in range(5):
        y = design.C @ x + v[t]
        u_shared, u_fresh = shared.step(y), fresh.step(y)
        np.testing.assert_array_equal(u_shared, u_fresh)
        assert shared.info.strategy == fresh.info.strategy and shared.sdp_solves == fresh.sdp_solves
        x = scenario.system.step(x, u_shared, w[t])
    assert shared.sdp_solves > 0
