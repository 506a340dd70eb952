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
from ..design.distributed import AgentDesign, abs_dot, nominal_box_rows
from .base import InfeasibleStart, RemoteStep, StepInfo, accept_design, adopt_offline, agent_state
from .qp import ParametricQP, condensed_cost, prediction_matrices

ROW_TOL = 1e-6      # the solvers' feasibility tolerance: a shifted plan is admitted to it
FREE_MARGIN = 1e-9  # the unconstrained S1 optimum is taken only strictly inside every row (no near-active row)


class Numbers(tuple):
    """A message's numbers: a tuple of plain floats that also carries them as a read-only float64 array.

    A broadcast goes to every robot in range; each receiver reads ``array`` instead of converting the same floats
    one by one again (31 plans of 58 numbers: about 40 us per robot and step). Equal, hashable and
    JSON-serialisable as the tuple it is; pickled as that tuple (the array is rebuilt on arrival).
    """

    def __new__(cls, values):
        return cls.adopt(np.array(values, dtype=float))

    @classmethod
    def adopt(cls, arr: np.ndarray) -> Numbers:
        """The numbers of ``arr`` without a copy: ``arr`` becomes read-only (its owner hands it over)."""
        arr.flags.writeable = False
        obj = tuple.__new__(cls, arr.tolist())
        obj.array = arr
        return obj

    def __reduce__(self):
        return (Numbers, (tuple(self),))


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


def _triu(n: int) -> np.ndarray:
    """Flat indices of the upper triangle of an n x n matrix, row by row (cached)."""
    idx = _TRIU.get(n)
    if idx is None:
        iu = np.triu_indices(n)
        idx = _TRIU[n] = iu[0] * n + iu[1]
    return idx


def pack_symmetric(X: np.ndarray) -> tuple:
    """The upper triangle of a symmetric matrix, row by row, as plain floats."""
    return tuple(X.ravel()[_triu(X.shape[0])].tolist())


def triangle_map(C: np.ndarray) -> np.ndarray:
    """The matrix of X -> C X C' on packed upper triangles (X symmetric n_j x n_j, result n_i x n_i)."""
    nj = C.shape[1]
    cols = []
    for k in _triu(nj):
        E = np.zeros(nj * nj)
        E[k] = 1.0
        E = E.reshape(nj, nj)
        E = E + E.T - np.diag(np.diag(E))          # the symmetric matrix of one triangle entry
        cols.append(pack_symmetric(C @ E @ C.T))
    return np.array(cols).T.reshape(-1, len(_triu(nj)))


def quadratic_features(rows: np.ndarray) -> np.ndarray:
    """Q with Q @ tri(X) = (r' X r for every row r): r_a r_b, doubled off the diagonal."""
    n = rows.shape[1]
    iu = np.triu_indices(n)
    Q = rows[:, iu[0]] * rows[:, iu[1]]
    Q[:, iu[0] != iu[1]] *= 2.0
    return Q.reshape(rows.shape[0], len(iu[0]))


class DPSMPCAgent(RemoteStep):
    """Agent i of ``dpsmpc``: the local problem (6.29) and the input (6.30).

    Parameters
    ----------
    design : AgentDesign
        Agent i's part of a :class:`~stochmpc.design.distributed.DPSMPCDesign`.
    skip_s2_by_bound : bool
        Do not solve S2 when a lower bound on its value (from the unconstrained problem) already exceeds
        S1's optimum: the choice of (6.29b) is the same, one QP fewer.
    """

    method = "dpsmpc"
    measures = "state"
    solver_swaps = 0     # how many agents had their solvers replaced (inject_failures): stacked stepping re-checks

    def __init__(self, design: AgentDesign, skip_s2_by_bound: bool = True) -> None:
        self.skip_s2_by_bound = bool(skip_s2_by_bound)
        self.design = accept_design(design, AgentDesign, "stochmpc.design.distributed.design_dpsmpc")
        d = design
        self.index = d.index
        self.name = d.name
        adopt_offline(self, "dpsmpc-agent", self._build_offline)
        self.info = StepInfo()
        self.reset()

    # ------------------------------------------------------------------ offline (once per design)
    def _build_offline(self) -> None:
        d = self.design
        n, m, N = d.n, d.m, d.N
        pred = prediction_matrices(d.A, d.B, d.K, N)
        H, Fc, Y = condensed_cost(pred, d.Q, d.R, d.S)   # (6.25) in v with u_hat_k = K x_hat_k + v_k
        # Z is a box in the coordinates T (a parallelotope in the plant's: |T^-1 z| <= zeta); X_hat_0 a box in the plant's
        T = d.transform
        plant = np.array_equal(T, np.eye(n))
        self._Tinv = None if plant else np.linalg.inv(T)
        box_H, box_h = nominal_box_rows(d.x_hat0)   # axes no constraint bounds: no row
        # a state row implied by the X_hat_0 box at its tightest value (X~ = X_bar) is implied at
        # every t (X~_t <= X_bar): it is left out of the QP, which keeps it small
        support = np.abs(d.state_rows) @ d.x_hat0 if np.all(np.isfinite(d.x_hat0)) else abs_dot(d.state_rows, d.x_hat0)
        keep = support > d.state_rhs(d.Xbar) - 1e-12
        srows_kept = d.state_rows[keep]
        nr, ns, nbox = srows_kept.shape[0], d.input_rows.shape[0], box_H.shape[0]
        eye = np.eye(n)
        Gv, Gx = [], []
        for k in range(N):                                  # per k: (6.29d) state rows, X_hat_0 box, (6.29e)
            for rows, O, Gm in ((srows_kept, pred.Ox[k], pred.Gx[k]), (box_H, pred.Ox[k], pred.Gx[k]),
                                (d.input_rows, pred.Ou[k], pred.Gu[k])):
                Gv.append(rows @ Gm)
                Gx.append(rows @ O)
        Gv.append(d.terminal_H @ pred.Gx[N])               # (6.29f)
        Gx.append(d.terminal_H @ pred.Ox[N])
        Gv, Gx = np.vstack(Gv), np.vstack(Gx)
        self._block_width = nr + nbox + ns
        self._nr, self._ns, self._nbox = nr, ns, nbox
        self._box = box_h
        # S1: x_hat_0 given; rows without v are checks on x_hat_0 (k = 0), not QP rows
        s1_rows = np.flatnonzero(np.abs(Gv).max(axis=1) > 0)
        x_rows = np.setdiff1d(np.arange(Gv.shape[0]), s1_rows)
        self._s1_rows, self._x_rows = s1_rows, x_rows
        self._Gx = Gx
        self._H, self._F, self._Y = H, Fc, Y
        # S2: z = (v, x_hat_0), plus x_t - x_hat_0 in Z (6.29b)
        nv = N * m
        H2 = np.block([[H, Fc], [Fc.T, 2 * Y]])
        Zrows = eye if plant else self._Tinv                # x_t - x_hat_0 in Z = T box(zeta): |T^-1 (x_t - x_hat_0)| <= zeta
        G2 = np.vstack([np.hstack([Gv, Gx]), np.hstack([np.zeros((n, nv)), Zrows]),
                        np.hstack([np.zeros((n, nv)), -Zrows])])
        self._H2, self._G2 = H2, G2
        self._nv = nv
        self._K = d.K
        self._terminal_h = d.terminal_h
        # the bound (6.13) and the rows it tightens, (6.15)/(6.16) with (6.22), as linear maps on the packed
        # upper triangle of X~ (what the messages carry): no matrix is unpacked on-line
        self._L_self = triangle_map(np.sqrt(d.self_weight) * d.F)
        self._L_neigh = [triangle_map(C) for C in d.couplings()]
        self._g = np.asarray(pack_symmetric(d.G))
        rows = np.vstack([srows_kept, d.input_rows @ d.K])
        self._quad = quadratic_features(rows)                 # r' X r = quad @ tri(X)
        self._factor = np.concatenate([d.f_state[keep], d.f_input])
        self._base = np.concatenate([(d.state_bounds - d.z_state)[keep], d.input_bounds - d.z_input])
        w = self._block_width
        self._slots = np.concatenate([np.arange(nr), np.arange(nr + nbox, w)])   # tightened rows of a block
        self._neigh = [int(j) for j in d.neighbours]
        self._influenced = [int(h) for h in d.influenced]
        self._Fi, self._Bi, self._m = d.F, d.B, m
        # when the x_hat_0-only rows lead (they are the k = 0 state and box rows), slices replace index arrays
        lead = len(x_rows)
        self._lead = lead if np.array_equal(x_rows, np.arange(lead)) else None
        self._zeta = d.zeta
        self._f2 = np.zeros(self._H2.shape[0])
        # S2's value is at least min_v J(v, x_hat) = x_hat' P x_hat >= lambda_min(P) ||x_hat||^2 (P > 0, the Schur
        # complement of S2's Hessian), and ||x_hat|| >= sigma_min(T) ||T^-1 x_hat|| >= sigma_min(T) times the distance
        # from 0 to the box T^-1 x_t (+) -box(zeta)
        P = Y - 0.5 * Fc.T @ np.linalg.solve(H, Fc)
        # S1's unconstrained minimiser v = -H^-1 F x_hat and value x_hat' P x_hat: the optimum whenever it
        # satisfies every row (H > 0), which is most steps once the nominal state has settled
        self._v_free = -np.linalg.solve(H, Fc)
        self._P_free = 0.5 * (P + P.T)
        self._G1 = np.ascontiguousarray(Gv[s1_rows])
        self._s2_floor = max(0.0, float(np.linalg.eigvalsh(0.5 * (P + P.T)).min())) * (1 - 1e-9)
        if not plant:
            self._s2_floor *= float(np.linalg.svd(T, compute_uv=False).min()) ** 2 * (1 - 1e-9)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Start a new closed loop: time 0, the initial windows of the design, the counts at zero."""
        d = self.design
        self.t = 0
        self._qp1 = ParametricQP(self._H, self._G1)
        self._qp2 = ParametricQP(self._H2, self._G2)
        self._window = [np.asarray(pack_symmetric(X)) for X in d.Xtilde0]   # tri(X~_t) .. tri(X~_{t+N-1})
        # one buffer: the rows of (6.29d)-(6.29f) (b, shared by S1 and S2), then S2's two box rows of (6.29b)
        nb = d.N * self._block_width + len(self._terminal_h)
        self._rhs2 = np.empty(nb + 2 * d.n)
        self._b = self._rhs2[:nb]
        self._blocks = self._b[:d.N * self._block_width].reshape(d.N, self._block_width)
        for k, tri in enumerate(self._window):
            self._blocks[k] = self._block_rhs(tri)
        self._b[d.N * self._block_width:] = self._terminal_h
        self._upper, self._lower = self._rhs2[nb:nb + d.n], self._rhs2[nb + d.n:]
        self._plan = None        # (v, x_hat_0) of the last applied plan
        self.counts = {"reset": 0, "predict": 0, "fallback": 0, "infeasible": 0}

    def _tightened(self, tri: np.ndarray) -> np.ndarray:
        """Right-hand sides of the state (6.15)/(6.22) and input (6.16)/(6.22) rows of one time, from tri(X~)."""
        return self._base - self._factor * np.sqrt(np.maximum(self._quad @ tri, 0.0))

    def _block_rhs(self, tri: np.ndarray) -> np.ndarray:
        """The rows of one time: state, the X_hat_0 box, inputs."""
        out = np.empty(self._block_width)
        out[self._slots] = self._tightened(tri)
        nr = self._nr
        out[nr:nr + self._nbox] = self._box
        return out

    def _next_bound(self, tri_own, received):
        """(6.13) with the design's weights: tri(X~_i) at t+N from the own and the neighbours' at t+N-1."""
        out = self._L_self @ tri_own + self._g
        for L, tri in zip(self._L_neigh, received):
            out += L @ tri
        return out

    def initial_outbox(self) -> list[Message]:
        """The messages of 'step -1': X~^[i]_{N-1}, which the neighbours need at t = 0."""
        return self._outbox(self._window[-1], -1, self.design.N - 1)

    def _outbox(self, tri, step: int, time: int) -> list[Message]:
        vals = tuple(tri.tolist())
        return [Message(self.index, h, step, time, vals) for h in self._influenced]

    # ------------------------------------------------------------------ on-line
    def step(self, x: np.ndarray, inbox) -> tuple[np.ndarray, list[Message]]:
        """One step of agent i: its input u_t^[i] (6.30) from its own measured state and its inbox, and the
        messages to send.

        Parameters
        ----------
        x : array_like, shape (n_i,) or (n_i, 1)
            The agent's measured local state x_t^[i].
        inbox : list of Message
            The messages received from the neighbours since the last step (at t = 0, their
            ``initial_outbox()``).

        Returns
        -------
        u : numpy.ndarray, shape (m_i,)
            The agent's input u_t^[i].
        outbox : list of Message
            The messages to deliver to the neighbours before their next step.

        Examples
        --------
        >>> import numpy as np
        >>> import stochmpc as sm
        >>> net = sm.builtin_case("four-tank").network.network
        >>> agents = [sm.DPSMPCAgent(a) for a in sm.design_dpsmpc(net, Q=1.0, R=0.1, N=10).agents]
        >>> router = sm.Router([net.influenced(j) for j in range(net.M)])
        >>> inboxes = router.route([a.initial_outbox() for a in agents])
        >>> x = np.array([0.274, 0.067, 0.203, 0.254])
        >>> steps = [a.step(xi, inbox) for a, xi, inbox in zip(agents, net.split(x), inboxes)]
        >>> [u.shape for u, _ in steps], [len(out) for _, out in steps]     # one message to the one neighbour
        ([(1,), (1,)], [1, 1])
        """
        x = agent_state(x, self.design.n, f"agent {self.name!r}")
        received = self._read(inbox)
        u = self._decide(x)
        new = self._extend(received)
        out = self._outbox(new, self.t, self.t + self.design.N)
        self.t += 1
        return u, out

    def _extend(self, received) -> np.ndarray:
        """The window one time on: tri(X~) at t + N (6.13) from the own and the ``received`` bounds at t + N - 1,
        and the tightened rows of that time; returns the new bound (what is sent)."""
        new = self._next_bound(self._window[-1], received)
        self._window.pop(0)
        self._window.append(new)
        blocks = self._blocks
        blocks[:-1] = blocks[1:]
        blocks[-1, self._slots] = self._tightened(new)        # the box rows stay as they are
        return new

    def _read(self, inbox) -> list[np.ndarray]:
        """The neighbours' X~_{t+N-1}, in N_i order; anything else in the inbox is refused."""
        got = {}
        me, step = self.index, self.t - 1
        if not isinstance(inbox, (list, tuple)) or not all(isinstance(m, Message) for m in inbox):
            raise InputError("inbox", f"agent {self.name!r}: must be a list of Messages (what the neighbours sent)")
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
        for j in self._neigh:
            if j not in got:
                raise InputError("inbox", f"agent {self.name!r} at step {self.t} is missing the message of "
                                 f"neighbour {int(j)}")
            out.append(np.array(got[j].values))
        return out

    def _decide(self, x: np.ndarray) -> np.ndarray:
        info = StepInfo()
        b = self._b
        best = None
        self._status1 = self._status2 = "optimal"
        if self._plan is not None:
            best = self._solve_s1(b)
        s2 = None
        # S2 is chosen only if strictly cheaper than S1, and its value is >= 0 and >= the bound
        if best is None or not self.skip_s2_by_bound or (best[2] > 0 and self._s2_bound(x) < best[2]):
            s2 = self._solve_s2(b, x)
        if s2 is not None and (best is None or s2[2] < best[2]):
            best = s2
        if best is None:
            if self._plan is None:
                # "x0: " is what the case runner strips: the rest names the agent
                raise InfeasibleStart(f"x0: (6.29) of agent {self.name!r} has no solution at its initial state "
                                      f"{np.array2string(x, precision=4)}")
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
        # (6.30) u = u_hat + K (x - x_hat) with u_hat = K x_hat + v_0: the K x_hat terms cancel
        return self._K @ x + v[:self._m]

    def _shifted(self):
        """x_hat_{t|t-1} and the shifted inputs (u_hat_{t+N} = K x_hat_{t+N}, i.e. v_N = 0)."""
        v, xh = self._plan
        m = self.design.m
        xnext = self.design.F @ xh + self.design.B @ v[:m]      # (6.5) with u_hat = K x_hat + v
        return np.concatenate([v[m:], np.zeros(m)]), xnext

    def _solve_s1(self, b):
        v_prev, xh_prev = self._plan
        xh = self._Fi @ xh_prev + self._Bi @ v_prev[:self._m]     # S1: x_hat_t = x_hat_{t|t-1} (6.5)
        slack = b - self._Gx @ xh                                  # every row of (6.29d)-(6.29f) at this x_hat
        if self._lead is not None:
            if self._lead and slack[:self._lead].min(initial=np.inf) < -ROW_TOL:   # k = 0 rows: conditions on x_hat alone
                self._status1 = "infeasible"
                return None
            rhs = slack[self._lead:]
        else:
            if slack[self._x_rows].min(initial=np.inf) < -ROW_TOL:
                self._status1 = "infeasible"
                return None
            rhs = slack[self._s1_rows]
        v = self._v_free @ xh
        if (self._G1 @ v - rhs).max(initial=-np.inf) <= -FREE_MARGIN:   # strictly inside (or no row): the free optimum
            self._status1 = "optimal"
            return v, xh, float(xh @ self._P_free @ xh), "predict"
        v, val, status = self._qp1.solve(self._F @ xh, rhs)
        self._status1 = status
        if status != "optimal":
            return None
        return v, xh, float(val + xh @ self._Y @ xh), "predict"

    def _s2_bound(self, x) -> float:
        """A lower bound on S2's optimal value; when it exceeds S1's, S2 cannot be chosen and is not solved."""
        gap = np.abs(x if self._Tinv is None else self._Tinv @ x) - self._zeta
        gap = gap[gap > 0]
        return self._s2_floor * float(gap @ gap)

    def _solve_s2(self, b, x):
        y = x if self._Tinv is None else self._Tinv @ x
        np.add(y, self._zeta, out=self._upper)                      # x_t - x_hat_t in Z^[i]
        np.subtract(self._zeta, y, out=self._lower)
        z, val, status = self._qp2.solve(self._f2, self._rhs2)
        self._status2 = status
        if status != "optimal":
            return None
        return z[:self._nv], z[self._nv:], float(val), "reset"

    # ------------------------------------------------------------------ tests of the fallback
    def inject_failures(self, steps: int) -> None:
        """Make S1 and S2 both fail (as a solver failure would) for the next ``steps`` steps (tests of the fallback)."""
        remaining = [steps, steps]

        def failing(which, solve):
            def run(*args):
                if remaining[which] > 0:
                    remaining[which] -= 1
                    setattr(self, f"_status{which + 1}", "failed")
                    return None
                return solve(*args)
            return run

        self._solve_s1 = failing(0, self._solve_s1)
        self._solve_s2 = failing(1, self._solve_s2)
        DPSMPCAgent.solver_swaps += 1
