"""The building case (§4.3) and the preview (known offsets, time-varying bounds) it needs."""

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases import builtin_case
from stochmpc.cases.building import U_MAX, ZONES, continuous_model, discrete_model, load_weather
from stochmpc.cli import main
from stochmpc.control.nominal import NominalMPC
from stochmpc.control.psmpc import FixedGainPSMPC
from stochmpc.control.tube import TubeMPC
from stochmpc.design.nominal import design_nominal
from stochmpc.design.tube import design_tsmpc
from stochmpc.model import Preview


def _small_preview(T=30, seed=1):
    system = sm.LinearSystem([[1.05, 0.3], [0.0, 0.9]], [[0.0], [1.0]], [[0.2], [1.0]])
    noise = sm.make_noise("uniform", [[0.01**2 / 3]])
    cons = [sm.ChanceConstraint("state", [1.0, 0.0], 2.0, 0.2), sm.ChanceConstraint("state", [-1.0, 0.0], 1.0, 0.2)]
    cons += sm.box_constraints("input", [-2.0], [2.0], 0.1, 1)
    rng = np.random.default_rng(seed)
    preview = Preview(rng.normal(0, 0.1, (T, 2)), np.column_stack([rng.normal(0, 0.3, T), np.zeros(T),
                                                                    rng.normal(0, 0.1, T), np.zeros(T)]))
    return system, noise, cons, preview


def _direct(system, preview, t, x0, ubar, Q, R, P):
    """Nominal prediction with offsets and its cost (4.22)."""
    x, xs, cost = x0, [x0], 0.0
    for k, u in enumerate(ubar):
        cost += x @ Q @ x + u @ R @ u
        x = system.A @ x + system.B @ u + preview.offsets(t + k, 1)[0]
        xs.append(x)
    return np.array(xs), cost + x @ P @ x


def test_preview_rows_and_cost_match_a_direct_simulation():
    system, noise, cons, preview = _small_preview()
    d = design_tsmpc(system, noise, cons, 1.0, 1.0, 5, terminal=False, inputs="robust")
    ctrl = TubeMPC(d, preview=preview)
    rng = np.random.default_rng(0)
    gaps = []
    for t in (0, 7):
        df, db, cross = ctrl._preview.terms(t)
        for _ in range(3):
            x0, v = rng.normal(size=2), rng.normal(size=d.N)
            # u_k = K x_bar_k + v_k along the offset prediction
            xs, ubar = [x0], []
            for k in range(d.N):
                ubar.append(d.K @ xs[-1] + v[k:k + 1])
                xs.append(system.A @ xs[-1] + system.B @ ubar[-1] + preview.offsets(t + k, 1)[0])
            X, cost = _direct(system, preview, t, x0, np.array(ubar), d.Q, d.R, d.P)
            rows = ctrl._state_step >= 0
            lhs = ctrl._G @ v + ctrl._E @ x0
            b = ctrl._b0 + db
            # every state row: g' x_bar_k <= h - beta_k + delta_{t+k}, i.e. G v + E x0 <= b0 + db
            steps = ctrl._state_step[rows]
            g = d.state_rows[ctrl._state_row[rows]]
            direct_lhs = np.einsum("ij,ij->i", g, X[steps])
            delta = preview.deltas(t, d.N + 1)[steps, d.state_source[ctrl._state_row[rows]].astype(int)]
            assert np.allclose(direct_lhs - delta, lhs[rows] - (b[rows] - ctrl._b0[rows]), atol=1e-10)
            qp_cost = 0.5 * v @ ctrl._H @ v + (ctrl._F @ x0 + df) @ v + x0 @ ctrl._Y @ x0 + x0 @ cross
            gaps.append(cost - qp_cost)
    # what is left is the offsets' own constant: the same for every plan of one step
    assert np.ptp(gaps[:3]) < 1e-9 and np.ptp(gaps[3:]) < 1e-9


def test_nominal_with_preview_keeps_the_time_varying_bounds_of_its_own_prediction():
    system, _, cons, preview = _small_preview()
    d = design_nominal(system, cons, 1.0, 1.0, 6)
    ctrl = NominalMPC(d, preview=preview)
    x = np.array([0.5, 0.0])
    for t in range(8):
        u = ctrl.step(x)
        assert not ctrl.info.softened
        x = system.A @ x + system.B @ u + preview.offset[t]
        up, lo = 2.0 + preview.bound_delta[t + 1, 0], -(1.0 + preview.bound_delta[t + 1, 1])
        assert lo - 1e-7 <= x[0] <= up + 1e-7            # noise-free: the plan's first state is the next state


def test_psmpc_reset_policy_feasible_resets_whenever_it_can():
    system, noise, cons, preview = _small_preview()
    d = sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5, terminal_set=False)
    rng = np.random.default_rng(2)
    for policy in ("cost", "feasible"):
        ctrl = FixedGainPSMPC(d, preview=preview, reset_policy=policy)
        x = np.array([0.5, 0.0])
        strategies = []
        for t in range(20):
            u = ctrl.step(x)
            strategies.append(ctrl.info.strategy)
            x = system.A @ x + system.B @ u + preview.offset[t] + system.Bw @ rng.uniform(-0.01, 0.01, 1)
        if policy == "feasible":
            assert set(strategies) == {"reset"}
    with pytest.raises(ValueError, match="reset_policy"):
        FixedGainPSMPC(d, reset_policy="sometimes")


def test_rc_model_is_physical():
    A_c, B_c, Bd_c = continuous_model()
    off = A_c - np.diag(np.diag(A_c))
    assert np.all(off >= 0) and np.all(np.linalg.eigvals(A_c).real < 0)     # Metzler and Hurwitz
    # at equilibrium every row of [A_c | Bd_c] sums to zero: all temperatures equal is a steady state
    assert np.allclose(A_c.sum(axis=1) + Bd_c[:, [0, 3]].sum(axis=1), 0.0)
    A, B, _ = discrete_model()
    assert np.abs(np.linalg.eigvals(A)).max() < 1
    # heat demand to hold 22 C at 0 C outside, no sun, nobody: positive and within u_max
    n = A_c.shape[0]
    air = [0, 3, 6]
    M = np.zeros((n + 3, n + 3))
    M[:n, :n], M[:n, n:] = A_c, B_c
    M[n + np.arange(3), air] = 1.0
    rhs = np.concatenate([-(Bd_c[:, 0] * 0.0 + Bd_c[:, 3] * 10.0), np.full(3, 22.0)])
    u = np.linalg.solve(M, rhs)[n:]
    assert np.all(u > 0) and np.all(u < np.array(U_MAX))
    assert u[0] == pytest.approx(u[2]) and u[1] < u[0]
    assert len(ZONES) == 3


def test_weather_excerpt_is_two_winter_weeks():
    temp, ghi, hour, day = load_weather()
    assert temp.size == 14 * 24 and set(hour) == set(range(24)) and day.max() == 13
    assert -15 < temp.min() < temp.mean() < 5 and ghi.min() == 0 and ghi.max() < 400


def test_building_case_runs_every_preview_method_and_names_the_rest(capsys):
    case = builtin_case("building")
    assert case.system.n == 12 and case.preview.offset.shape[1] == 12
    # every method on the same weights and the same fixed gain (issue 13): R = 10, K from gain_R = 0.3
    assert case.for_method("nominal").controller.R[0, 0] == 10 and case.controller.R[0, 0] == 10
    assert case.controller.gain_R[0, 0] == 0.3
    for method in ("nominal", "robust", "tsmpc", "avsmpc", "psmpc-fixed", "ifsmpc", "rismpc"):
        assert main(["run", "building", "--method", method, "--runs", "1", "--steps", "4", "--workers", "1"]) == 0
    assert main(["run", "building", "--method", "psmpc", "--runs", "1", "--steps", "4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: method: psmpc does not take forecasts")


def test_tradeoff_front_excludes_dominated_points_and_nominal():
    """The trade-off's front: non-dominated robust points only; nominal is a point of its own; dominated points
    (of any method) are flagged; margins are run by run against that front."""
    from stochmpc.experiments.building import dominance_and_margins, non_dominated_front

    def pt(method, knob, e, kh):
        return (method, knob, np.array(e, dtype=float), np.array(kh, dtype=float))

    points = {"nominal": pt("nominal", None, [101.0, 103.0], [5.0, 7.0]),
              "robust w=0.5": pt("robust", 0.5, [100.0, 102.0], [4.0, 6.0]),
              "robust w=1": pt("robust", 1.0, [104.0, 106.0], [2.0, 2.0]),
              "robust w=2": pt("robust", 2.0, [106.0, 108.0], [2.5, 2.5]),     # dominated by w=1
              "psmpc-fixed p=0.1": pt("psmpc-fixed", 0.1, [102.0, 104.0], [3.0, 3.0]),
              "ifsmpc p=0.1": pt("ifsmpc", 0.1, [105.0, 107.0], [3.0, 3.0])}
    dominated, front, margins = dominance_and_margins(points)
    assert front == ["robust w=0.5", "robust w=1"]
    assert dominated["nominal"] == ["robust w=0.5"]
    assert dominated["robust w=2"] == ["robust w=1"]
    assert dominated["ifsmpc p=0.1"] == ["robust w=1", "psmpc-fixed p=0.1"]     # nearest in energy first
    assert "psmpc-fixed p=0.1" not in dominated and "robust w=1" not in dominated
    # p-SMPC at 103 kWh (mean): the front runs from (101, 5) to (105, 2), so at 103 it is 3.5: margin -0.5
    m = margins["psmpc-fixed p=0.1"]
    assert m["of_means"] == pytest.approx(-0.5)
    # run by run: run 0 front (100, 4)-(104, 2) at 102 -> 3; run 1 (102, 6)-(106, 2) at 104 -> 4
    assert m["mean"] == pytest.approx(((3 - 3) + (3 - 4)) / 2) and m["runs"] == 2
    assert "ifsmpc p=0.1" not in margins            # 106 kWh: outside the front's energy range
    assert [p[2] for p in non_dominated_front([(1, 2, "a"), (2, 1, "b"), (2, 2, "c"), (1, 2, "d")])] == ["a", "d", "b"]
    # the report's findings are this sweep's own numbers, not a text measured once
    from stochmpc.experiments.building import tradeoff_findings

    text = tradeoff_findings(points, dominated, margins, {"ifsmpc p=0.1": 0.025, "psmpc-fixed p=0.1": 0.0})
    # ifsmpc (105, 107 kWh; 3, 3 K h) against robust w=1 (104, 106; 2, 2): -1 kWh and -1 K h in both runs
    assert ("* ifsmpc p=0.1 is dominated by robust w=1: robust w=1 minus ifsmpc p=0.1 is -1 kWh [-1, -1] and -1 K h "
            "[-1, -1]; dominated run by run in 2 of 2 runs.") in text
    assert "* psmpc-fixed p=0.1 is dominated by no point of the sweep." in text
    assert ("* psmpc-fixed p=0.1 lies -0.5 K h [-6.85, 5.85] from robust MPC's front at its energy (below it in 1 of 2 "
            "runs).") in text
    assert text.endswith("Asked beyond the heaters' range (fraction of heater-steps): ifsmpc p=0.1 0.025.")
