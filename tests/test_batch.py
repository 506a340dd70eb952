"""Batched closed loops (``--batch B``, issue 24): the document is the same whatever B."""

import json
from functools import partial

import numpy as np
import pytest

import stochmpc as sm
from stochmpc.cases import builtin_table, case_from_dict
from stochmpc.cases.runner import run_case, scenario_for
from stochmpc.sim.batch import batch_supported, child_seeds, child_states, process_noise, simulate_batch
from stochmpc.sim.closed_loop import noise_sequences
from stochmpc.sim.montecarlo import run_seed

TIMES = ("wall_time_s", "steps_per_second", "step_time_ms")
COSTS = ("cost_mean", "input_abs_sum_mean", "mean_square_state", "violation_magnitude_mean")


def _compare(a, b, path=""):
    """Equal apart from times; costs (sums of products the batched path groups differently) to 1e-9 relative."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k not in TIMES:
                _compare(a[k], b[k], f"{path}.{k}") if k not in COSTS else _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{path}[{i}]")
    else:
        assert a == b, (path, a, b)


def _close(a, b, path):
    if a is None or b is None:
        assert a is b, path
    else:
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), (path, a, b)


# three cases on which psmpc-fixed is batched: the thesis' academic example (x0 outside the feasible set, so S1
# is often infeasible and S2 decides), a double integrator, one held at its bound (many active sets) and a
# mass-spring-damper with hard actuator limits (the plant gets the clipped input; saturated_steps counted), and
# four-room, whose loops meet hundreds of regions (each tries its own and the OTHER_SETS most used before a solve)
CASES = [("academic", 60, None), ("double-integrator", 40, 25), ("held-at-bound", 40, 25),
         ("mass-spring-damper", 30, 20), ("four-room", 40, 40)]


@pytest.mark.parametrize("name,runs,steps", CASES)
def test_documents_identical_whatever_batch(name, runs, steps):
    case = sm.builtin_case(name)
    docs = {B: run_case(case, "psmpc-fixed", runs=runs, steps=steps, seed=3, workers=1, batch=B).document
            for B in (1, 7, runs)}
    for B in (7, runs):
        _compare(docs[1], docs[B])
    # the documents are JSON as written, and the strategies are per run, not shared by a batch
    json.dumps(docs[7])
    assert docs[1]["strategy_counts"]["reset"] + docs[1]["strategy_counts"]["predict"] == runs * docs[1]["steps"]


@pytest.mark.parametrize("name,runs,steps", [("academic", 60, None), ("four-room", 30, 30)])
def test_tsmpc_documents_identical_whatever_batch(name, runs, steps):
    case = sm.builtin_case(name)
    _, sc = scenario_for(case, "tsmpc", steps=steps)
    assert batch_supported(sc)
    docs = {B: run_case(case, "tsmpc", runs=runs, steps=steps, seed=4, workers=1, batch=B).document
            for B in (1, 7, runs)}
    for B in (7, runs):
        _compare(docs[1], docs[B])


def _variant(name, **edits):
    """A built-in case with some fields changed (``a__b=v`` sets data["a"]["b"]; a digit indexes a list)."""
    data = builtin_table(name)
    for path, value in edits.items():
        *keys, last = path.split("__")
        table = data
        for k in keys:
            table = table[int(k)] if k.isdigit() else table[k]
        table[last] = value
    return case_from_dict(data)


def _open_loop_inputs_case():
    # psmpc-of-fixed with the open-loop inputs of §5.4.3 (the plant gets u_bar_t, a hard input row; A stable)
    return case_from_dict({
        "name": "open-loop-inputs",
        "system": {"A": [[0.8, 0.3], [0.0, 0.7]], "B": [[0.0, 1.0], [1.0, 0.0]], "C": [[1.0, 0.0]]},
        "noise": {"distribution": "gaussian", "cov": [[0.01, 0.0], [0.0, 0.01]]},
        "measurement_noise": {"distribution": "gaussian", "cov": [[0.001]]},
        "constraints": [{"kind": "state", "a": [1.0, 0.0], "b": 1.0, "p": 0.1},
                        {"kind": "input", "a": [1.0, 0.0], "b": 0.05, "p": 0.1}],
        "controller": {"method": "psmpc-of-fixed", "horizon": 6, "Q": 1.0, "R": 1.0, "input_bounds": "open-loop"},
        "simulation": {"x0": [0.8, 0.2], "steps": 25, "runs": 40},
    })


_MEASURED = {"distribution": "gaussian", "cov": [[1e-4, 0.0], [0.0, 1e-4]]}
# nominal, ifsmpc, rismpc on three built-ins each (rismpc's recovery z_0 = z_{1|t-1} is taken on the academic
# example, the double integrator and, in most steps, on held-at-bound); psmpc-of-fixed on the only built-in it
# runs on, the academic example measured through y = x + v, and open-loop inputs (the plant gets u_bar_t)
MORE = [("nominal", "academic", 60, None), ("nominal", "double-integrator", 40, 25),
        ("nominal", "mass-spring-damper", 30, 20),
        ("ifsmpc", "academic", 60, None), ("ifsmpc", "double-integrator", 40, 25), ("ifsmpc", "held-at-bound", 40, 25),
        ("rismpc", "academic", 60, None), ("rismpc", "double-integrator", 40, 25), ("rismpc", "held-at-bound", 40, 25),
        ("psmpc-of-fixed", "of-double-integrator", 40, 25), ("psmpc-of-fixed", "academic+y", 40, 20),
        ("psmpc-of-fixed", "open-loop-inputs", 30, 20)]


def _case(name):
    if name == "academic+y":
        return _variant("academic", system__C=[[1.0, 0.0], [0.0, 1.0]], measurement_noise=_MEASURED)
    if name == "open-loop-inputs":
        return _open_loop_inputs_case()
    return sm.builtin_case(name)


@pytest.mark.parametrize("method,name,runs,steps", MORE)
def test_more_methods_documents_identical_whatever_batch(method, name, runs, steps):
    case = _case(name)
    _, sc = scenario_for(case, method, steps=steps)
    assert batch_supported(sc)
    docs = {B: run_case(case, method, runs=runs, steps=steps, seed=6, workers=1, batch=B).document
            for B in (1, 7, runs)}
    for B in (7, runs):
        _compare(docs[1], docs[B])
    if method == "rismpc":
        assert docs[1]["strategy_counts"]["predict"] > 0          # the recovery is exercised
    if method == "psmpc-of-fixed":
        assert docs[1]["strategy_counts"]["predict"] > 0          # and S2


def _academic(noise_cov, b):
    plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    noise = sm.make_noise("uniform", cov=np.eye(2) * noise_cov)
    cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=b, p=0.2)]
    cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
    return plant, noise, cons


def _records_agree(sc, runs, rtol=1e-9):
    seeds = [run_seed(2, k) for k in range(runs)]
    alone = [sm.simulate(sc, s) for s in seeds]
    together = simulate_batch(sc, seeds, [False] * runs)
    for a, b in zip(alone, together):
        assert a.counts == b.counts
        assert np.array_equal(a.violations, b.violations)
        assert b.cost == pytest.approx(a.cost, rel=rtol)
    return alone


def test_nominal_softened_steps_are_counted_per_run():
    # a tight row and a large noise: the nominal plan needs slack in many steps, from t = 0 (x_0 violates it)
    plant, noise, cons = _academic(0.25, 0.05)
    design = sm.design_nominal(plant, cons, Q=1.0, R=1.0, N=5)
    sc = sm.Scenario(plant, noise, tuple(cons), partial(sm.NominalMPC, design), x0=[0.8, -0.2], steps=25,
                     Q=np.eye(2), R=np.eye(1))
    assert batch_supported(sc)
    # DAQP's own solutions of this problem (slack weights 10^-6 x penalty) carry errors of 10^-10, which the
    # unstable plant amplifies over 25 steps: costs agree to 10^-7 here, counts exactly
    alone = _records_agree(sc, 40, rtol=1e-7)
    assert sum(r.counts["softened"] for r in alone) > 50


@pytest.mark.parametrize("method", ["ifsmpc", "rismpc"])
def test_prs_terminal_equalities_are_batched(method):
    # z_N = 0: the QP's first rows are equalities, in every active set, their multipliers of either sign
    from stochmpc.control.batched import batched_controller
    from stochmpc.control.prs import IndirectFeedbackSMPC, RecoveryInitSMPC
    from stochmpc.design.prs import design_prs_smpc

    plant, noise, cons = _academic(1 / 9, 0.5)
    design = design_prs_smpc(plant, noise, cons, 1.0, 1.0, 6, method=method, tightening="quantile", terminal="origin")
    ctrl = IndirectFeedbackSMPC if method == "ifsmpc" else RecoveryInitSMPC
    sc = sm.Scenario(plant, noise, tuple(cons), partial(ctrl, design, 0), x0=[0.3, -0.2], steps=25,
                     Q=np.eye(2), R=np.eye(1))
    assert design.terminal == "origin"
    alone = _records_agree(sc, 40)
    stepper = batched_controller(sc.controller_factory, 8)
    X = np.tile([0.3, -0.2], (8, 1)) + np.linspace(-0.02, 0.02, 8)[:, None]
    for _ in range(3):
        X = X @ plant.A.T + stepper.step(X) @ plant.B.T
    assert stepper.region_hits > stepper.scalar_steps             # the equality regions certify
    if method == "rismpc":
        assert sum(r.counts["predict"] for r in alone) > 0


def test_batched_records_match_one_at_a_time():
    case = sm.builtin_case("academic")
    _, sc = scenario_for(case, "psmpc-fixed")
    assert batch_supported(sc)
    seeds = [run_seed(5, k) for k in range(40)]
    alone = [sm.simulate(sc, s, keep_trajectory=True) for s in seeds]
    together = simulate_batch(sc, seeds, [True] * len(seeds))
    for a, b in zip(alone, together):
        assert np.array_equal(a.violations, b.violations)
        assert a.counts == b.counts
        assert np.array_equal(a.strategy_steps, b.strategy_steps)
        np.testing.assert_allclose(b.x, a.x, rtol=1e-9, atol=1e-12)
        assert b.cost == pytest.approx(a.cost, rel=1e-9)
    # S2 is really exercised: the academic start leaves many runs with an infeasible S1 at t = 1
    assert sum(r.counts["predict"] for r in together) > 0


def test_noise_is_each_runs_own_stream():
    _, sc = scenario_for(sm.builtin_case("academic"), "psmpc-fixed")
    seeds = [run_seed(0, k) for k in (0, 1, 17)]
    expected = np.stack([noise_sequences(sc, s)[0] for s in seeds])
    assert np.array_equal(process_noise(sc, seeds), expected)          # bit for bit, not to round-off


def test_methods_not_batched_fall_back_and_say_so():
    case = sm.builtin_case("academic")
    said = []
    doc = run_case(case, "avsmpc", runs=4, steps=5, workers=1, batch=8, log=said.append).document
    ref = run_case(case, "avsmpc", runs=4, steps=5, workers=1, batch=1).document
    _compare(doc, ref)
    assert len(said) == 1 and "--batch" in said[0] and "avsmpc" in said[0]


def test_batch_must_be_positive():
    with pytest.raises(sm.InputError if hasattr(sm, "InputError") else ValueError, match="--batch"):
        run_case(sm.builtin_case("academic"), "psmpc-fixed", runs=2, steps=3, workers=1, batch=0)


@pytest.mark.parametrize("seed", [0, 1, 2**32 + 5, 2**100 + 3])
def test_child_seeds_are_numpys_children(seed):
    ks = np.array([0, 1, 17, 999, 2**31 + 7, 2**32 - 1])
    states = child_states(seed, ks)
    for k, state, child in zip(ks, states, child_seeds(seed, ks)):
        ss = np.random.SeedSequence(seed, spawn_key=(int(k),))
        assert np.array_equal(state, ss.generate_state(4, np.uint64))
        assert np.array_equal(np.random.default_rng(child).random(5), np.random.default_rng(ss).random(5))
        assert np.array_equal(child.generate_state(3), ss.generate_state(3))      # any other request: NumPy's


@pytest.mark.parametrize("method,name", [("psmpc-fixed", "academic"), ("rismpc", "academic"),
                                         ("psmpc-of-fixed", "of-double-integrator")])
def test_batched_document_is_exactly_the_same_whatever_the_workers(method, name):
    # the batches (runs 1..B, B+1..2B, ...) do not depend on who runs them, and a batch's numbers depend on its
    # own runs alone: bit for bit the same document, costs included
    case = sm.builtin_case(name)
    a = run_case(case, method, runs=50, steps=12, workers=1, batch=8).document
    b = run_case(case, method, runs=50, steps=12, workers=2, batch=8).document
    strip = [{k: v for k, v in d.items() if k not in TIMES} for d in (a, b)]
    assert strip[0] == strip[1]


def test_clipped_inputs_are_counted_per_run_as_one_at_a_time():
    plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=1.0, N=5, tightening="quantile")
    sc = sm.Scenario(plant, noise, tuple(cons), lambda: sm.FixedGainPSMPC(design), x0=[0.3, -0.2], steps=15,
                     Q=np.eye(2), R=np.eye(1), input_limits=(np.array([-0.05]), np.array([0.05])))
    seeds = [run_seed(2, k) for k in range(12)]
    alone = [sm.simulate(sc, s) for s in seeds]
    together = simulate_batch(sc, seeds, [False] * len(seeds))
    assert sum(int(r.saturated.sum()) for r in alone) > 0           # the limits bite
    for a, b in zip(alone, together):
        assert np.array_equal(a.saturated, b.saturated) and a.counts == b.counts
        assert np.array_equal(a.violations, b.violations)
        assert b.cost == pytest.approx(a.cost, rel=1e-9)


@pytest.mark.parametrize("case,method,expected", [("academic", "ifsmpc", "default"), ("four-room", "rismpc", 1)])
def test_pilot_takes_the_batch_only_where_loops_meet_known_regions(case, method, expected):
    from stochmpc.sim.batch import PILOT_ALONE, default_batch, pilot_batch

    _, sc = scenario_for(sm.builtin_case(case), method)
    # academic: a handful of misses in 64 x 20 loop-steps; four-room's rismpc: about two per loop-step
    chosen = [pilot_batch(sc, 0, 1000) for _ in range(2)]
    assert chosen == [default_batch(sc) if expected == "default" else 1] * 2       # the same choice every time
    assert pilot_batch(sc, 0, PILOT_ALONE) == 1          # a handful of runs: no pilot, one at a time


def test_pilot_gives_up_once_its_misses_pass_the_rate(monkeypatch):
    import stochmpc.sim.batch as sb

    _, sc = scenario_for(sm.builtin_case("academic"), "ifsmpc", steps=5)
    seen = []
    real = sb._simulate_batch

    def spy(*args, **kwargs):
        out = real(*args, **kwargs)
        seen.append(out)
        return out

    monkeypatch.setattr(sb, "_simulate_batch", spy)
    assert sb.pilot_batch(sc, 0, 1000) == sb.default_batch(sc) and seen[-1] is not None
    monkeypatch.setattr(sb, "PILOT_MISS_RATE", 0.0)      # the first step's solve is already one miss too many
    assert sb.pilot_batch(sc, 0, 1000) == 1 and seen[-1] is None


def test_default_batch_document_is_that_of_one_at_a_time():
    # whatever the pilot picks, the counts and strategies are those of --batch 1, and costs to round-off
    case = sm.builtin_case("academic")
    said = []
    auto = run_case(case, "rismpc", runs=70, steps=10, seed=1, workers=1, log=said.append).document
    one = run_case(case, "rismpc", runs=70, steps=10, seed=1, workers=1, batch=1).document
    _compare(one, auto)
    assert not said                                  # the pilot chooses silently


@pytest.mark.parametrize("seed", [0, 2**70 + 3])
def test_pcg64_doubles_are_numpys_streams(seed):
    # the vectorised PCG64 itself (process_noise would fall back to one generator per run if it were wrong)
    from stochmpc.sim.batch import _seed_words, pcg64_doubles, seed_block

    seeds = list(child_seeds(seed, range(1500))) + [np.random.SeedSequence(seed, spawn_key=(7, 1))]
    expected = np.stack([np.random.default_rng(s).random(41) for s in seeds])
    assert np.array_equal(pcg64_doubles(_seed_words(seeds), 41), expected)
    block = seed_block(seed, range(1500))[100:300]
    assert np.array_equal(_seed_words(block), _seed_words(seeds[100:300]))


def test_batch_summary_from_arrays_is_that_of_the_records():
    # a campaign reduces the batched runs from their arrays: field for field what their RunRecords reduce to
    from dataclasses import fields

    from stochmpc.sim.batch import simulate_outcomes
    from stochmpc.sim.closed_loop import counted_from
    from stochmpc.sim.montecarlo import _summarise, _summarise_outcomes

    _, sc = scenario_for(sm.builtin_case("academic"), "psmpc-fixed", steps=12)
    indices = list(range(1, 30))
    keep = [k < 5 for k in indices]
    outcomes = simulate_outcomes(sc, 3, indices, keep, 7)
    joint = np.array([i for i, c in enumerate(sc.constraints) if c.kind != "input"], dtype=int)
    kinds = [c.kind for c in sc.constraints]
    agents = [None] * len(kinds)
    a = _summarise_outcomes(indices, outcomes, joint, counted_from(sc), kinds, agents)
    b = _summarise(indices, [r for o in outcomes for r in o.records()], keep, joint, counted_from(sc), kinds, agents)
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "kept":
            assert [i for i, _ in x] == [i for i, _ in y] == [1, 2, 3, 4]
            assert all(np.array_equal(r.x, s.x) and r.run_index == s.run_index for (_, r), (_, s) in zip(x, y))
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name
    assert a.by_strategy is not None and a.counts["predict"] > 0
