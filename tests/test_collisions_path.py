"""Collisions along the continuous zero-order-hold path of the linear fleet model (issue 20, deliverable 2):
the closed-form minimum, a pass between two samples, and the result document's path and at-samples fields."""

from __future__ import annotations

import numpy as np
import pytest

from stochmpc.cases import builtin_case
from stochmpc.cases.runner import run_case
from stochmpc.cases.tracking import unicycle_model
from stochmpc.sim.collisions import path_min_distance
from stochmpc.sim.fleet import FleetScenario, simulate_fleet


def _grid_min(c0, c1, c2, tau, n=10001):
    s = np.linspace(0.0, tau, n)
    d = c0[:, None, :] + c1[:, None, :] * s[None, :, None] + c2[:, None, :] * s[None, :, None] ** 2
    return np.linalg.norm(d, axis=2).min(axis=1)


@pytest.mark.parametrize("kind", ["general", "c2 = 0", "c1 = 0", "c1 = c2 = 0", "through zero"])
def test_path_min_distance_matches_a_fine_grid(kind):
    rng = np.random.default_rng(7)
    n, tau = 200, 0.8
    c0, c1, c2 = (rng.normal(scale=s, size=(n, 2)) for s in (3.0, 4.0, 2.0))
    if kind in ("c2 = 0", "c1 = c2 = 0"):
        c2[:] = 0.0
    if kind in ("c1 = 0", "c1 = c2 = 0"):
        c1[:] = 0.0
    if kind == "through zero":                 # the path passes (almost) through the origin inside the interval
        s0 = rng.uniform(0.1, tau - 0.1, size=(n, 1))
        c0 = -(c1 * s0 + c2 * s0 ** 2) + rng.normal(scale=1e-3, size=(n, 2))
    exact = path_min_distance(c0, c1, c2, tau)
    grid = _grid_min(c0, c1, c2, tau)
    assert np.all(exact <= grid + 1e-9)                         # never above any point of the path
    # and no lower than the grid allows: the grid's spacing bounds how far its minimum can be above the true one
    speed = np.linalg.norm(c1, axis=1) + 2 * tau * np.linalg.norm(c2, axis=1)
    assert np.all(grid - exact <= speed * tau / 10000 + 1e-9)


def test_path_min_distance_keeps_the_batch_shape():
    c = np.zeros((3, 5, 2))
    c[..., 0] = 1.0
    assert path_min_distance(c, c, c, 1.0).shape == (3, 5)


class _Coast:
    """An agent that applies a fixed acceleration and sends nothing."""

    def __init__(self, acc):
        self.acc = np.asarray(acc, dtype=float)

    def initial_outbox(self):
        return []

    def step_record(self, x, inbox):
        return self.acc, [], ("predict", False, False, 0.0), 0.0

    def close(self):
        pass


def _two_robots(x0, acc=((0.0, 0.0), (0.0, 0.0)), steps=2, tau=1.0, obstacles=None, obstacle_radii=None):
    A, B, _ = unicycle_model(tau)
    extra = {} if obstacles is None else {"obstacles": np.asarray(obstacles, dtype=float),
                                          "obstacle_radii": np.asarray(obstacle_radii, dtype=float)}
    M = len(x0)
    return FleetScenario(tuple(f"r{i + 1}" for i in range(M)), tuple((lambda a=a: _Coast(a)) for a in acc[:M]),
                         np.concatenate(x0), steps,
                         tuple(((0, np.asarray(x)[[0, 2]]),) for x in x0), A, B,
                         tuple(np.zeros((4, 4)) for _ in range(M)), np.ones(M), tau=tau, **extra)


def test_a_pass_between_two_samples_is_a_collision():
    # head on at 10 m/s each, 0.5 m apart laterally, radii 1 + 1: 10.01 m apart at both samples, 0.5 m at s = 0.5
    sc = _two_robots([np.array([-5.0, 10.0, 0.0, 0.0]), np.array([5.0, -10.0, 0.5, 0.0])])
    rec = simulate_fleet(sc, np.random.SeedSequence(0))
    e = rec.extras
    assert e["pair_collided"] == [True] and e["pair_collided_at_samples"] == [False]
    assert e["pair_min"][0] == pytest.approx(0.5 - 2.0, abs=1e-9)
    assert e["pair_min_at_samples"][0] > 8.0
    pair_row = [k for k, c in enumerate(sc.constraints) if c.kind == "coupling"][0]
    np.testing.assert_array_equal(rec.violations[pair_row], [True, False])      # the first interval only


def test_a_held_acceleration_curves_the_path_into_an_obstacle():
    # from rest at 8 m/s^2 along the x axis: 0 -> 4 m in one sample, past an obstacle 0.9 m off the line
    x0 = [np.array([0.0, 0.0, 0.0, 0.0])]
    sc = _two_robots(x0, acc=((8.0, 0.0),), steps=1, obstacles=[[2.0, 0.9]], obstacle_radii=[0.5])
    rec = simulate_fleet(sc, np.random.SeedSequence(0))
    e = rec.extras
    # positions 0 -> 4 along y = 0; the obstacle's centre is 0.9 off the line: gap 0.9 - 1.5 < 0 on the path,
    # while both samples are at least sqrt(2^2 + 0.9^2) - 1.5 > 0.6 away
    assert e["obstacle_collided"] == [[True]] and e["obstacle_collided_at_samples"] == [[False]]
    assert e["obstacle_min"][0][0] == pytest.approx(0.9 - 1.5, abs=1e-9)


def test_path_flags_agree_with_a_fine_sampling_of_the_zoh_path():
    """On real closed loops: the per-interval flags and the smallest gap equal a 2001-point sampling's."""
    run = run_case(builtin_case("robots-swap"), "dpsmpc-tracking", runs=3, steps=40, workers=1, keep_trajectories=3)
    sc = run.result.scenario
    A, B = sc.A, sc.B
    pair_row = [k for k, c in enumerate(sc.constraints) if c.kind == "coupling"][0]
    s = np.linspace(0.0, sc.tau, 2001)
    for rec in run.result.records:
        x = rec.x.reshape(sc.steps + 1, 2, 4)
        u = rec.u.reshape(sc.steps, 2, 2)
        gaps = []
        for t in range(sc.steps):
            p = x[t][:, [0, 2]][:, None] + x[t][:, [1, 3]][:, None] * s[:, None] + 0.5 * u[t][:, None] * s[:, None] ** 2
            path = np.linalg.norm(p[0] - p[1], axis=1) - 3.0
            end = x[t + 1][:, [0, 2]]
            gaps.append(min(path.min(), np.linalg.norm(end[0] - end[1]) - 3.0))
            assert np.allclose(x[t] @ A.T + u[t] @ B.T, np.c_[p[:, -1, 0], x[t][:, 1] + u[t][:, 0] * sc.tau,
                                                               p[:, -1, 1], x[t][:, 3] + u[t][:, 1] * sc.tau])
        gaps = np.array(gaps)
        assert rec.extras["pair_min"][0] <= gaps.min() + 1e-12
        assert rec.extras["pair_min"][0] >= gaps.min() - 1e-3          # the grid's resolution at ~10 m/s
        flagged = rec.violations[pair_row]
        assert np.all(flagged[gaps < -1e-3]) and not np.any(flagged[gaps > 1e-3])


def test_robots_swap_documents_path_and_sample_collisions():
    doc = run_case(builtin_case("robots-swap"), "dpsmpc-tracking", runs=20, workers=1).document
    c = doc["collisions"][0]
    for key in ("collision_rate", "collision_rate_ci95", "collision_rate_at_samples", "collision_rate_at_samples_ci95",
                "worst_step", "holds", "min_distance", "min_distance_at_samples", "p", "between"):
        assert key in c
    assert c["collision_rate"] >= c["collision_rate_at_samples"]
    assert c["min_distance"] <= c["min_distance_at_samples"]
    assert set(c["worst_step"]) >= {"step", "rate", "ci95"}
    pair_row = [r for r in doc["constraints"] if r["kind"] == "coupling"][0]
    assert c["worst_step"]["rate"] == pair_row["worst_step"]["rate"]
    assert c["worst_step"]["rate"] <= c["collision_rate"]            # a step's runs are among the runs with any
    assert doc["runs_with_any_collision"]["rate"] >= doc["runs_with_any_collision_at_samples"]["rate"]
    assert doc["runs_with_any_collision"]["rate"] == c["collision_rate"]      # one pair, no obstacle
