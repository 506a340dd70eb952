"""Robust MPC with affine disturbance feedback (§4.3.4): constraints for every admissible disturbance."""

import itertools

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases.spec import case_from_dict
from stochmpc.control.robust import RobustMPC
from stochmpc.design.robust import RobustDesign, design_robust
from stochmpc.sets import Polytope, is_robust_positively_invariant, maximal_robust_positive_invariant


def _small():
    system = sm.LinearSystem([[1.05, 0.5], [0.0, 0.9]], [[0.0], [1.0]], [[0.5], [1.0]])
    noise = sm.make_noise("uniform", [[0.05**2 / 3]])          # |w| <= 0.05
    cons = [sm.ChanceConstraint("state", [1.0, 0.0], 1.0, 0.1)] + sm.box_constraints("input", [-1.0], [1.0], 0.1, 1)
    return system, noise, cons


def test_never_violates_on_every_vertex_disturbance_sequence():
    system, noise, cons = _small()
    d = design_robust(system, noise, cons, 1.0, 1.0, 4)
    x0 = np.array([0.7, 0.2])                                      # x1 reaches 0.86 + w at t = 1
    ctrl = RobustMPC(d)
    worst_x1, worst_u = -np.inf, 0.0
    for signs in itertools.product((-1.0, 1.0), repeat=8):            # 256 sequences of vertices of W
        ctrl.reset()
        x = x0.copy()
        for s in signs:
            u = ctrl.step(x)
            assert not ctrl.info.fallback and not ctrl.info.infeasible
            worst_u = max(worst_u, abs(u[0]))
            x = system.step(x, u, np.array([0.05 * s]))
            worst_x1 = max(worst_x1, x[0])
    assert worst_x1 <= 1.0 + 1e-7 and worst_u <= 1.0 + 1e-7


def test_terminal_set_is_robust_invariant():
    system, noise, cons = _small()
    d = design_robust(system, noise, cons, 1.0, 1.0, 4)
    Xf = Polytope(d.terminal_H, d.terminal_h)
    assert is_robust_positively_invariant(d.A + d.B @ d.K, Xf, d.Bw, d.w_bounds)


def test_epsilon_tightened_rpi_set_by_sampling():
    Phi, Bw, wb = np.array([[0.9, 0.2], [0.0, 0.8]]), np.eye(2), np.array([0.03, 0.03])
    O = maximal_robust_positive_invariant(Phi, Polytope.box([-1, -1], [1, 1]), Bw, wb)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (3000, 2))
    inside = [p for p in pts if O.contains(p)]
    assert len(inside) > 200
    for p in inside[:300]:
        for w in itertools.product((-0.03, 0.03), repeat=2):
            assert O.contains(Phi @ p + np.array(w), tol=1e-9)


def test_bounds_and_errors():
    system, _, cons = _small()
    with pytest.raises(ValueError, match="^disturbance_bound: robust MPC needs a bound on w"):
        design_robust(system, sm.make_noise("gaussian", [[0.01]]), cons, 1.0, 1.0, 4)
    d = design_robust(system, sm.make_noise("gaussian", [[0.01]]), cons, 1.0, 1.0, 4, bound=0.05)
    np.testing.assert_allclose(d.w_bounds, [0.05])
    case = case_from_dict({
        "name": "too-noisy", "system": {"A": [[1.05, 0.5], [0.0, 0.9]], "B": [[0.0], [1.0]], "Bw": [[0.5], [1.0]]},
        "noise": {"distribution": "gaussian", "cov": [[0.01]]},
        "constraints": [{"kind": "state", "a": [1.0, 0.0], "b": 1.0, "p": 0.1}],
        "controller": {"method": "robust", "horizon": 4, "disturbance_bound": 5.0},
        "simulation": {"x0": [0.0, 0.0]},
    })
    with pytest.raises(ValueError, match="^controller.disturbance_bound: the worst-case disturbance exhausts"):
        sm.cases.methods.get_method("robust").build(case)


def test_design_round_trip(tmp_path):
    system, noise, cons = _small()
    d = design_robust(system, noise, cons, 1.0, 1.0, 4)
    d.save(tmp_path / "r.npz")
    e = RobustDesign.load(tmp_path / "r.npz")
    np.testing.assert_array_equal(e.terminal_H, d.terminal_H)
    assert "robust MPC" in str(e)


@pytest.mark.slow
def test_academic_robust_is_the_most_conservative():
    case = sm.builtin_case("academic")
    docs = {m: sm.run_case(case, m, runs=200, workers=2).document for m in ("robust", "psmpc-fixed", "nominal")}
    v = {m: doc["constraints"][0]["violation_rate_by_step"][1] for m, doc in docs.items()}
    assert v["robust"] == 0.0 < v["psmpc-fixed"] < v["nominal"]        # ordering of conservativeness
    assert docs["robust"]["infeasible_steps"] == 0 and docs["robust"]["fallback_steps"] == 0


def test_shifted_policy_then_terminal_law_keeps_every_constraint(monkeypatch):
    """With the solver failing after t = 0, the first policy and then u = K x must stay admissible for all w."""
    system, noise, cons = _small()
    d = design_robust(system, noise, cons, 1.0, 1.0, 4)
    ctrl = RobustMPC(d)
    real = ctrl._qp.solve
    worst_x1, worst_u = -np.inf, 0.0
    for signs in itertools.product((-1.0, 1.0), repeat=8):
        ctrl.reset()
        monkeypatch.setattr(ctrl._qp, "solve", real)
        x = np.array([0.7, 0.2])
        for t, s in enumerate(signs):
            u = ctrl.step(x)
            if t == 0:
                monkeypatch.setattr(ctrl._qp, "solve", lambda f, b: (None, np.inf, "failed"))
            else:
                assert ctrl.info.fallback
            worst_u = max(worst_u, abs(u[0]))
            x = system.step(x, u, np.array([0.05 * s]))
            worst_x1 = max(worst_x1, x[0])
    assert worst_x1 <= 1.0 + 1e-7 and worst_u <= 1.0 + 1e-7
