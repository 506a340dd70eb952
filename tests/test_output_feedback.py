"""Chapter 5 with constant gains (p-SMPCc): covariance recursion, Lemmas 3-4, closed loop, case files."""

import numpy as np
import pytest
import scipy.linalg as sla

import stochmpc as sm
from stochmpc.cases.spec import case_from_dict
from stochmpc.design.output_feedback import design_psmpc_of, sigma_d_step, sigma_dynamics


@pytest.fixture
def of_plant():
    system = sm.LinearSystem([[1, 1], [0, 1.0]], [[0.5], [1.0]], np.eye(2), np.eye(2))
    w = sm.make_noise("gaussian", 0.01 * np.eye(2))
    v = sm.make_noise("gaussian", 1e-4 * np.eye(2))
    cons = [sm.ChanceConstraint("state", [0, 1], 2, 0.1)] + sm.box_constraints("input", [-1], [1], 0.1, 1)
    return system, w, v, cons


def test_sigma_recursion_matches_monte_carlo(of_plant):
    system, w, v, cons = of_plant
    d = design_psmpc_of(system, w, v, cons, 1.0, 0.01, 9)
    Phi, Psi = d.sigma_matrices()
    rng = np.random.default_rng(0)
    runs, J = 200_000, 6
    e0 = rng.multivariate_normal(np.zeros(2), d.P_estimation, runs)
    sigma = np.hstack([e0, np.zeros((runs, 2))])
    for _ in range(J):
        xi = np.hstack([w.sample(rng, runs), v.sample(rng, runs)])
        sigma = sigma @ Phi.T + xi @ Psi.T                                   # (5.9)
    np.testing.assert_allclose(np.cov(sigma.T), d.Sigma_table[J], rtol=0.02, atol=2e-4)   # MC std ~ 4e-5


def test_lemma4_block_diagonal_bound():
    rng = np.random.default_rng(1)
    for _ in range(50):
        G = rng.normal(size=(6, 6))
        M = G @ G.T
        D = sla.block_diag(2 * M[:3, :3], 2 * M[3:, 3:])
        assert np.linalg.eigvalsh(D - M).min() >= -1e-9


def test_lemma3_part1_on_random_gains():
    rng = np.random.default_rng(2)
    n, p = 3, 2
    for _ in range(50):
        A, B, Bw, C = rng.normal(size=(n, n)), rng.normal(size=(n, 1)), rng.normal(size=(n, n)), rng.normal(size=(p, n))
        K, L = rng.normal(size=(1, n)), rng.normal(size=(n, p))
        W, V = np.diag(rng.uniform(0.1, 1, n)), np.diag(rng.uniform(0.1, 1, p))
        G = rng.normal(size=(2 * n, 2 * n))
        Sigma = G @ G.T                                                      # any covariance ...
        S11, S22 = 2 * Sigma[:n, :n], 2 * Sigma[n:, n:]                      # ... and its Lemma-4 bound
        Phi, Psi = sigma_dynamics(A, B, Bw, C, K, L)
        nxt = Phi @ Sigma @ Phi.T + Psi @ sla.block_diag(W, V) @ Psi.T       # (5.10)
        S11n, S22n = sigma_d_step(A, B, Bw, C, K, L, W, V, S11, S22)         # (5.29)
        assert np.linalg.eigvalsh(sla.block_diag(S11n, S22n) - nxt).min() >= -1e-8 * np.abs(nxt).max()


def test_design_validation(of_plant):
    system, w, v, cons = of_plant
    with pytest.raises(ValueError, match="^system.C: output feedback needs"):
        design_psmpc_of(sm.LinearSystem(system.A, system.B), w, v, cons, 1.0, 0.01, 9)
    with pytest.raises(ValueError, match="^measurement_noise.cov: must be positive definite"):
        design_psmpc_of(system, w, sm.make_noise("gaussian", np.zeros((2, 2))), cons, 1.0, 0.01, 9)
    with pytest.raises(ValueError, match="^tightening: unknown rule"):
        design_psmpc_of(system, w, v, cons, 1.0, 0.01, 9, tightening="chebyshev")


def test_quantile_tables_reduce_to_the_covariance_for_gaussian_laws(of_plant):
    # the lattice path sums Gaussian terms in closed form: its tables must equal f * sqrt(b' X^(J) b)
    system, w, v, cons = of_plant
    import stochmpc.design.output_feedback as of

    closed = design_psmpc_of(system, w, v, cons, 1.0, 0.01, 9, tightening="gaussian")
    saved = of.GaussianNoise
    of.GaussianNoise = type("NotGaussian", (), {})        # force the term-by-term path
    try:
        lattice = design_psmpc_of(system, w, v, cons, 1.0, 0.01, 9, tightening="quantile")
    finally:
        of.GaussianNoise = saved
    np.testing.assert_allclose(lattice.state_rhs, closed.state_rhs, atol=1e-9)
    np.testing.assert_allclose(lattice.input_rhs, closed.input_rhs, atol=1e-9)


def test_design_round_trip(of_plant, tmp_path):
    system, w, v, cons = of_plant
    d = design_psmpc_of(system, w, v, cons, 1.0, 0.01, 9, tightening="cantelli")
    d.save(tmp_path / "of.json")
    e = sm.design.output_feedback.OutputFeedbackDesign.load(tmp_path / "of.json")
    np.testing.assert_array_equal(e.L, d.L)
    np.testing.assert_array_equal(e.Sigma_table, d.Sigma_table)
    assert "Theorem 2" in str(e)


def _partial_measurement_case(runs=300):
    return case_from_dict({
        "name": "partial",
        "system": {"A": [[1.1, 0.4], [0.0, 0.9]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]},
        "noise": {"distribution": "uniform", "cov": [[0.002, 0.0], [0.0, 0.002]]},
        "measurement_noise": {"distribution": "triangular", "cov": [[0.001]]},
        "constraints": [{"kind": "state", "a": [1.0, 0.0], "b": 0.5, "p": 0.15},
                        {"kind": "input", "lower": [-3.0], "upper": [3.0], "p": 0.1}],
        "controller": {"method": "psmpc-of-fixed", "horizon": 8, "Q": 1.0, "R": 0.1, "tightening": "cantelli"},
        "simulation": {"x0": [0.8, -0.2], "steps": 30, "runs": runs, "seed": 3, "constraints_from": 2},
    })


@pytest.mark.slow
def test_closed_loop_with_partial_non_gaussian_measurements_keeps_violations_below_p():
    run = sm.run_case(_partial_measurement_case(), workers=2)
    assert run.document["infeasible_steps"] == 0 and run.document["fallback_steps"] == 0
    for row in run.document["constraints"]:
        assert row["violation_rate"] <= row["p"]
        assert row["violation_rate_by_step"][2] <= row["p"]        # the constraint binds at t = 2


@pytest.mark.slow
def test_quantile_output_feedback_is_exact_with_non_gaussian_noise():
    raw = dict(_partial_measurement_case(runs=2000).raw)          # uniform w, triangular v
    raw["controller"] = {**raw["controller"], "tightening": "quantile"}
    run = sm.run_case(case_from_dict(raw), workers=2)
    row = run.document["constraints"][0]
    k = round(row["violation_rate_by_step"][2] * 2000)
    lo, hi = sm.sim.clopper_pearson(k, 2000, 0.99)
    assert lo <= row["p"] <= hi
    assert run.document["fallback_steps"] == 0


@pytest.mark.slow
def test_gaussian_output_feedback_tightening_is_exact_at_the_binding_step():
    raw = dict(_partial_measurement_case().raw)
    raw["noise"] = {"distribution": "gaussian", "cov": [[0.002, 0.0], [0.0, 0.002]]}
    raw["measurement_noise"] = {"distribution": "gaussian", "cov": [[0.001]]}
    raw["controller"] = {**raw["controller"], "tightening": "gaussian"}
    raw["simulation"] = {**raw["simulation"], "runs": 2000}
    run = sm.run_case(case_from_dict(raw), workers=2)
    row = run.document["constraints"][0]
    k = round(row["violation_rate_by_step"][2] * 2000)
    lo, hi = sm.sim.clopper_pearson(k, 2000, 0.99)
    assert lo <= row["p"] <= hi                 # x1 at t = 2 is decided by u_0: violation exactly p


def test_output_feedback_method_needs_measurement_noise(capsys):
    from stochmpc.cli import main

    assert main(["run", "academic", "--method", "psmpc-of-fixed", "--runs", "2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: measurement_noise: ") or err.startswith("error: system.C: "), err


def test_of_case_runs_from_the_cli(tmp_path, capsys):
    from stochmpc.cli import main

    out = tmp_path / "of.json"
    assert main(["run", "of-double-integrator", "--runs", "4", "--steps", "10", "--workers", "1", "--quiet",
                 "--json", str(out)]) == 0
    import json

    doc = json.loads(out.read_text())
    assert doc["method"] == "psmpc-of-fixed" and doc["infeasible_steps"] == 0


# ---------------------------------------------------------------------------- p-SMPCl (optimised gains)
@pytest.fixture(scope="module")
def lmi_pair():
    case = sm.builtin_case("of-double-integrator")
    fixed, ffix = sm.cases.methods.get_method("psmpc-of-fixed").build(case)
    opt, fopt = sm.cases.methods.get_method("psmpc-of").build(case)
    return case, fixed, ffix, opt, fopt


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_lmi_design_round_trip(lmi_pair, tmp_path, suffix):
    _, _, _, opt, _ = lmi_pair
    opt.save(tmp_path / f"d{suffix}")
    back = sm.design.output_feedback.OutputFeedbackDesign.load(tmp_path / f"d{suffix}")
    assert back.variant == "of-optimised" and back.input_mode == "probabilistic"
    np.testing.assert_array_equal(back.state_rhs, opt.state_rhs)
    np.testing.assert_array_equal(back.Sigma_bar, opt.Sigma_bar)
    assert "Corollary 1" in str(back)


def test_terminal_bound_is_block_diagonal_and_dominates(lmi_pair):
    _, fixed, _, opt, _ = lmi_pair
    n = opt.n
    assert np.abs(opt.Sigma_bar[:n, n:]).max() < 1e-12          # (5.33) by the separation principle
    assert np.linalg.eigvalsh(opt.P_estimation - fixed.P_estimation).min() >= -1e-12   # P^D >= P (Lemma 3)


def test_lmi_feasible_set_is_inside_the_constant_gain_one(lmi_pair):
    _, _, ffix, _, fopt = lmi_pair
    c_fix, c_opt = ffix(), fopt()
    zero = np.zeros((2, 2))
    tested = 0
    for x0 in ([0.0, 0.0], [3.0, -1.0], [-4.0, 1.5], [8.0, -3.0], [12.0, 1.0], [-10.0, 0.5]):
        x0 = np.array(x0)
        c_opt.reset()
        if c_opt._solve(x0, c_opt._S11_pred, zero, 0, "reset") is not None:
            tested += 1
            c_fix._inner.reset()
            assert c_fix._inner._solve_reset(x0, 0) is not None, x0         # p-SMPCl region within p-SMPCc's
    assert tested >= 2
    c_opt.reset()
    assert c_opt._solve(np.array([-4.0, 2.3]), c_opt._S11_pred, zero, 0, "reset") is None   # x2 <= 2 at k = 0


def test_lmi_plan_check_and_fallback(lmi_pair, monkeypatch):
    case, _, _, opt, fopt = lmi_pair
    c = fopt()
    c.step(case.system.C @ case.simulation.x0)
    cand = c._candidate()
    assert c._admissible(cand, 1)                                   # the shifted plan is feasible (§5.5)
    bad = dict(cand, ubar=cand["ubar"] + 5.0)
    assert not c._admissible(bad, 1)
    monkeypatch.setattr(c, "_solve", lambda *a, **k: None)
    x_hat = c.x_hat.copy()
    u = c.step(case.system.C @ cand["xbar0"])
    assert c.info.fallback and c.info.strategy == "predict"
    np.testing.assert_allclose(u, cand["ubar"][0] + cand["K"][0] @ (x_hat - cand["xbar0"]))          # (5.5)


@pytest.mark.slow
def test_lmi_closed_loop_has_no_fallback_and_respects_p():
    case = sm.builtin_case("of-double-integrator")
    run = sm.run_case(case, "psmpc-of", runs=4, steps=12, workers=2)
    assert run.document["infeasible_steps"] == 0 and run.document["fallback_steps"] == 0
    for row in run.document["constraints"]:
        assert row["violation_rate"] <= row["p"]


# ---------------------------------------------------------------------------- hard input bounds (§5.4.3)
def _hard_input_case(mode: str, A=((0.8, 0.3), (0.0, 0.7))):
    return case_from_dict({
        "name": "hard-input",
        "system": {"A": [list(r) for r in A], "B": [[0.0, 1.0], [1.0, 0.0]], "C": [[1.0, 0.0]]},
        "noise": {"distribution": "gaussian", "cov": [[0.01, 0.0], [0.0, 0.01]]},
        "measurement_noise": {"distribution": "gaussian", "cov": [[0.001]]},
        "constraints": [{"kind": "state", "a": [1.0, 0.0], "b": 1.0, "p": 0.1},
                        {"kind": "input", "a": [1.0, 0.0], "b": 0.05, "p": 0.1}],
        "controller": {"method": "psmpc-of-fixed", "horizon": 6, "Q": 1.0, "R": 1.0, "input_bounds": mode},
        "simulation": {"x0": [0.8, 0.2], "steps": 25, "runs": 40},
    })


@pytest.mark.parametrize("mode", ["null-gain", "open-loop"])
def test_hard_input_bound_holds_in_every_run(mode):
    run = sm.run_case(_hard_input_case(mode), workers=1, keep_trajectories=40)
    U = np.array([r.u for r in run.result.records])
    assert U[:, :, 0].max() <= 0.05 + 1e-9                  # with probability 1, not 1 - p
    assert run.document["infeasible_steps"] == 0 and run.document["fallback_steps"] == 0
    if mode == "null-gain":
        np.testing.assert_allclose(run.design.K[0], 0.0)     # H K_bar = 0
    else:
        d = run.design
        Phi, _ = d.sigma_matrices()
        ST, QT = sla.block_diag(d.S_L, d.S), sla.block_diag(d.Q_L, d.Q)
        assert np.linalg.eigvalsh(QT - ST + Phi.T @ ST @ Phi).max() <= 0     # (5.17)


def test_probabilistic_inputs_can_violate_but_rarely():
    run = sm.run_case(_hard_input_case("probabilistic"), runs=200, workers=2)
    row = [r for r in run.document["constraints"] if r["kind"] == "input"][0]
    assert row["violation_rate"] <= row["p"]


def test_hard_input_preconditions_are_named():
    with pytest.raises(ValueError, match="^controller.input_bounds: the open-loop option .* needs A stable"):
        sm.cases.methods.get_method("psmpc-of-fixed").build(_hard_input_case("open-loop", A=((1.1, 0.3), (0.0, 0.7))))
    case = sm.builtin_case("of-double-integrator").with_controller(input_bounds="null-gain")
    with pytest.raises(ValueError, match="^controller.input_bounds: null-gain needs a gain K with H K = 0"):
        sm.cases.methods.get_method("psmpc-of-fixed").build(case)
    with pytest.raises(ValueError, match="^controller.input_bounds: 'null-gain' is an option of psmpc-of-fixed only"):
        sm.cases.methods.get_method("psmpc").build(sm.builtin_case("double-integrator").with_controller(input_bounds="null-gain"))


@pytest.mark.slow
def test_lmi_runs_with_fewer_outputs_than_states():
    case = case_from_dict({
        "name": "partial-lmi",
        "system": {"A": [[1.05, 0.4], [0.0, 0.9]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]},
        "noise": {"distribution": "gaussian", "cov": [[0.001, 0.0], [0.0, 0.001]]},
        "measurement_noise": {"distribution": "gaussian", "cov": [[0.001]]},
        "constraints": [{"kind": "state", "a": [1.0, 0.0], "b": 1.0, "p": 0.2},
                        {"kind": "input", "lower": [-2.0], "upper": [2.0], "p": 0.1}],
        "controller": {"method": "psmpc-of", "horizon": 6, "Q": 1.0, "R": 1.0, "tightening": "gaussian",
                       "terminal_noise_scale": 1.2},
        "simulation": {"x0": [0.5, 0.0], "steps": 12, "runs": 3},
    })
    run = sm.run_case(case, workers=1)
    assert run.document["infeasible_steps"] == 0 and run.document["fallback_steps"] == 0
