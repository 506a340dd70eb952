"""Chapter 7 (dpc): design checks, Theorem 4's invariants at run time, the two thesis examples, the deadlock case,
the information pattern and the user-error boundary."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stochmpc._checks import InputError
from stochmpc.cases import builtin_case, builtin_table, case_from_dict
from stochmpc.cases.runner import run_case, scenario_for
from stochmpc.control.tracking import DPCAgent, tangent_normal
from stochmpc.design.tracking import DPCDesign, design_dpc
from stochmpc.sim.network import Router
from stochmpc.sim.tracking import TrackingScenario


def _linear_loop(sc, steps, after_step=None):
    """Run the agents of ``sc`` on the linear model (7.5) the theorem is about; returns the agents."""
    from stochmpc.sim.network import InProcessAgents

    agents = InProcessAgents(sc.agent_factories)
    net = sc.network
    router = Router([net.talks_to(j) for j in range(net.M)])
    inboxes = router.route(agents.initial_outboxes())
    x = sc.x0.copy()
    A, B, _ = net.collective()
    for _ in range(steps):
        res = [a.step(xi, ib) for a, xi, ib in zip(agents.agents, net.split(x), inboxes)]
        inboxes = router.route([o for _, o in res])
        x = A @ x + B @ np.concatenate([u for u, _ in res])
        if after_step is not None:
            after_step(agents.agents)
    return agents.agents


def _audited(case_name, steps=None):
    """The case's scenario with agents that record the residuals of (7.28), (7.30), (7.31), (7.35), (7.36)."""
    case = builtin_case(case_name)
    design, sc = scenario_for(case, "dpc", steps)
    facs = tuple(lambda f=f: DPCAgent(*f.args, check_invariants=True) for f in sc.agent_factories)
    import dataclasses

    return design, dataclasses.replace(sc, agent_factories=facs)


def test_four_tank_tracking_reaches_the_nearest_feasible_setpoint_and_keeps_every_constraint():
    case = builtin_case("four-tank-tracking")
    run = run_case(case, "dpc", keep_trajectories=1)
    doc = run.document
    assert all(c["violations"] == 0 for c in doc["constraints"])
    assert doc["fallback_steps"] == 0 and doc["infeasible_steps"] == 0
    y1_infeasible = [s for s in doc["setpoints"] if s["agent"] == "tank12" and s["setpoint"] == [2.5]][0]
    # 2.5 lies outside Y_1: (7.39) is the box clip, and the output settles there before the next switch
    lo, hi = doc["design"]["Y"]["tank12"]
    assert hi[0] < 2.5 and y1_infeasible["nearest_feasible"] == [pytest.approx(hi[0])]
    y = run.result.records[0].extras["y"]
    assert y[599, 0] == pytest.approx(hi[0], abs=1e-3)
    assert doc["goal_reached"] == {"tank12": 1.0, "tank34": 1.0}
    # only z~ travels (one message each way, 2 numbers: the lower level and the pump)
    assert doc["messages_per_step"] == 2.0 and doc["message_floats_per_step"] == 4.0


@pytest.mark.parametrize("case_name", ["four-tank-tracking", "unicycles-3"])
def test_theorem4_invariants_hold_at_every_step(case_name):
    _, sc = _audited(case_name)
    agents = _linear_loop(sc, 200 if case_name == "four-tank-tracking" else 80)
    worst = max(v for a in agents for r in a.residuals for v in r.values())
    assert worst <= 1e-6
    assert all(a.counts["fallback"] == 0 for a in agents)


def test_unicycles_reach_their_goals_by_45s_without_collision_between_samples():
    run = run_case(builtin_case("unicycles-3"), "dpc", keep_trajectories=1)
    doc = run.document
    assert doc["goal_reached"] == {"r1": 1.0, "r2": 1.0, "r3": 1.0}
    assert max(doc["time_to_goal_s"].values()) <= 45.0
    rec = run.result.records[0]
    fine = rec.extras["fine"]                       # every integration step of the unicycle (7.49)
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        gap = np.linalg.norm(fine[:, i] - fine[:, j], axis=1) - 7.5
        assert gap.min() > 0
        assert gap.min() == pytest.approx(min(c["min_distance"] for c in doc["collisions"]
                                              if c["between"] == [f"r{i + 1}", f"r{j + 1}"]))
    assert doc["deadlocks"]["runs_with_deadlock"] == 0
    # contract §6: a robot pair is a coupling row naming its two agents; local rows name their agent
    pairs = [r for r in doc["constraints"] if r["kind"] == "coupling"]
    assert [r["agents"] for r in pairs] == [["r1", "r2"], ["r1", "r3"], ["r2", "r3"]]
    assert all("agent" in r for r in doc["constraints"] if r["kind"] in ("state", "input"))
    # each robot sends y~ and its set-point to both others
    assert doc["messages_per_step"] == 6.0 and doc["message_floats_per_step"] == 24.0


def test_symmetric_swap_with_conflicting_goals_is_reported_as_a_deadlock():
    doc = run_case(builtin_case("unicycles-swap"), "dpc").document
    assert doc["deadlocks"]["runs_with_deadlock"] == 1
    events = doc["deadlocks"]["events"]
    assert {e["agent"] for e in events} == {"r1", "r2"} and not any(e["resolved"] for e in events)
    assert doc["goal_reached"] == {"r1": 0.0, "r2": 0.0}
    assert doc["collisions"][0]["collision_rate"] == 0.0


def test_tangent_rows_keep_the_previous_references_feasible_and_are_the_same_for_both_ends():
    rng = np.random.default_rng(3)
    for _ in range(200):
        P, Q = rng.uniform(0, 100, 2), rng.uniform(0, 100, 2)
        margin = rng.uniform(1, 0.9 * np.linalg.norm(P - Q))
        ga, gf = rng.uniform(0, 100, 2), rng.uniform(0, 100, 2)
        a = tangent_normal(P, Q, margin, ga, gf, 1.0)
        assert np.linalg.norm(a) == pytest.approx(1.0)
        assert a @ (Q - P) == pytest.approx(margin)          # tangent: k = l~ (Fig. 7.4)
        b = tangent_normal(P, Q, margin, ga, gf, 0.5)
        assert b @ (Q - P) >= margin - 1e-9                  # any rotation back keeps the row valid, with slack


def test_design_round_trips_through_json(tmp_path):
    design, _ = scenario_for(builtin_case("four-tank-tracking"), "dpc")
    path = tmp_path / "dpc.json"
    design.save(path)
    back = DPCDesign.load(path)
    for a, b in zip(design.agents, back.agents):
        np.testing.assert_array_equal(a.sigma_H, b.sigma_H)
        np.testing.assert_array_equal(a.E_H, b.E_H)
        assert a.neighbours == b.neighbours
    assert back.small_gain == design.small_gain


def test_information_pattern_a_message_off_the_graph_is_refused():
    design, sc = scenario_for(builtin_case("unicycles-3"), "dpc")
    agent = sc.agent_factories[0]()
    outbox = agent.initial_outbox()
    router = Router([[] for _ in range(3)])            # a graph without edges
    with pytest.raises(InputError, match="not an edge of the neighbour graph"):
        router.route([outbox, [], []])
    from stochmpc.control.distributed import Message

    with pytest.raises(InputError, match="not one of its neighbours|addressed"):
        agent.step(sc.x0[:4], [Message(7, 0, -1, 2, (0.0, 0.0))])


def test_agents_as_dask_actors_give_the_identical_document():
    distributed = pytest.importorskip("distributed")
    case = builtin_case("four-tank-tracking")
    local = run_case(case, "dpc", steps=60).document
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cl, \
            distributed.Client(cl) as client:
        remote = run_case(case, "dpc", steps=60, agents_on_dask=client).document
    for key in ("constraints", "goal_reached", "messages_per_step", "setpoints", "cost_mean"):
        assert local[key] == remote[key]


def _mutated(name, edit):
    t = builtin_table(name)
    edit(t)
    return t


@pytest.mark.parametrize("edit, field", [
    (lambda t: t["controller"].__setitem__("epsilon", 0.0), "controller.epsilon"),
    (lambda t: t["controller"].__setitem__("epsilon", -1.0), "controller.epsilon"),
    (lambda t: t["tracking"]["agents"][0].__setitem__("Cz", [[0.0, 1.0, 0.0]]), "tracking.agents[0].Cz"),
    (lambda t: t["tracking"]["agents"][1]["setpoints"][1].__setitem__("y", [1.0, 2.0]),
     "tracking.agents[1].setpoints[1].y"),
    (lambda t: t["tracking"]["couplings"][0].__setitem__("L", [[1.0]]), "tracking.couplings[0].L"),
    (lambda t: t["controller"].__setitem__("gain_R", 3.0), "agents[1]"),
    (lambda t: t["controller"].__setitem__("T", 1e-7), "controller.T"),
])
def test_bad_tracking_input_is_a_user_error_naming_the_field(edit, field):
    with pytest.raises(InputError) as err:
        case = case_from_dict(_mutated("four-tank-tracking", edit))
        scenario_for(case, "dpc")
    assert err.value.where.endswith(field) or err.value.where == field


@pytest.mark.parametrize("edit, field", [
    (lambda t: t["robots"]["fleet"][1].__setitem__("start", [29.0, 52.0]), "robots.fleet[1].start"),
    (lambda t: t["robots"]["fleet"][0].__setitem__("radius", 0.0), "robots.fleet[0].radius"),
    (lambda t: t["robots"]["fleet"][0].__setitem__("goal", [200.0, 10.0]), "robots.fleet[0].goal"),
])
def test_bad_fleet_input_is_a_user_error_naming_the_field(edit, field):
    with pytest.raises(InputError) as err:
        case_from_dict(_mutated("unicycles-3", edit))
    assert err.value.where == field


def test_assumption9_failure_names_the_agent():
    # slower tube gains (gain_R = 3 instead of 0.1) amplify the coupling errors around the loop tank12 -> tank34
    t = builtin_table("four-tank-tracking")
    t["controller"]["gain_R"] = 3.0
    with pytest.raises(InputError, match="Assumption 9 fails at agent 'tank34'"):
        scenario_for(case_from_dict(t), "dpc")


def test_cli_runs_dpc_and_refuses_other_methods_on_tracking_cases(tmp_path):
    out = tmp_path / "u.json"
    exe = str(Path(sys.executable).parent / "stochmpc")
    r = subprocess.run([exe, "run", "unicycles-3", "--steps", "20", "--json", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["method"] == "dpc"
    r = subprocess.run([exe, "run", "four-tank-tracking", "--method", "psmpc-fixed"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--method" in r.stderr


def test_epsilon_too_large_for_the_transients_is_refused():
    case = builtin_case("four-tank-tracking")
    net = case.tracking.network
    with pytest.raises(InputError, match="lower controller.epsilon"):
        design_dpc(net, N=3, gamma=1e-6, epsilon=0.5, gain_R=0.1)


def test_scenario_is_a_frozen_picklable_record():
    import pickle

    _, sc = scenario_for(builtin_case("four-tank-tracking"), "dpc", 10)
    assert isinstance(sc, TrackingScenario)
    back = pickle.loads(pickle.dumps(sc))
    a = sc.run(np.random.SeedSequence(0))
    b = back.run(np.random.SeedSequence(0))
    np.testing.assert_array_equal(a.violations, b.violations)
    assert a.cost == b.cost


def test_a_start_closer_than_the_pair_margin_is_refused_naming_the_initial_state():
    t = builtin_table("unicycles-3")
    t["robots"]["fleet"][1]["start"] = [40.0, 40.0]       # 12.6 cm from r1: inside the 19.5 cm row margin
    with pytest.raises(InputError) as err:
        scenario_for(case_from_dict(t), "dpc")
    assert err.value.where == "simulation.x0" and "closer than their row's margin" in err.value.what


def test_a_coupling_output_constraint_is_split_by_7_28_and_never_violated():
    t = builtin_table("four-tank-tracking")
    t["tracking"]["constraints"] = [{"H": {"tank12": [1.0], "tank34": [1.0]}, "l": 4.0, "name": "y1 + y3 <= 4"}]
    with pytest.raises(InputError, match=r"must be a coupling output, H_h y = H_h\^z z \(7.4\)"):
        scenario_for(case_from_dict(t), "dpc")
    # (7.4): the constrained outputs become coupling outputs (a third row of z that no neighbour's s reads)
    for a in t["tracking"]["agents"]:
        a["Cz"] = a["Cz"] + [[1.0, 0.0]]
        a["Dz"] = a["Dz"] + [[0.0]]
    for c in t["tracking"]["couplings"]:
        c["L"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    case = case_from_dict(t)
    run = run_case(case, "dpc", keep_trajectories=1)
    doc = run.document
    row = [c for c in doc["constraints"] if c["kind"] == "coupling"][0]
    assert row["agents"] == ["tank12", "tank34"] and row["violations"] == 0
    y = run.result.records[0].extras["y"]
    ltilde = run.design.agents[0].cons_ltilde[0]             # (7.26): 4 less the sets' supports
    assert 1.0 < ltilde < 4.0
    assert np.max(y.sum(axis=1)) <= 4.0
    # it binds in the middle interval (2.42 + 1.5 > l~): the outputs settle on the tightened line
    assert np.max(y.sum(axis=1)) == pytest.approx(ltilde, abs=0.02)
    # the coupling constraint keeps both from their (7.39) set-points: reported as a stall, then resolved
    assert doc["deadlocks"]["runs_with_stall"] == 1
    _, sc = scenario_for(case, "dpc")
    import dataclasses

    sc = dataclasses.replace(sc, agent_factories=tuple(lambda f=f: DPCAgent(*f.args, check_invariants=True)
                                                       for f in sc.agent_factories))

    def k_within(agents):
        k = sum(a.references()["y"][-1][0] for a in agents)     # k_{h,t+N-1} (7.27)
        assert k <= ltilde + 1e-9                                 # (7.40)

    agents = _linear_loop(sc, 500, k_within)
    assert max(v for a in agents for r in a.residuals for v in r.values()) <= 1e-6
