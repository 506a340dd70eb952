"""H-polytopes {x : H x <= h} with the operations MPC design needs.

LPs go to HiGHS through :func:`scipy.optimize.linprog`; vertex enumeration and hulls to
scipy's Qhull bindings (:class:`scipy.spatial.HalfspaceIntersection`, :class:`ConvexHull`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

from .._checks import InputError, as_matrix, as_vector

_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class Polytope:
    """The set {x in R^n : H x <= h}.

    Parameters
    ----------
    H : array_like, shape (r, n)
    h : array_like, shape (r,)
    """

    H: np.ndarray
    h: np.ndarray

    def __post_init__(self):
        H = as_matrix("H", self.H)
        h = as_vector("h", self.h, H.shape[0])
        H.setflags(write=False)
        h.setflags(write=False)
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "h", h)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def box(cls, lower, upper) -> Polytope:
        """The box lower <= x <= upper."""
        lo, up = as_vector("lower", lower), as_vector("upper", upper)
        if lo.size != up.size or np.any(lo > up):
            raise InputError("lower", "must have the size of upper and lie below it")
        n = lo.size
        return cls(np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([up, -lo]))

    @classmethod
    def from_vertices(cls, V) -> Polytope:
        """Convex hull of the rows of V (full-dimensional)."""
        V = as_matrix("V", V)
        if V.shape[1] == 1:
            return cls.box([V.min()], [V.max()])
        hull = ConvexHull(V)
        eq = hull.equations
        return cls(eq[:, :-1], -eq[:, -1]).remove_redundancy()

    # ------------------------------------------------------------------ basic queries
    @property
    def dim(self) -> int:
        return self.H.shape[1]

    def contains(self, x, tol: float = 1e-9) -> bool:
        """x in P (within ``tol``)."""
        return bool(np.all(self.H @ np.asarray(x, dtype=float) <= self.h + tol))

    def support(self, d) -> float:
        """h_P(d) = max_{x in P} d' x (``inf`` if unbounded, ``-inf`` if empty)."""
        d = as_vector("d", d, self.dim)
        # h_P(s d) = s h_P(d): the LP in the unit direction (HiGHS reads a cost vector of norm 1e-8, e.g. a row
        # of H Phi^k deep in Gilbert and Tan's iteration over an unbounded set, as no cost and fails)
        scale = float(np.abs(d).max(initial=0.0))
        if scale == 0.0:
            return -np.inf if self.is_empty() else 0.0
        res = linprog(-d / scale, A_ub=self.H, b_ub=self.h, bounds=[(None, None)] * self.dim, method="highs")
        if res.status == 2:
            return -np.inf
        if res.status == 3:
            return np.inf
        if res.status != 0:
            raise RuntimeError(f"support LP failed: {res.message}")
        return float(-res.fun) * scale

    def is_empty(self) -> bool:
        """True when no x satisfies H x <= h."""
        res = linprog(np.zeros(self.dim), A_ub=self.H, b_ub=self.h, bounds=[(None, None)] * self.dim,
                      method="highs")
        return res.status == 2

    def is_bounded(self) -> bool:
        return all(np.isfinite(self.support(s * e)) for e in np.eye(self.dim) for s in (1, -1))

    def chebyshev_ball(self) -> tuple[np.ndarray, float]:
        """Centre and radius of the largest ball inside P (radius < 0: empty)."""
        norms = np.linalg.norm(self.H, axis=1)
        c = np.zeros(self.dim + 1)
        c[-1] = -1.0
        A = np.hstack([self.H, norms[:, None]])
        res = linprog(c, A_ub=A, b_ub=self.h, bounds=[(None, None)] * self.dim + [(None, None)], method="highs")
        if res.status == 2:
            return np.full(self.dim, np.nan), -np.inf
        if res.status == 3:
            return np.full(self.dim, np.nan), np.inf
        return res.x[:-1], float(res.x[-1])

    def inner_radius_at_origin(self) -> float:
        """Largest r with the ball {|x| <= r} inside P: sigma_bar of Theorem 1 (3.29)."""
        norms = np.linalg.norm(self.H, axis=1)
        keep = norms > 0
        if np.any(self.h[~keep] < 0):
            return -np.inf
        return float(np.min(self.h[keep] / norms[keep])) if keep.any() else np.inf

    # ------------------------------------------------------------------ operations
    def intersect(self, other: Polytope) -> Polytope:
        """P intersected with Q."""
        return Polytope(np.vstack([self.H, other.H]), np.concatenate([self.h, other.h]))

    def pontryagin_difference(self, other: Polytope) -> Polytope:
        """P minus Q = {x : x + q in P for all q in Q}: h_i - h_Q(H_i) row by row."""
        shift = np.array([other.support(row) for row in self.H])
        return Polytope(self.H, self.h - shift)

    def minkowski_sum(self, other: Polytope) -> Polytope:
        """P + Q via the hull of pairwise vertex sums (both bounded)."""
        Vp, Vq = self.vertices(), other.vertices()
        S = (Vp[:, None, :] + Vq[None, :, :]).reshape(-1, self.dim)
        return Polytope.from_vertices(S)

    def linear_map(self, M) -> Polytope:
        """{M x : x in P} for square M (exact through M^{-1} if invertible, else through vertices)."""
        M = as_matrix("M", M)
        if M.shape == (self.dim, self.dim) and abs(np.linalg.det(M)) > 1e-12:
            return Polytope(self.H @ np.linalg.inv(M), self.h)
        return Polytope.from_vertices(self.vertices() @ M.T)

    def preimage(self, M) -> Polytope:
        """{x : M x in P}."""
        M = as_matrix("M", M, None, None)
        return Polytope(self.H @ M, self.h)

    def scale(self, factor: float) -> Polytope:
        """factor * P for factor > 0."""
        return Polytope(self.H, self.h * factor)

    def remove_redundancy(self) -> Polytope:
        """Drop rows implied by the others (one LP per row) and exact duplicates."""
        norms = np.linalg.norm(self.H, axis=1)
        keep = norms > 1e-14
        if np.any(self.h[~keep] < -_TOL):
            return self  # empty: leave as is
        H, h = self.H[keep] / norms[keep, None], self.h[keep] / norms[keep]
        _, first = np.unique(np.round(np.hstack([H, h[:, None]]), 10), axis=0, return_index=True)
        order = np.sort(first)
        H, h = H[order], h[order]
        kept = np.ones(len(h), dtype=bool)
        for i in range(len(h)):
            others = kept.copy()
            others[i] = False
            if not others.any():
                continue
            # is H_i x <= h_i implied? maximise H_i x under the others, with the row itself relaxed by 1
            A = np.vstack([H[others], H[i]])
            b = np.concatenate([h[others], [h[i] + 1.0]])
            res = linprog(-H[i], A_ub=A, b_ub=b, bounds=[(None, None)] * H.shape[1], method="highs")
            if res.status == 0 and -res.fun <= h[i] + _TOL:
                kept[i] = False
        return Polytope(H[kept], h[kept])

    def vertices(self) -> np.ndarray:
        """Vertices of a bounded, full-dimensional P (rows)."""
        if self.dim == 1:
            return np.array([[self.support([-1.0]) * -1.0], [self.support([1.0])]])
        centre, r = self.chebyshev_ball()
        if not np.isfinite(r) or r <= 1e-12:
            raise InputError("polytope", "vertices need a bounded set with an interior")
        hs = HalfspaceIntersection(np.hstack([self.H, -self.h[:, None]]), centre)
        V = hs.intersections
        if self.dim == 2:
            c = V.mean(axis=0)
            V = V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]
        return _unique_rows(V)

    def plot(self, ax, **kwargs):
        """Fill a 2-D polytope (or its projection onto the first two coordinates if bounded)."""
        if self.dim != 2:
            raise InputError("polytope", "plot needs a 2-D polytope")
        V = self.vertices()
        kwargs.setdefault("alpha", 0.3)
        return ax.fill(V[:, 0], V[:, 1], **kwargs)

    def to_dict(self) -> dict:
        return {"H": self.H.tolist(), "h": self.h.tolist()}


def _unique_rows(V: np.ndarray) -> np.ndarray:
    out = []
    for v in V:
        if not any(np.allclose(v, u, atol=1e-9) for u in out):
            out.append(v)
    return np.array(out)
