"""Critical regions of the parametric QP: exact where they answer, silent where they do not, same closed loop."""

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases import builtin_case
from stochmpc.cases.runner import scenario_for
from stochmpc.cases.spec import case_from_dict
from stochmpc.control.qp import CriticalRegions, ParametricQP, evaluate_region
from stochmpc.sim.closed_loop import noise_sequence


def _random_parametric_qp(rng, nv=6, rows=14, n_p=3):
    M = rng.normal(size=(nv, nv))
    H = M @ M.T + nv * np.eye(nv)
    F = rng.normal(size=(nv, n_p))
    G = rng.normal(size=(rows, nv))
    E = rng.normal(size=(rows, n_p))
    beta = rng.uniform(0.5, 2.0, size=rows)
    return H, F, G, E, beta


@pytest.mark.parametrize("row", [0, 1])
def test_region_answers_equal_the_solver_and_refuse_outside(row):
    rng = np.random.default_rng(7)
    H, F, G, E, beta = _random_parametric_qp(rng)
    Y = np.eye(3)
    betas = np.vstack([beta, beta + rng.uniform(0.0, 0.5, size=beta.size)])
    beta = betas[row]
    regions = CriticalRegions(H, G, F, E, Y, betas=betas)
    qp = ParametricQP(H, G)
    answered = refused = 0
    for _ in range(300):
        p = rng.normal(scale=1.5, size=3)
        v, fval, status = qp.solve(F @ p, beta - E @ p)
        if status != "optimal":
            continue
        region = regions.find(np.flatnonzero(qp.last_duals > 0).tobytes(), row)
        hit = evaluate_region(region, p)
        assert hit is not None                        # the region of the solver's own active set holds p
        w, value, _, _ = hit
        np.testing.assert_allclose(w[:6], v, atol=1e-9)
        np.testing.assert_allclose(w[6:], p, atol=0)
        assert value == pytest.approx(fval + p @ Y @ p, abs=1e-9)
        # another parameter: either the same active set (same formula) or refused
        q = p + rng.normal(scale=0.3, size=3)          # a nearby parameter, as from one step to the next
        other = evaluate_region(region, q)
        v2, _, status = qp.solve(F @ q, beta - E @ q)
        if status != "optimal":
            assert other is None                      # a region never answers an infeasible problem
        elif other is None:
            refused += 1
        else:
            answered += 1
            np.testing.assert_allclose(other[0][:6], v2, atol=1e-9)
    assert answered > 20 and refused > 20               # both branches were exercised


def test_linearly_dependent_active_rows_are_left_to_the_solver():
    H = np.eye(2)
    G = np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])   # rows 0 and 1 are parallel
    regions = CriticalRegions(H, G, np.eye(2), np.zeros((3, 2)), np.zeros((2, 2)), betas=np.ones((1, 3)))
    assert regions.find(np.array([0, 1], dtype=np.intp).tobytes()) is None
    assert regions.find(np.array([0, 2], dtype=np.intp).tobytes()) is not None


def _assert_same_closed_loops(scenario, with_regions, plain, runs=4, steps=60):
    """Both controllers see the states of ``plain``'s closed loop; inputs, strategies and costs must agree."""
    steps = min(scenario.steps, steps)
    for seed in range(runs):
        w = noise_sequence(scenario.noise, np.random.SeedSequence(seed), steps)
        x = scenario.x0.copy()
        with_regions.reset()
        plain.reset()
        for t in range(steps):
            u, u_plain = with_regions.step(x), plain.step(x)
            np.testing.assert_allclose(u, u_plain, atol=1e-9)
            assert with_regions.info.strategy == plain.info.strategy
            assert with_regions.info.cost == pytest.approx(plain.info.cost, rel=1e-9, abs=1e-12)
            x = scenario.system.step(x, u_plain, w[t])
    assert plain.region_hits == 0


@pytest.mark.parametrize("case_name", ["academic", "double-integrator", "four-room"])
def test_regions_change_no_decision_of_the_closed_loop(case_name):
    _, scenario = scenario_for(builtin_case(case_name), "psmpc-fixed")
    with_regions = scenario.controller_factory()
    plain = sm.FixedGainPSMPC(with_regions.design, with_regions.constraints_from,
                              reset_policy=with_regions.reset_policy, explicit_regions=False)
    _assert_same_closed_loops(scenario, with_regions, plain)
    daqp_calls = with_regions._qp.calls + with_regions._qp_predict.calls
    assert with_regions.region_hits > daqp_calls       # most QPs never reach the solver


@pytest.mark.parametrize("case_name", ["academic", "four-room"])
def test_tube_regions_change_no_input(case_name):
    from stochmpc.control.tube import TubeMPC

    _, scenario = scenario_for(builtin_case(case_name), "tsmpc")
    with_regions = scenario.controller_factory()
    plain = TubeMPC(with_regions.design, with_regions.constraints_from, explicit_regions=False)
    _assert_same_closed_loops(scenario, with_regions, plain)
    assert with_regions.region_hits > with_regions._qp.calls


def test_controllers_on_one_design_share_the_offline_problem():
    case = builtin_case("academic")
    design, scenario = scenario_for(case, "psmpc-fixed")
    a, b = scenario.controller_factory(), scenario.controller_factory()
    assert a._H is b._H and a._regions_s2 is b._regions_s2
    assert a._qp is not b._qp                            # solver workspaces stay per controller
    other = sm.FixedGainPSMPC(sm.PSMPCDesign.from_dict(design.to_dict()), 1)
    assert other._H is not a._H
    np.testing.assert_array_equal(other._H, a._H)


def test_explicit_regions_case_key():
    data = {
        "name": "regions",
        "system": {"A": [[1.0, 1.0], [0.0, 1.0]], "B": [[0.5], [1.0]]},
        "noise": {"distribution": "gaussian", "cov": [[0.01, 0.0], [0.0, 0.01]]},
        "constraints": [{"kind": "state", "a": [1.0, 0.0], "b": 2.0, "p": 0.2}],
        "controller": {"method": "psmpc-fixed", "horizon": 6, "Q": 1.0, "R": 1.0, "explicit_regions": False},
        "simulation": {"x0": [0.5, 0.2], "steps": 12, "runs": 5},
    }
    case = case_from_dict(data)
    _, scenario = scenario_for(case, "psmpc-fixed")
    assert scenario.controller_factory().explicit_regions is False
    data["controller"]["explicit_regions"] = "no"
    with pytest.raises(ValueError, match="^controller.explicit_regions: must be true or false, got 'no'$"):
        case_from_dict(data)


def test_shared_offline_data_goes_with_its_design():
    import gc

    from stochmpc.control import base

    design, scenario = scenario_for(builtin_case("academic"), "psmpc-fixed")
    scenario.controller_factory()
    key = (id(design), "fixed-gain")
    assert key in base._OFFLINE
    del design, scenario
    gc.collect()
    assert key not in base._OFFLINE
