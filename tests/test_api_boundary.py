"""The Python boundary: a caller's mistake is a ValueError naming the argument, never another exception or a
silent answer (found by fuzzing the public API: NaN states stepped into NaN or finite inputs, truthy strings read
as yes, objects of the wrong kind failing deep inside)."""

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases.runner import scenario_for


def _refused(call, where: str) -> str:
    with pytest.raises(ValueError) as err:
        call()
    assert type(err.value).__name__ == "InputError", repr(err.value)
    assert str(err.value).startswith(f"{where}: "), str(err.value)
    return str(err.value)


@pytest.fixture(scope="module")
def academic():
    system = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    noise = sm.make_noise("gaussian", cov=np.eye(2) / 144)
    cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
    return system, noise, cons


@pytest.mark.parametrize("method", ["psmpc-fixed", "tsmpc", "ssmpc", "robust", "nominal", "ifsmpc", "rismpc"])
@pytest.mark.parametrize("bad, says", [([np.nan, 0.0], "must contain only finite numbers"),
                                       (np.array([0.0, np.inf]), "must contain only finite numbers"),
                                       ([True, False], "must be a list of numbers; got a boolean"),
                                       ("ab", "must be a list of numbers; got a string")])
def test_every_controller_refuses_a_measurement_that_is_no_state(method, bad, says):
    _, scenario = scenario_for(sm.builtin_case("academic"), method)
    ctrl = scenario.controller_factory()
    assert _refused(lambda: ctrl.step(bad), "x").startswith(f"x: {says}")
    assert ctrl.t == 0                                        # nothing was stepped


def test_the_plant_step_refuses_nan_and_keeps_its_fast_path_exact(academic):
    system, _, _ = academic
    _refused(lambda: system.step([np.nan, 2.0], [0.5], [0.0, 0.0]), "x")
    _refused(lambda: system.step(np.zeros(2), np.array([np.inf]), np.zeros(2)), "u")
    x, u, w = np.array([0.3, -0.2]), np.array([0.5]), np.array([0.01, 0.02])
    np.testing.assert_array_equal(system.step(x, u, w), system.A @ x + system.B @ u + w)


@pytest.mark.parametrize("change, where", [
    ({"noise": None}, "noise"),
    ({"noise": {"cov": 1.0}}, "noise"),
    ({"constraints": None}, "constraints"),
    ({"constraints": [{}]}, "constraints"),
    ({"system": "plant"}, "system"),
    ({"K": [[1.0, 1.0, 1.0]]}, "K"),
    ({"K": "lqr"}, "K"),
    ({"K": [[np.nan, 1.0]]}, "K"),
    ({"terminal_set": "no"}, "terminal_set"),
    ({"terminal_inputs": 2}, "terminal_inputs"),
])
def test_design_psmpc_names_the_argument_of_the_wrong_kind(academic, change, where):
    system, noise, cons = academic
    args = {"system": system, "noise": noise, "constraints": cons, "Q": 1.0, "R": 1.0, "N": 5, **change}
    _refused(lambda: sm.design_psmpc(**args), where)


def test_a_one_input_gain_may_be_a_flat_row(academic):
    system, noise, cons = academic
    K = sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5).K
    flat = sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5, K=K[0].tolist())
    np.testing.assert_array_equal(flat.K, K)


def test_tube_flags_and_noise_dimension(academic):
    system, noise, cons = academic
    _refused(lambda: sm.design_tsmpc(system, noise, cons, 1.0, 1.0, 5, bound=0.3, terminal="no"), "terminal")
    three = sm.make_noise("gaussian", cov=0.01 * np.eye(3))
    assert _refused(lambda: sm.design_scenario(system, three, cons, 1.0, 1.0, 5), "noise.cov").endswith(
        "must be 2x2 to match Bw, is 3x3")


def test_controllers_refuse_a_design_or_preview_of_the_wrong_kind(academic):
    system, noise, cons = academic
    tube = sm.design_tsmpc(system, noise, cons, 1.0, 1.0, 5, bound=0.3)
    fixed = sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5)
    _refused(lambda: sm.FixedGainPSMPC(None), "design")
    _refused(lambda: sm.OptimisedGainPSMPC(fixed), "design")
    _refused(lambda: sm.make_psmpc_controller(tube), "design")
    _refused(lambda: sm.FixedGainPSMPC(fixed, preview="x"), "preview")
    wrong = sm.Preview(offset=np.zeros((20, 3)), bound_delta=np.zeros((20, 3)))
    assert "must hold 2 offsets and 3 bound changes a step" in _refused(
        lambda: sm.FixedGainPSMPC(fixed, preview=wrong), "preview")


@pytest.fixture(scope="module")
def saved(academic, tmp_path_factory):
    system, noise, cons = academic
    design = sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5)
    folder = tmp_path_factory.mktemp("designs")
    design.save(folder / "d.json")
    design.save(folder / "d.npz")
    return design, folder


@pytest.mark.parametrize("edit, where, says", [
    (lambda d: d.update(A=[[float("nan"), 0.0], [0.0, 1.0]]), "design.A", "must not contain NaN"),
    (lambda d: d.update(K=[[1.0, 2.0, 3.0]]), "design.K", "must be 1x2 (inputs x states), has shape (1, 3)"),
    (lambda d: d.pop("K"), "design.K", "is missing"),
    (lambda d: d.update(N="five"), "design.N", "must be a whole number"),
    (lambda d: d.update(A="ab"), "design.A", "must be an array of numbers"),
])
def test_a_design_document_edited_wrong_is_refused_naming_its_field(saved, edit, where, says):
    design, _ = saved
    data = design.to_dict()
    edit(data)
    assert _refused(lambda: sm.PSMPCDesign.from_dict(data), where) == f"{where}: {says}"


def test_a_design_file_missing_cut_short_or_of_another_kind_is_refused_naming_the_path(saved, tmp_path):
    design, folder = saved
    for suffix in (".json", ".npz"):
        again = sm.PSMPCDesign.load(folder / f"d{suffix}")
        assert again.to_dict() == design.to_dict()                  # the checks refuse nothing that was saved
        cut = tmp_path / f"cut{suffix}"
        cut.write_bytes((folder / f"d{suffix}").read_bytes()[:200])
        assert "cannot read a" in _refused(lambda c=cut: sm.PSMPCDesign.load(c), "path")
    _refused(lambda: sm.PSMPCDesign.load(tmp_path / "nowhere.json"), "path")
    _refused(lambda: sm.PSMPCDesign.load(tmp_path), "path")
    (tmp_path / "list.json").write_text("[1, 2]")
    _refused(lambda: sm.PSMPCDesign.load(tmp_path / "list.json"), "design")
    (tmp_path / "file").write_text("not a directory")
    _refused(lambda: design.save(tmp_path / "file" / "d.json"), "path")
    design.save(tmp_path / "new" / "folder" / "d.json")            # a missing directory is made
    assert sm.PSMPCDesign.load(tmp_path / "new" / "folder" / "d.json").to_dict() == design.to_dict()


def test_noise_draws_lqr_and_campaign_arguments_are_checked(academic):
    system, noise, cons = academic
    rng = np.random.default_rng(0)
    _refused(lambda: noise.sample(None, 3), "rng")
    _refused(lambda: noise.sample(rng, -1), "size")
    _refused(lambda: noise.sample(rng, 1.5), "size")
    assert noise.sample(np.random.default_rng(1), 4).shape == (4, 2)
    assert _refused(lambda: sm.lqr_gain(np.diag([2.0, 1.0]), [[0.0], [1.0]], np.eye(2), 1.0), "Q").endswith(
        "(A, B) not stabilisable or (Q, A) not detectable")
    _refused(lambda: sm.lqr_gain(np.eye(2), [[1.0], [0.0]], np.eye(2), [[0.0]]), "R")
    design = sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5)
    good = {"system": system, "noise": noise, "constraints": tuple(cons),
            "controller_factory": lambda: sm.FixedGainPSMPC(design), "x0": [0.3, -0.2], "steps": 5,
            "Q": np.eye(2), "R": np.eye(1)}
    _refused(lambda: sm.Scenario(**{**good, "steps": 0}), "steps")
    _refused(lambda: sm.Scenario(**{**good, "controller_factory": 5}), "controller_factory")
    _refused(lambda: sm.Scenario(**{**good, "Q": np.eye(3)}), "Q")
    scenario = sm.Scenario(**good)
    _refused(lambda: sm.monte_carlo(scenario, runs=4, workers=1, batch=0), "batch")
    _refused(lambda: sm.monte_carlo(scenario, runs=4, workers=1, keep_trajectories=-1), "keep_trajectories")
    _refused(lambda: sm.run_case(None), "case")
    by_name = sm.run_case("academic", runs=3, steps=4, workers=1).document
    by_case = sm.run_case(sm.builtin_case("academic"), runs=3, steps=4, workers=1).document
    assert by_name["constraints"] == by_case["constraints"]


def test_toolkit_networks_and_agents_name_what_is_wrong():
    from stochmpc.chance.tightening import gaussian_tightening, linearised_bound

    noise = sm.make_noise("gaussian", cov=np.eye(2))
    assert gaussian_tightening([1.0, 0.0], np.eye(2), noise, 0.1) == pytest.approx(1.2815515655446004)
    _refused(lambda: gaussian_tightening([np.nan, 0.0], np.eye(2), noise, 0.1), "g")
    _refused(lambda: gaussian_tightening([1.0, 0.0], np.ones((2, 3)), noise, 0.1), "E_i")
    _refused(lambda: gaussian_tightening([1.0, 0.0], np.eye(2), None, 0.1), "noise")
    _refused(lambda: linearised_bound(1.0, float("nan"), 0.2), "f")
    _refused(lambda: sm.box_constraints("state", [-1.0, -1.0], [1.0, 1.0], 0.1, names=("a",)), "names")
    _refused(lambda: sm.ChanceConstraint("state", [1.0, 0.0], 1.0, 0.1, name=3), "name")
    _refused(lambda: sm.Network([1, 2]), "agents[0]")
    _refused(lambda: sm.BlockNoise([1, 2]), "parts")
    _refused(lambda: sm.design_dpsmpc(None), "network")
    case = sm.builtin_case("four-tank")
    from stochmpc.cases.runner import scenario_for

    _, scenario = scenario_for(case, "dpsmpc")
    agents = [f() for f in scenario.agent_factories]
    first = agents[0]
    _refused(lambda: first.step(np.zeros(first.design.n), None), "inbox")
    _refused(lambda: first.step(np.zeros(first.design.n), [1, 2]), "inbox")


def test_controller_options_and_the_router_are_checked(academic):
    from stochmpc.sim.network import Router

    system, noise, cons = academic
    tube = sm.design_tsmpc(system, noise, cons, 1.0, 1.0, 5, bound=0.3)
    robust = sm.design_robust(system, sm.make_noise("uniform", cov=np.eye(2) / 144), cons, 1.0, 1.0, 5)
    _refused(lambda: sm.TubeMPC(tube, hard_inputs=(5,)), "hard_inputs")
    _refused(lambda: sm.RobustMPC(robust, hard_inputs=(-7,)), "hard_inputs")
    _refused(lambda: sm.TubeMPC(tube, soften="yes"), "soften")
    _refused(lambda: sm.FixedGainPSMPC(sm.design_psmpc(system, noise, cons, 1.0, 1.0, 5), explicit_regions="no"),
             "explicit_regions")
    _refused(lambda: Router([[5], [0]]), "allowed[0]")
    _refused(lambda: Router([[1], [0]]).route([[]]), "outboxes")


def test_remaining_kinds_and_variants_are_named(saved, tmp_path):
    design, _ = saved
    _refused(lambda: sm.make_noise("gaussian", cov=1.0, dim=0), "dim")
    _refused(lambda: sm.make_noise("gaussian", cov=1.0, dim=True), "dim")
    _refused(lambda: sm.Subsystem("x", [[0.9]], [[0.1]], None), "noise")
    data = design.to_dict()
    data["variant"] = "nope"
    _refused(lambda: sm.PSMPCDesign.from_dict(data), "design.variant")
    _refused(lambda: sm.PSMPCDesign.load(5), "path")
    system = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    uniform = sm.make_noise("uniform", cov=np.eye(2) / 144)
    _refused(lambda: sm.design_robust(system, uniform, sm.box_constraints("input", [-2.0], [2.0], 0.1), 1.0, 1.0, 5,
                                      bound="x"), "disturbance_bound")


def test_small_leftovers_of_the_fuzz_round():
    _refused(lambda: sm.LinearSystem(np.zeros((0, 0)), np.zeros((0, 1))), "A")
    _refused(lambda: sm.box_constraints("state", None, None, 0.1, size=0), "size")
    net = sm.builtin_case("four-tank").network.network
    assert [b.size for b in net.split(np.zeros(4))] == [2, 2]
    _refused(lambda: net.split(np.zeros(3)), "x")
    _refused(lambda: net.split(np.zeros(4), dim="q"), "dim")
    _refused(lambda: net.influenced(-1), "j")
    _refused(lambda: net.influenced(99), "j")
    from stochmpc.network import CouplingConstraint

    _refused(lambda: CouplingConstraint({"a": [1.0]}, 1.0, p=2.0), "p")
    _refused(lambda: sm.run_case("academic", runs=2, steps=3, workers=1, log=5), "log")
