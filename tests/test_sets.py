"""Sets: property tests of polytope operations and invariance by sampling."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from stochmpc.sets import Polytope, is_positively_invariant, maximal_positive_invariant, mrpi_outer_approximation

boxes = st.tuples(st.floats(0.2, 3), st.floats(0.2, 3))
directions = st.tuples(st.floats(-1, 1), st.floats(-1, 1)).filter(lambda d: abs(d[0]) + abs(d[1]) > 1e-3)


@settings(max_examples=25, deadline=None)
@given(boxes, boxes, directions)
def test_support_of_minkowski_sum_is_sum(a, b, d):
    P = Polytope.box([-a[0], -a[1]], [a[0], 2 * a[1]])
    Q = Polytope.box([-b[0], -0.5 * b[1]], [b[0], b[1]])
    assert np.isclose(P.minkowski_sum(Q).support(d), P.support(d) + Q.support(d), atol=1e-7)


@settings(max_examples=25, deadline=None)
@given(boxes, st.floats(0.05, 0.19), st.floats(0.05, 0.19))
def test_pontryagin_then_minkowski_is_inside(a, qx, qy):
    P = Polytope.from_vertices([[-a[0], -a[1]], [a[0], -a[1]], [0.2 * a[0], a[1]]])
    Q = Polytope.box([-qx, -qy], [qx, qy])
    D = P.pontryagin_difference(Q)
    if D.is_empty() or D.chebyshev_ball()[1] <= 1e-6:
        return
    S = D.minkowski_sum(Q)
    for v in S.vertices():
        assert P.contains(v, tol=1e-7)


def test_maximal_invariant_set_is_invariant_by_sampling():
    Phi = np.array([[0.95, 0.3], [-0.2, 0.8]])
    O = maximal_positive_invariant(Phi, Polytope.box([-1, -0.5], [1, 0.5]))
    assert is_positively_invariant(Phi, O)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (20000, 2)) * [1, 0.5]
    inside = pts[[O.contains(p) for p in pts]]
    assert len(inside) > 100
    assert all(O.contains(Phi @ p) for p in inside)
    # maximality: a point outside O leaves the constraint box within a few steps
    outside = pts[[not O.contains(p) for p in pts]][:200]
    for p in outside:
        x, left = p, False
        for _ in range(200):
            if not Polytope.box([-1, -0.5], [1, 0.5]).contains(x):
                left = True
                break
            x = Phi @ x
        assert left


def test_mrpi_approximation_is_robustly_invariant():
    Phi = np.array([[0.5, 0.2], [0.0, 0.6]])
    W = Polytope.box([-0.1, -0.1], [0.1, 0.1])
    F = mrpi_outer_approximation(Phi, W, 1e-4)
    for row, h in zip(F.H, F.h):
        assert F.support(Phi.T @ row) + W.support(row) <= h + 1e-7


def test_chebyshev_ball_of_box():
    c, r = Polytope.box([-1, -2], [3, 2]).chebyshev_ball()
    assert np.isclose(r, 2.0)
    assert Polytope.box([-1, -2], [3, 2]).inner_radius_at_origin() == 1.0
