"""Agent i of ``dpsmpc-tracking`` in the general case of thesis §8.1-8.2: linear coupling chance constraints (8.3c)."""

from __future__ import annotations

import numpy as np

from ..._checks import InputError
from ..distributed import Message
from .common import ROW_MARGIN, Plan, _features
from .fixed import SDPCAgent


class SDPCCouplingAgent(SDPCAgent):
    """Agent i of ``dpsmpc-tracking`` in the general case of §8.1-8.2: independent dynamics (8.1), local chance
    constraints (8.6a), (8.6b), and linear coupling chance constraints (8.3c) sum_j d_{l,j}' x_j <= b_l.

    The rows are the distributed split of §8.1.3. Each agent keeps its contribution within its share of the slack the
    previous plans left:
    * (8.7a): d_{l,i}'(x_bar_{t+k} - x_bar_{t+k|t-1}) <= delta_l(t+k|t-1) / nu_l, for k = 1..N-1. At k = 0 it is a
      condition on the initialisation.
    * delta_l of (8.8) comes from every member's previous mean and variance contributions.
    * The terminal row (8.20) on z~, with delta_l^z of (8.19).
    With the gain fixed, (8.7b) holds by construction: both initialisations give X_{t+k} <= X_{t+k|t-1}. So the
    coupling rows need only the means.

    Messages go to the constraint neighbours N_i only. Each carries, for every coupling row l of the sender:
    * l;
    * d_{l,i}' x_bar_{t-1+k} and d_{l,i}' X_{t-1+k} d_{l,i} for k = 0..N;
    * d_{l,i}' x~ of the sender's z~.
    That is 2 N + 4 numbers per row.
    """

    SCREENS_FAR_OTHERS = False        # its coupling rows come from its own _rows
    CERTIFIES_GUESSES = False         # nor are they laid out as SDPCAgent's (other, k) rows the guesses map

    def _build_offline(self) -> None:
        super()._build_offline()
        d = self.design
        N, n, p = d.N, d.n, d.C.shape[0]
        D = d.coupling_rows
        pred = self._pred
        Gx = np.array([np.hstack([pred.Gx[k], np.zeros((n, p))]) for k in range(N + 1)])     # (N+1, n, nth)
        self._cm_G = np.einsum("ri,kij->rkj", D, Gx)                                          # d' x_bar_k in theta
        self._cm_G0 = np.einsum("ri,kij->rkj", D, pred.Ox)                                    # ... in x_bar_t
        self._cq = np.array([[_features((dr @ self._Fk[k])[None])[0] for k in range(N + 1)] for dr in D]).reshape(
            len(D), N + 1, -1)                                                                # d' X_k d in pack(X_t)
        self._cs = np.array([[float(dr @ self._X0[k] @ dr) for k in range(N + 1)] for dr in D]).reshape(len(D), N + 1)
        self._cz = D @ d.Mx                                                                   # d' x~ = d' Mx z~
        # the QP's rows are whitened (see SDPCAgent): the same rows in phi = R theta
        self._cm_G_w = self._cm_G @ self._Ri
        self._cz_w = np.hstack([np.zeros((len(D), self._nv)), self._cz]) @ self._Ri
        self._y_G = np.array([d.C @ pred.Gx[k] for k in range(N + 1)])
        self._y_G0 = np.array([d.C @ pred.Ox[k] for k in range(N + 1)])
        self._row_of = {int(l): r for r, l in enumerate(d.coupling_ids)}
        self._receivers = [int(j) for j in d.coupling_neighbours]

    def reset(self) -> None:
        d = self.design
        self.t = 0
        self._plan = None
        self._heard = {}
        self._cap = -1
        self._allocate(1)
        self.counts = {"reset": 0, "predict": 0, "fallback": 0, "infeasible": 0}
        # initialisation I-IV of §8.4: z~_0 = z_0, x_bar_{k|0} = x_0, X_{0|0} = 0
        z0 = d.C @ self._x0
        N = d.N
        means = np.tile((d.coupling_rows @ self._x0)[:, None], (1, N + 1))
        self._contrib = (means, self._cs.copy(), self._cz @ z0, -1)
        self._own = Plan(z0.copy(), np.tile(z0, (N + 1, 1)), np.zeros((N + 1, 0)), 0.0, -1)

    def _record(self, theta, x0, Xt) -> None:
        d = self.design
        z = theta[self._nv:]
        means = self._cm_G @ theta + self._cm_G0 @ x0
        var = self._cq @ Xt + self._cs
        self._contrib = (means, var, self._cz @ z, self.t)
        outputs = np.einsum("kij,j->ki", self._y_G, theta[:self._nv]) + np.einsum("kij,j->ki", self._y_G0, x0)
        self._own = Plan(z.copy(), outputs, np.zeros((d.N + 1, 0)), 0.0, self.t)

    def _broadcast(self, step: int) -> list:
        means, var, zt, _ = self._contrib
        vals = []
        for r, l in enumerate(self.design.coupling_ids):
            vals += [float(l), *means[r].tolist(), *var[r].tolist(), float(zt[r])]
        return [Message(self.index, j, step, step, tuple(vals)) for j in self._receivers]

    def _read(self, inbox) -> None:
        N = self.design.N
        width = 2 * N + 4
        for msg in inbox:
            if msg.receiver != self.index:
                raise InputError("inbox", f"agent {self.name!r} got a message addressed to agent {msg.receiver}")
            if msg.sender == self.index:
                raise InputError("inbox", f"agent {self.name!r} got its own message")
            if msg.sender not in self._receivers:
                raise InputError("inbox", f"agent {self.name!r} got a message from agent {msg.sender}, which shares "
                                 "no coupling constraint with it")
            if msg.step != self.t - 1:
                raise InputError("inbox", f"agent {self.name!r} at step {self.t} got a message of step {msg.step}")
            v = np.asarray(msg.values, dtype=float)
            if v.size % width:
                raise InputError("inbox", f"agent {self.name!r} got {v.size} numbers, not rows of {width}")
            for row in v.reshape(-1, width):
                l = int(row[0])
                if l in self._row_of:
                    self._heard[(l, msg.sender)] = (row[1:N + 2], row[N + 2:2 * N + 3], row[-1], msg.step)
        stale = [key for key, (*_, sent) in self._heard.items() if self.t - 1 - sent > self.memory]
        for key in stale:
            del self._heard[key]

    def _rows(self):
        d = self.design
        N = d.N
        r0 = self._r_fixed
        nc = len(d.coupling_ids)
        if nc == 0:
            return (self._Gb[:r0], self._bb[:r0], self._G0b[:r0], self._tight_q, self._tight_s, self._tight_f,
                    np.zeros((0, d.n)), np.zeros(0))
        means, var, zt, sent = self._contrib
        ks = np.arange(N)
        own_idx = np.minimum(self.t - sent + ks, N)             # the previous plan at times t..t+N-1
        m_own = means[:, own_idx]
        m_sum, s_sum, z_sum = m_own.copy(), var[:, own_idx].copy(), zt.copy()
        for (l, _), (m_j, s_j, z_j, sent_j) in self._heard.items():
            r = self._row_of[l]
            idx = np.minimum(self.t - sent_j + ks, N)
            m_sum[r] += m_j[idx]
            s_sum[r] += s_j[idx]
            z_sum[r] += z_j
        delta = d.coupling_bounds[:, None] - m_sum - d.coupling_f[:, None] * np.sqrt(np.maximum(s_sum, 0.0))   # (8.8)
        share = d.coupling_share[:, None] * delta
        delta_z = d.coupling_bounds - z_sum - d.coupling_terminal                                         # (8.19)
        share_z = d.coupling_share * delta_z
        # (8.7a), (8.20) asked with ROW_MARGIN while the share allows it, never below the previous plan's own value:
        # the margin keeps a plan that misses a row by DAQP's tolerance inside the true constraint, and the floor keeps
        # the shifted previous plan (whose contribution is exactly m_own) admissible, so the margin cannot eat the
        # slack step after step into infeasibility (it did, at 9 of 96 000 agent-steps, before the floor)
        rhs = m_own[:, 1:] + np.maximum(share[:, 1:] - ROW_MARGIN, 0.0)
        rhs_z = zt + np.maximum(share_z - ROW_MARGIN, 0.0)
        Gk = self._cm_G_w[:, 1:N].reshape(-1, self._nth)
        G0k = self._cm_G0[:, 1:N].reshape(-1, d.n)
        Gz = self._cz_w
        G = np.vstack([self._Gb[:r0], Gk, Gz])
        G0 = np.vstack([self._G0b[:r0], G0k, np.zeros((nc, d.n))])
        b0 = np.concatenate([self._bb[:r0], rhs.ravel(), rhs_z])
        # k = 0 holds x_bar_t alone, a condition on the initialisation: -d' x_bar_t >= -(m_own + share), floored alike
        return (G, b0, G0, self._tight_q, self._tight_s, self._tight_f, -d.coupling_rows,
                -(m_own[:, 0] + np.maximum(share[:, 0], 0.0)))

    def step_traced(self, x, inbox):
        """``step_record`` plus what plots need: z~_t and the predicted outputs C x_bar_{t..t+N|t}."""
        u, out, info, dt = self.step_record(x, inbox)
        return u, out, info, dt, self._own.z_tilde.copy(), self._own.positions.copy()

    def initial_outbox(self) -> list:
        return self._broadcast(-1)
