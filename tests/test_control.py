"""Online p-SMPC: the S1/S2 logic on crafted states, fallback, infeasible start."""

import numpy as np
import pytest

from stochmpc import FixedGainPSMPC, InfeasibleStart, OptimisedGainPSMPC, design_psmpc


@pytest.fixture
def fixed(academic):
    system, noise, cons = academic
    return system, design_psmpc(system, noise, cons, 1.0, 1.0, 5, tightening="quantile")


def test_reset_when_measurement_is_admissible(fixed):
    system, d = fixed
    c = FixedGainPSMPC(d)
    c.step(np.zeros(2))
    c.step(np.array([0.01, -0.01]))
    assert c.info.strategy == "reset" and not c.info.fallback


def test_prediction_when_measurement_violates_constraint(fixed):
    system, d = fixed
    c = FixedGainPSMPC(d)
    c.step(np.array([0.3, 0.0]))
    x = np.array([0.7, 0.0])            # g'x = 0.7 > 0.5: S1 has no solution (k = 0 row)
    u = c.step(x)
    assert c.info.strategy == "predict"
    prev_pred = c._prev
    np.testing.assert_allclose(u, prev_pred.ubar0 + d.K @ (x - prev_pred.xbar0))   # (3.28)


def test_infeasible_start_is_reported(fixed):
    system, d = fixed
    with pytest.raises(InfeasibleStart, match="^x0: "):
        FixedGainPSMPC(d).step(np.array([-5.0, 60.0]))          # outside unless constraints_from = 1
    FixedGainPSMPC(d, constraints_from=1).step(np.array([-5.0, 60.0]))


def test_solver_failure_applies_shifted_candidate(fixed, monkeypatch):
    system, d = fixed
    c = FixedGainPSMPC(d)
    c.step(np.array([0.3, 0.0]))
    candidate = c._shifted_candidate()
    for qp in (c._qp, c._qp_predict):              # S1 and S2 workspaces both fail
        monkeypatch.setattr(qp, "solve", lambda f, b: (None, np.inf, "failed"))
    x = np.array([0.7, 0.0])
    u = c.step(x)
    assert c.info.fallback and c.info.strategy == "predict" and not c.info.infeasible
    np.testing.assert_allclose(u, candidate.ubar0 + d.K @ (x - candidate.xbar0))


def test_s1_cost_comparison_prefers_cheaper_plan(fixed):
    system, d = fixed
    c = FixedGainPSMPC(d)
    c.step(np.array([0.2, 0.1]))
    cand = c._shifted_candidate()
    c.step(cand.xbar0)                 # measurement equal to the prediction: S1 costs J_v less
    assert c.info.strategy == "reset"


def test_optimised_gains_step(double_integrator):
    system, noise, cons = double_integrator
    d = design_psmpc(system, noise, cons, 1e-3, 1.0, 6, variant="optimised", tightening="cantelli")
    c = OptimisedGainPSMPC(d)
    rng = np.random.default_rng(3)
    x = np.array([4.2, -2.9, 0.4, -0.3])
    seen = set()
    for _ in range(15):
        u = c.step(x)
        seen.add(c.info.strategy)
        assert not c.info.fallback and not c.info.infeasible
        x = system.step(x, u, noise.sample(rng, 1)[0])
    assert seen == {"reset", "predict"}


def test_optimised_gains_never_apply_an_unchecked_plan(double_integrator, monkeypatch):
    system, noise, cons = double_integrator
    d = design_psmpc(system, noise, cons, 1e-3, 1.0, 6, variant="optimised", tightening="cantelli")
    c = OptimisedGainPSMPC(d)
    x = np.array([4.2, -2.9, 0.4, -0.3])
    c.step(x)
    candidate = c._shifted_candidate()
    monkeypatch.setattr(c, "_admissible", lambda plan, t, tol=1e-6: False)
    monkeypatch.setattr(c, "_solve_reset", lambda x, t: None)          # force S2
    u = c.step(candidate.xbar0)
    assert c.info.fallback and c.info.strategy == "predict"
    np.testing.assert_allclose(u, candidate.input_for(candidate.xbar0))


def test_exact_plan_check_rejects_a_violating_plan(double_integrator):
    system, noise, cons = double_integrator
    d = design_psmpc(system, noise, cons, 1e-3, 1.0, 6, variant="optimised", tightening="cantelli")
    c = OptimisedGainPSMPC(d)
    c.step(np.array([1.0, 0.5, 0.0, 0.0]))
    plan = c._shifted_candidate()
    assert c._admissible(plan, 1)
    plan.ubar = plan.ubar.copy()
    plan.ubar[0] = [5.0, 0.0]                   # far beyond |u| <= 1
    assert not c._admissible(plan, 1)


def test_closed_form_s2_is_the_sdps_optimum(double_integrator):
    """The certified closed form of S2 gives the plans the SDP gives (1e-6), on the same draws, and is used."""
    system, noise, cons = double_integrator
    d = design_psmpc(system, noise, cons, 1e-3, 1.0, 6, variant="optimised", tightening="cantelli")
    fast, ref = OptimisedGainPSMPC(d), OptimisedGainPSMPC(d)
    ref.use_closed_form = False
    ref.ATTEMPTS = ({"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},)  # the SDP near exact
    rng = np.random.default_rng(5)
    x = np.array([4.2, -2.9, 0.4, -0.3])
    checked = 0
    for _ in range(40):
        if ref._prev is not None and fast._prev is not None:
            cand = fast._shifted_candidate()
            closed = fast._closed_form_predict(cand, fast.t)
            if closed is not None:
                sdp = ref._solve_predict(cand, fast.t)
                np.testing.assert_allclose(closed.ubar, sdp.ubar, atol=1e-6)
                np.testing.assert_allclose(closed.gains[0] @ cand.X0,
                                           sdp.gains[0] @ cand.X0, atol=1e-6)
                np.testing.assert_allclose(closed.cost, sdp.cost, rtol=1e-6)
                checked += 1
        u_fast, u_ref = fast.step(x), ref.step(x)
        np.testing.assert_allclose(u_fast, u_ref, atol=1e-6)
        assert fast.info.strategy == ref.info.strategy
        x = system.step(x, u_fast, noise.sample(rng, 1)[0])
    assert checked >= 5 and fast.counts["closed_form"] >= 5 and ref.counts["closed_form"] == 0
    assert fast.counts["sdp"] >= 1                    # the corner start needs the SDP at first


def test_sparse_formulation_applies_the_dense_formulations_inputs():
    """SparseFixedGainPSMPC is the same controller on a block-banded QP (PIQP) instead of the condensed one."""
    from functools import partial

    from stochmpc.control.psmpc import SparseFixedGainPSMPC
    from stochmpc.scaling import random_plant
    from stochmpc.sim.closed_loop import Scenario, simulate

    system, noise, cons, x0 = random_plant(4)
    d = design_psmpc(system, noise, cons, 1.0, 1.0, 30)
    out = {}
    for cls in (FixedGainPSMPC, SparseFixedGainPSMPC):
        sc = Scenario(system, noise, tuple(cons), partial(cls, d), x0, 25, np.eye(4), np.eye(system.m))
        out[cls] = simulate(sc, np.random.SeedSequence(3), keep_trajectory=True)
    assert np.abs(out[FixedGainPSMPC].u - out[SparseFixedGainPSMPC].u).max() < 1e-6
    assert out[SparseFixedGainPSMPC].counts["fallback"] == 0


def test_sparse_formulation_with_a_preview_matches_the_dense_one():
    from stochmpc.cases import builtin_case
    from stochmpc.cases.runner import run_case

    # At the thesis' R = 100 the plans agree to 1e-5 kW. At the case's R = 10 with the gain of gain_R = 0.3 the QP
    # is flatter: at one step of 30 PIQP's 1e-9 stop lands 6e-4 kW away from DAQP's exact vertex, and the loops
    # meet again (states within 5e-4 C).
    case = builtin_case("building")
    for R, tol in ((100.0, 1e-5), (10.0, 1e-3)):
        docs = [run_case(case.with_controller(qp_formulation=form, R=R * np.eye(3)), "psmpc-fixed", runs=1, steps=30,
                         workers=1, keep_trajectories=1) for form in ("dense", "sparse")]
        U = [r.result.records[0].u for r in docs]
        X = [r.result.records[0].x for r in docs]
        assert np.abs(U[0] - U[1]).max() < tol and np.abs(X[0] - X[1]).max() < tol


def test_controllers_of_one_design_share_the_sdp_and_give_a_fresh_ones_numbers(double_integrator):
    """psmpc's S2 SDP is built and compiled once per design (not per run). A controller on a design whose SDP
    others have solved at other states steps exactly as one on a copy of the design (its own, fresh SDP)."""
    import dataclasses

    system, noise, cons = double_integrator
    d = design_psmpc(system, noise, cons, 1e-3, 1.0, 6, variant="optimised", tightening="cantelli")
    used = OptimisedGainPSMPC(d)
    used.use_closed_form = False                       # every S2 through the SDP
    x = np.array([-3.0, 2.5, -0.2, 0.3])
    for _ in range(4):
        x = system.step(x, used.step(x), np.array([0.3, -0.2]))
    shared, fresh = OptimisedGainPSMPC(d), OptimisedGainPSMPC(dataclasses.replace(d))
    assert shared._s2 is used._s2 and fresh._s2 is not used._s2
    rng = np.random.default_rng(7)
    x = np.array([4.2, -2.9, 0.4, -0.3])
    for c in (shared, fresh):
        c.use_closed_form = False
    for _ in range(6):
        u_shared, u_fresh = shared.step(x), fresh.step(x)
        np.testing.assert_array_equal(u_shared, u_fresh)
        assert shared.info.strategy == fresh.info.strategy and shared.info.cost == fresh.info.cost
        x = system.step(x, u_shared, noise.sample(rng, 1)[0])
    assert shared.counts == fresh.counts and shared.counts["sdp"] > 0


def test_controllers_built_in_one_thread_and_stepped_in_several_do_not_share_a_problem():
    """The shared SDP is looked up by the thread that solves: four controllers built in this thread and solved at
    the same time in four threads give exactly the plans they give one after the other."""
    import threading

    from stochmpc.cases import builtin_case
    from stochmpc.cases.runner import scenario_for

    _, sc = scenario_for(builtin_case("double-integrator"), "psmpc", 10)

    def made(s):
        c = sc.controller_factory()
        c.use_closed_form = False
        c.step(np.array(sc.x0, dtype=float) * (1 - 0.1 * s))
        return c

    def plans(c, out, key):
        out[key] = [c._solve_predict(c._shifted_candidate(), 1).ubar.copy() for _ in range(3)]

    alone = {}
    for s in range(4):
        plans(made(s), alone, s)
    together = {}
    controllers = [made(s) for s in range(4)]
    threads = [threading.Thread(target=plans, args=(c, together, s)) for s, c in enumerate(controllers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s in range(4):
        for a, b in zip(together[s], alone[s]):
            np.testing.assert_array_equal(a, b)


def test_the_cvxpy_reference_of_bench_solves_psmpc_s2_on_the_shared_problem():
    """``stochmpc bench`` times our step against the same step in cvxpy, S2 on the controller's own SDP."""
    from stochmpc.bench import _reference_times
    from stochmpc.cases import builtin_case
    from stochmpc.cases.runner import scenario_for

    design, scenario = scenario_for(builtin_case("double-integrator"), "psmpc", 6)
    times = _reference_times(design, scenario, 6)
    assert times.shape == (6,) and np.all(times > 0)
