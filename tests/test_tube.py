"""t-SMPC (§4.1.1) and av-SMPC (§4.1.2): tightenings, terminal set, recursive feasibility, violation budget."""

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases import builtin_case
from stochmpc.cases.runner import run_case
from stochmpc.chance.tightening import quantile_tightening
from stochmpc.control.tube import AverageViolationMPC, TubeMPC
from stochmpc.design.tube import AverageViolationDesign, TubeDesign, design_avsmpc, design_tsmpc
from stochmpc.sets import Polytope
from stochmpc.sim.stats import clopper_pearson


def _small(p=0.2):
    system = sm.LinearSystem([[1.05, 0.5], [0.0, 0.9]], [[0.0], [1.0]], [[0.5, 0.0], [0.0, 1.0]])
    noise = sm.make_noise("uniform", np.diag([0.1**2 / 3, 0.1**2 / 3]))       # |w_l| <= 0.1
    cons = [sm.ChanceConstraint("state", [1.0, 0.0], 1.2, p)] + sm.box_constraints("input", [-1.5], [1.5], 0.1, 1)
    return system, noise, cons


def _academic():
    case = builtin_case("academic")
    c = case.controller
    return case, design_tsmpc(case.system, case.noise, list(case.constraints), c.Q, c.R, c.horizon)


def test_beta_starts_at_the_one_step_quantile_and_dominates_the_pure_quantiles():
    case, d = _academic()
    g, p = d.state_rows[0], d.state_p[0]
    Phi = d.A + d.B @ d.K
    beta = d.beta()[:, 0]
    assert beta[1] == pytest.approx(quantile_tightening(g, d.Bw, case.noise, p), rel=1e-12)   # beta_1 = q_1(1-p)
    for i in range(1, d.N + 1):
        E_i = np.hstack([np.linalg.matrix_power(Phi, i - 1 - j) @ d.Bw for j in range(i)])   # (2.11)
        q_i = quantile_tightening(g, E_i, case.noise, p)
        assert beta[i] >= q_i - 1e-9, i
    assert np.all(np.diff(beta[1:]) > 0) and beta[-1] < d.state_beta_bar[0]


def test_dual_mode_terminal_set_is_invariant_under_every_admissible_disturbance():
    system, noise, cons = _small()
    d = design_tsmpc(system, noise, cons, 1.0, 1.0, 4)
    S = Polytope(d.terminal_H, d.terminal_h)
    Phi = d.A + d.B @ d.K
    D = np.linalg.matrix_power(Phi, d.N) @ d.Bw        # the shifted terminal state gains Phi^N Bw w_t
    for hrow, hval in zip(S.H, S.h):
        assert S.support(Phi.T @ hrow) + np.abs(hrow @ D) @ d.w_bounds <= hval + 1e-8


def test_tsmpc_is_recursively_feasible_on_vertex_disturbances_and_its_candidate_is_admissible():
    system, noise, cons = _small()
    d = design_tsmpc(system, noise, cons, 1.0, 1.0, 4)
    ctrl = TubeMPC(d)
    rng = np.random.default_rng(3)
    for _run in range(10):
        ctrl.reset()
        x = np.array([0.9, -0.3])
        for _ in range(150):
            if ctrl._v_prev is not None:
                # the shifted plan must be admissible for the new problem (the feasibility argument of [77])
                cand = np.concatenate([ctrl._v_prev[d.m:], np.zeros(d.m)])
                b = ctrl._rhs(x)
                assert np.all(ctrl._G @ cand <= b + 1e-8)
            u = ctrl.step(x)
            assert not ctrl.info.fallback and not ctrl.info.infeasible
            assert abs(u[0]) <= 1.5 + 1e-7                       # hard input rows kept robustly
            x = system.step(x, u, 0.1 * rng.choice([-1.0, 1.0], size=2))


def test_solver_failure_applies_the_shifted_plan_and_counts_it():
    system, noise, cons = _small()
    # every step on the solver (a critical region would answer x1 without calling it)
    ctrl = TubeMPC(design_tsmpc(system, noise, cons, 1.0, 1.0, 4), explicit_regions=False)
    x = np.array([0.9, -0.3])
    ctrl.step(x)
    v_prev = ctrl._v_prev.copy()
    ctrl._qp.solve = lambda f, b: (None, np.inf, "failed")
    x1 = system.step(x, ctrl.design.K @ x + v_prev[:1], np.array([0.1, -0.1]))
    u = ctrl.step(x1)
    assert ctrl.info.fallback and not ctrl.info.infeasible
    assert u == pytest.approx(v_prev[1:2] + ctrl.design.K @ x1)


def test_designs_round_trip_without_pickle(tmp_path):
    system, noise, cons = _small()
    for design, cls in ((design_tsmpc(system, noise, cons, 1.0, 1.0, 3), TubeDesign),
                        (design_avsmpc(system, noise, cons, 1.0, 1.0, 3, forgetting=0.9), AverageViolationDesign)):
        for suffix in (".json", ".npz"):
            path = tmp_path / f"d{suffix}"
            design.save(path)
            back = cls.load(path)
            assert np.array_equal(back.terminal_H, design.terminal_H)
            assert np.array_equal(back.state_margin, design.state_margin)
            if cls is AverageViolationDesign:
                assert np.array_equal(back.budget_tau, design.budget_tau) and back.forgetting == 0.9


def test_unbounded_noise_needs_a_stated_bound():
    system, _, cons = _small()
    with pytest.raises(ValueError, match="disturbance_bound"):
        design_tsmpc(system, sm.make_noise("gaussian", np.eye(2) * 1e-3), cons, 1.0, 1.0, 3)
    d = design_tsmpc(system, sm.make_noise("gaussian", np.eye(2) * 1e-3), cons, 1.0, 1.0, 3, bound=0.1)
    assert d.w_bounds.tolist() == [0.1, 0.1]


def test_hard_inputs_that_cannot_be_kept_robustly_are_named():
    case = builtin_case("four-room").with_controller(tube_inputs="robust")
    with pytest.raises(ValueError, match=r"controller\.tube_inputs"):
        run_case(case, "tsmpc", runs=1, steps=2)


def test_avsmpc_budget_follows_the_violation_count():
    """(4.7): beta_t = max(p (t+1) - v_t, p); a budget >= 1 drops the row and affords r_t more steps."""
    system, noise, cons = _small(p=0.3)
    d = design_avsmpc(system, noise, cons, 1.0, 1.0, 4)
    ctrl = AverageViolationMPC(d)
    inside, outside = np.array([0.0, 0.0]), np.array([1.3, 0.0])
    ctrl.step(inside)                                 # t = 0: beta_0 = p
    assert ctrl.levels[0] == pytest.approx(0.3)
    ctrl.step(inside)                                 # t = 1, v_1 = 0: beta = 2p = 0.6
    assert ctrl.levels[0] == pytest.approx(0.6)
    ctrl.step(inside)                                 # t = 2: beta = 0.9
    assert ctrl.levels[0] == pytest.approx(0.9)
    ctrl.step(inside)                                 # t = 3: beta = 1.2 >= 1: row dropped, r = 1
    assert np.isinf(ctrl.levels[0]) and ctrl.relaxed[0] == 1
    ctrl.reset()
    ctrl.step(inside)
    ctrl.t = 1
    try:
        ctrl.step(outside)                            # a violation at t = 1: beta = max(0.6 - 1, p) = p
    except ValueError:
        pass
    assert ctrl.levels[0] == pytest.approx(0.3)


def test_avsmpc_forgetting_discounts_old_violations():
    system, noise, cons = _small(p=0.3)
    ctrl = AverageViolationMPC(design_avsmpc(system, noise, cons, 1.0, 1.0, 4, forgetting=0.5))
    ctrl.loss_sum[:] = 1.0
    ctrl.count = 1.0
    ctrl.t = 5
    ctrl._rhs(np.zeros(2))
    # budget = xi (gamma n + 1) - gamma v = 0.3 * 1.5 - 0.5 = -0.05 -> the floor
    assert ctrl.levels[0] == pytest.approx(0.3)


@pytest.mark.slow
def test_academic_violation_at_t1_is_at_most_p_for_both_tube_methods():
    case = builtin_case("academic")
    for method in ("tsmpc", "avsmpc"):
        run = run_case(case, method, runs=600, workers=1)
        c = run.document["constraints"][0]
        k = round(c["violation_rate_by_step"][1] * 600)
        lo, hi = clopper_pearson(k, 600, 0.99)
        assert lo <= 0.2, (method, k)                 # consistent with violation <= p
        assert hi >= 0.1, (method, k)                 # and not the worst-case 0: beta_1 is the quantile
        assert run.document["infeasible_steps"] == 0 and run.document["fallback_steps"] == 0


@pytest.mark.slow
def test_academic_ordering_of_conservativeness_at_t1():
    """Table 4.1: robust < ssmpc < the analytic methods < nominal. t-SMPC and p-SMPC share beta_1 = q_1(1-p),
    so at t = 1 they coincide; the thesis' 0.10 for t-SMPC would need a larger first-step tightening."""
    case = builtin_case("academic")
    v = {m: run_case(case, m, runs=300, workers=1).document["constraints"][0]["violation_rate_by_step"][1]
         for m in ("robust", "ssmpc", "tsmpc", "avsmpc", "psmpc-fixed", "nominal")}
    assert v["robust"] == 0.0 < v["ssmpc"] < min(v["tsmpc"], v["avsmpc"], v["psmpc-fixed"])
    assert max(v["tsmpc"], v["avsmpc"], v["psmpc-fixed"]) < v["nominal"]
    assert v["tsmpc"] == pytest.approx(v["psmpc-fixed"], abs=2 / 300)


@pytest.mark.slow
def test_building_long_run_comfort_violation_stays_below_p_for_the_tube_methods():
    """The time average the av-SMPC budget controls, and t-SMPC's pointwise promise, over 3 days of real weather."""
    case = builtin_case("building")
    for method in ("avsmpc", "tsmpc"):
        run = run_case(case, method, runs=2, steps=216, workers=1)
        comfort = run.document["constraints"][:6]
        k = sum(c["violations"] for c in comfort)
        n = sum(c["counted"] for c in comfort) // 2          # each (zone, step) can violate one side only
        lo, _ = clopper_pearson(k, n, 0.99)
        assert lo <= 0.2, (method, k, n)
        assert run.document["infeasible_steps"] == 0


def test_hinge_loss_tightening_bounds_the_expected_excess():
    """[76]'s loss max(g'x - h, 0): the one-step tightening tau(beta) keeps E[max(e - tau, 0)] <= beta."""
    system, noise, cons = _small()
    d = design_avsmpc(system, noise, cons, 1.0, 1.0, 4, loss="hinge", floor=0.002, cap=0.02)
    g = d.state_rows[0]
    rng = np.random.default_rng(0)
    e = noise.sample(rng, 400_000) @ (g @ d.Bw)
    for level, tau in zip(d.budget_grid[::20], d.budget_tau[::20, 0]):
        excess = np.maximum(e - tau, 0.0).mean()
        assert excess <= level + 3e-5, (level, tau, excess)
        assert excess >= 0.5 * level                      # and not wastefully conservative
    ctrl = AverageViolationMPC(d)
    x = np.array([0.9, -0.3])
    for _ in range(30):
        x = system.step(x, ctrl.step(x), rng.uniform(-0.1, 0.1, 2))
        assert not ctrl.info.infeasible
    with pytest.raises(ValueError, match="floor"):
        design_avsmpc(system, noise, cons, 1.0, 1.0, 4, loss="hinge", floor=0.5, cap=0.02)
