"""Agents of robust distributed predictive control for tracking (thesis Chapter 7, §7.2-7.3), method ``dpc``.

``step(x_i, inbox) -> (u_i, outbox)``. Each step agent i

1. completes its reference state x~_{t+N} (7.7a) with the coupling input s~_{t+N-1} = sum_j L_ij z~^[j]_{t+N-1}
   (7.7d) that its dynamic neighbours sent;
2. solves the i-DPC problem (7.33)-(7.36) and applies (7.38). In the deviations (x_hat - x~, u_hat - u~) the
   problem has a fixed Hessian, no linear term and fixed rows; only the right-hand sides move with the
   references and x_t: one parametric QP built once (DAQP), with the zero deviation checked first (it is the
   optimum whenever it is admissible, which is most steps);
3. solves the reference-output problem (7.29)-(7.31) with the coupling split (7.28) (a QP in p_i variables);
4. updates its references after (7.38): y~_{t+N}, e~_{t+N} (7.7b), u~_{t+N} (7.7f), z~_{t+N} (7.7c);
5. sends z~_{t+N} to the agents whose coupling input it enters, and y~_{t+N} to its constraint neighbours (with
   its set-point to the partner of a collision pair it anchors).

Collision pairs (§7.5): the row of the coupling constraint is the tangent of Fig. 7.4, renewed every step from
the two newest reference outputs, which both agents of the pair hold, so both build the same row. The anchor is
the lower-index agent; of the two tangents, the one whose half-plane is nearer the anchor's set-point is kept
(ties: the counter-clockwise one). Because the previous references satisfy the new row with equality, (7.28)
stays feasible and both new references keep the pair apart (the argument of (7.40), step by step).
"""

from __future__ import annotations

import math

import daqp
import numpy as np

from .._checks import InputError
from ..design.tracking import DPCAgentDesign
from .base import InfeasibleStart, StepInfo, accept_design, adopt_offline
from .distributed import Message
from .qp import ParametricQP, condensed_cost, prediction_matrices

ROW_TOL = 1e-7


class DPCAgent:
    """Agent i of ``dpc``: the reference-output layer (7.29), the reference state layer (7.7) and the i-DPC (7.33).

    Parameters
    ----------
    design : DPCAgentDesign
    start : dict
        Initial windows (:meth:`~stochmpc.design.tracking.DPCDesign.start`).
    setpoints : sequence of (step, y)
        Piecewise-constant set-points y_set-point^[i] from each ``step`` on.
    check_invariants : bool
        Record, every step, the largest residual of (7.28), (7.30), (7.31), (7.35), (7.36) (tests of Theorem 4).
    """

    method = "dpc"
    measures = "state"

    def __init__(self, design: DPCAgentDesign, start: dict, setpoints, check_invariants: bool = False):
        self.design = accept_design(design, DPCAgentDesign, "stochmpc.design.tracking.design_dpc")
        self.index, self.name = design.index, design.name
        self._start = {k: np.array(v, dtype=float) for k, v in start.items()}
        sp = sorted((int(k), np.asarray(y, dtype=float).reshape(-1)) for k, y in setpoints)
        if not sp or sp[0][0] != 0:
            raise InputError("setpoints", f"agent {self.name!r}: the first set-point must start at step 0")
        for _, y in sp:
            if y.size != design.C.shape[0]:
                raise InputError("setpoints", f"agent {self.name!r}: a set-point has {y.size} entries, the agent has "
                                 f"{design.C.shape[0]} outputs")
        self._setpoints = sp
        self.check_invariants = bool(check_invariants)
        adopt_offline(self, "dpc-agent", self._build_offline)
        self.info = StepInfo()
        self.reset()

    # ------------------------------------------------------------------ offline
    def _build_offline(self) -> None:
        d = self.design
        n, m, N = d.n, d.m, d.N
        pred = prediction_matrices(d.A, d.B, np.zeros((m, n)), N)       # deviation dynamics: s~ cancels
        H, Fc, Y = condensed_cost(pred, d.Q, d.R, d.P)                   # (7.34) in the deviations
        rows_v, rows_x, kinds = [], [], []
        for k in range(N):
            Gx, Ox, Gu, Ou = pred.Gx[k], pred.Ox[k], pred.Gu[k], pred.Ou[k]
            zG = d.Cz @ Gx + d.Dz @ Gu                                   # (7.35b)
            zO = d.Cz @ Ox + d.Dz @ Ou
            for blkv, blkx, kind in ((zG, zO, "z"), (-zG, -zO, "z"), (Gx, Ox, "xu"), (-Gx, -Ox, "xl"),
                                     (Gu, Ou, "uu"), (-Gu, -Ou, "ul")):
                rows_v.append(blkv)
                rows_x.append(blkx)
                kinds += [(kind, k)] * blkv.shape[0]
        rows_v.append(d.sigma_H @ pred.Gx[N])                           # (7.36)
        rows_x.append(d.sigma_H @ pred.Ox[N])
        kinds += [("sigma", N)] * d.sigma_H.shape[0]
        Gv, Gx = np.vstack(rows_v), np.vstack(rows_x)
        self._kinds = kinds
        self._Gv, self._Gx = Gv, Gx
        self._H, self._F, self._Y = H, Fc, Y
        # the fixed part of the right-hand sides, and where the references enter
        nb = Gv.shape[0]
        base = np.zeros(nb)
        r = 0
        for _ in range(N):
            nz = d.Cz.shape[0]
            base[r:r + 2 * nz] = np.concatenate([d.delta_z, d.delta_z])
            r += 2 * nz
            base[r:r + n] = d.x_hat_upper
            base[r + n:r + 2 * n] = -d.x_hat_lower
            r += 2 * n
            base[r:r + m] = d.u_hat_upper
            base[r + m:r + 2 * m] = -d.u_hat_lower
            r += 2 * m
        base[r:] = d.sigma_h
        self._base = base
        bw = 2 * d.Cz.shape[0] + 2 * n + 2 * m
        self._bw = bw
        self._xcol = [(k * bw + 2 * d.Cz.shape[0], n) for k in range(N)]
        self._ucol = [(k * bw + 2 * d.Cz.shape[0] + 2 * n, m) for k in range(N)]
        nv = N * m
        self._nv = nv
        if d.e_zero:
            # E_i = {0}: x_hat_t = x_t, the decision is the input deviations only
            self._qp_H, self._qp_G = H, Gv
            self._v_free = -np.linalg.solve(H, Fc)
        else:
            # decision (v, dx0): x_t - x_hat_t in E_i (7.35a) adds E_H rows on dx0
            H2 = np.block([[H, Fc], [Fc.T, 2 * Y]])
            G2 = np.vstack([np.hstack([Gv, Gx]), np.hstack([np.zeros((d.E_H.shape[0], nv)), -d.E_H])])
            self._qp_H, self._qp_G = H2, G2
        self._pN = pred
        p = d.C.shape[0]
        self._G_static = np.vstack([np.eye(p), -np.eye(p), np.eye(p), -np.eye(p)])
        self._g_static = np.concatenate([d.y_upper, -d.y_lower])
        self._Hy = 2 * (d.gamma * np.eye(p) + d.T)
        self._Hy_inv = np.linalg.inv(self._Hy)
        self._lower_bounds = {}

    def reset(self) -> None:
        d = self.design
        st = self._start
        self.t = 0
        self._y, self._x, self._e, self._u = st["y"].copy(), st["x"].copy(), st["e"].copy(), st["u"].copy()
        self._z = self._x[:d.N] @ d.Cz.T + self._u @ d.Dz.T
        self._s = st["s"].copy()                     # s~_t .. s~_{t+N-1}; the last arrives with the inbox
        self._qp = ParametricQP(self._qp_H, self._qp_G)
        self._plan = None
        self._sp_index = 0
        self.counts = {"reset": 0, "predict": 0, "fallback": 0, "infeasible": 0}
        self.residuals = []
        self.last_reference_rows = None

    # ------------------------------------------------------------------ messages
    def _layout(self, sender: int) -> tuple[bool, bool, bool]:
        d = self.design
        dyn = sender in d.neighbours
        con = sender in d.constraint_neighbours
        sp = sender in d.pair_partner
        return dyn, con, sp

    def _message_for(self, receiver: int, step: int, time: int) -> Message:
        d = self.design
        vals = []
        if receiver in d.influenced:
            vals += self._z[-1].tolist()                        # z~_{t+N}
        if receiver in d.constraint_neighbours:
            vals += self._y[-1].tolist()                        # y~_{t+N}
        if receiver in d.pair_partner:
            vals += self.setpoint(max(step, 0)).tolist()        # the set-point: the side of Fig. 7.4's tangent
        return Message(self.index, receiver, step, time, tuple(vals))

    def receivers(self) -> list[int]:
        d = self.design
        return sorted(set(d.influenced) | set(d.constraint_neighbours))

    def initial_outbox(self) -> list[Message]:
        """'Step -1': z~_{N-1} and y~_{N-1} of the initial windows."""
        self._z_last = self._z[-1]
        return [self._message_for(h, -1, self.design.N - 1) for h in self.receivers()]

    def _read(self, inbox):
        d = self.design
        z_parts, y_parts, sps = {}, {}, {}
        for msg in inbox:
            if msg.receiver != self.index:
                raise InputError("inbox", f"agent {self.name!r} got a message addressed to agent {msg.receiver}")
            if msg.step != self.t - 1:
                raise InputError("inbox", f"agent {self.name!r} at step {self.t} got a message of step {msg.step}")
            dyn, con, sp = self._layout(msg.sender)
            if not (dyn or con):
                raise InputError("inbox", f"agent {self.name!r} got a message from agent {msg.sender}, which is not "
                                 "one of its neighbours")
            v = np.asarray(msg.values, dtype=float)
            k = 0
            if dyn:
                nz = d.neighbour_nz[d.neighbours.index(msg.sender)]
                z_parts[msg.sender], k = v[k:k + nz], k + nz
            if con:
                p = d.neighbour_p[d.constraint_neighbours.index(msg.sender)]
                y_parts[msg.sender], k = v[k:k + p], k + p
            if sp:
                sps[msg.sender] = v[k:k + 2]
        missing = [j for j in set(d.neighbours) | set(d.constraint_neighbours) if j not in z_parts and j not in y_parts]
        if missing:
            raise InputError("inbox", f"agent {self.name!r} at step {self.t} is missing the message of agent {missing[0]}")
        z = np.concatenate([z_parts[j] for j in d.neighbours]) if d.neighbours else np.zeros(0)
        y = np.concatenate([y_parts[j] for j in d.constraint_neighbours]) if d.constraint_neighbours else np.zeros(0)
        return z, y, y_parts, sps

    def setpoint(self, t: int) -> np.ndarray:
        out = self._setpoints[0][1]
        for k, y in self._setpoints:
            if k <= t:
                out = y
        return out

    # ------------------------------------------------------------------ on-line
    def step(self, x: np.ndarray, inbox) -> tuple[np.ndarray, list[Message]]:
        """Input u_t^[i] (7.38) for the measured local state, and the messages to send."""
        d = self.design
        x = np.asarray(x, dtype=float)
        if x.shape != (d.n,):
            raise InputError("x", f"agent {self.name!r} measures {d.n} states, got shape {x.shape}")
        z_nb, y_nb, y_parts, sps = self._read(inbox)
        s_last = d.L @ z_nb if d.L.size else np.zeros(d.E.shape[1])          # (7.7d) at t + N - 1
        self._s[-1] = s_last
        # (7.7a): x~_{t+N}
        self._x[-1] = d.A @ self._x[-2] + d.B @ self._u[-1] + (d.E @ s_last if d.E.size else 0.0)
        u = self._decide(x)
        y_new = self._reference_output(y_nb, y_parts, sps)
        # the updates after (7.38): y~_{t+N}, e~_{t+N} (7.7b), u~_{t+N} (7.7f), z~_{t+N} (7.7c)
        e_new = self._e[-1] + y_new - d.C @ self._x[-2]
        x_new = self._x[-1]
        u_new = d.Kx @ x_new + d.Ke @ e_new
        z_new = d.Cz @ x_new + d.Dz @ u_new
        self._y = np.vstack([self._y[1:], y_new])
        self._e = np.vstack([self._e[1:], e_new])
        self._u = np.vstack([self._u[1:], u_new])
        self._z = np.vstack([self._z[1:], z_new])
        self._x = np.vstack([self._x[1:], x_new])          # x~_{t+1..t+N}, and a slot for x~_{t+N+1}
        self._s = np.vstack([self._s[1:], np.zeros_like(s_last)])
        out = [self._message_for(h, self.t, self.t + d.N) for h in self.receivers()]
        self.t += 1
        return u, out

    def _rhs(self, x: np.ndarray) -> np.ndarray:
        """Right-hand sides of (7.35b)-(7.36) in the deviations, for the current reference windows."""
        b = self._base.copy()
        n, m = self.design.n, self.design.m
        for k, ((cx, _), (cu, _)) in enumerate(zip(self._xcol, self._ucol)):
            b[cx:cx + n] -= self._x[k]
            b[cx + n:cx + 2 * n] += self._x[k]
            b[cu:cu + m] -= self._u[k]
            b[cu + m:cu + 2 * m] += self._u[k]
        return b

    def _decide(self, x: np.ndarray) -> np.ndarray:
        d = self.design
        info = StepInfo(strategy="predict")
        b = self._rhs(x)
        dev = x - self._x[0]                                   # x_t - x~_t
        self._x_prev0 = self._x[0].copy()
        sol = None
        if d.e_zero:
            dx0 = dev                                          # x_hat_t = x_t
            rhs = b - self._Gx @ dx0
            v = self._v_free @ dx0
            if (self._Gv @ v - rhs).max() <= ROW_TOL if rhs.size else True:
                sol = (v, dx0)
            else:
                v, _, status = self._qp.solve(self._F @ dx0, rhs)
                if status == "optimal":
                    sol = (v, dx0)
        else:
            rhs = np.concatenate([b, d.E_h - d.E_H @ dev])     # (7.35a): E_H (dev - dx0) <= E_h
            if rhs.min() >= -ROW_TOL:
                sol = (np.zeros(self._nv), np.zeros(d.n))      # the zero deviation: admissible, cost 0, optimal
            else:
                zsol, _, status = self._qp.solve(np.zeros(self._qp_H.shape[0]), rhs)
                if status == "optimal":
                    sol = (zsol[:self._nv], zsol[self._nv:])
        if sol is None:
            if self._plan is None:
                raise InfeasibleStart(f"agent {self.name!r}: the i-DPC problem (7.33) has no solution at the initial state")
            sol = self._shifted()
            info.fallback = True
            info.infeasible = True
        v, dx0 = sol
        self._plan = (v, dx0)
        info.cost = float(0.5 * v @ self._H @ v + (self._F @ dx0) @ v + dx0 @ self._Y @ dx0)
        self.info = info
        self.counts["predict"] += 1
        self.counts["fallback"] += info.fallback
        self.counts["infeasible"] += info.infeasible
        if self.check_invariants:
            self._audit(x, v, dx0, b)
        # (7.38): u = u_hat + K (x - x_hat), u_hat = u~ + v_0, x_hat = x~ + dx0
        return self._u[0] + v[:d.m] + d.K @ (dev - dx0)

    def _shifted(self):
        """The candidate of the feasibility proof: x_hat_{t|t-1} and the shifted inputs with (7.44)."""
        d = self.design
        v, dx0 = self._plan
        dx1 = d.A @ dx0 + d.B @ v[:d.m]
        xs = self._pN.Ox[d.N] @ dx0 + self._pN.Gx[d.N] @ v                  # deviation at t + N
        return np.concatenate([v[d.m:], d.K @ xs]), dx1

    def _audit(self, x, v, dx0, b) -> None:
        d = self.design
        res = {"7.35b-d,7.36": float(np.max(self._Gv @ v + self._Gx @ dx0 - b)) if b.size else 0.0}
        if not d.e_zero:
            res["7.35a"] = float(np.max(d.E_H @ (x - self._x[0] - dx0) - d.E_h))
        self.residuals.append(res)

    # ------------------------------------------------------------------ the reference-output layer (7.29)
    def _reference_rows(self, y_nb, y_parts, sps):
        """Rows G y <= g of (7.30), (7.31), (7.28), and the tangent rows of the collision pairs."""
        d = self.design
        prev = self._y[-1]                                     # y~_{t+N-1}
        G = [self._G_static]
        g = [prev + d.epsilon, d.epsilon - prev, self._g_static]           # (7.30) with q = inf, (7.31)
        for h in range(d.cons_own.shape[0]):                   # (7.28)
            others = float(d.cons_others[h] @ y_nb) if y_nb.size else 0.0
            k = float(d.cons_own[h] @ prev) + others           # k_{h,t+N-1} (7.27)
            nh, lt = d.cons_nh[h], d.cons_ltilde[h]
            G.append(d.cons_own[h][None, :])
            g.append(np.array([lt - others - (nh - 1) / nh * (lt - k)]))
        for q, lead, margin in zip(d.pair_partner, d.pair_leader, d.pair_margin):
            other = y_parts[q]
            anchor, far = (prev, other) if lead else (other, prev)
            # both ends use the set-points sent last step, so both build the same row
            mine = self.setpoint(max(self.t - 1, 0))
            goals = (mine, sps[q]) if lead else (sps[q], mine)
            a = tangent_normal(anchor, far, margin, goals[0], goals[1], d.pair_rotation)
            # the row a' y_anchor - a' y_far <= -margin, split by (7.28) with n_h = 2; k = a'(anchor - far)
            k = float(a @ (anchor - far))
            lt = -margin
            if lead:
                G.append(a[None, :])
                g.append(np.array([lt + a @ far - 0.5 * (lt - k)]))
            else:
                G.append(-a[None, :])
                g.append(np.array([lt - a @ anchor - 0.5 * (lt - k)]))
        return np.vstack(G), np.concatenate(g)

    def _reference_output(self, y_nb, y_parts, sps) -> np.ndarray:
        """y~_{t+N}: the minimiser of (7.29) subject to (7.28), (7.30), (7.31)."""
        d = self.design
        prev = self._y[-1]
        ysp = self.setpoint(self.t)
        Hm = self._Hy
        f = -2 * (d.gamma * prev + d.T @ ysp)
        G, g = self._reference_rows(y_nb, y_parts, sps)
        self.last_reference_rows = (G, g)
        y = -self._Hy_inv @ f
        if np.max(G @ y - g) > 0:
            lower = self._lower_bounds.get(g.size)
            if lower is None:
                lower = self._lower_bounds[g.size] = (np.full(g.size, -1e30), np.zeros(g.size, dtype=np.int32))
            sol, _, flag, _ = daqp.solve(Hm, f, G, g, lower[0], lower[1])
            y = np.asarray(sol) if flag in (1, 2) else None
            if y is None or np.max(G @ y - g) > 1e-6 * max(1.0, np.abs(g).max()):
                # the shifted reference (y~_{t+N} = y~_{t+N-1}) is the feasibility candidate of Theorem 4
                self.counts["fallback"] += 1
                self.info.fallback = True
                y = prev.copy()
        if self.check_invariants:
            self.residuals[-1]["7.28,7.30,7.31"] = float(np.max(G @ y - g))
        return y

    # ------------------------------------------------------------------ remote execution (Dask actors)
    def step_record(self, x, inbox):
        """``step`` for a remote caller: (u, outbox, info as a tuple, seconds)."""
        import time

        t0 = time.perf_counter()
        u, out = self.step(x, inbox)
        dt = time.perf_counter() - t0
        i = self.info
        return u, out, (i.strategy, i.fallback, i.infeasible, i.cost), dt

    def step_traced(self, x, inbox):
        """``step_record`` plus what plots need: y~_t and the predicted outputs C x_hat_{t..t+N|t}."""
        y_now = self._y[0].copy()
        u, out, info, dt = self.step_record(x, inbox)
        v, dx0 = self._plan
        d = self.design
        dev = np.array([self._pN.Ox[k] @ dx0 + self._pN.Gx[k] @ v for k in range(d.N + 1)])
        # x~ has shifted by one: the plan's times t..t+N are the window's -1..N-1
        xref = np.vstack([self._x_prev0, self._x[:d.N]])
        return u, out, info, dt, y_now, (xref + dev) @ d.C.T

    def references(self) -> dict:
        """The current windows (for plots and tests): y~, x~, u~ from time t."""
        return {"y": self._y.copy(), "x": self._x[:-1].copy(), "u": self._u.copy()}


def tangent_normal(anchor: np.ndarray, far: np.ndarray, margin: float, goal_anchor: np.ndarray,
                   goal_far: np.ndarray, share: float = 1.0) -> np.ndarray:
    """The unit normal a of the pair's row a'(y_anchor - y_far) <= -margin (Fig. 7.4).

    The two tangents from ``anchor`` to the circle of radius ``margin`` around ``far`` have normals
    a = (margin/D) r + or - sqrt(1 - (margin/D)^2) r_perp. Of the two, the side is the one whose half-planes
    (a'(y - anchor) <= 0 for the anchor, a'(y - far) >= 0 for the other) lie nearer the two set-points
    (summed distance; ties: counter-clockwise). ``share`` = 1 is the tangent itself, which pins both references
    to their lines (the row holds with equality); with ``share`` < 1 the normal is rotated back towards the line
    of centres by that share of the angle, so the row keeps slack (D cos(theta) - margin) to split while the
    pair is far apart, and becomes the tangent as they meet.
    """
    rx, ry = float(far[0] - anchor[0]), float(far[1] - anchor[1])
    D = math.hypot(rx, ry)
    if D <= margin:                  # the pair is already too close (never after a feasible start): push apart
        return np.array([rx / D, ry / D]) if D > 0 else np.array([1.0, 0.0])
    hx, hy = rx / D, ry / D
    theta = math.acos(margin / D)
    c, s = math.cos(theta), math.sin(theta)
    gax, gay = float(goal_anchor[0] - anchor[0]), float(goal_anchor[1] - anchor[1])
    gfx, gfy = float(goal_far[0] - far[0]), float(goal_far[1] - far[1])
    best, best_cost = 1.0, math.inf
    for sgn in (1.0, -1.0):
        tx, ty = c * hx - sgn * s * hy, c * hy + sgn * s * hx          # cos(theta) r + sgn sin(theta) r_perp
        cost = max(0.0, tx * gax + ty * gay) + max(0.0, -(tx * gfx + ty * gfy))
        if cost < best_cost - 1e-12:
            best, best_cost = sgn, cost
    th = share * theta
    c, s = math.cos(th), math.sin(th)
    return np.array([c * hx - best * s * hy, c * hy + best * s * hx])
