"""ifsmpc and rismpc: the reference implementation's inputs, the indirect-feedback error, recovery, closed-loop
chance constraints on held-at-bound, fallbacks, the design's boundary and the CLI."""

import json
import warnings

import numpy as np
import pytest
import tomli_w

import stochmpc as sm
from stochmpc import InfeasibleStart
from stochmpc.cases import builtin_case, builtin_table
from stochmpc.cases.runner import run_case, scenario_for
from stochmpc.cli import main
from stochmpc.control.prs import IndirectFeedbackSMPC, RecoveryInitSMPC
from stochmpc.design.prs import PRSDesign, design_prs_smpc
from stochmpc.sim.stats import clopper_pearson


def _pendulum_ours(ampyc_params, K, P, method):
    s = ampyc_params.sys
    system = sm.LinearSystem(s.A, s.B, np.eye(2))
    noise = sm.make_noise("gaussian", s.covariance)
    cons = (sm.box_constraints("state", -s.b_x[[1, 3], 0], s.b_x[[0, 2], 0], 0.1, 2)
            + sm.box_constraints("input", [-5.0], [5.0], 0.1, 1))
    return design_prs_smpc(system, noise, cons, ampyc_params.ctrl.Q, ampyc_params.ctrl.R, ampyc_params.ctrl.N,
                           method=method, K=K, terminal_cost=P if method == "ifsmpc" else None, terminal="origin")


def _our_tightenings(d, rows_a, b_a, rows_ours, rhs_ours, length):
    """Our tightening tables, in the reference's row order, for absolute steps 0..length-1."""
    index = [int(np.argmin(np.abs(rows_ours - a).sum(1))) for a in rows_a]
    J = np.minimum(np.arange(length), d.table_length)
    return np.array([b_a[j] - rhs_ours[J, index[j]] for j in range(len(b_a))])


@pytest.mark.parametrize("method", ["ifsmpc", "rismpc"])
def test_inputs_agree_with_ampyc_on_its_pendulum(method):
    """AMPyC's SMPCParams pendulum, its tube gain and terminal weight, our PRS tightenings given to both: the
    closed-loop inputs agree to 1e-6 over 40 steps on identical draws (the first is saturated, the rest are not)."""
    pytest.importorskip("casadi")
    ampyc = pytest.importorskip("ampyc")
    del ampyc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from ampyc.controllers import IndirectFeedbackSMPC as RefIF
        from ampyc.controllers import RecoveryInitializationSMPC as RefRI
        from ampyc.params import SMPCParams
        from ampyc.systems import LinearSystem as RefSystem
        from ampyc.utils import compute_prs

        params = SMPCParams()
        ref_sys = RefSystem(params.sys)
        N = params.ctrl.N
        x_tight_ref, _, _, p_tilde, P, K = compute_prs(ref_sys, 0.9, params.sim.num_steps + N)
    d = _pendulum_ours(params, K, P, method)
    # the PRS variances are the same objects: ampyc's tightening / sqrt(chi2) = sqrt(a' X^(J) a)
    ours_sd = np.array([np.sqrt(np.einsum("i,jik,k->j", a, d.cov_table[1:N], a)) for a in ref_sys.X.A])
    np.testing.assert_allclose(ours_sd, x_tight_ref[:, 1:N] / np.sqrt(p_tilde), atol=1e-12)
    xt = _our_tightenings(d, ref_sys.X.A, ref_sys.X.b.reshape(-1), d.state_rows, d.state_rhs, 60)
    ut = _our_tightenings(d, ref_sys.U.A, ref_sys.U.b.reshape(-1), d.input_rows, d.input_rhs, 60)
    ours = (IndirectFeedbackSMPC if method == "ifsmpc" else RecoveryInitSMPC)(d)
    ref = RefIF(ref_sys, params.ctrl, P, K) if method == "ifsmpc" else RefRI(ref_sys, params.ctrl, K)
    w = np.random.default_rng(0).multivariate_normal(np.zeros(2), params.sys.covariance, size=40)
    x = params.sim.x_0.reshape(-1).copy()
    z = x.copy()
    unsaturated = 0
    for j in range(40):
        u = ours.step(x)
        extra = {"x_tight": xt[:, j:j + N], "u_tight": ut[:, j:j + N]}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if method == "ifsmpc":
                ub, zs, err = ref.solve(x, additional_parameters={**extra, "z_0": z}, verbose=False, solver="CLARABEL")
                u_ref, z = ub[:, 0], zs[:, 1]
            else:
                ub, zs, err = ref.solve(x, additional_parameters=extra, verbose=False, solver="CLARABEL")
                assert err is None                           # every step restarts from the measurement here
                u_ref, z = ub[:, 0], zs[:, 1]
        assert err is None
        np.testing.assert_allclose(u, u_ref, atol=1e-6)
        unsaturated += abs(u[0]) < 4.99
        x = params.sys.A @ x + params.sys.B @ u + w[j]
    assert unsaturated >= 30
    assert ours.counts["fallback"] == 0


def _small_design(method, **kw):
    system = sm.LinearSystem([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]])
    noise = sm.make_noise("gaussian", 1e-4 * np.eye(2))
    cons = sm.box_constraints("state", [-1.0, -1.0], [1.0, 1.0], 0.1, 2) + sm.box_constraints("input", [-2.0], [2.0],
                                                                                              0.1, 1)
    return system, noise, design_prs_smpc(system, noise, cons, 1.0, 1.0, 8, method=method, **kw)


def test_indirect_feedback_error_is_the_open_loop_tube_error():
    """x - z obeys e+ = (A + B K) e + w exactly whatever the optimiser does: the reason ifsmpc's rows hold in closed
    loop."""
    system, noise, d = _small_design("ifsmpc")
    c = IndirectFeedbackSMPC(d)
    w = noise.sample(np.random.default_rng(3), 60)
    x = np.array([0.8, -0.5])
    e = np.zeros(2)
    for t in range(60):
        u = c.step(x)
        x = system.step(x, u, w[t])
        e = d.Phi @ e + w[t]
        np.testing.assert_allclose(x - c.nominal(), e, atol=1e-10)
    assert c.counts == {"reset": 0, "predict": 60, "fallback": 0}


def test_recovery_restarts_from_the_measurement_unless_it_violates():
    system, noise, d = _small_design("rismpc")
    c = RecoveryInitSMPC(d)
    c.step(np.array([0.5, 0.0]))
    assert c.info.strategy == "reset"
    np.testing.assert_allclose(c.nominal(), d.Phi @ [0.5, 0.0] + d.B @ (c._c[:1]), atol=1e-12)
    z = c.nominal()
    c.step(np.array([1.2, 0.0]))                       # outside |x1| <= 1: no restart possible
    assert c.info.strategy == "predict" and not c.info.fallback
    assert c.counts["reset"] == 1 and c.counts["predict"] == 1
    assert z is not None


def test_solver_failure_applies_the_shifted_plan_and_counts_it(monkeypatch):
    _, _, d = _small_design("ifsmpc")
    c = IndirectFeedbackSMPC(d)
    x = np.array([0.5, 0.2])
    c.step(x)
    shifted = np.concatenate([c._c[1:], [0.0]])
    z = c.nominal()
    monkeypatch.setattr(c._qp, "solve", lambda f, b: (None, np.inf, "failed"))
    u = c.step(x)
    assert c.info.fallback and c.counts["fallback"] == 1
    np.testing.assert_allclose(u, d.K @ x + shifted[:1])
    np.testing.assert_allclose(c.nominal(), d.Phi @ z + d.B @ shifted[:1])
    fresh = IndirectFeedbackSMPC(d)
    monkeypatch.setattr(fresh._qp, "solve", lambda f, b: (None, np.inf, "infeasible"))
    with pytest.raises(InfeasibleStart):
        fresh.step(x)


def test_design_boundary_and_round_trip(tmp_path):
    with pytest.raises(ValueError, match="^terminal: "):
        _small_design("ifsmpc", terminal="box")
    with pytest.raises(ValueError, match="^method: "):
        _small_design("psmpc")
    with pytest.raises(ValueError, match="^terminal_cost: "):
        _small_design("ifsmpc", terminal_cost=-np.eye(2))
    with pytest.raises(ValueError, match="^design: a rismpc design cannot drive ifsmpc"):
        IndirectFeedbackSMPC(_small_design("rismpc")[2])
    _, _, d = _small_design("rismpc", terminal="origin")
    for suffix in (".json", ".npz"):
        d.save(tmp_path / f"d{suffix}")
        back = PRSDesign.load(tmp_path / f"d{suffix}")
        assert back.method == "rismpc" and back.terminal == "origin"
        np.testing.assert_array_equal(back.state_rhs, d.state_rhs)
        a, b = RecoveryInitSMPC(d), RecoveryInitSMPC(back)
        np.testing.assert_allclose(a.step(np.array([0.05, 0.01])), b.step(np.array([0.05, 0.01])), atol=1e-14)


def test_the_terminal_origin_is_reached_by_the_plan():
    _, _, d = _small_design("ifsmpc", terminal="origin")
    c = IndirectFeedbackSMPC(d)
    x = np.array([0.05, -0.02])
    c.step(x)
    pred = c._pred
    zN = pred.Ox[d.N] @ x + pred.Gx[d.N] @ c._c
    np.testing.assert_allclose(zN, 0.0, atol=1e-7)


@pytest.mark.slow
def test_closed_loop_chance_constraint_on_held_at_bound():
    """Identical draws: ifsmpc holds p = 0.1 at every step of the stationary window (no Clopper-Pearson interval
    above p, Bonferroni over the 20 steps), p-SMPC with the cost choice exceeds it at most of them. Each step's count
    is binomial over independent runs."""
    case = builtin_case("held-at-bound")
    R = 4000
    above = {}
    for method in ("ifsmpc", "psmpc-fixed"):
        res = run_case(case, method, runs=R, steps=40, workers=1).result
        counts = res.violation_counts[0][20:40]
        above[method] = sum(clopper_pearson(int(k), R, 1 - 0.05 / len(counts))[0] > 0.1 for k in counts)
        if method == "ifsmpc":
            assert res.counts["fallback"] == 0
    assert above["ifsmpc"] == 0
    assert above["psmpc-fixed"] >= 10


def test_methods_run_on_every_single_system_case():
    for name in ("academic", "double-integrator", "four-room"):
        for method in ("ifsmpc", "rismpc"):
            doc = run_case(builtin_case(name), method, runs=2, steps=15, workers=1).document
            assert doc["method"] == method and doc["fallback_steps"] == 0
    # the building's weather preview and time-varying comfort band reach the rows and the nominal
    _, scenario = scenario_for(builtin_case("building"), "ifsmpc", steps=30)
    assert scenario.controller_factory().preview is not None
    doc = run_case(builtin_case("building"), "ifsmpc", runs=1, steps=30, workers=1).document
    assert doc["fallback_steps"] == 0


def test_cli_runs_ifsmpc_and_names_a_bad_terminal_constraint(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["run", "academic", "--method", "ifsmpc", "--runs", "3", "--quiet", "--workers", "1",
                 "--json", str(out)]) == 0
    assert json.loads(out.read_text())["method"] == "ifsmpc"
    capsys.readouterr()
    table = builtin_table("academic")
    table["controller"]["terminal_constraint"] = "box"
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(table))
    assert main(["run", str(path), "--method", "ifsmpc", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: controller.terminal_constraint: ")
