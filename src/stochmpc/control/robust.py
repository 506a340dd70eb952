"""Robust MPC on-line with affine disturbance feedback (thesis §4.3.4, (2.13)), as one parametric QP.

Variables z = (c, theta, t). Along the horizon x_k = A^k x0 + Gamma_k c + (Lambda_k + Gamma_k Theta) w,
u_k = c_k + Theta_k w, with Theta strictly block-lower-triangular. A row a' v <= b (on x_k, u_k or
the terminal state) must hold for all |w_l| <= b_l: with its w-coefficients a_w = a0 + M theta,

    a' (nominal part) + sum_j b_j t_j <= b,   t_j >= a_w,j,   t_j >= -a_w,j   (Goulart et al., 2006),

so only the right-hand side (through x0) and the cost's linear term change on-line. The cost is
the nominal one (w = 0) plus a tiny weight on (theta, t) that keeps the Hessian definite for DAQP.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .._checks import InputError, as_int, measured_state
from ..design.robust import RobustDesign
from .base import InfeasibleStart, StepInfo, accept_design
from .qp import INF, ParametricQP, condensed_cost, prediction_matrices

REGULARISATION = 1e-6


class RobustMPC:
    """``robust``: worst-case MPC for bounded noise; applies u_t = c_0 of the optimal policy.

    On a solver failure the shifted previous policy is applied with the realised disturbances
    (recovered from the measured states), then the terminal law u = K x: both are admissible for
    every disturbance in W (recursive feasibility), and the step is counted as a fallback.

    ``hard_inputs`` (inputs with ``hard = true``): the input rows hold at every step the problem is solved (u_t = c_0
    is the row at k = 0, with no disturbance term). On a fallback the realised disturbances are projected onto W
    before they enter the shifted policy: the policy meets every input row for every w in W, so the input it gives
    is within the limits by construction, also after noise beyond the bound (without the hard rows the realised
    disturbances enter as they are).
    """

    method = "robust"
    measures = "state"

    def __init__(self, design: RobustDesign, constraints_from: int = 0, hard_inputs: tuple = ()) -> None:
        self.design = accept_design(design, RobustDesign, "stochmpc.design.robust.design_robust")
        if any(not 0 <= int(i) < design.m for i in hard_inputs):
            raise InputError("hard_inputs", f"input indices must lie in 0..{design.m - 1}, got {list(hard_inputs)}")
        self._hard = bool(len(hard_inputs))
        self.constraints_from = as_int("constraints_from", constraints_from, minimum=0)
        self._build()
        self.reset()

    def _build(self):
        d = self.design
        n, m, nw, N = d.n, d.m, d.nw, d.N
        pred = prediction_matrices(d.A, d.B, np.zeros((m, n)), N)     # Ox = A^k, Gx = Gamma_k, Gu = I
        Hc, Fc, self._Y = condensed_cost(pred, d.Q, d.R, d.S)
        Lam = np.zeros((N + 1, n, N * nw))                             # effect of w on x_k
        for k in range(1, N + 1):
            Lam[k] = d.A @ Lam[k - 1]
            Lam[k][:, (k - 1) * nw:k * nw] += d.Bw
        # free entries of Theta: blocks (k, j), j < k, each m x nw
        self._theta_index = [(k, j, a, b) for k in range(1, N) for j in range(k) for a in range(m) for b in range(nw)]
        ntheta = len(self._theta_index)
        E_theta = np.zeros((ntheta, N * m, N * nw))                    # Theta = sum_p theta_p E_p
        for p, (k, j, a, b) in enumerate(self._theta_index):
            E_theta[p, k * m + a, j * nw + b] = 1.0
        robust_rows = []                                               # (c-coefficients, x0-coefficients, a0, M, rhs, step)
        for k in range(1, N + 1):
            for r, g in enumerate(d.state_rows):
                Mg = np.einsum("i,ij,pjl->lp", g, pred.Gx[k], E_theta)
                robust_rows.append((g @ pred.Gx[k], g @ pred.Ox[k], g @ Lam[k], Mg, d.state_bounds[r], k, k))
        for k in range(N):
            for s_, cu in enumerate(d.input_rows):
                sel = np.zeros((m, N * m))
                sel[:, k * m:(k + 1) * m] = np.eye(m)
                Mu = np.einsum("i,ij,pjl->lp", cu, sel, E_theta)
                robust_rows.append((cu @ sel, np.zeros(n), np.zeros(N * nw), Mu, d.input_bounds[s_], -1, k))
        for i, hrow in enumerate(d.terminal_H):
            Mt = np.einsum("i,ij,pjl->lp", hrow, pred.Gx[N], E_theta)
            robust_rows.append((hrow @ pred.Gx[N], hrow @ pred.Ox[N], hrow @ Lam[N], Mt, d.terminal_h[i], -1, N))
        # auxiliaries only for the disturbance coordinates that can matter (w_j, j < k)
        nvar_c = N * m
        t_offsets, nt = [], 0
        for *_, k in robust_rows:
            t_offsets.append(nt)
            nt += k * nw
        nz = nvar_c + ntheta + nt
        G, E, b0, step = [], [], [], []
        wb = np.tile(d.w_bounds, N)
        for (cc, cx, a0, M, rhs, st, k), off in zip(robust_rows, t_offsets):
            q = k * nw
            row = np.zeros(nz)
            row[:nvar_c] = cc
            row[nvar_c + ntheta + off: nvar_c + ntheta + off + q] = wb[:q]
            G.append(row); E.append(cx); b0.append(rhs); step.append(st)
            for j in range(q):                                         # t_j >= +-(a0_j + M_j theta)
                for sign in (1.0, -1.0):
                    row = np.zeros(nz)
                    row[nvar_c:nvar_c + ntheta] = sign * M[j]
                    row[nvar_c + ntheta + off + j] = -1.0
                    G.append(row); E.append(np.zeros(n)); b0.append(-sign * a0[j]); step.append(-1)
        self._G = np.array(G)
        self._E = np.array(E)
        self._b0 = np.array(b0)
        self._state_step = np.array(step)
        H = np.eye(nz) * REGULARISATION
        H[:nvar_c, :nvar_c] += Hc
        self._H = H
        self._F = np.vstack([Fc, np.zeros((nz - nvar_c, n))])
        self._nc, self._ntheta = nvar_c, ntheta
        self._qp = ParametricQP(self._H, self._G)

    def reset(self) -> None:
        """Start a new closed loop: time 0, no previous plan, ``info`` cleared."""
        self.t = 0
        self._plan = None            # (c, Theta, start time, observed w since then)
        self._last = None            # (x, u) of the previous step, to recover w
        self.info = StepInfo()

    def step(self, x: ArrayLike) -> np.ndarray:
        """One closed-loop step: solve the worst-case problem with the affine disturbance-feedback policy
        (2.13) at the measured state and apply its first input c_0 (§4.3.4).

        Parameters
        ----------
        x : array_like, shape (n,) or (n, 1)
            The measured state x_t.

        Returns
        -------
        numpy.ndarray, shape (m,)
            The input u_t to apply. Afterwards ``info`` (a :class:`~stochmpc.StepInfo`) says what the step did.

        Raises
        ------
        InfeasibleStart
            At time 0, when the method's problem has no solution at ``x``.

        Examples
        --------
        >>> import numpy as np
        >>> import stochmpc as sm
        >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
        >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
        >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
        >>> cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
        >>> ctrl = sm.RobustMPC(sm.design_robust(plant, noise, cons, Q=1.0, R=1.0, N=5))
        >>> u = ctrl.step([0.1, 0.0])
        >>> u.shape, ctrl.info.infeasible
        ((1,), False)
        """
        d = self.design
        x = measured_state("x", x, d.n)
        if self._last is not None and self._plan is not None:
            xp, up = self._last
            w = np.linalg.lstsq(d.Bw, x - d.A @ xp - d.B @ up, rcond=None)[0]
            self._plan["w"].append(w)
        b = self._b0 - self._E @ x
        if self.t < self.constraints_from:
            b = b.copy()
            b[(self._state_step >= 0) & (self.t + self._state_step < self.constraints_from)] = INF
        z, _, status = self._qp.solve(self._F @ x, b)
        if status == "optimal":
            c = z[: self._nc].reshape(d.N, d.m)
            Theta = np.zeros((d.N * d.m, d.N * d.nw))
            for p, (k, j, a, bb) in enumerate(self._theta_index):
                Theta[k * d.m + a, j * d.nw + bb] = z[self._nc + p]
            self._plan = {"c": c, "Theta": Theta, "w": []}
            u = c[0]
            self.info = StepInfo(cost=float(0.5 * z @ self._H @ z + (self._F @ x) @ z + x @ self._Y @ x))
        elif self._plan is not None:
            u = self._shifted_input(x)
            self.info = StepInfo(fallback=True, infeasible=status == "infeasible")
            # beyond the policy's horizon the terminal law K x keeps the rows only inside the terminal set
            if self._hard and len(d.input_rows) and np.any(d.input_rows @ u > d.input_bounds + 1e-9):
                self.info.infeasible = True
        else:
            raise InfeasibleStart(f"x0: the robust problem is infeasible at {np.array2string(x, precision=4)} "
                                  "(no disturbance-feedback policy meets the constraints for every w)")
        self._last = (x, u)
        self.t += 1
        return u

    def _shifted_input(self, x) -> np.ndarray:
        """u_{t0+s} = c_s + sum_{j<s} theta_{s,j} w_{t0+j} of the last policy, then K x beyond its horizon."""
        d, p = self.design, self._plan
        s = len(p["w"])
        if s >= d.N:
            return d.K @ x
        w = np.concatenate(p["w"] + [np.zeros(d.nw)] * (d.N - s))
        if self._hard:                       # the policy's rows hold on W: evaluate it there
            wb = np.tile(d.w_bounds, d.N)
            w = np.clip(w, -wb, wb)
        return p["c"][s] + p["Theta"][s * d.m:(s + 1) * d.m] @ w
