"""On-line t-SMPC (§4.1.1) and av-SMPC (§4.1.2) as one parametric QP each.

Variables v_0..v_{N-1} of (4.2), u_{t+i} = v_{t+i} + K x_{t+i}, predictions from x_bar_t = x_t.
Rows: state rows at steps 1..N with tightening beta_i (4.4), input rows at steps 0..N-1 (if the
design keeps them), the terminal set (4.5). t-SMPC's right-hand side moves only with x_t; av-SMPC
also rewrites the first r_t + 1 state steps from its violation budget (4.7). If the solver fails,
the shifted plan (v_1..v_{N-1}, 0) -- feasible by the recursive-feasibility argument of [77] and
[75] for noise inside the bound -- is applied and counted.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .._checks import InputError, as_flag, as_int, measured_state
from ..design.tube import AverageViolationDesign, TubeDesign
from ..model import Preview
from .base import InfeasibleStart, StepInfo, accept_design, adopt_offline
from .qp import INF, CriticalRegions, ParametricQP, PreviewTerms, condensed_cost, evaluate_region, prediction_matrices

FEAS_TOL = 1e-7
SOFT_PENALTY = 1e4


class TubeMPC:
    """``tsmpc``: stochastic tube MPC with the offline tightenings of (4.4) and terminal set (4.5).

    Parameters
    ----------
    design : TubeDesign
        From :func:`~stochmpc.design.tube.design_tsmpc`.
    constraints_from : int
        First time step at which state constraints are enforced.
    preview : Preview, optional
        Known offsets and time-varying bounds.
    soften : bool, optional
        Soften the state rows (exact l1 penalty) when the problem is infeasible; default: when
        the design has no terminal set.
    explicit_regions : bool
        Answer from the critical region of the last solve when x_t lies in it (t-SMPC without a
        preview; :class:`~stochmpc.control.qp.CriticalRegions`). Same optimum; off, every step
        calls the solver.
    hard_inputs : tuple of int
        Inputs with hard limits (``hard = true``). Whenever the QP is solved they hold: the input row at
        k = 0 is exact (the input u_t = K x_t + v_0 is known, beta_0 = 0) and stays hard when the state rows
        are softened. A fallback applies the shifted plan's nominal input K z_t + v_1 on them (the feedback
        K (x_t - z_t) dropped for that step), which the plan's row at k = 1 kept within b - beta_1 <= b; the
        other inputs keep (4.2).
    """

    method = "tsmpc"
    measures = "state"
    design_type = TubeDesign

    def __init__(self, design: TubeDesign, constraints_from: int = 0, preview: Preview | None = None,
                 soften: bool | None = None, explicit_regions: bool = True, hard_inputs: tuple = ()) -> None:
        self.design = accept_design(design, self.design_type, f"stochmpc.design.tube.design_{self.method}")
        self._hard = np.array(sorted(set(int(i) for i in hard_inputs)), dtype=int)
        if np.any((self._hard < 0) | (self._hard >= design.m)):
            raise InputError("hard_inputs", f"input indices must lie in 0..{design.m - 1}, got {self._hard.tolist()}")
        self.constraints_from = as_int("constraints_from", constraints_from, minimum=0)
        d = design
        # without a terminal set nothing guarantees feasibility: soften the state rows rather than
        # apply a stale plan (default); with one, infeasibility means noise beyond the bound
        soften = len(d.terminal_h) == 0 if soften is None else as_flag("soften", soften)
        adopt_offline(self, "tube", self._build_offline)
        self.preview = preview
        self._preview = None
        if preview is not None:
            self._preview = PreviewTerms(preview, self._pred, d.A + d.B @ d.K, d.Q, d.R, d.K, d.P, *self._preview_rows)
        self._qp = ParametricQP(self._H, self._G)
        self._soft_qp = None
        self.soften = soften
        # t-SMPC's table is fixed, so its solves have critical regions (av-SMPC rewrites its rows)
        self.explicit_regions = as_flag("explicit_regions", explicit_regions)
        self._use_regions = (self.explicit_regions and preview is None and self._regions is not None
                             and type(self)._rhs is TubeMPC._rhs and type(self)._observe is TubeMPC._observe)
        self.region_hits = 0
        self.reset()

    def _build_offline(self):
        """The condensed QP in v (offline; shared by every controller on this design)."""
        d = self.design
        self._pred = pred = prediction_matrices(d.A, d.B, d.K, d.N)
        self._H, self._F, self._Y = condensed_cost(pred, d.Q, d.R, d.P)      # (4.6), v = 0 after N
        G, E, b0, step, row = [], [], [], [], []
        vecs, pstep, psrc = [], [], []     # for the preview: state vector, prediction step, constraint
        beta = d.state_tau[None, :] + d.state_margin
        for k in range(1, d.N + 1):
            for r, g in enumerate(d.state_rows):
                G.append(g @ pred.Gx[k]); E.append(g @ pred.Ox[k])
                b0.append(d.state_bounds[r] - beta[k, r]); step.append(k); row.append(r)
                vecs.append(g); pstep.append(k); psrc.append(int(d.state_source[r]))
        for k in range(d.N):
            for s, c in enumerate(d.input_rows):
                G.append(c @ pred.Gu[k]); E.append(c @ pred.Ou[k])
                b0.append(d.input_bounds[s] - d.input_beta[k, s]); step.append(-1); row.append(-1)
                vecs.append(d.K.T @ c); pstep.append(k); psrc.append(int(d.input_source[s]))
        for hrow, hval in zip(d.terminal_H, d.terminal_h):
            G.append(hrow @ pred.Gx[d.N]); E.append(hrow @ pred.Ox[d.N]); b0.append(hval); step.append(-1)
            row.append(-1); vecs.append(hrow); pstep.append(d.N); psrc.append(-1)
        nv = pred.Gx.shape[2]
        self._G = np.array(G).reshape(-1, nv)
        self._E = np.array(E).reshape(-1, d.n)
        self._b0 = np.array(b0)
        self._state_step = np.array(step)
        self._state_row = np.array(row)
        self._nv = nv
        self._preview_rows = (pstep, vecs, psrc)
        self._regions = (CriticalRegions(self._H, self._G, self._F, self._E, self._Y, betas=self._b0[None],
                                         outputs=d.K) if self._G.shape[0] else None)

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Start a new closed loop: time 0, no previous plan, ``info`` cleared."""
        self.t = 0
        self._v_prev: np.ndarray | None = None
        self._z_next: np.ndarray | None = None    # hard inputs: the applied plan's nominal state at t + 1
        self._region = None          # the critical region of this loop's last solve
        self.info = StepInfo()

    def _rhs(self, x: np.ndarray) -> np.ndarray:
        b = self._b0 - self._E @ x
        if self.t < self.constraints_from:
            b[(self._state_step >= 0) & (self.t + self._state_step < self.constraints_from)] = INF
        return b

    def _observe(self, x: np.ndarray) -> None:
        """Hook for av-SMPC's violation counter."""

    def _solve_softened(self, f: np.ndarray, b: np.ndarray):
        """The same problem with an exact l1 penalty on the state rows (built once, on first need).

        Used when the tube problem is infeasible -- which the recursive-feasibility argument rules out
        for noise inside the bound with a terminal set, but not without one or beyond the bound. The
        input and terminal rows stay hard; the slack is counted in ``info.softened``.
        """
        if self._soft_qp is None:
            rows = self._state_step >= 0
            ns = int(rows.sum())
            nv = self._nv
            G = np.zeros((self._G.shape[0] + ns, nv + ns))
            G[: self._G.shape[0], :nv] = self._G
            G[np.flatnonzero(rows), nv + np.arange(ns)] = -1.0
            G[self._G.shape[0]:, nv:] = -np.eye(ns)
            H = np.zeros((nv + ns, nv + ns))
            H[:nv, :nv] = self._H
            H[nv:, nv:] = 1e-6 * SOFT_PENALTY * np.eye(ns)
            self._soft_qp = ParametricQP(H, G)
            self._soft_ns = ns
        ns = self._soft_ns
        z, fval, status = self._soft_qp.solve(np.concatenate([f, np.full(ns, SOFT_PENALTY)]),
                                              np.concatenate([b, np.zeros(ns)]))
        if status != "optimal":
            return None, np.inf, status
        v = z[: self._nv]
        return v, float(0.5 * v @ self._H @ v + f @ v), status

    def step(self, x: ArrayLike) -> np.ndarray:
        """One closed-loop step: solve the tube problem at the measured state and apply u_t = v_t + K x_t
        of its plan (4.2).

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
        >>> ctrl = sm.TubeMPC(sm.design_tsmpc(plant, noise, cons, Q=1.0, R=1.0, N=5))
        >>> ctrl.step(np.array([[0.3], [-0.2]])).shape           # a (n, 1) column state
        (1,)
        """
        d = self.design
        x = measured_state("x", x, d.n)
        self._observe(x)
        regions = self._use_regions and self.t >= self.constraints_from
        if regions and self._region is not None:
            hit = evaluate_region(self._region, x)
            if hit is not None:            # x_t in the last solve's critical region: its optimum, exactly
                w, value, Kx, _ = hit
                v = w[: self._nv]
                self.region_hits += 1
                self.info = StepInfo(cost=value)
                self._v_prev = v
                u = v[: d.m] + Kx
                if self._hard.size:
                    self._z_next = self._nominal_next(x, u)
                self.t += 1
                return u
        b = self._rhs(x)
        f = self._F @ x
        cross = 0.0
        if self._preview is not None:
            df, db, cx = self._preview.terms(self.t)
            f, b, cross = f + df, b + db, float(x @ cx)
        v, fval, status = self._qp.solve(f, b)
        softened = False
        if status == "infeasible" and self.soften:
            v, fval, status = self._solve_softened(f, b)
            softened = status == "optimal"
        if status == "optimal":
            self.info = StepInfo(cost=float(fval + x @ self._Y @ x + cross), softened=softened)
            if regions and not softened:
                self._region = self._regions.find(np.flatnonzero(self._qp.last_duals > 0).tobytes())
        elif self._v_prev is not None:
            v = np.concatenate([self._v_prev[d.m:], np.zeros(d.m)])
            ok = bool((self._G @ v <= b + FEAS_TOL * np.maximum(1.0, np.abs(b))).all())
            self.info = StepInfo(fallback=True, infeasible=not ok,
                                 cost=float(0.5 * v @ self._H @ v + f @ v + x @ self._Y @ x + cross))
        else:
            # the worst-case tube is what method 'robust' runs with robust_policy = "tube"
            name = "robust (fixed-gain tube)" if d.tightening == "worst-case" else self.method
            raise InfeasibleStart(f"x0: the {name} problem is infeasible at "
                                  f"{np.array2string(x, precision=4, max_line_width=10**6)}")
        self._v_prev = v
        u = v[: d.m] + d.K @ x
        if self._hard.size:
            u = self._keep_hard(x, u, v, fallback=self.info.fallback)
        self.t += 1
        return u

    def _nominal_next(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        d = self.design
        nxt = d.A @ z + d.B @ u
        if self.preview is not None:
            nxt = nxt + self.preview.offsets(self.t, 1)[0]
        return nxt

    def _keep_hard(self, x, u, v, fallback: bool) -> np.ndarray:
        """Hard inputs on a fallback step: the shifted plan's nominal input K z_t + v_1 (its row at k = 1 held),
        not K x_t + v_1, whose error feedback the noise can drive beyond the limit; the nominal state moves on."""
        d = self.design
        if not fallback or self._z_next is None:
            self._z_next = self._nominal_next(x, u)
            return u
        z = self._z_next
        nominal = v[: d.m] + d.K @ z
        u = u.copy()
        u[self._hard] = nominal[self._hard]
        self._z_next = self._nominal_next(z, nominal)
        # only after N fallbacks in a row without a terminal set can the terminal law v = 0 leave the limit
        soft = np.setdiff1d(np.arange(d.m), self._hard)
        rows = d.input_rows[:, self._hard].any(axis=1) & ~d.input_rows[:, soft].any(axis=1)
        if np.any(d.input_rows[rows] @ u > d.input_bounds[rows] + FEAS_TOL):
            self.info.infeasible = True
        return u


class AverageViolationMPC(TubeMPC):
    """``avsmpc``: the one-step level beta_t follows the running average of the losses (4.7).

    State row r keeps v (the discounted loss sum) and n (the discounted count of measured steps);
    with target xi the budget for the next step is xi (gamma n + 1) - gamma v. A budget >= 1 (indicator
    loss) means a violation is affordable and the row is dropped; r_t further steps are dropped
    while consecutive violations stay affordable (at most n_s); the others keep the set-S rows.
    """

    method = "avsmpc"
    design_type = AverageViolationDesign

    def reset(self) -> None:
        super().reset()
        r = len(self.design.state_bounds)
        self.loss_sum = np.zeros(r)
        self.count = 0.0
        self.levels = np.full(r, np.nan)   # one-step level used at the last step (inf: dropped)
        self.relaxed = np.zeros(r, dtype=int)

    def _loss(self, x: np.ndarray) -> np.ndarray:
        d = self.design
        excess = d.state_rows @ x - d.state_bounds
        return (excess > 0).astype(float) if d.loss == "indicator" else np.maximum(excess, 0.0)

    def _observe(self, x: np.ndarray) -> None:
        if self.t >= max(1, self.constraints_from):
            gamma = self.design.forgetting
            self.loss_sum = gamma * self.loss_sum + self._loss(x)
            self.count = gamma * self.count + 1.0

    def _affordable_run(self) -> np.ndarray:
        """r_t: how many consecutive violations from t+1 on keep each row's average <= its target."""
        d = self.design
        if d.loss != "indicator":
            return np.zeros(len(d.state_bounds), dtype=int)
        v, n = self.loss_sum.copy(), self.count
        runs = np.zeros(len(v), dtype=int)
        alive = np.ones(len(v), dtype=bool)
        for _ in range(d.max_relaxed + 1):
            v = d.forgetting * v + 1.0
            n = d.forgetting * n + 1.0
            alive &= v <= d.target * n + 1e-12
            runs += alive
            if not alive.any():
                break
        return runs

    def _rhs(self, x: np.ndarray) -> np.ndarray:
        b = super()._rhs(x)
        d = self.design
        if self.t + 1 < self.constraints_from:
            return b          # the next state is not constrained yet: the tube rows stand as designed
        gamma = d.forgetting
        budget = d.target * (gamma * self.count + 1.0) - gamma * self.loss_sum        # (4.7), beta_t
        runs = self._affordable_run()
        level = np.clip(budget, d.floor, d.cap)
        j = np.searchsorted(d.budget_grid, level, side="right") - 1                 # round the level down
        tau = d.budget_tau[np.clip(j, 0, len(d.budget_grid) - 1), np.arange(len(level))]
        first = (self._state_step == 1)
        rows = self._state_row[first]
        b[first] = np.where(runs[rows] >= 1, INF, d.state_bounds[rows] - tau[rows] - self._E[first] @ x)
        # steps 2..r_t are dropped: a violation there is already paid for
        later = (self._state_step >= 2)
        drop = later & (self._state_step <= runs[np.maximum(self._state_row, 0)])
        b[drop] = INF
        self.levels = np.where(runs >= 1, np.inf, level)
        self.relaxed = runs
        return b
