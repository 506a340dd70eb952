"""Certainty-equivalent (nominal) MPC on-line, thesis §4.3.3, as one parametric QP.

Variables z = (v, s): nominal inputs u_bar_k = K x_bar_k + v_k (pre-stabilised condensing) and one
slack per state row and step. Minimise J_m(v) + penalty * 1's + (mu/2) s's subject to
g' x_bar_k <= h + s, s >= 0 (softened state constraints) and c' u_bar_k <= b (hard inputs). The
tiny mu keeps the Hessian positive definite for DAQP; the l1 term is the exact penalty.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .._checks import as_int, measured_state
from ..design.nominal import NominalDesign
from ..model import Preview
from .base import InfeasibleStart, StepInfo, accept_design
from .qp import INF, ParametricQP, PreviewTerms, condensed_cost, prediction_matrices

SOFT_TOL = 1e-7


class NominalMPC:
    """``nominal``: applies u_t = u_bar_{t|t} of the certainty-equivalent plan from the measured x_t.

    ``info.softened`` marks a step at which the plan needed slack, i.e. the hard nominal problem was
    infeasible. If even the hard input constraints cannot be met, the previous plan's next input
    (admissible for the same input constraints) is applied and counted as ``infeasible``.
    """

    method = "nominal"
    measures = "state"

    def __init__(self, design: NominalDesign, constraints_from: int = 0, preview: Preview | None = None) -> None:
        self.design = accept_design(design, NominalDesign, "stochmpc.design.nominal.design_nominal")
        self.constraints_from = as_int("constraints_from", constraints_from, minimum=0)
        d = design
        pred = prediction_matrices(d.A, d.B, d.K, d.N)
        H, F, self._Y = condensed_cost(pred, d.Q, d.R, d.S)
        nv, nr = H.shape[0], len(d.state_bounds)
        nslack = d.N * nr
        mu = 1e-6 * d.penalty
        self._nv, self._nslack = nv, nslack
        self._H = np.block([[H, np.zeros((nv, nslack))], [np.zeros((nslack, nv)), mu * np.eye(nslack)]])
        self._F = np.vstack([F, np.zeros((nslack, d.n))])
        self._f_slack = np.concatenate([np.zeros(nv), d.penalty * np.ones(nslack)])
        rows, E, b0, step = [], [], [], []
        pstep, vecs, psrc = [], [], []     # for the preview: prediction step, state vector, constraint
        for k in range(1, d.N + 1):                              # softened state rows
            for r, g in enumerate(d.state_rows):
                row = np.zeros(nv + nslack)
                row[:nv] = g @ pred.Gx[k]
                row[nv + (k - 1) * nr + r] = -1.0
                rows.append(row); E.append(g @ pred.Ox[k]); b0.append(d.state_bounds[r]); step.append(k)
                pstep.append(k); vecs.append(g); psrc.append(int(d.state_source[r]))
        for j in range(nslack):                                  # s >= 0
            row = np.zeros(nv + nslack)
            row[nv + j] = -1.0
            rows.append(row); E.append(np.zeros(d.n)); b0.append(0.0); step.append(-1)
            pstep.append(-1); vecs.append(np.zeros(d.n)); psrc.append(-1)
        for k in range(d.N):                                     # hard input rows
            for s_, c in enumerate(d.input_rows):
                row = np.zeros(nv + nslack)
                row[:nv] = c @ pred.Gu[k]
                rows.append(row); E.append(c @ pred.Ou[k]); b0.append(d.input_bounds[s_]); step.append(-1)
                pstep.append(k); vecs.append(d.K.T @ c); psrc.append(int(d.input_source[s_]))
        self._G = np.array(rows).reshape(-1, nv + nslack)
        self._E = np.array(E).reshape(-1, d.n)
        self._b0 = np.array(b0)
        self._state_step = np.array(step)
        self._pred = pred
        self.preview = preview
        self._preview = (PreviewTerms(preview, pred, d.A + d.B @ d.K, d.Q, d.R, d.K, d.S, pstep, vecs, psrc,
                                      nv=nv + nslack) if preview is not None else None)
        self._qp = ParametricQP(self._H, self._G)
        self.reset()

    def reset(self) -> None:
        """Start a new closed loop: time 0, no previous plan, ``info`` cleared."""
        self.t = 0
        self._next_inputs: list[np.ndarray] = []
        self.info = StepInfo()

    def step(self, x: ArrayLike) -> np.ndarray:
        """One closed-loop step: solve the certainty-equivalent problem at the measured state and apply the
        first input of its plan (§4.3.3).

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
        >>> ctrl = sm.NominalMPC(sm.design_nominal(plant, cons, Q=1.0, R=1.0, N=5))
        >>> u = ctrl.step([0.3, -0.2])
        >>> u.shape, bool(abs(u[0]) <= 2.0)                       # the input rows are hard
        ((1,), True)
        """
        d = self.design
        x = measured_state("x", x, d.n)
        b = self._b0 - self._E @ x
        if self.t < self.constraints_from:
            b = b.copy()
            b[(self._state_step >= 0) & (self.t + self._state_step < self.constraints_from)] = INF
        f = self._F @ x + self._f_slack
        cross, drift = 0.0, None
        if self._preview is not None:
            df, db, cx = self._preview.terms(self.t)
            f, b, cross = f + df, b + db, float(x @ cx)
            drift = self._preview.drift(self.t)
        z, fval, status = self._qp.solve(f, b)
        if status == "optimal":
            v = z[: self._nv]
            ubar = (np.einsum("kij,j->ki", self._pred.Ou, x) + np.einsum("kij,j->ki", self._pred.Gu, v))
            if drift is not None:
                ubar = ubar + drift[:-1] @ self.design.K.T
            softened = bool(self._nslack and z[self._nv:].max() > SOFT_TOL)
            self.info = StepInfo(softened=softened, cost=float(fval + x @ self._Y @ x + cross))
            self._next_inputs = list(ubar[1:])
            u = ubar[0]
        elif self._next_inputs:
            u = self._next_inputs.pop(0)
            self.info = StepInfo(infeasible=status == "infeasible", fallback=True)
        else:
            raise InfeasibleStart(f"x0: the nominal problem is infeasible at {np.array2string(x, precision=4)} "
                                  "(the hard input constraints cannot be met)")
        self.t += 1
        return u
