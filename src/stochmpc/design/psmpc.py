"""Offline design of state-feedback p-SMPC (thesis Chapter 3).

Everything that does not depend on the measured state is computed here once: the auxiliary
gain K_bar (LQ), the terminal cost S (3.15), the terminal covariance X_bar (3.23), the
tightening tables of (3.9)/(3.12) (fixed gains) or the linear forms (3.10)/(3.13) (optimised
gains), the terminal set X_f of (3.20)/(3.22) meeting (3.25a)/(3.25b), and the variance cost
J_v (3.19) of every initialisation the controller can be in. The result is an immutable
:class:`PSMPCDesign` that can be printed, inspected and saved without pickle.

Choices where the thesis is silent, and departures:

* With K_t = K_bar the covariance is not a decision: after J steps of noise since the last
  reset, X_t = X^{(J)} = sum_{i<J} Phi^i Bw W Bw' Phi'^i exactly. The tightening of (3.9)/(3.12)
  is therefore tabulated in J once, and the on-line problem only picks a row.
* For ``tightening="quantile"`` row J holds the (1-p)-quantile (2.22) of sum_{i<J} r' Phi^i Bw w_i,
  the error after J independent steps. Like the thesis, it ignores that the reset times
  themselves depend on the noise.
* Each table is made non-decreasing in J (running maximum), and the terminal tightening is at
  least its last row. The shifted plan of §3.4.1 then stays admissible for every noise law.
  For symmetric unimodal laws the quantiles are already non-decreasing, so nothing changes;
  empirical laws may need it.
* The terminal tightening (3.25) at W_bar = scale * W uses the same rule: f sqrt(r' X_bar r), or
  the stationary quantile of the noise scaled by sqrt(scale) (Remark 3, nonlinear form).
* (3.25b) is printed with f(p^u) where (3.13) and the proof of §3.4.1 need f(p^u)^2; we use the square.
* The offline S1 gains of the optimised variant are the J_v minimisers, i.e. the finite-horizon
  LQ gains from P_N = S. When K_bar is the LQ gain (the default) they all equal K_bar.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .._checks import InputError, as_flag, as_gain, as_int, as_scalar, horizon_alias, weight_matrix
from ..chance.errormaps import accumulated_error_rows
from ..chance.ffunc import f_factor
from ..chance.quantile import cumulative_quantiles
from ..chance.tightening import linearised_bound
from ..constraints import ChanceConstraint, check_dimensions
from ..model import LinearSystem, accepts_state_space, lqr_gain, lyapunov_cost, spectral_radius, stationary_covariance
from ..noise import NoiseModel, make_noise
from ..sets import EmptyTerminalSet, Polytope, maximal_positive_invariant
from .io import PersistentDesign

VARIANTS = ("fixed", "optimised")
CONVERGENCE_TOL = 1e-6
MAX_TABLE = 600
QUANTILE_POINTS = 2**15


class GainTables:
    """What every fixed-gain design with tightening tables by accumulated steps offers (p-SMPC, ifsmpc, rismpc)."""

    @property
    def Phi(self) -> np.ndarray:
        """A + B K_bar."""
        return self.A + self.B @ self.K

    @property
    def table_length(self) -> int:
        """Largest J of the tightening tables; beyond it the stationary value is used."""
        return self.state_rhs.shape[0] - 1


@dataclass(frozen=True, eq=False)
class PSMPCDesign(GainTables, PersistentDesign):
    """Offline ingredients of p-SMPC. Arrays are read-only; build with :func:`design_psmpc`.

    Attributes
    ----------
    variant : {"fixed", "optimised"}
        ``fixed``: K_t = K_bar, exact tightening (3.9)/(3.12) (method ``psmpc-fixed``);
        ``optimised``: gains optimised on-line, linearised (3.10)/(3.13) (method ``psmpc``).
    K, S, Xbar : ndarray
        K_bar (u = K x convention), S of (3.15), X_bar of (3.23).
    state_rows, state_bounds, input_rows, input_bounds : ndarray
        b_r, x_r^max and c_s, u_s^max of (3.2)-(3.3) (output constraints mapped to the state).
    state_rhs, input_rhs : ndarray, shape (J+1, n_r), (J+1, n_s)
        Right-hand side of the nominal constraint when the error has accumulated J steps of
        noise since the last reset: x^max - q_J (fixed) or the linear form (3.10) at X^{S1}_J.
    terminal_H, terminal_h : ndarray
        X_f = {x : H x <= h}.
    jv : ndarray
        J_v (3.19) of the plan that starts with J accumulated steps (fixed), or of S1 (optimised).
    gains_s1 : ndarray, shape (N, m, n)
        Gains of the reset problem S1 (K_bar for the fixed variant; for the optimised variant the
        minimisers of J_v with X_0 = 0, §3.2.4).
    cov_table : ndarray, shape (J+N+1, n, n)
        X^{(J)}: covariance after J steps under K_bar from X = 0 (3.8).
    """

    variant: str
    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    W: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: int
    tightening: str
    epsilon: float
    terminal_noise_scale: float
    K: np.ndarray
    S: np.ndarray
    Xbar: np.ndarray
    state_rows: np.ndarray
    state_bounds: np.ndarray
    state_p: np.ndarray
    state_source: np.ndarray
    input_rows: np.ndarray
    input_bounds: np.ndarray
    input_p: np.ndarray
    input_source: np.ndarray
    state_rhs: np.ndarray
    input_rhs: np.ndarray
    state_offset: np.ndarray
    state_slope: np.ndarray
    input_offset: np.ndarray
    input_slope: np.ndarray
    terminal_H: np.ndarray
    terminal_h: np.ndarray
    jv: np.ndarray
    gains_s1: np.ndarray
    cov_table: np.ndarray
    noise: dict = field(default_factory=dict)

    FORMAT = "stochmpc.PSMPCDesign/1"
    KNOWN_VARIANTS = ("fixed", "optimised")
    SCALAR_FIELDS = ("variant", "tightening", "noise", "measurement_noise", "N", "epsilon", "terminal_noise_scale",
                     "input_mode")
    JSON_FIELDS = ("noise", "measurement_noise")
    ROW_FIELDS = {"state_rows": "n", "input_rows": "m", "terminal_H": "n"}

    # ------------------------------------------------------------------ derived
    @property
    def terminal_set(self) -> Polytope:
        return Polytope(self.terminal_H, self.terminal_h)

    def covariance(self, J: int) -> np.ndarray:
        """X^{(J)} (J capped at the table's end, where it has converged)."""
        return self.cov_table[min(J, self.cov_table.shape[0] - 1)]

    def theorem1(self) -> dict:
        """Condition (3.29) of Theorem 1 and the asymptotic bound on E||x||^2; see :mod:`.certificates`."""
        from .certificates import theorem1_certificate

        return theorem1_certificate(self)

    def summary(self) -> str:
        """Human-readable description of the design."""
        cert = self.theorem1()
        lines = [
            f"p-SMPC design ({self.variant} gains, {self.tightening} tightening), N = {self.N}",
            f"  n = {self.n}, m = {self.m}, state constraints {len(self.state_bounds)}, "
            f"input constraints {len(self.input_bounds)}",
            f"  K_bar = {np.array2string(self.K, precision=4)}",
            f"  spectral radius of A + B K_bar = {spectral_radius(self.Phi):.4f}",
            f"  terminal set: {self.terminal_H.shape[0]} half-spaces, inner radius {cert['sigma_bar']:.4g}",
            f"  lambda_min(X_bar) = {cert['lambda_min_Xbar']:.4g}, W_bar = {self.terminal_noise_scale:g} W",
            f"  Theorem 1 (3.29): {'holds' if cert['holds'] else 'does not hold'} "
            f"(lhs {cert['lhs']:.4g} vs min(sigma_bar^2, lambda_min(X_bar)) {cert['rhs']:.4g})",
            f"  asymptotic bound on E||x||^2 (rho -> 1): {cert['bound_mean_square']:.4g}",
        ]
        return "\n".join(lines)

    __str__ = summary

    @classmethod
    def _fix_shapes(cls, kwargs: dict) -> None:
        """Empty tables keep their 2-D shape through JSON."""
        super()._fix_shapes(kwargs)
        for name in ("state_rhs", "input_rhs"):
            optimised = kwargs["variant"] in ("optimised", "of-optimised")
            kwargs[name] = kwargs[name].reshape(kwargs["N"] if optimised else len(kwargs["jv"]), -1)

    def noise_model(self) -> NoiseModel:
        return make_noise(**self.noise)


# ---------------------------------------------------------------------------- design steps
def _split_constraints(system: LinearSystem, constraints: list[ChanceConstraint]):
    state = [(i, c.on_state(system), c.b, c.p) for i, c in enumerate(constraints) if c.kind != "input"]
    inputs = [(i, c.a, c.b, c.p) for i, c in enumerate(constraints) if c.kind == "input"]

    def pack(items, dim):
        if not items:
            return np.zeros((0, dim)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
        idx, rows, b, p = zip(*items)
        return np.array(rows, float), np.array(b, float), np.array(p, float), np.array(idx, int)

    return pack(state, system.n), pack(inputs, system.m)


def _table_length(Phi: np.ndarray, N: int) -> int:
    M, J = np.eye(Phi.shape[0]), 0
    while np.linalg.norm(M, 2) > CONVERGENCE_TOL and J < MAX_TABLE:
        M = Phi @ M
        J += 1
    return max(J, 1) + N


def _covariance_table(Phi, Wx, length) -> np.ndarray:
    X = np.zeros((length + 1,) + Phi.shape)
    for J in range(length):
        X[J + 1] = Phi @ X[J] @ Phi.T + Wx
    return X


def _exact_tightening_table(rows, p, rule, Phi, Bw, noise, cov_table, X_inf, length) -> np.ndarray:
    """q_J for J = 0..length: f sqrt(r' X^{(J)} r) or the quantile (2.22) of sum_{i<J} r' Phi^i Bw w_i."""
    T = np.zeros((length + 1, len(rows)))
    for j, (r, pj) in enumerate(zip(rows, p)):
        if rule == "quantile":
            steps = [noise.projection_terms(v) for v in accumulated_error_rows(Phi, Bw, r, length)]
            T[:, j] = cumulative_quantiles(steps, 1.0 - pj, QUANTILE_POINTS)
        else:
            var = np.einsum("i,jik,k->j", r, cov_table[: length + 1], r)
            T[:, j] = f_factor(rule, pj) * np.sqrt(np.maximum(var, 0.0))
            # the last entry stands for every J beyond the table: use the limit X_inf >= X^{(J)}
            T[-1, j] = f_factor(rule, pj) * np.sqrt(max(r @ X_inf @ r, 0.0))
    return np.maximum.accumulate(T, axis=0)   # q_J non-decreasing: the shifted plan stays admissible


def _terminal_tightening(rows, p, rule, Phi, Bw, noise_bar, Xbar, length, running_max) -> np.ndarray:
    """Tightening of the terminal constraints (3.25) in nonlinear form (Remark 3), at W_bar."""
    out = np.zeros(len(rows))
    for j, (r, pj) in enumerate(zip(rows, p)):
        if rule == "quantile":
            steps = [noise_bar.projection_terms(v) for v in accumulated_error_rows(Phi, Bw, r, length)]
            out[j] = cumulative_quantiles(steps, 1.0 - pj, QUANTILE_POINTS)[-1]
        else:
            out[j] = f_factor(rule, pj) * np.sqrt(max(r @ Xbar @ r, 0.0))
    return np.maximum(out, running_max)


def _riccati_gains(A, B, Q, R, S, N) -> np.ndarray:
    """Minimisers of J_v (3.19) over K_0..K_{N-1}: the finite-horizon LQ gains with P_N = S.

    J_v is the LQ cost written on covariances, so its minimiser does not depend on X_0 and is
    the Riccati recursion (this is the offline S1 gain sequence of §3.2.4). When K_bar is the
    LQ gain, S is the Riccati solution and every K_k equals K_bar.
    """
    P, gains = S, []
    for _ in range(N):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        Acl = A + B @ K
        P = Q + K.T @ R @ K + Acl.T @ P @ Acl
        P = 0.5 * (P + P.T)
    return np.array(gains[::-1])


def _jv(gains, X0, A, B, Q, R, S, Wx) -> float:
    """J_v (3.19) of a gain sequence from covariance X0."""
    total, X = 0.0, X0
    for K in gains:
        total += float(np.trace((Q + K.T @ R @ K) @ X))
        Acl = A + B @ K
        X = Acl @ X @ Acl.T + Wx
    return total + float(np.trace(S @ X))


def _terminal_set(Phi, K, state_rows, state_rhs_terminal, input_rows, input_rhs_terminal,
                  state_source, input_source) -> Polytope:
    H = np.vstack([state_rows, input_rows @ K]) if len(input_rows) else state_rows
    h = np.concatenate([state_rhs_terminal, input_rhs_terminal])
    if H.shape[0] == 0:
        return Polytope(np.zeros((0, Phi.shape[0])), np.zeros(0))
    try:
        return maximal_positive_invariant(Phi, Polytope(H, h))
    except EmptyTerminalSet as err:
        source = np.concatenate([state_source, input_source])
        i = int(source[err.rows[0]])
        raise InputError(f"constraints[{i}].p", f"the tightening for this constraint exceeds its bound at the "
                         f"terminal covariance (right-hand side {h[err.rows[0]]:.4g} <= 0): the design admits "
                         "no terminal set; allow a larger p, reduce the noise, or change Q/R") from None


@horizon_alias
@accepts_state_space
def design_psmpc(system: LinearSystem, noise: NoiseModel, constraints: list[ChanceConstraint], Q: ArrayLike,
                 R: ArrayLike, N: int, variant: str = "fixed", tightening: str = "gaussian", epsilon: float = 0.2,
                 terminal_noise_scale: float = 1.0, K: ArrayLike | None = None, terminal_inputs: bool = True,
                 terminal_set: bool = True) -> PSMPCDesign:
    """Design state-feedback p-SMPC (Chapter 3).

    Parameters
    ----------
    system : LinearSystem
    noise : NoiseModel
        The noise w_t; its covariance is W and, for ``tightening="quantile"``, its law enters (2.22).
    constraints : list of ChanceConstraint
        Individual chance constraints (3.2)-(3.3); output constraints act on y = C x.
    Q, R : array_like
        Weights of (3.14) (a number, a diagonal or a matrix).
    N : int
        Prediction horizon.
    horizon : int, optional
        Another name for ``N`` (the case files' ``[controller] horizon``), keyword only; giving both with
        different values is a ``ValueError`` naming both.
    variant : {"fixed", "optimised"}
        ``fixed`` = Remark 2 / §4.1.4 (K_t = K_bar, exact (3.9)/(3.12)); ``optimised`` = LMI form.
    tightening : {"gaussian", "cantelli", "quantile"}
        f(1-p) = N^{-1}(1-p), sqrt((1-p)/p), or the exact quantiles (2.22) of the noise law
        (``quantile`` only with fixed gains: the linearisation needs a scalar factor).
    epsilon : float
        Linearisation parameter of (3.10)/(3.13), optimised variant.
    terminal_noise_scale : float
        W_bar = scale * W in (3.23); must be >= 1 so that W_bar >= W.
    K : array_like, optional
        Auxiliary gain K_bar for u = K x (the sign of :func:`stochmpc.lqr_gain`, the opposite of
        python-control's ``dlqr``); the LQ gain for (A, B, Q, R) by default.
    terminal_inputs : bool
        Keep the input rows (3.25b) in the terminal set (default). ``False`` enforces the input chance
        constraints along the horizon only, the simplification of §4.1.4 ("input constraints are
        neglected" in the terminal ingredients); recursive feasibility of the input rows is then not
        guaranteed, and the controller counts any fallback.
    terminal_set : bool
        ``False`` drops the terminal set (3.20) altogether: for cases whose equilibrium moves with
        known offsets (a preview), where a set about the origin does not apply. The recursive
        feasibility of §3.4.1 is then not guaranteed; fallbacks are counted.

    Returns
    -------
    PSMPCDesign
        The immutable offline design: K_bar, S (3.15), X_bar (3.23), the tightening tables, the terminal set
        (3.25) and Theorem 1's certificate (3.29). ``print(design)`` summarises it; ``design.save(path)``
        writes JSON or npz (no pickle). Controllers: :class:`FixedGainPSMPC` (``variant="fixed"``),
        :class:`OptimisedGainPSMPC` (``"optimised"``).

    Raises
    ------
    ValueError
        Naming the argument: wrong shapes, p outside (0, 1), an unstabilisable (A, B), or a tightening
        that leaves no terminal set (``constraints[i].p``).

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
    >>> design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=1.0, N=5, tightening="quantile")
    >>> design.N, design.K.shape, design.variant
    (5, (1, 2), 'fixed')
    >>> ctrl = sm.FixedGainPSMPC(design)
    >>> u = ctrl.step([0.3, -0.2])
    >>> u.shape, ctrl.info.strategy
    ((1,), 'reset')
    """
    if variant not in VARIANTS:
        raise InputError("variant", f"unknown variant {variant!r}; one of {', '.join(VARIANTS)}")
    N = as_int("N", N, minimum=1)
    check_dimensions(constraints, system, noise)
    n, m = system.n, system.m
    terminal_inputs, terminal_set = as_flag("terminal_inputs", terminal_inputs), as_flag("terminal_set", terminal_set)
    Q = weight_matrix("Q", Q, n, definite=False)
    R = weight_matrix("R", R, m, definite=True)
    scale = as_scalar("terminal_noise_scale", terminal_noise_scale)
    if scale < 1:
        raise InputError("terminal_noise_scale", f"must be >= 1 so that W_bar >= W, got {scale:g}")
    if tightening not in ("gaussian", "cantelli", "quantile"):
        raise InputError("tightening", f"unknown rule {tightening!r}; one of gaussian, cantelli, quantile")
    if variant == "optimised" and tightening == "quantile":
        raise InputError("tightening", "the optimised-gain variant (psmpc) linearises f(1-p)^2 b'Xb and needs "
                         "a scalar factor: use 'gaussian' or 'cantelli' (or method psmpc-fixed for quantiles)")
    epsilon = as_scalar("epsilon", epsilon)
    if variant == "optimised" and not 0 < epsilon <= 1:
        raise InputError("epsilon", f"must lie in (0, 1], got {epsilon:g}")
    system.require_stabilisable()

    if K is None:
        try:
            K, _ = lqr_gain(system.A, system.B, Q, R)
        except (np.linalg.LinAlgError, ValueError):
            raise InputError("Q", "the LQ problem has no stabilising solution ((Q, A) not detectable?)") from None
    K = as_gain("K", K, m, n)
    Phi = system.A + system.B @ K
    if spectral_radius(Phi) >= 1:
        raise InputError("K", f"A + B K is not stable (spectral radius {spectral_radius(Phi):.4g})")
    S = lyapunov_cost(Phi, Q + K.T @ R @ K)                                   # (3.15)
    Wx = system.Bw @ noise.cov @ system.Bw.T
    Xbar = stationary_covariance(Phi, scale * Wx)                              # (3.23)
    X_inf = stationary_covariance(Phi, Wx)

    (Gs, hs, ps, srcs), (Cu, hu, pu, srcu) = _split_constraints(system, constraints)
    length = _table_length(Phi, N) if variant == "fixed" else N
    cov_table = _covariance_table(Phi, Wx, max(length, 1) + N)

    if variant == "fixed":
        state_T = _exact_tightening_table(Gs, ps, tightening, Phi, system.Bw, noise, cov_table, X_inf, length)
        input_T = _exact_tightening_table(Cu @ K, pu, tightening, Phi, system.Bw, noise, cov_table, X_inf, length)
        noise_bar = noise.scaled(scale) if tightening == "quantile" else None
        term_s = _terminal_tightening(Gs, ps, tightening, Phi, system.Bw, noise_bar, Xbar, length, state_T[-1])
        term_u = _terminal_tightening(Cu @ K, pu, tightening, Phi, system.Bw, noise_bar, Xbar, length, input_T[-1])
        state_rhs, input_rhs = hs[None, :] - state_T, hu[None, :] - input_T
        term_rhs_s, term_rhs_u = hs - term_s, hu - term_u
        gains_s1 = np.repeat(K[None], N, axis=0)
        jv = np.array([_jv(gains_s1, cov_table[min(J, len(cov_table) - 1)], system.A, system.B, Q, R, S, Wx)
                       for J in range(length + 1)])
        offs = slopes = offu = slopeu = np.zeros(0)
    else:
        for src, b in [(srcs, hs), (srcu, hu)]:
            for i, bi in zip(src, b):
                if bi <= 0:
                    raise InputError(f"constraints[{int(i)}].b", "the linearised tightening (3.10)/(3.13) needs a "
                                     "bound > 0 (the origin inside the constraint set)")
        offs, slopes = _linear_forms(hs, ps, tightening, epsilon)
        offu, slopeu = _linear_forms(hu, pu, tightening, epsilon)
        gains_s1 = _riccati_gains(system.A, system.B, Q, R, S, N)
        Xs1 = [np.zeros((n, n))]
        for Kk in gains_s1:
            Acl = system.A + system.B @ Kk
            Xs1.append(Acl @ Xs1[-1] @ Acl.T + Wx)
        if np.linalg.eigvalsh(Xbar - Xs1[-1]).min() < -1e-9 * max(1.0, np.abs(Xbar).max()):
            raise InputError("terminal_noise_scale", "the reset plan's terminal covariance exceeds X_bar; "
                             "increase terminal_noise_scale")
        state_rhs = np.array([offs - slopes * np.einsum("ri,ij,rj->r", Gs, Xs1[k], Gs) for k in range(N)])
        input_rhs = np.array([offu - slopeu * np.einsum("si,ij,sj->s", Cu @ gains_s1[k], Xs1[k], Cu @ gains_s1[k])
                              for k in range(N)])
        Ubar = K @ Xbar @ K.T
        term_rhs_s = offs - slopes * np.einsum("ri,ij,rj->r", Gs, Xbar, Gs)          # (3.25a)
        term_rhs_u = offu - slopeu * np.einsum("si,ij,sj->s", Cu, Ubar, Cu)          # (3.25b), with f^2
        jv = np.array([_jv(gains_s1, np.zeros((n, n)), system.A, system.B, Q, R, S, Wx)])

    if not terminal_set:
        Xf = Polytope(np.zeros((0, n)), np.zeros(0))
    elif terminal_inputs:
        Xf = _terminal_set(Phi, K, Gs, term_rhs_s, Cu, term_rhs_u, srcs, srcu)
    else:
        Xf = _terminal_set(Phi, K, Gs, term_rhs_s, Cu[:0], term_rhs_u[:0], srcs, srcu[:0])
    if Xf.H.shape[0] and Xf.is_empty():
        raise InputError("constraints", "the tightened constraints admit no terminal set")

    return PSMPCDesign(
        variant=variant, A=system.A.copy(), B=system.B.copy(), Bw=system.Bw.copy(), W=noise.cov.copy(),
        Q=Q, R=R, N=N, tightening=tightening, epsilon=epsilon, terminal_noise_scale=scale,
        K=K, S=S, Xbar=Xbar, state_rows=Gs, state_bounds=hs, state_p=ps, state_source=srcs.astype(float),
        input_rows=Cu, input_bounds=hu, input_p=pu, input_source=srcu.astype(float),
        state_rhs=_as_table(state_rhs, len(jv) if variant == "fixed" else N, len(hs)),
        input_rhs=_as_table(input_rhs, len(jv) if variant == "fixed" else N, len(hu)),
        state_offset=offs, state_slope=slopes, input_offset=offu, input_slope=slopeu,
        terminal_H=Xf.H.copy(), terminal_h=Xf.h.copy(), jv=jv, gains_s1=gains_s1, cov_table=cov_table,
        noise=noise.to_dict(),
    )


def _as_table(values, rows: int, cols: int) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(rows, cols)


def _linear_forms(bounds, p, rule, epsilon):
    """(offset, slope) of (3.10)/(3.13) for each constraint."""
    if len(bounds) == 0:
        return np.zeros(0), np.zeros(0)
    pairs = [linearised_bound(b, f_factor(rule, pi), epsilon) for b, pi in zip(bounds, p)]
    return np.array([o for o, _ in pairs]), np.array([s for _, s in pairs])
