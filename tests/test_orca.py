"""ORCA like for like (issue 20, deliverable 5): the acceleration wrapper, the continuous-path check, the sweep."""

import numpy as np
import pytest

pytest.importorskip("pyrvo")

from stochmpc.experiments.orca import (  # noqa: E402
    limit_acceleration,
    noise_draws,
    orca_run,
    orca_sweep,
    substep_gaps,
    swap_setup,
)


def test_limit_acceleration_bounds_every_axis():
    rng = np.random.default_rng(1)
    v_prev = rng.normal(0, 3, (50, 2))
    v_new = rng.normal(0, 3, (50, 2))
    v = limit_acceleration(v_prev, v_new, a_max=1.0, dt=0.25)
    assert np.all(np.abs(v - v_prev) <= 0.25 + 1e-12)
    small = v_prev + 0.1 * np.sign(v_new - v_prev)          # within the limit: ORCA's velocity is kept
    assert np.allclose(limit_acceleration(v_prev, small, 1.0, 0.25), small)


def test_orca_run_respects_the_acceleration_limit():
    setup = swap_setup(8)
    setup.steps = 20
    w = noise_draws(setup, 0, 0)
    assert w.shape == (20, 8, 4)
    r = orca_run(setup, w, margin=0.3, max_speed=6.0, substeps=4)
    assert r["peak_dv_inf"] <= setup.u_max * setup.tau / 4 + 1e-9
    free = orca_run(setup, w, margin=0.3, max_speed=6.0, substeps=4, accel_limit=False)
    assert free["peak_dv_inf"] > setup.u_max * setup.tau / 4       # unwrapped ORCA jumps to its preferred speed


def test_path_check_catches_a_pass_between_substeps():
    # two robots of radius 1.5 swap places within one substep: 10 m apart at both ends, through each other between
    P0 = np.array([[[-5.0, 0.0], [5.0, 0.0]]])
    V = np.array([[[10.0, 0.0], [-10.0, 0.0]]])
    radii = np.array([1.5, 1.5])
    end = P0 + V * 1.0
    assert np.linalg.norm(end[0, 0] - end[0, 1]) - 3.0 > 0          # the samples see no collision
    gap = substep_gaps(P0, V, 1.0, radii)
    assert gap.shape == (1, 1)
    assert gap[0, 0] == pytest.approx(-3.0)
    offset = P0 + np.array([[[0.0, 0.0], [0.0, 4.0]]])              # passing 4 m apart: 1 m clear
    assert substep_gaps(offset, V, 1.0, radii)[0, 0] == pytest.approx(1.0)


def test_sweep_returns_the_documented_keys():
    out = orca_sweep(8, runs=1, margins=(0.0, 0.5), max_speed=4.0, time_horizons=(5.0,), steps=30)
    assert set(out) >= {"robots", "runs", "max_speed", "margins", "time_horizons", "sweep", "best", "best_margin_m",
                        "best_time_horizon_s"}
    assert [r["margin_m"] for r in out["sweep"]] == [0.0, 0.5]
    assert out["best"] in out["sweep"] and out["best_margin_m"] == out["best"]["margin_m"]
    for r in out["sweep"]:
        assert set(r) >= {"runs_with_any_collision", "runs_with_any_collision_ci95", "runs_with_any_collision_at_samples",
                          "all_goals_reached", "time_all_at_goal_s_median", "runs_with_deadlock", "step_ms_median"}
        lo, hi = r["runs_with_any_collision_ci95"]
        assert lo <= r["runs_with_any_collision"] <= hi
        assert r["runs_with_any_collision"] >= r["runs_with_any_collision_at_samples"]


@pytest.mark.slow
def test_orca_noise_is_the_fleet_noise():
    # the w that moved our robots (x+ - A x - B u) is the w ORCA gets, run by run
    from stochmpc.cases import builtin_case
    from stochmpc.cases.runner import run_case

    res = run_case(builtin_case("fleet-swap-8"), "dpsmpc-tracking", runs=2, steps=4, workers=1, keep_trajectories=2)
    sc = res.result.scenario
    setup = swap_setup(8)
    setup.steps = 4
    for k, rec in enumerate(res.result.records):
        x, u = rec.x.reshape(5, 8, 4), rec.u.reshape(4, 8, 2)
        w = x[1:] - (x[:-1] @ sc.A.T + u @ sc.B.T)
        assert np.allclose(w, noise_draws(setup, 0, k), atol=1e-12)
