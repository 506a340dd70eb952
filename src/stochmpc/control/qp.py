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


class ParametricQP:
    """min 0.5 v'Hv + f'v  s.t.  G v <= b, with H and G fixed; DAQP workspace set up once."""

    def __init__(self, H: np.ndarray, G: np.ndarray):
        self.H = np.ascontiguousarray(H, dtype=float)
        self.G = np.ascontiguousarray(G, dtype=float)
        self.nv = H.shape[0]
        self._model = daqp.Model()
        self._lower = np.full(G.shape[0], -INF)
        self._ready = False
        self.last_exitflag = None
        self.last_duals = None

    def solve(self, f: np.ndarray, b: np.ndarray):
        """Return (v, value of 0.5 v'Hv + f'v, status) with status in {"optimal", "infeasible", "failed"}."""
        if self.G.shape[0] == 0:
            v = -np.linalg.solve(self.H, f)
            return v, float(0.5 * v @ self.H @ v + f @ v), "optimal"
        if not self._ready:
            flag, _ = self._model.setup(self.H, f, self.G, b, self._lower, np.zeros(self.G.shape[0], dtype=np.int32))
            if flag < 0:
                # DAQP can detect infeasibility already in setup; it then keeps no workspace,
                # so the next call sets up again
                self.last_exitflag = int(flag)
                return None, np.inf, "infeasible" if flag == EXIT_INFEASIBLE else "failed"
            self._ready = True
        else:
            self._model.update(f=f, bupper=b)
        v, fval, flag, info = self._model.solve()
        self.last_exitflag = int(flag)
        self.last_duals = info.get("lam") if isinstance(info, dict) else None
        if flag in EXIT_OPTIMAL:
            v = np.asarray(v, dtype=float)
            # never trust a solution that does not satisfy the problem's own constraints
            if (self.G @ v <= b + 1e-6 * np.maximum(1.0, np.abs(b))).all():
                return v, float(fval), "optimal"
            return v, float(fval), "failed"
        if flag == EXIT_INFEASIBLE:
            return None, np.inf, "infeasible"
        return None, np.inf, "failed"
