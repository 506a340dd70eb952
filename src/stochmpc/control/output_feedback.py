"""On-line output-feedback p-SMPC with constant gains, p-SMPCc (``psmpc-of-fixed``, thesis §5.3-§5.4.2).

The observer (5.4) supplies x_hat_t; the p-SMPC problem is the fixed-gain QP of Chapter 3 with
the output-feedback tables of :func:`stochmpc.design.output_feedback.design_psmpc_of`:

* S1 (reset, (5.25)): (x_bar_t, Sigma_t) = (x_hat_t, diag(Sigma_11, 0)), the table row J = 0;
* S2 (prediction): (x_bar_{t|t-1}, Sigma_{t|t-1}), row J + 1,

chosen by the same sequential procedure. The control law is (5.5), u = u_bar + K_bar (x_hat - x_bar).
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
from numpy.typing import ArrayLike

from .._checks import InputError, as_state, as_vector
from ..design.output_feedback import OutputFeedbackDesign
from .base import StepInfo, per_thread
from .psmpc import FixedGainPSMPC, solve_compiled


class OutputFeedbackPSMPC:
    """``psmpc-of-fixed``: measures y_t = C x_t + v_t and returns u_t.

    Parameters
    ----------
    design : OutputFeedbackDesign
    x_hat0 : array_like
        Initial state estimate (the design assumes its error covariance is at most the
        stationary one, ``design.P_estimation``).
    constraints_from : int
        First step at which state constraints are enforced.
    """

    method = "psmpc-of-fixed"
    measures = "output"

    def __init__(self, design: OutputFeedbackDesign, x_hat0, constraints_from: int = 0):
        if not isinstance(design, OutputFeedbackDesign):
            raise InputError("design", "must be an OutputFeedbackDesign (see stochmpc.design_psmpc_of)")
        self.design = design
        self._x_hat0 = as_vector("x_hat0", x_hat0, design.n)
        self._inner = FixedGainPSMPC(design, constraints_from)
        self._inner.method = self.method        # errors name the method the user chose
        self.reset()

    @property
    def x_hat(self) -> np.ndarray:
        """The current estimate x_hat_t (based on y up to t - 1)."""
        return self._x_hat

    def estimation_error_dynamics(self):
        """(A - L C, L, history): what the simulator needs to draw the stationary initial estimation error."""
        d = self.design
        return d.A - d.L @ d.C, d.L, d.table_length

    @property
    def info(self) -> StepInfo:
        return self._inner.info

    def reset(self) -> None:
        self._inner.reset()
        self._x_hat = self._x_hat0.copy()

    def step(self, y: ArrayLike) -> np.ndarray:
        """u_t from the measurement y_t; then the observer update (5.4) gives x_hat_{t+1}."""
        d = self.design
        y = as_state("y", y, d.C.shape[0])
        u_hat = self._inner.step(self._x_hat)                                          # (5.5)
        # open-loop input (§5.4.3): the plant gets u_bar, the observer the feedback input u_hat
        u = self._inner._prev.ubar0 if d.input_mode == "open-loop" else u_hat
        self._x_hat = d.A @ self._x_hat + d.B @ u_hat + d.L @ (y - d.C @ self._x_hat)   # (5.4)
        return np.array(u, dtype=float)


# eps of the strictly convex term eps * sum_k ||Z_k / z||_F^2 added to the S1/S2 cost, z = |L_bar|max / lambda_max(P)
# the scale of Z at the stationary gains (Z = Sigma_tilde_11 L, so Z / z is about L). Without it the optimum is a
# face: the cost is flat in Z (Z_0 of S1 above all), two solver settings at tolerance 1e-9 return Z (hence L)
# 2e-4 apart, and M is anything between (5.66) and M_lin. With eps = 1e-2 they agree to 3e-5, which is Clarabel's
# own accuracy at 1e-9 (1e-9 against 1e-10 alone: 1.5e-5; eps up to 1e-1 does no better, 1e-3 and below do
# worse); tests/test_psmpc_of_unique.py. The price: u_bar moves by up to ~4e-3 from the eps = 0 plan (whose own
# u_bar is not determined beyond ~1e-5), and the closed-loop statistics stay inside the intervals of the
# unregularised controller (20 runs, same tests). M is then its least feasible value (``_least_M``).
REGULARISER = 1e-2


class OptimisedOutputFeedbackPSMPC:
    """``psmpc-of``: output-feedback p-SMPC with optimised observer and control gains (p-SMPCl, §5.4.1, §5.6).

    S1 and S2 are the SDPs of (5.61), (5.62), (5.65), (5.66), (5.69) with the linear constraints
    (5.32), the terminal conditions (5.19), (5.34) and the cost (5.15) + (5.36), each built once in
    cvxpy with parameters and solved by Clarabel.

    Departure, the coupling M_tilde = M^{-1}. (5.67)-(5.68) pair M with M_tilde and drive
    tr(M M_tilde) to n by cone-complementarity linearisation. On the §5.7 example that did not
    converge (gap tr(M M_tilde)/n - 1 about 8 after 12 iterations; larger weights stall the
    solver), and M is singular whenever p < n. We use the convex-concave procedure on the same
    pair instead:
    * iteration j fixes M_tilde_k = (M_lin)^{-1}, with M_lin = (1 + ``growth``) M_k^{(j-1)} + delta I and
      delta = 1e-3 lambda_max(M_k^{(j-1)}) (M has rank p < n when fewer outputs than states);
    * it imposes the linear constraint M_k <= M_lin, which makes the M_tilde term of (5.65)
      conservative;
    * it runs at most ``iterations`` times, stopping when the cost improves by less than
      ``tolerance`` (relative), or (not on the legacy path) when M_lin was already a fixed point.

    (5.65) also puts Delta_{k+1} >= Sigma^D_11,k+1 where L_k = Sigma^D_11,k+1 Z_k belongs, which is
    not an upper bound in general. So every plan is checked on the exact bound recursion (5.29)
    with its recovered gains K_k = Xi_k (Sigma^D_22,k)^{-1}, L_k = (Sigma_tilde_11,k+1)^{-1} Z_k. By
    Lemma 3 that recursion dominates the true covariance, so a checked plan meets (5.13) and the
    terminal conditions rigorously. If neither S1 nor S2 yields one, the shifted previous plan
    (feasible by §5.5) is applied and counted as a fallback.

    One optimum (issue 24). The SDP carries ``REGULARISER`` eps * sum ||Z_k / z||^2, and M is not a variable:
    M <= M_lin with (5.66) is (5.66) at M_lin ((5.66) is monotone in M), and M_k is taken as its least feasible
    value after the solve, which is what the next linearisation starts from. The variables are solved for in
    units of their stationary sizes and each LMI is scaled by a constant congruence (``_scales``), so that
    Clarabel reaches 1e-9 in ~12 iterations (unscaled it stops "almost solved" after ~40, u_bar uncertain to ~1e-5).

    Paths (``solver``):
    * ``"fast"`` (default): Clarabel directly on cvxpy's parametric program (compiled once at construction;
      per solve one sparse product, no cvxpy bookkeeping), and the iterations stop as soon as M_lin is a fixed
      point to ``tolerance`` (max_k |M_k - M_k^guess| / |M_k^guess|); the guess is the shifted M of the previous
      step with its last three stages kept in place. About 1.2 SDPs per step instead of 3;
    * ``"reference"``: the same problem and rule through cvxpy's ``Problem.solve`` (a new solver every time) at
      the same tolerances 1e-9; the fast path's plans equal it to 1e-6 (tests/test_psmpc_of_unique.py);
    * ``"legacy"``: the controller before issue 24 (no regulariser, unscaled, M a variable, Clarabel's
      defaults, the stationary M appended to the guess, at least two SDPs per solve), for ``stochmpc bench``.

    Attributes
    ----------
    sdp_solves, retries : int
        SDPs solved since ``reset``, and how many of them were solved again at Clarabel's default tolerances
        after a numerical stop short of 1e-9.
    """

    method = "psmpc-of"
    measures = "output"
    # Clarabel at tolerances 1e-9 ("almost solved" only within 1e-8), without chordal decomposition (these cones
    # are small and dense, 8 x 8 at most: splitting them adds variables and, at tight tolerances, numerical
    # failures), without equilibration (the variables and LMIs are scaled already, ``_scales``: 12 iterations
    # instead of 17) and without iterative refinement (15 % per iteration). Both the fast path and the reference
    # use them; the reference goes through cvxpy's Problem.solve. The cost is flat in u_bar to ~1e-5 at Clarabel's
    # default 1e-8, so a plan equal to 1e-6 needs the tighter tolerance.
    SOLVER_OPTIONS: dict = {"chordal_decomposition_enable": False, "equilibrate_enable": False,
                            "iterative_refinement_enable": False, "tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9,
                            "tol_feas": 1e-9, "reduced_tol_gap_abs": 1e-8, "reduced_tol_gap_rel": 1e-8,
                            "reduced_tol_feas": 1e-8, "max_iter": 400}
    REFERENCE_OPTIONS: dict = SOLVER_OPTIONS
    # when Clarabel stops on a numerical error a step short of 1e-9 (gap ~1e-7), the SDP is solved again with
    # its defaults (tolerances 1e-8, equilibration, iterative refinement), counted in ``retries``
    RETRY_OPTIONS: dict = {"chordal_decomposition_enable": False}
    LEGACY_OPTIONS: dict = {}          # the path before the reformulation (``solver="legacy"``): Clarabel's defaults
    SOLVERS = ("fast", "reference", "legacy")

    def __init__(self, design: OutputFeedbackDesign, x_hat0, constraints_from: int = 0,
                 iterations: int = 3, tolerance: float = 1e-3, growth: float = 0.05, solver: str = "fast"):
        """
        Parameters
        ----------
        design : OutputFeedbackDesign
            Variant ``"of-optimised"`` (``design_psmpc_of_lmi``).
        x_hat0 : array_like
            Initial state estimate.
        constraints_from : int
            First step at which state constraints are enforced.
        iterations, tolerance, growth
            Of the convex-concave iterations (class docstring).
        solver : {"fast", "reference", "legacy"}
            The solver path (class docstring).
        """
        if not isinstance(design, OutputFeedbackDesign) or design.variant != "of-optimised":
            raise InputError("design", "psmpc-of needs an OutputFeedbackDesign with variant 'of-optimised' "
                             "(see design_psmpc_of_lmi)")
        if solver not in self.SOLVERS:
            raise InputError("solver", f"must be one of {', '.join(self.SOLVERS)}, not {solver!r}")
        self.design = design
        self._x_hat0 = as_vector("x_hat0", x_hat0, design.n)
        self.constraints_from = constraints_from
        self.iterations, self.tolerance, self.growth = iterations, tolerance, growth
        self.solver = solver
        d = design
        s2 = np.sqrt(2.0)
        Zbar = np.linalg.solve(d.P_estimation, d.L)
        Wbar = s2 * d.C @ d.P_estimation @ (s2 * d.C).T + 2.0 * d.V
        self._M_stationary = Zbar @ Wbar @ Zbar.T
        self._scale = self._scales()
        self._problems_key = "psmpc-of-sdp-" + repr((solver, REGULARISER, self.SOLVER_OPTIONS, self.RETRY_OPTIONS))
        _ = self._problems          # built and compiled in the constructing thread now, not inside its first step
        self.reset()

    @property
    def _problems(self) -> dict:
        """The two SDPs of this design and solver path in the calling thread, not one pair per run (about 0.5 s
        each time): every solve puts every parameter and Clarabel starts cold, so a run's numbers do not depend on
        the runs before it (see :func:`.base.per_thread`)."""
        return per_thread(self.design, self._problems_key, self._build_problems)

    def _build_problems(self) -> dict:
        problems = {s: self._build(s) for s in ("reset", "predict")}
        if self.solver == "fast":
            for prob in problems.values():
                self._compile_direct(prob)
        return problems

    def _scales(self) -> dict:
        """Typical magnitudes of the SDP's variables, from the design (all 1 on the ``legacy`` path).

        St ~ P^-1, Delta ~ P (P = ``P_estimation``), Z = St L ~ P^-1 |L_bar|, M ~ M at the stationary
        gains, Sigma_22 ~ Sigma_bar_22, Xi = K Sigma_22, U = K Sigma_22 K'. The variables are solved for in
        these units and every LMI is scaled by a constant congruence diag(d_i I) (d_i = scale of its
        diagonal block^-1/2): an equivalent cone, but Clarabel then converges to its tolerance instead of
        stalling at "almost solved" (the unscaled problem mixes 1e-4 and 1e3).
        """
        d = self.design
        one = dict.fromkeys(("D", "St", "S", "Z", "M", "X", "U", "VD"), 1.0)
        if self.solver == "legacy":
            return one
        n = d.n
        p0 = float(np.linalg.eigvalsh(d.P_estimation).max())
        k = max(1.0, float(np.abs(d.K).max()))
        S = max(float(np.abs(d.Sigma_bar[n:, n:]).max()), 1e-12)
        return {"D": p0, "St": 1.0 / p0, "S": S, "Z": max(1.0, float(np.abs(d.L).max())) / p0,
                "M": max(float(np.abs(self._M_stationary).max()), 1e-12), "X": k * S, "U": k * k * S,
                "VD": max(2.0 * float(np.abs(d.V).max()), 1e-12)}

    def _build(self, strategy: str) -> dict:
        import cvxpy as cp

        d = self.design
        n, m, N, p = d.n, d.m, d.N, d.C.shape[0]
        nw = d.Bw.shape[1]
        s2 = np.sqrt(2.0)
        AD, BD, CD, VD = s2 * d.A, s2 * d.B, s2 * d.C, 2.0 * d.V
        Wh = _psd_sqrt(d.W)
        VDh = _psd_sqrt(VD)
        reset = strategy == "reset"
        legacy = self.solver == "legacy"
        sc = self._scale
        r = {key: 1.0 / np.sqrt(val) for key, val in sc.items()}        # congruence factors of the LMIs

        def lmi(blocks, f):
            return cp.bmat([[f[i] * f[j] * B for j, B in enumerate(row)] for i, row in enumerate(blocks)]) >> 0

        # attributes (symmetric, PSD) only on the legacy path: elsewhere parameters are plain, so that the direct
        # path can hand their values to cvxpy's parametric program as they are (their use makes them symmetric)
        sym = {"symmetric": True} if legacy else {}
        P = {"xbar0": cp.Parameter(n), "St0": cp.Parameter((n, n), **sym),
             "D0": cp.Parameter((n, n), **sym), "S22_0": cp.Parameter((n, n), **sym),
             "Mt": [cp.Parameter((n, n), **({"PSD": True} if legacy else {})) for _ in range(N)],
             "Mlin": [cp.Parameter((n, n), **({"PSD": True} if legacy else {})) for _ in range(N)],
             "relax": cp.Parameter((N, max(len(d.state_bounds), 1)), **({"nonneg": True} if legacy else {}))}
        layout = []                                            # (name, k, variable, unit, symmetric)

        def var(name, k, shape, unit, symmetric=False):
            """A variable solved for in ``unit``s; symmetric ones as their upper triangle (no attribute to undo)."""
            if legacy:
                return cp.Variable(shape, symmetric=symmetric)
            if symmetric:
                v = cp.Variable(shape[0] * (shape[0] + 1) // 2)
                layout.append((name, k, v, unit, True))
                return unit * cp.reshape(_upper(shape[0]) @ v, shape, order="F")
            v = cp.Variable(shape)
            layout.append((name, k, v, unit, False))
            return unit * v

        ubar = cp.Variable((N, m))
        layout.append(("ubar", 0, ubar, 1.0, False))
        St = [P["St0"]] + [var("St", k + 1, (n, n), sc["St"], True) for k in range(N)]
        Dl = [P["D0"]] + [var("Dl", k + 1, (n, n), sc["D"], True) for k in range(N)]
        S22 = [np.zeros((n, n)) if reset else P["S22_0"]] + [var("S22", k + 1, (n, n), sc["S"], True)
                                                              for k in range(N)]
        Z = [var("Z", k, (n, p), sc["Z"]) for k in range(N)]
        Xi = [np.zeros((m, n)) if (reset and k == 0) else var("Xi", k, (m, n), sc["X"]) for k in range(N)]
        # M only stands between (5.66) and M <= M_lin: (5.66) at M = M_lin is the same set (it is monotone in
        # M), so the fast and reference paths drop M and take its least feasible value after the solve
        M = [cp.Variable((n, n), symmetric=True) for _ in range(N)] if legacy else list(P["Mlin"])
        Ub = [np.zeros((m, m)) if (reset and k == 0) else var("Ub", k, (m, m), sc["U"], m > 1) for k in range(N)]
        xbar = [P["xbar0"]]
        for k in range(N):
            xbar.append(d.A @ xbar[k] + d.B @ ubar[k])
        I, nr = np.eye(n), len(d.state_bounds)
        zw, zp, znp = np.zeros((n, nw)), np.zeros((n, p)), np.zeros((nw, p))
        cons, cost = [], 0
        for k in range(N):
            Theta = [St[k + 1] @ AD - Z[k] @ CD, St[k + 1] @ d.Bw @ Wh, Z[k] @ VDh]
            cons.append(lmi([[St[k], zw, zp, Theta[0].T], [zw.T, np.eye(nw), znp, Theta[1].T],
                             [zp.T, znp.T, np.eye(p), Theta[2].T], [Theta[0], Theta[1], Theta[2], St[k + 1]]],
                            (r["St"], 1.0, 1.0, r["St"])))                                          # (5.61)
            cons.append(lmi([[Dl[k + 1], I], [I, St[k + 1]]], (r["D"], r["St"])))                       # (5.62)
            cons.append(lmi([[M[k], Z[k] @ VD, Z[k] @ CD], [(Z[k] @ VD).T, VD, zp.T],
                             [(Z[k] @ CD).T, zp, St[k]]], (r["M"], r["VD"], r["St"])))                # (5.66)
            if legacy:
                cons.append(P["Mlin"][k] - M[k] >> 0)                                # M <= M_tilde^{-1} (CCP)
            if reset and k == 0:
                cons.append(lmi([[S22[1], Dl[1]], [Dl[1], P["Mt"][0]]], (r["S"], 1.0 / r["M"])))       # (5.65), k = 0
            else:
                G = AD @ S22[k] + BD @ Xi[k]
                cons.append(lmi([[S22[k + 1], G, Dl[k + 1]], [G.T, S22[k], np.zeros((n, n))],
                                 [Dl[k + 1], np.zeros((n, n)), P["Mt"][k]]], (r["S"], r["S"], 1.0 / r["M"])))  # (5.65)
                cons.append(lmi([[Ub[k], Xi[k]], [Xi[k].T, S22[k]]], (r["U"], r["S"])))                 # (5.69)
            if k >= 1 and nr:                                                                       # (5.32a)
                quad = cp.hstack([b @ (Dl[k] + S22[k]) @ b for b in d.state_rows])
                cons.append(d.state_rows @ xbar[k] <= d.state_offset - cp.multiply(d.state_slope, quad)
                            + P["relax"][k, :nr])
            if len(d.input_rows):                                                                   # (5.32b)
                if reset and k == 0:
                    cons.append(d.input_rows @ ubar[0] <= d.input_offset)
                else:
                    quad = cp.hstack([c @ Ub[k] @ c for c in d.input_rows])
                    cons.append(d.input_rows @ ubar[k] <= d.input_offset - cp.multiply(d.input_slope, quad))
            cost += cp.trace(d.Q_L @ Dl[k]) + cp.trace(d.Q @ S22[k]) + cp.trace(d.R @ Ub[k])          # (5.36)
        if len(d.terminal_h):
            cons.append(d.terminal_H @ xbar[N] <= d.terminal_h)                                       # (5.19)
        cons.append((d.Sigma_bar[:n, :n] - Dl[N]) / sc["D"] >> 0)                                     # (5.34)
        cons.append((d.Sigma_bar[n:, n:] - S22[N]) / sc["S"] >> 0)
        cost += cp.trace(d.S_L @ Dl[N]) + cp.trace(d.S @ S22[N])
        from .qp import condensed_cost, prediction_matrices

        H, F, _ = condensed_cost(prediction_matrices(d.A, d.B, np.zeros((m, n)), N), d.Q, d.R, d.S)
        u = cp.vec(ubar.T, order="F")
        cost += 0.5 * cp.quad_form(u, H) + (F @ P["xbar0"]) @ u                                         # (5.15)
        if not legacy:                  # the strictly convex term that makes the optimum unique (REGULARISER)
            cost += REGULARISER * sum(cp.sum_squares(Z[k] / sc["Z"]) for k in range(N))
        problem = cp.Problem(cp.Minimize(cost), cons)
        for par in [P["St0"], P["D0"], P["S22_0"]] + P["Mt"] + P["Mlin"]:
            par.value = np.eye(n)
        P["relax"].value = np.zeros(P["relax"].shape)
        P["xbar0"].value = np.zeros(n)
        if not problem.is_dcp(dpp=True):  # pragma: no cover - a construction error, not a user error
            raise RuntimeError(f"the {strategy} problem of psmpc-of is not DPP")
        return {"problem": problem, "params": P, "vars": (ubar, St, S22, Z, Xi, M), "layout": layout,
                "direct": None, "values": {par.id: par.value for par in problem.parameters()}}

    # ------------------------------------------------------------------ lifecycle
    @property
    def x_hat(self) -> np.ndarray:
        return self._x_hat

    def estimation_error_dynamics(self):
        """(A - L_bar C, L_bar, history) for the simulator's initial estimation error."""
        d = self.design
        return d.A - d.L @ d.C, d.L, 100

    def reset(self) -> None:
        self.t = 0
        self._x_hat = self._x_hat0.copy()
        self._S11_pred = self.design.P_estimation.copy()     # Sigma^D_11,t|t-1
        self._prev = None
        self._M_guess = [self._M_stationary.copy() for _ in range(self.design.N)]
        self.info = StepInfo()
        self.sdp_solves = self.retries = 0

    def step(self, y: ArrayLike) -> np.ndarray:
        """u_t from y_t by the sequential S1/S2 procedure; then the observer update (5.4) with L_t."""
        d = self.design
        y = as_state("y", y, d.C.shape[0])
        t, xh = self.t, self._x_hat
        s1 = self._solve(xh, self._S11_pred, np.zeros((d.n, d.n)), t, "reset")
        if self._prev is None:
            if s1 is None:
                from .base import InfeasibleStart

                raise InfeasibleStart(f"x0: the {self.method} problem is infeasible at the initial estimate "
                                      f"{np.array2string(xh, precision=4)} (S1 has no solution)")
            chosen, info = s1, StepInfo(strategy="reset", cost=s1["cost"])
        else:
            cand = self._candidate()
            if s1 is not None and s1["cost"] <= cand["cost"]:
                chosen, info = s1, StepInfo(strategy="reset", cost=s1["cost"])
            else:
                s2 = self._solve(cand["xbar0"], cand["S11"], cand["S22"], t, "predict")
                if s2 is None:
                    chosen, info = cand, StepInfo(strategy="predict", fallback=True, cost=cand["cost"])
                elif s1 is not None and s1["cost"] <= s2["cost"]:
                    chosen, info = s1, StepInfo(strategy="reset", cost=s1["cost"])
                else:
                    chosen, info = s2, StepInfo(strategy="predict", cost=s2["cost"])
        u = chosen["ubar"][0] + chosen["K"][0] @ (xh - chosen["xbar0"])                          # (5.5)
        self._x_hat = d.A @ xh + d.B @ u + chosen["L"][0] @ (y - d.C @ xh)                       # (5.4)
        self._S11_pred = chosen["S11s"][1]
        if "M" in chosen:
            # the warm start of the next step's iterations: the shifted M. The legacy path appends the stationary
            # M; the others keep the last three stages in place (their M is shaped by the end of the horizon: the
            # shifted M_{N-1} is ~4 % from the next optimum's M_{N-2}, which costs two more iterations)
            Ms = list(chosen["M"])
            self._M_guess = Ms[1:] + [self._M_stationary] if self.solver == "legacy" else Ms[1:-2] + Ms[-3:]
        self._prev = chosen
        self.info = info
        self.t = t + 1
        return u

    # ------------------------------------------------------------------ plans
    def _plan(self, xbar0, S11, S22, ubar, K, L, strategy) -> dict:
        from ..design.output_feedback import sigma_d_recursion

        xs, S11s, S22s = sigma_d_recursion(self.design, xbar0, S11, S22, ubar, K, L)
        return {"xbar0": xbar0, "S11": S11, "S22": S22, "ubar": ubar, "K": K, "L": L, "xs": xs,
                "S11s": S11s, "S22s": S22s, "cost": self._cost(xs, ubar, S11s, S22s, K), "strategy": strategy}

    def _cost(self, xs, ubar, S11s, S22s, K) -> float:
        """(5.15) + (5.36) on the exact bound recursion."""
        d, N = self.design, len(ubar)
        Jm = sum(float(xs[k] @ d.Q @ xs[k] + ubar[k] @ d.R @ ubar[k]) for k in range(N)) + float(xs[N] @ d.S @ xs[N])
        Jv = sum(float(np.trace(d.Q_L @ S11s[k] + d.Q @ S22s[k] + d.R @ K[k] @ S22s[k] @ K[k].T)) for k in range(N))
        return Jm + Jv + float(np.trace(d.S_L @ S11s[N] + d.S @ S22s[N]))

    def _candidate(self) -> dict:
        """{u_bar_{t|t-1}.., K_bar x_bar_N}, {K.., K_bar}, {L.., L_bar} from (x_bar_{t|t-1}, Sigma^D_{t|t-1}) (§5.5)."""
        d, p = self.design, self._prev
        ubar = np.vstack([p["ubar"][1:], (d.K @ p["xs"][-1])[None]])
        K = np.concatenate([p["K"][1:], d.K[None]])
        L = np.concatenate([p["L"][1:], d.L[None]])
        return self._plan(p["xs"][1], p["S11s"][1], p["S22s"][1], ubar, K, L, "predict")

    def _admissible(self, plan, t, tol=1e-6) -> bool:
        """(5.32), (5.19), (5.34) on the exact bound recursion (5.29) of the plan."""
        d = self.design
        first = 0 if plan["strategy"] == "reset" else 1     # a reset must admit the state constraint at k = 0 too
        for k in range(d.N):
            if k >= first and t + k >= self.constraints_from and len(d.state_rows):
                X = plan["S11s"][k] + plan["S22s"][k]
                rhs = d.state_offset - d.state_slope * np.einsum("ri,ij,rj->r", d.state_rows, X, d.state_rows)
                if np.any(d.state_rows @ plan["xs"][k] > rhs + tol * np.maximum(1, np.abs(rhs))):
                    return False
            if len(d.input_rows):
                CK = d.input_rows @ plan["K"][k]
                rhs = d.input_offset - d.input_slope * np.einsum("si,ij,sj->s", CK, plan["S22s"][k], CK)
                if np.any(d.input_rows @ plan["ubar"][k] > rhs + tol * np.maximum(1, np.abs(rhs))):
                    return False
        n, xN = d.n, plan["xs"][-1]
        if len(d.terminal_h) and np.any(d.terminal_H @ xN > d.terminal_h + tol * np.maximum(1, np.abs(d.terminal_h))):
            return False
        scale = max(1.0, np.abs(d.Sigma_bar).max())
        return bool(np.linalg.eigvalsh(d.Sigma_bar[:n, :n] - plan["S11s"][-1]).min() >= -tol * scale
                    and np.linalg.eigvalsh(d.Sigma_bar[n:, n:] - plan["S22s"][-1]).min() >= -tol * scale)

    def _solve(self, xbar0, S11, S22, t, strategy):
        """S1 or S2 by the convex-concave iterations; the cheapest checked plan, or None."""
        d, n = self.design, self.design.n
        prob = self._problems[strategy]
        P = prob["params"]
        put = self._setter(prob)
        D0 = 0.5 * (S11 + S11.T)
        put(P["xbar0"], np.asarray(xbar0, dtype=float))
        put(P["D0"], D0)
        put(P["St0"], np.linalg.inv(D0))
        put(P["S22_0"], 0.5 * (S22 + S22.T))
        relax = np.zeros(P["relax"].shape)
        for k in range(d.N):
            if t + k < self.constraints_from:
                relax[k, :] = 1e6
        put(P["relax"], relax)
        guess, best, last = list(self._M_guess), None, np.inf
        for _ in range(self.iterations):
            for k in range(d.N):
                Mk = 0.5 * (guess[k] + guess[k].T)
                # delta I keeps M_lin invertible when M has rank p < n (conservative: M <= M_lin)
                lin = (1.0 + self.growth) * Mk + 1e-3 * max(1e-12, float(np.linalg.eigvalsh(Mk).max())) * np.eye(n)
                put(P["Mlin"][k], lin)
                put(P["Mt"][k], np.linalg.inv(lin))
            # an inaccurate solution is not trusted anyway: every plan is checked below
            sol = self._solve_sdp(prob)
            if sol is None:
                break
            self.sdp_solves += 1
            ubar = sol["ubar"]
            K = np.array([d.K if (k == 0 and strategy == "reset") else
                          sol["Xi"][k] @ np.linalg.pinv(sol["S22"][k], hermitian=True) for k in range(d.N)])
            L = np.array([np.linalg.solve(sol["St"][k + 1], sol["Z"][k]) for k in range(d.N)])
            plan = self._plan(xbar0, S11, S22, ubar, K, L, strategy)
            plan["M"] = sol["M"]
            plan["Z"] = sol["Z"]
            if self._admissible(plan, t) and (best is None or plan["cost"] < best["cost"]):
                best = plan
            moved = max(float(np.linalg.norm(a - b)) / max(float(np.linalg.norm(b)), 1e-300)
                        for a, b in zip(plan["M"], guess))
            guess = plan["M"]
            value = sol["value"]
            if abs(last - value) <= self.tolerance * max(1.0, abs(value)):
                break
            if self.solver != "legacy" and moved <= self.tolerance:
                break           # M_lin was already a fixed point (to ``tolerance``): the next SDP is this one
            last = value
        return best

    def _setter(self, prob):
        """put(parameter, value): into the direct path's value table, else onto the cvxpy parameter."""
        if self.solver == "fast" and prob["direct"] is not False:
            values = prob["values"]

            def put(par, value):
                values[par.id] = value          # no cvxpy validation per value: the table goes to apply_parameters
            return put

        def put_cvxpy(par, value):
            par.value = value
        return put_cvxpy

    def _solve_sdp(self, prob) -> dict | None:
        """One SDP of the convex-concave iterations on the path ``solver``: its values, or None if not solved."""
        import cvxpy as cp

        sdp = prob["problem"]
        if self.solver == "fast" and prob["direct"] is not False:
            out = self._solve_direct(prob)
            if out is not None or prob["direct"] is not False:
                return out
        if self.solver == "reference":
            for options in (self.REFERENCE_OPTIONS, self.RETRY_OPTIONS):
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        sdp.solve(solver=cp.CLARABEL, warm_start=False, **options)   # a new solver each time
                except cp.error.SolverError:
                    self.retries += options is self.REFERENCE_OPTIONS
                    continue
                break
            if sdp.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                return None
        elif not solve_compiled(sdp, self.LEGACY_OPTIONS if self.solver == "legacy" else self.SOLVER_OPTIONS,
                                accept_inaccurate=True):
            return None
        ubar_v, St, S22, Z, Xi, M = prob["vars"]
        out = {"ubar": np.array(ubar_v.value), "St": [np.asarray(_value(x)) for x in St],
               "S22": [np.asarray(_value(x)) for x in S22], "Z": [np.asarray(z.value) for z in Z],
               "Xi": [np.asarray(_value(x)) for x in Xi], "value": float(sdp.value)}
        out["M"] = ([0.5 * (M[k].value + M[k].value.T) for k in range(self.design.N)] if self.solver == "legacy"
                    else self._least_M(out["St"], out["Z"]))
        return out

    def _solve_direct(self, prob) -> dict | None:
        """The SDP on Clarabel from cvxpy's parametric program, without cvxpy per solve.

        The program (compiled once, DPP) maps the parameter vector to Clarabel's data by one sparse product
        (``apply_parameters``); the variables are read from Clarabel's x at their columns. Same data, same
        solver, same settings as ``solve_compiled``: only the bookkeeping of cvxpy's inverse chain is skipped.
        If cvxpy's internals differ from what this expects, the problem falls back to ``solve_compiled``.
        """
        import clarabel
        import scipy.sparse as sp

        d = self.design
        if prob["direct"] is None:
            self._compile_direct(prob)
        if prob["direct"] is False:
            return None
        pp, cones, cols, settings = prob["direct"]
        Pq, q, offset, A, b = pp.apply_parameters(prob["values"], quad_obj=True)
        Pq, A = sp.triu(Pq).tocsc(), sp.csc_matrix(-A)
        for attempt in settings:
            sol = clarabel.DefaultSolver(Pq, q, A, b, cones, attempt).solve()
            if str(sol.status) in ("Solved", "AlmostSolved"):
                break
            self.retries += attempt is settings[0]
        else:
            return None
        x = np.asarray(sol.x)
        N, n, m = d.N, d.n, d.m
        P = prob["params"]
        reset = prob is self._problems["reset"]
        out = {"St": [prob["values"][P["St0"].id]] + [None] * N,
               "S22": [np.zeros((n, n)) if reset else prob["values"][P["S22_0"].id]] + [None] * N,
               "Z": [None] * N, "Xi": [np.zeros((m, n))] + [None] * (N - 1), "Dl": [None] * (N + 1),
               "Ub": [None] * N, "value": float(sol.obj_val + offset)}
        for name, k, col, size, shape, unit, sym in cols:
            v = x[col:col + size]
            if sym:
                q_ = int(round((np.sqrt(8 * size + 1) - 1) / 2))
                val = unit * (_upper(q_) @ v).reshape((q_, q_), order="F")
            else:
                val = unit * v.reshape(shape, order="F")
            if name == "ubar":
                out["ubar"] = val
            else:
                out[name][k] = val
        out["M"] = self._least_M(out["St"], out["Z"])
        return out

    def _compile_direct(self, prob) -> None:
        """Compile ``prob`` once for the direct path (cvxpy's parametric program, the cones, the columns of the
        variables, Clarabel's settings); on anything unexpected mark it for ``solve_compiled``."""
        import clarabel

        try:
            import cvxpy as cp
            from cvxpy import settings as cps
            from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones

            for par in prob["problem"].parameters():
                par.value = prob["values"][par.id]
            data, _, _ = prob["problem"].get_problem_data(cp.CLARABEL)
            pp = data[cps.PARAM_PROB]
            ids = {par.id for par in prob["problem"].parameters()}
            if not set(pp.param_id_to_col) - {-1} <= ids or pp.P is None:
                raise KeyError("parameters")
            cols = [(name, k, pp.var_id_to_col[v.id], v.size, v.shape, unit, sym)
                    for name, k, v, unit, sym in prob["layout"]]
            settings = []
            for options in (self.SOLVER_OPTIONS, self.RETRY_OPTIONS):
                settings.append(clarabel.DefaultSettings())
                settings[-1].verbose = False
                for key, val in options.items():
                    setattr(settings[-1], key, val)
            prob["direct"] = (pp, dims_to_solver_cones(data["dims"]), cols, settings)
        except Exception:  # noqa: BLE001 - cvxpy's internals changed: take solve_compiled
            prob["direct"] = False
            for par in prob["problem"].parameters():
                par.value = prob["values"][par.id]

    def _least_M(self, St, Z) -> list:
        """The least M_k that (5.66) admits, Z_k (V^D + C^D Sigma_tilde_11,k^-1 C^D') Z_k': the unique minimiser of
        tr M_k given the rest (the fast and reference paths do not carry M as a variable)."""
        d = self.design
        CD, VD = np.sqrt(2.0) * d.C, 2.0 * d.V
        out = []
        for k in range(d.N):
            Zk = np.asarray(Z[k])
            Mk = Zk @ (VD + CD @ np.linalg.solve(np.asarray(St[k]), CD.T)) @ Zk.T
            out.append(0.5 * (Mk + Mk.T))
        return out


@functools.lru_cache(maxsize=8)
def _upper(q: int) -> np.ndarray:
    """T with vec(X) = T v for the upper triangle v of a symmetric q x q matrix X (column-major vec)."""
    T = np.zeros((q * q, q * (q + 1) // 2))
    for col, (i, j) in enumerate(zip(*np.triu_indices(q))):
        T[i + q * j, col] = T[j + q * i, col] = 1.0
    return T


def _value(x):
    return x.value if hasattr(x, "value") else x


def _psd_sqrt(M):
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    return V * np.sqrt(np.clip(lam, 0, None))
