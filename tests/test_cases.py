"""Case files beyond the CLI: output constraints, empirical noise, overrides, the README example."""

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases.spec import case_from_dict


def _base(**changes):
    data = {
        "name": "out",
        "system": {"A": [[0.9, 0.2], [0.0, 0.8]], "B": [[0.0], [1.0]], "C": [[1.0, 1.0]]},
        "noise": {"distribution": "gaussian", "cov": [[0.01, 0.0], [0.0, 0.01]]},
        "constraints": [{"kind": "output", "a": [1.0], "b": 0.8, "p": 0.2}],
        "controller": {"method": "psmpc-fixed", "horizon": 6, "Q": [1.0, 1.0], "R": 1.0},
        "simulation": {"x0": [0.5, 0.2], "steps": 12, "runs": 5},
    }
    data.update(changes)
    return data


def test_output_constraint_acts_on_C_x():
    case = case_from_dict(_base())
    design, _ = sm.cases.methods.get_method("psmpc-fixed").build(case)
    np.testing.assert_allclose(design.state_rows[0], [1.0, 1.0])          # g = C' a
    run = sm.run_case(case, workers=1, keep_trajectories=5)
    rec = run.result.records[0]
    y = rec.x[:-1] @ np.array([1.0, 1.0])
    np.testing.assert_array_equal(rec.violations[0], y > 0.8)
    assert run.document["constraints"][0]["kind"] == "output"


def test_output_constraint_without_C_is_named():
    data = _base()
    del data["system"]["C"]
    with pytest.raises(ValueError, match="^constraints\\[0\\]\\.kind: an output constraint needs system.C"):
        case_from_dict(data)


def test_empirical_noise_in_a_case_file():
    samples = np.random.default_rng(0).uniform(-0.2, 0.2, (300, 2)).tolist()
    case = case_from_dict(_base(noise={"distribution": "empirical", "samples": samples}))
    case = case.with_controller(tightening="quantile")
    run = sm.run_case(case, workers=1)
    assert run.document["infeasible_steps"] == 0


def test_weights_as_number_list_matrix():
    for Q in (2.0, [2.0, 2.0], [[2.0, 0.0], [0.0, 2.0]]):
        case = case_from_dict(_base(controller={"method": "psmpc-fixed", "horizon": 4, "Q": Q, "R": 1.0}))
        np.testing.assert_allclose(case.controller.Q, 2 * np.eye(2))


def test_box_indices_map_back_to_the_table():
    data = _base(constraints=[{"kind": "output", "a": [1.0], "b": 0.8, "p": 0.2},
                              {"kind": "input", "lower": [-1.0], "upper": [1.0], "p": 0.1},
                              {"kind": "state", "lower": [-0.01, -5], "upper": [0.01, 5], "p": 0.01}])
    case = case_from_dict(data)
    assert case.constraint_source == (0, 1, 1, 2, 2, 2, 2)
    with pytest.raises(ValueError, match="^constraints\\[2\\]\\.p: "):
        sm.cases.methods.get_method("psmpc-fixed").build(case.with_controller(tightening="cantelli"))


def test_readme_example_runs():
    plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=1.0, N=5, tightening="quantile")
    assert "Theorem 1" in str(design)
    ctrl = sm.FixedGainPSMPC(design)
    x = np.array([0.3, -0.2])
    for t in range(50):
        u = ctrl.step(x)
        assert not ctrl.info.fallback
        x = plant.step(x, u, noise.sample(np.random.default_rng(t), 1)[0])
    assert np.linalg.norm(x) < 1.0


def test_tightening_tables_are_monotone_and_design_round_trips(tmp_path):
    case = sm.builtin_case("double-integrator")
    design, _ = sm.cases.methods.get_method("psmpc-fixed").build(case)
    assert np.all(np.diff(design.state_rhs, axis=0) <= 1e-12)            # q_J non-decreasing in J
    opt, _ = sm.cases.methods.get_method("psmpc").build(case)
    opt.save(tmp_path / "d.json")
    back = sm.PSMPCDesign.load(tmp_path / "d.json")
    np.testing.assert_array_equal(back.gains_s1, opt.gains_s1)
    np.testing.assert_array_equal(back.state_slope, opt.state_slope)
    assert back.variant == "optimised"
