"""Condensed parametric QP of the nominal prediction and its DAQP workspace.

The nominal inputs are parameterised around the auxiliary law, u_bar_k = K_bar x_bar_k + v_k,
so predictions run on the stable Phi = A + B K_bar and the condensed matrices stay well
conditioned for long horizons and unstable plants (the parameterisation is a bijection, so the
optimum is unchanged). With x_bar = Ox x0 + Gx v and u_bar = Ou x0 + Gu v:

    J_m = 0.5 v' H v + (F x0)' v + x0' Y x0,     rows:  G v <= b(J, t) - E x0.

Only the vectors f = F x0 and the right-hand side change on-line (OSQP-style
setup / update / solve), so the workspace is set up once.
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np

INF = 1e30
EXIT_OPTIMAL = (1, 2)
EXIT_INFEASIBLE = -1
EQUALITY = 5          # DAQP sense: an active, immutable row (an equality when lower = upper)


@dataclass(frozen=True)
class Prediction:
    """x_bar_k = Ox[k] x0 + Gx[k] v (k = 0..N), u_bar_k = Ou[k] x0 + Gu[k] v (k = 0..N-1)."""

    Ox: np.ndarray
    Gx: np.ndarray
    Ou: np.ndarray
    Gu: np.ndarray


def prediction_matrices(A, B, K, N) -> Prediction:
    n, m = B.shape
    Phi = A + B @ K
    Ox = np.zeros((N + 1, n, n))
    Gx = np.zeros((N + 1, n, N * m))
    Ox[0] = np.eye(n)
    for k in range(N):
        Ox[k + 1] = Phi @ Ox[k]
        Gx[k + 1] = Phi @ Gx[k]
        Gx[k + 1][:, k * m:(k + 1) * m] += B
    Ou = np.einsum("ij,kjl->kil", K, Ox[:N])
    Gu = np.einsum("ij,kjl->kil", K, Gx[:N])
    for k in range(N):
        Gu[k][:, k * m:(k + 1) * m] += np.eye(m)
    return Prediction(Ox, Gx, Ou, Gu)


def condensed_cost(pred: Prediction, Q, R, S):
    """(H, F, Y) of J_m (3.18) in the variables v."""
    N = pred.Gu.shape[0]
    H = np.zeros((pred.Gx.shape[2],) * 2)
    F = np.zeros((pred.Gx.shape[2], pred.Ox.shape[1]))
    Y = np.zeros((pred.Ox.shape[1],) * 2)
    for k in range(N + 1):
        W = S if k == N else Q
        H += pred.Gx[k].T @ W @ pred.Gx[k]
        F += pred.Gx[k].T @ W @ pred.Ox[k]
        Y += pred.Ox[k].T @ W @ pred.Ox[k]
        if k < N:
            H += pred.Gu[k].T @ R @ pred.Gu[k]
            F += pred.Gu[k].T @ R @ pred.Ou[k]
            Y += pred.Ou[k].T @ R @ pred.Ou[k]
    return 2 * 0.5 * (H + H.T), 2 * F, 0.5 * (Y + Y.T)


PRIMAL_TOL = 1e-9         # DAQP's primal tolerance in ParametricQP (its default is 1e-6)


class ParametricQP:
    """min 0.5 v'Hv + f'v  s.t.  G v <= b (the first ``equalities`` rows: G v = b), with H and G fixed; DAQP
    workspace set up once."""

    def __init__(self, H: np.ndarray, G: np.ndarray, equalities: int = 0):
        self.H = np.ascontiguousarray(H, dtype=float)
        self.G = np.ascontiguousarray(G, dtype=float)
        self.nv = H.shape[0]
        self._model = daqp.Model()
        # DAQP's default 1e-6 lets its answer depend on the active set it starts from (a row missed by up to 1e-6
        # is accepted): two controllers at the same parameter, with different histories, could return optima 1e-4
        # apart, or one "optimal" where the other says infeasible. At the 1e-9 the critical regions are checked to,
        # the answer is the problem's, whatever the start.
        self._model.settings = {"primal_tol": PRIMAL_TOL}
        self._lower = np.full(G.shape[0], -INF)
        self._neq = int(equalities)            # the first rows hold with equality: lower = upper
        self._sense = np.zeros(G.shape[0], dtype=np.int32)
        self._sense[:self._neq] = EQUALITY
        self._ready = False
        self.last_exitflag = None
        self._info = None
        self.calls = 0

    def solve(self, f: np.ndarray, b: np.ndarray):
        """Return (v, value of 0.5 v'Hv + f'v, status) with status in {"optimal", "infeasible", "failed"}.

        The hot path of every condensed controller: one DAQP update and solve, then the check
        that the solution satisfies the problem's own rows. Its cost is measured against the
        bare DAQP call in ``stochmpc bench``.
        """
        self.calls += 1
        if self._neq:
            self._lower[:self._neq] = b[:self._neq]
        if self._ready:
            if self._neq:
                self._model.update(f=f, bupper=b, blower=self._lower)
            else:
                self._model.update(f=f, bupper=b)
        else:
            if self.G.shape[0] == 0:
                v = -np.linalg.solve(self.H, f)
                return v, float(0.5 * v @ self.H @ v + f @ v), "optimal"
            flag, _ = self._model.setup(self.H, f, self.G, b, self._lower, self._sense)
            if flag < 0:
                # DAQP can detect infeasibility already in setup; it then keeps no workspace,
                # so the next call sets up again
                self.last_exitflag = int(flag)
                return None, np.inf, "infeasible" if flag == EXIT_INFEASIBLE else "failed"
            self._ready = True
        v, fval, flag, self._info = self._model.solve()
        self.last_exitflag = flag
        if flag in EXIT_OPTIMAL:
            return self._checked(v, fval, b)
        return None, np.inf, "infeasible" if flag == EXIT_INFEASIBLE else "failed"

    @property
    def last_duals(self):
        """Multipliers of the rows at the last solve (None before the first)."""
        info = self._info
        return info.get("lam") if isinstance(info, dict) else None

    def _checked(self, v, fval, b):
        """Never trust a solution that does not satisfy the problem's own rows (10^-6, relative above 1)."""
        excess = np.dot(self.G, v)
        excess -= b
        if self._neq:
            excess[:self._neq] = np.abs(excess[:self._neq])
        worst = excess.argmax()       # argmax, not max: a fraction of the reduction's fixed cost
        if excess[worst] <= 1e-6 or (excess <= 1e-6 * np.maximum(1.0, np.abs(b))).all():
            return v, fval, "optimal"
        return v, fval, "failed"


class PreviewTerms:
    """How known offsets and time-varying bounds (a :class:`~stochmpc.model.Preview`) enter the condensed QP.

    With x_{k+1} = A x_k + B u_k + c_{t+k}, u_k = K x_k + v_k, the prediction gains
    s_k = sum_{j<k} Phi^{k-1-j} c_{t+j}: x_bar_k = Ox x0 + Gx v + s_k. A row ``vec' x_bar_k <= b``
    loses vec' s_k from its right-hand side and gains the bound change of its constraint at t + k;
    the cost gains a linear term in v and a cross term in x0 (the s-only constant is the same for
    every plan of one step and is dropped). Built once; per step only matrix-vector products.

    Parameters
    ----------
    row_steps, row_vecs, row_sources : arrays
        For every QP row: its prediction step k (-1: not a prediction row, e.g. a slack bound), the
        state vector of the row (g, K'c for an input row c, a terminal row), and the scalar constraint
        whose bound it carries (-1: none, e.g. a terminal row).
    """

    def __init__(self, preview, pred: Prediction, Phi, Q, R, K, P, row_steps, row_vecs, row_sources, nv=None):
        self.preview = preview
        self.Phi = Phi
        N = pred.Gu.shape[0]
        n = Phi.shape[0]
        self.N, self.n = N, n
        nvar = pred.Gx.shape[2]
        Fv = np.zeros((nvar, (N + 1) * n))
        Fx = np.zeros((n, (N + 1) * n))
        for k in range(N + 1):
            W = P if k == N else Q
            blk = slice(k * n, (k + 1) * n)
            Fv[:, blk] += 2 * pred.Gx[k].T @ W
            Fx[:, blk] += 2 * pred.Ox[k].T @ W
            if k < N:
                Fv[:, blk] += 2 * pred.Gu[k].T @ R @ K
                Fx[:, blk] += 2 * pred.Ou[k].T @ R @ K
        total = nvar if nv is None else nv
        self._Fv = np.zeros((total, (N + 1) * n))
        self._Fv[:nvar] = Fv
        self._Fx = Fx
        self.row_steps = np.asarray(row_steps, dtype=int)
        self.row_vecs = np.asarray(row_vecs, dtype=float).reshape(len(self.row_steps), n)
        self.row_sources = np.asarray(row_sources, dtype=int)
        self._pred_rows = self.row_steps >= 0
        self._bound_rows = self._pred_rows & (self.row_sources >= 0)

    def drift(self, t: int) -> np.ndarray:
        """s_0 .. s_N, (N+1, n)."""
        c = self.preview.offsets(t, self.N)
        s = np.zeros((self.N + 1, self.n))
        for k in range(self.N):
            s[k + 1] = self.Phi @ s[k] + c[k]
        return s

    def terms(self, t: int):
        """(df, db, cross): add df to f and db to b; the plan's cost gains x0 @ cross."""
        s = self.drift(t)
        flat = s.ravel()
        db = np.zeros(len(self.row_steps))
        k = self.row_steps[self._pred_rows]
        db[self._pred_rows] = -np.einsum("ij,ij->i", self.row_vecs[self._pred_rows], s[k])
        if self.preview.bound_delta.shape[1]:
            kb = self.row_steps[self._bound_rows]
            delta = self.preview.deltas(t, self.N + 1)
            db[self._bound_rows] += delta[kb, self.row_sources[self._bound_rows]]
        return self._Fv @ flat, db, self._Fx @ flat


class SparseParametricQP:
    """min 0.5 z'Pz + q'z  s.t.  A z = b, G z <= h, with P, A, G fixed and sparse; PIQP set up once.

    The long-horizon counterpart of :class:`ParametricQP`: states stay variables, so the KKT
    system is block-banded and a solve grows about linearly with the horizon, where the
    condensed dense QP grows with its cube. Only q, b and h change on-line.
    """

    def __init__(self, P, A, G, tol: float = 1e-6):
        import piqp
        import scipy.sparse as sp

        self._piqp = piqp
        self.P = sp.csc_matrix(P)
        self.A = sp.csc_matrix(A)
        self.G = sp.csc_matrix(G)
        self.tol = tol
        self._solver = piqp.SparseSolver()
        self._solver.settings.verbose = False
        self._solver.settings.eps_abs = 1e-9
        self._solver.settings.eps_rel = 1e-10
        self._lower = np.full(self.G.shape[0], -INF)
        self._ready = False

    def solve(self, q: np.ndarray, b: np.ndarray, h: np.ndarray):
        """Return (z, value of 0.5 z'Pz + q'z, status) with status in {"optimal", "infeasible", "failed"}."""
        h = np.minimum(h, INF)
        if not self._ready:
            self._solver.setup(self.P, q, self.A, b, self.G, self._lower, h)
            self._ready = True
        else:
            self._solver.update(c=q, b=b, h_u=h)
        status = self._solver.solve()
        if status == self._piqp.PIQP_SOLVED:
            z = np.asarray(self._solver.result.x, dtype=float)
            ok_ineq = (self.G @ z <= h + self.tol * np.maximum(1.0, np.abs(h))).all()
            ok_eq = np.abs(self.A @ z - b).max(initial=0.0) <= self.tol * max(1.0, np.abs(b).max(initial=0.0))
            if ok_ineq and ok_eq:
                return z, float(0.5 * z @ (self.P @ z) + q @ z), "optimal"
            return z, np.inf, "failed"
        if status == self._piqp.PIQP_PRIMAL_INFEASIBLE:
            return None, np.inf, "infeasible"
        return None, np.inf, "failed"


class CriticalRegions:
    """Pieces of the explicit solution of a parametric QP, learned on-line from the solver's active sets.

    The problem is  min 0.5 v'Hv + (F p)'v  s.t.  G v <= beta_j - E p,  with the parameter p (the
    state the plan starts from) and a row beta_j of the right-hand-side table (S1 uses row 0, S2
    the row of its accumulated noise steps). For an active set A whose rows G_A are linearly
    independent, the KKT conditions give the optimum and its multipliers as affine functions of p,
    valid on the critical region where the multipliers are non-negative and every row holds (the
    pieces of explicit MPC: Bemporad, Morari, Dua and Pistikopoulos, Automatica 38, 2002). A region
    is built the first time the solver reports its active set; later a step first tries the region
    it used last. If both conditions hold there, the KKT conditions are met and, H being positive
    definite, the point is the unique optimum: no solver call is needed. Otherwise the solver runs.

    The conditions are checked to 10^-9, as tight as the solver's (PRIMAL_TOL), so a parameter near
    a region's boundary goes to the solver. A region depends only on the problem, A and j: one
    store serves every controller built on the same problem, and a hit returns the same numbers
    whichever controller built the region.

    Parameters
    ----------
    H, G, F, E : arrays
        The problem data, as above.
    Y : array
        The constant p'Yp of the cost: the value returned is 0.5 v'Hv + (Fp)'v + p'Yp.
    betas : array
        The table rows beta_j, one per row.
    checks : (C, gamma, tol), optional
        Extra conditions C p <= gamma + tol that a region must also satisfy (S1's state rows at
        k = 0, which the QP does not contain).
    outputs : array, optional
        Rows O whose product O p a hit also returns (K_bar x_t, for the input).
    after : array, optional
        Rows T whose product with w = (v, p) a hit also returns (the next step's candidate data).
    capacity_bytes : int
        Memory for stored regions (a region of a large problem holds a (rows x n) matrix); past
        it, new regions are built for the step that needs them but not stored.
    """

    TOL = 1e-9

    def __init__(self, H, G, F, E, Y, betas, checks=None, outputs=None, after=None,
                 capacity_bytes: int = 32 * 2**20):
        self.H, self.G, self.F, self.E, self.Y = H, G, F, E, Y
        Hinv = np.linalg.inv(H)
        self._Hinv = 0.5 * (Hinv + Hinv.T)
        self._HinvF = self._Hinv @ F
        n_p = F.shape[1]
        self.betas = np.atleast_2d(np.asarray(betas, dtype=float))
        self._checks = checks if checks is not None else (np.zeros((0, n_p)), np.zeros(0), 0.0)
        self._outputs = outputs if outputs is not None else np.zeros((0, n_p))
        self._after = after if after is not None else np.zeros((0, H.shape[0] + n_p))
        self.capacity_bytes = capacity_bytes
        self.stored_bytes = 0
        self._store: dict = {}

    def __len__(self) -> int:
        return len(self._store)

    def find(self, active: bytes, row: int = 0):
        """The region of an active set (``np.intp`` row indices as bytes) at table row ``row``; None if degenerate."""
        key = (row, active)
        store = self._store
        if key in store:
            return store[key]
        region = self._build(np.frombuffer(active, dtype=np.intp), row)
        size = 0 if region is None else region.rows.nbytes + region.const.nbytes
        if self.stored_bytes + size <= self.capacity_bytes:
            store[key] = region
            self.stored_bytes += size
        return region

    def _build(self, active: np.ndarray, row: int):
        piece = self._piece(active, row)
        return None if piece is None else self._region(active, self.betas[row], *piece)

    def _piece(self, active: np.ndarray, row: int):
        """(Vp, vc, Lp, lc): the optimum v = Vp p + vc and multipliers lam_A = Lp p + lc of an active set, by
        eliminating v through H^-1; None where LICQ fails (degenerate sets stay with the solver)."""
        G, E, Hinv = self.G, self.E, self._Hinv
        nv, n_p = self.H.shape[0], self.F.shape[1]
        beta = self.betas[row]
        GA = G[active]
        if GA.shape[0] > nv or (GA.shape[0] and np.linalg.matrix_rank(GA) < GA.shape[0]):
            return None
        HG = Hinv @ GA.T
        if GA.shape[0]:
            S = GA @ HG
            Lp = -np.linalg.solve(S, GA @ self._HinvF - E[active])
            lc = -np.linalg.solve(S, beta[active])
        else:
            Lp, lc = np.zeros((0, n_p)), np.zeros(0)
        return -self._HinvF - HG @ Lp, -HG @ lc, Lp, lc

    def _sign_checked(self, active: np.ndarray) -> np.ndarray:
        """1 for every active row whose multiplier must be >= 0 inside the region (here: all of them)."""
        return np.ones(active.size)

    def _region(self, active, beta, Vp, vc, Lp, lc) -> _Region:
        """The stacked rows of a region from its affine piece: the checks (multipliers, inactive rows, extra
        checks), then the value, the plan, the outputs and the ``after`` rows."""
        H, G, F, E = self.H, self.G, self.F, self.E
        nv, n_p = H.shape[0], F.shape[1]
        Qp = 0.5 * Vp.T @ H @ Vp + F.T @ Vp + self.Y                # value: p'Qp p + qc'p + c
        Qp = 0.5 * (Qp + Qp.T)
        qc = Vp.T @ H @ vc + F.T @ vc
        C, gamma, ctol = self._checks
        Wp = np.vstack([Vp, np.eye(n_p)])                           # the plan w = (v, p) = Wp p + wc
        wc = np.concatenate([vc, np.zeros(n_p)])
        sign = self._sign_checked(active)                           # a multiplier without a sign: a void check
        rows = np.vstack([-Lp * sign[:, None], G @ Vp + E, C, Qp, Wp, self._outputs, self._after @ Wp])
        const = np.concatenate([np.where(sign > 0, -lc - self.TOL, -1.0), G @ vc - beta - self.TOL,   # <= 0 inside
                                -gamma - ctol, qc, wc, np.zeros(self._outputs.shape[0]), self._after @ wc])
        n_check = Lp.shape[0] + G.shape[0] + C.shape[0]
        return _Region(np.ascontiguousarray(rows), const, n_check, n_p, nv, self._outputs.shape[0],
                       float(0.5 * vc @ H @ vc))

def evaluate_region(region, p: np.ndarray):
    """(w = (v, p), value, outputs, after) if p lies in ``region``, else None."""
    out = np.dot(region.rows, p)
    out += region.const
    if out[out[: region.n_check].argmax()] > 0.0:
        return None
    return out[region.w], p.dot(out[region.q]) + region.c, out[region.o], out[region.after]


class _Region:
    """One critical region, stacked so that evaluating it is one matrix-vector product."""

    __slots__ = ("rows", "const", "n_check", "q", "w", "o", "after", "c")

    def __init__(self, rows, const, n_check, n_p, nv, n_out, c):
        self.rows, self.const, self.n_check, self.c = rows, const, n_check, c
        start = n_check + n_p
        self.q = slice(n_check, start)
        self.w = slice(start, start + nv + n_p)
        self.o = slice(start + nv + n_p, start + nv + n_p + n_out)
        self.after = slice(start + nv + n_p + n_out, rows.shape[0])
