"""Agents of distributed p-SMPC (thesis Chapter 6, §6.2): one small on-line object per subsystem.

An agent's whole view of the network is ``step(x_i, inbox) -> (u_i, outbox)``: its own measured state
x_t^[i] and the messages its dynamic neighbours N_i sent at the previous step. The only thing they send
is their newest variance bound X~^[j] (6.13), needed N steps ahead; the nominal model (6.5) is
decentralised and the coupling is rejected by the RPI box Z^[i] (Assumption 3), so nothing about the
neighbours' states or plans is ever needed.

Per step an agent

1. solves the local problem (6.29) as two parametric QPs built once (DAQP): S1 with x_hat_t = x_hat_{t|t-1}
   and S2 with x_hat_t in x_t (+) -Z^[i] (6.29b) a decision; the cheaper admissible one is applied through
   (6.30). At t = 0 only S2 exists;
2. extends its window of bounds, X~^[i]_{t+N} from its own X~^[i]_{t+N-1} and the received X~^[j]_{t+N-1}
   (6.13, with the weights of the design), and tightens the rows of time t + N (6.15), (6.16), (6.22);
3. sends X~^[i]_{t+N} to the agents it influences.

On a solver failure of both problems the shifted plan of §6.4.2 (the recursive-feasibility candidate) is
applied and counted, so no input is applied that the agent's own problem did not admit.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._checks import InputError
from ..design.distributed import AgentDesign
from .base import InfeasibleStart, StepInfo, accept_design, adopt_offline
from .qp import ParametricQP, condensed_cost, prediction_matrices

ROW_TOL = 1e-7


class Message(NamedTuple):
    """A message: plain numbers, JSON-serialisable with ``_asdict()``.

    ``values`` holds the upper triangle (row by row) of the sender's X~ at time ``time``.
    """

    sender: int
    receiver: int
    step: int
    time: int
    values: tuple

    def to_dict(self) -> dict:
        return {"sender": self.sender, "receiver": self.receiver, "step": self.step, "time": self.time,
                "values": list(self.values)}


_TRIU: dict = {}


def _triu(n: int):
    idx = _TRIU.get(n)
    if idx is None:
        iu = np.triu_indices(n)
        flat_upper = iu[0] * n + iu[1]
        flat_lower = iu[1] * n + iu[0]
        idx = _TRIU[n] = (flat_upper, flat_lower)
    return idx


def pack_symmetric(X: np.ndarray) -> tuple:
    """The upper triangle of a symmetric matrix, row by row, as plain floats."""
    return tuple(X.ravel()[_triu(X.shape[0])[0]].tolist())


def unpack_symmetric(values, n: int) -> np.ndarray:
    up, lo = _triu(n)
    X = np.empty(n * n)
    X[up] = values
    X[lo] = values
    return X.reshape(n, n)


class DPSMPCAgent:
    """Agent i of ``dpsmpc``: the local problem (6.29) and the input (6.30).

    Parameters
    ----------
    design : AgentDesign
        Agent i's part of a :class:`~stochmpc.design.distributed.DPSMPCDesign`.
    neighbour_sizes : sequence of int
        n_j of every j in N_i (to read their messages); taken from the coupling blocks when omitted.
    """

    method = "dpsmpc"
    measures = "state"

    def __init__(self, design: AgentDesign, neighbour_sizes=None):
        self.design = accept_design(design, AgentDesign, "stochmpc.design.distributed.design_dpsmpc")
        d = design
        self.index = d.index
        self.name = d.name
        self._neighbour_sizes = (list(neighbour_sizes) if neighbour_sizes is not None
                                 else [np.shape(c)[1] for c in d.coupling_blocks])
        adopt_offline(self, "dpsmpc-agent", self._build_offline)
        self.info = StepInfo()
        self.reset()

    # ------------------------------------------------------------------ offline (once per design)
    def _build_offline(self) -> None:
        d = self.design
        n, m, N = d.n, d.m, d.N
        pred = prediction_matrices(d.A, d.B, d.K, N)
        H, Fc, Y = condensed_cost(pred, d.Q, d.R, d.S)   # (6.25) in v with u_hat_k = K x_hat_k + v_k
        # a state row implied by the X_hat_0 box at its tightest value (X~ = X_bar) is implied at
        # every t (X~_t <= X_bar): it is left out of the QP, which keeps it small
        keep = np.abs(d.state_rows) @ d.x_hat0 > d.state_rhs(d.Xbar) - 1e-12
        self._keep_state = keep
        srows_kept = d.state_rows[keep]
        nr, ns = srows_kept.shape[0], d.input_rows.shape[0]
        eye = np.eye(n)
        Gv, Gx = [], []
        for k in range(N):                                  # per k: (6.29d) state rows, X_hat_0 box, (6.29e)
            for rows, O, Gm in ((srows_kept, pred.Ox[k], pred.Gx[k]), (np.vstack([eye, -eye]), pred.Ox[k], pred.Gx[k]),
                                (d.input_rows, pred.Ou[k], pred.Gu[k])):
                Gv.append(rows @ Gm)
                Gx.append(rows @ O)
        Gv.append(d.terminal_H @ pred.Gx[N])               # (6.29f)
        Gx.append(d.terminal_H @ pred.Ox[N])
        Gv, Gx = np.vstack(Gv), np.vstack(Gx)
        self._block_width = nr + 2 * n + ns
        self._nr, self._ns = nr, ns
        self._box = np.concatenate([d.x_hat0, d.x_hat0])
        # S1: x_hat_0 given; rows without v are checks on x_hat_0 (k = 0), not QP rows
        s1_rows = np.flatnonzero(np.abs(Gv).max(axis=1) > 0)
        x_rows = np.setdiff1d(np.arange(Gv.shape[0]), s1_rows)
        self._s1_rows, self._x_rows = s1_rows, x_rows
        self._Gv, self._Gx = Gv, Gx
        self._Gx_s1 = np.ascontiguousarray(Gx[s1_rows])
        self._Gx_check = np.ascontiguousarray(Gx[x_rows])
        self._H, self._F, self._Y = H, Fc, Y
        # S2: z = (v, x_hat_0), plus x_t - x_hat_0 in Z (6.29b)
        nv = N * m
        H2 = np.block([[H, Fc], [Fc.T, 2 * Y]])
        G2 = np.vstack([np.hstack([Gv, Gx]), np.hstack([np.zeros((n, nv)), eye]), np.hstack([np.zeros((n, nv)), -eye])])
        self._H2, self._G2 = H2, G2
        self._nv = nv
        self._K = d.K
        self._pred = pred
        self._terminal_h = d.terminal_h
        # the bound (6.13) and the rows it tightens, (6.15)/(6.16) with (6.22)
        self._Fs = np.sqrt(d.self_weight) * d.F
        self._Cs = d.couplings()
        self._G = d.G
        self._srows = srows_kept
        self._f_state = d.f_state[keep]
        self._irowsK = d.input_rows @ d.K
        self._s_base = (d.state_bounds - d.z_state)[keep]
        self._i_base = d.input_bounds - d.z_input
        self._neigh = [int(j) for j in d.neighbours]
        self._Fi, self._Bi, self._m = d.F, d.B, m
        # when the x_hat_0-only rows lead (they are the k = 0 state and box rows), slices replace index arrays
        lead = len(x_rows)
        if np.array_equal(x_rows, np.arange(lead)):
            self._x_rows, self._s1_rows = slice(0, lead), slice(lead, None)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        d = self.design
        self.t = 0
        self._qp1 = ParametricQP(self._H, self._Gv[self._s1_rows])
        self._qp2 = ParametricQP(self._H2, self._G2)
        self._window = [np.array(X) for X in d.Xtilde0]          # X~_t .. X~_{t+N-1}
        blocks = np.empty((d.N, self._block_width))
        for k, X in enumerate(self._window):
            blocks[k] = self._block_rhs(X)
        self._b = np.concatenate([blocks.ravel(), self._terminal_h])
        self._blocks = self._b[:d.N * self._block_width].reshape(d.N, self._block_width)
        self._plan = None        # (v, x_hat_0) of the last applied plan
        self.counts = {"reset": 0, "predict": 0, "fallback": 0, "infeasible": 0}

    def _block_rhs(self, X: np.ndarray) -> np.ndarray:
        """The rows of one time: state (6.15)/(6.22), the X_hat_0 box, inputs (6.16)/(6.22)."""
        d = self.design
        s_sd = np.sqrt(np.maximum(((self._srows @ X) * self._srows).sum(axis=1), 0.0))
        i_sd = np.sqrt(np.maximum(((self._irowsK @ X) * self._irowsK).sum(axis=1), 0.0))
        return np.concatenate([self._s_base - self._f_state * s_sd, self._box, self._i_base - d.f_input * i_sd])

    def _next_bound(self, X_own, received):
        """(6.13) with the design's weights: X~_i at t+N from the own and the neighbours' X~ at t+N-1."""
        F = self._Fs
        out = F @ X_own @ F.T + self._G
        for C, Xj in zip(self._Cs, received):
            out += C @ Xj @ C.T
        return out

    def initial_outbox(self) -> list[Message]:
        """The messages of 'step -1': X~^[i]_{N-1}, which the neighbours need at t = 0."""
        return self._outbox(self._window[-1], -1, self.design.N - 1)

    def _outbox(self, X, step: int, time: int) -> list[Message]:
        vals = pack_symmetric(X)
        return [Message(self.index, int(h), step, time, vals) for h in self.design.influenced]

    # ------------------------------------------------------------------ on-line
    def step(self, x: np.ndarray, inbox) -> tuple[np.ndarray, list[Message]]:
        """Input u_t^[i] (6.30) for the measured local state, and the messages to send."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.design.n,):
            raise InputError("x", f"agent {self.name!r} measures {self.design.n} states, got shape {x.shape}")
        received = self._read(inbox)
        u = self._decide(x)
        # (6.13): the bound N steps ahead, from the own and the received bounds at t + N - 1
        Xnew = self._next_bound(self._window[-1], received)
        self._window.pop(0)
        self._window.append(Xnew)
        self._blocks[:-1] = self._blocks[1:]
        self._blocks[-1] = self._block_rhs(Xnew)
        out = self._outbox(Xnew, self.t, self.t + self.design.N)
        self.t += 1
        return u, out

    def _read(self, inbox) -> list[np.ndarray]:
        """The neighbours' X~_{t+N-1}, in N_i order; anything else in the inbox is refused."""
        got = {}
        me, step = self.index, self.t - 1
        for msg in inbox:
            if msg.receiver != me:
                raise InputError("inbox", f"agent {self.name!r} got a message addressed to agent {msg.receiver}")
            if msg.sender not in self._neigh:
                raise InputError("inbox", f"agent {self.name!r} got a message from agent {msg.sender}, which is not "
                                 "one of its neighbours")
            if msg.step != step:
                raise InputError("inbox", f"agent {self.name!r} at step {self.t} got a message of step {msg.step}")
            got[msg.sender] = msg
        out = []
        for j, nj in zip(self._neigh, self._neighbour_sizes):
            if j not in got:
                raise InputError("inbox", f"agent {self.name!r} at step {self.t} is missing the message of "
                                 f"neighbour {int(j)}")
            out.append(unpack_symmetric(got[j].values, nj))
        return out

    def _decide(self, x: np.ndarray) -> np.ndarray:
        info = StepInfo()
        b = self._b
        best = None
        self._status1 = self._status2 = "optimal"
        if self._plan is not None:
            best = self._solve_s1(b)
        s2 = self._solve_s2(b, x)
        if s2 is not None and (best is None or s2[2] < best[2]):
            best = s2
        if best is None:
            if self._plan is None:
                raise InfeasibleStart(f"agent {self.name!r}: (6.29) has no solution at the initial state")
            v, xh = self._shifted()
            # the candidate of §6.4.2: admissible by construction; counted
            info.fallback = True
            info.infeasible = "failed" not in (self._status1, self._status2)
            best = (v, xh, float(0.5 * v @ self._H @ v + (self._F @ xh) @ v + xh @ self._Y @ xh), "predict")
        v, xh, cost, strategy = best
        info.strategy = strategy
        info.cost = cost
        self.info = info
        self._plan = (v, xh)
        self.counts[strategy] += 1
        self.counts["fallback"] += info.fallback
        self.counts["infeasible"] += info.infeasible
        u_hat = self._K @ xh + v[:self._m]
        return u_hat + self._K @ (x - xh)                     # (6.30)

    def _shifted(self):
        """x_hat_{t|t-1} and the shifted inputs (u_hat_{t+N} = K x_hat_{t+N}, i.e. v_N = 0)."""
        v, xh = self._plan
        m = self.design.m
        xnext = self.design.F @ xh + self.design.B @ v[:m]      # (6.5) with u_hat = K x_hat + v
        return np.concatenate([v[m:], np.zeros(m)]), xnext

    def _solve_s1(self, b):
        v_prev, xh_prev = self._plan
        xh = self._Fi @ xh_prev + self._Bi @ v_prev[:self._m]     # S1: x_hat_t = x_hat_{t|t-1} (6.5)
        rhs_check = b[self._x_rows]
        if np.any(self._Gx_check @ xh > rhs_check + ROW_TOL * np.maximum(1.0, np.abs(rhs_check))):
            self._status1 = "infeasible"
            return None
        rhs = b[self._s1_rows] - self._Gx_s1 @ xh
        v, val, status = self._qp1.solve(self._F @ xh, rhs)
        self._status1 = status
        if status != "optimal":
            return None
        return v, xh, float(val + xh @ self._Y @ xh), "predict"

    def _solve_s2(self, b, x):
        zeta = self.design.zeta
        rhs = np.concatenate([b, x + zeta, zeta - x])               # x_t - x_hat_t in Z^[i]
        z, val, status = self._qp2.solve(np.zeros(self._H2.shape[0]), rhs)
        self._status2 = status
        if status != "optimal":
            return None
        return z[:self._nv], z[self._nv:], float(val), "reset"

    # ------------------------------------------------------------------ remote execution (Dask actors)
    def step_record(self, x, inbox):
        """``step`` for a remote caller: (u, outbox, info as a tuple, seconds)."""
        import time

        t0 = time.perf_counter()
        u, out = self.step(x, inbox)
        dt = time.perf_counter() - t0
        i = self.info
        return u, out, (i.strategy, i.fallback, i.infeasible, i.cost), dt

    def inject_failures(self, steps: int) -> None:
        """Make both QPs report a solver failure for the next ``steps`` steps (tests of the fallback)."""
        for qp in (self._qp1, self._qp2):
            original = qp.solve
            remaining = [steps]

            def failing(f, b, original=original, remaining=remaining):
                if remaining[0] > 0:
                    remaining[0] -= 1
                    return None, np.inf, "failed"
                return original(f, b)

            qp.solve = failing
