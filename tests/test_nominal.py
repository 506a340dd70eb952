"""Certainty-equivalent MPC (§4.3.3): what it promises and what it does not."""

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases.spec import case_from_dict
from stochmpc.control.nominal import NominalMPC
from stochmpc.design.nominal import NominalDesign, design_nominal


@pytest.mark.slow
def test_nominal_puts_the_mean_on_the_bound_so_half_the_runs_violate():
    run = sm.run_case(sm.builtin_case("academic"), "nominal", runs=1000, workers=2)
    k = round(run.document["constraints"][0]["violation_rate_by_step"][1] * 1000)
    lo, hi = sm.sim.clopper_pearson(k, 1000, 0.99)
    assert lo <= 0.5 <= hi                         # symmetric noise, prediction on the constraint
    assert run.document["softened_steps"] == 0 and run.document["strategy_counts"] is None


def test_exact_penalty_returns_the_hard_solution_when_it_exists():
    import cvxpy as cp

    system = sm.LinearSystem([[1.2, 0.5], [0.0, 0.9]], [[0.0], [1.0]])
    cons = [sm.ChanceConstraint("state", [1.0, 0.0], 1.0, 0.1)] + sm.box_constraints("input", [-2.0], [2.0], 0.1, 1)
    d = design_nominal(system, cons, 1.0, 0.5, 8)
    x0 = np.array([0.6, 0.3])
    u_soft = NominalMPC(d).step(x0)
    u = cp.Variable((8, 1))
    x = [x0]
    for k in range(8):
        x.append(d.A @ x[k] + d.B @ u[k])
    cost = sum(cp.quad_form(x[k], d.Q) + cp.quad_form(u[k], d.R) for k in range(8)) + cp.quad_form(x[8], d.S)
    hard = [x[k][0] <= 1.0 for k in range(1, 9)] + [cp.abs(u) <= 2.0]
    cp.Problem(cp.Minimize(cost), hard).solve(solver="CLARABEL")
    np.testing.assert_allclose(u_soft, u.value[0], atol=1e-5)


def _relative_degree_two(runs=100):
    return case_from_dict({
        "name": "rd2",
        "system": {"A": [[1.1, 0.4], [0.0, 0.9]], "B": [[0.0], [1.0]]},
        "noise": {"distribution": "gaussian", "cov": [[0.01, 0.0], [0.0, 0.01]]},
        "constraints": [{"kind": "state", "a": [1.0, 0.0], "b": 0.3, "p": 0.1},
                        {"kind": "input", "lower": [-1.0], "upper": [1.0], "p": 0.1}],
        "controller": {"method": "nominal", "horizon": 8, "Q": 1.0, "R": 1.0},
        "simulation": {"x0": [0.25, 0.1], "steps": 30, "runs": runs, "seed": 1},
    })


def test_softened_steps_are_counted_and_inputs_stay_hard():
    run = sm.run_case(_relative_degree_two(), workers=1, keep_trajectories=100)
    assert run.document["softened_steps"] > 0            # x1 at k = 1 is not reachable by u: noise forces slack
    U = np.array([r.u for r in run.result.records])
    assert np.abs(U).max() <= 1.0 + 1e-7                  # input constraints are hard for nominal MPC
    assert run.document["infeasible_steps"] == 0


def test_nominal_design_round_trip(tmp_path):
    case = _relative_degree_two()
    d, _ = sm.cases.methods.get_method("nominal").build(case)
    d.save(tmp_path / "n.json")
    e = NominalDesign.load(tmp_path / "n.json")
    np.testing.assert_array_equal(e.K, d.K)
    assert e.penalty == d.penalty and "nominal MPC" in str(e)


def test_nominal_in_compare_document(tmp_path, capsys):
    import json

    from stochmpc.cli import main

    out = tmp_path / "c.json"
    assert main(["compare", "academic", "--methods", "nominal,psmpc-fixed", "--runs", "3", "--steps", "4",
                 "--workers", "1", "--quiet", "--json", str(out)]) == 0
    docs = json.loads(out.read_text())["results"]
    assert docs[0]["softened_steps"] == 0 and docs[1]["softened_steps"] is None
