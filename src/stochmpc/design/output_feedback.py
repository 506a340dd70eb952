"""Offline design of output-feedback p-SMPC with constant gains, p-SMPCc (thesis §5.4.2).

Regulator: observer (5.4) x_hat+ = A x_hat + B u + L_bar (y - C x_hat) and control law (5.5)
u = u_bar + K_bar (x_hat - x_bar). The errors sigma = (e, eps) = (x - x_hat, x_hat - x_bar) obey
(5.9) with the constant Phi, Psi of (5.39), so that Sigma_{t+1} = Phi Sigma_t Phi' + Psi Omega Psi'.

Choices where the thesis is silent:

* Gains: K_bar, L_bar follow Assumption 1 (steady-state LQG of the sqrt(2)-scaled system with
  W_bar = scale W and V_bar = 2 scale V), so both output-feedback variants share them and the
  weights (5.37) exist.
* The observer starts at its stationary error covariance P (Sigma_11 = P for all t, under any
  strategy): the initial estimate is x0 and Sigma_{0|0} = diag(P, 0) covers any initial
  estimation error with covariance <= P. Then, as for state feedback, Sigma_t depends only on
  the number J of steps since the last reset: Sigma^{(J)} = Phi^J diag(P, 0) Phi'^J + sum_{i<J}
  Phi^i Psi Omega Psi' Phi'^i, and the tightening (5.13) and J_v (5.18) are tabulated in J.
* Terminal weights S, S_L solve (5.37) with equality; by Lemma 4 they then satisfy (5.17).
* Tightening ``quantile`` computes the exact quantiles (2.22) of a' delta x after J steps. That is
  a sum of independent terms: the stationary initial estimation error propagated by Phi^J, plus
  the post-reset noise. It uses the lattice convolution of :mod:`stochmpc.chance.quantile`, one
  convolution per J, with the history truncated where ||A_L^i|| falls below 1e-6.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .._checks import InputError, as_int, as_scalar, horizon_alias, weight_matrix
from ..chance.ffunc import f_factor
from ..constraints import ChanceConstraint, check_dimensions
from ..model import LinearSystem, accepts_state_space, lqr_gain, spectral_radius
from ..noise import GaussianNoise, NoiseModel
from .psmpc import PSMPCDesign, _as_table, _split_constraints, _table_length, _terminal_set


@dataclass(frozen=True, eq=False)
class OutputFeedbackDesign(PSMPCDesign):
    """p-SMPCc ingredients. Besides the fields of :class:`PSMPCDesign` (with ``cov_table`` holding
    X^{(J)} = [I I] Sigma^{(J)} [I I]'), it carries the observer gain and the sigma-covariances."""

    C: np.ndarray | None = None
    V: np.ndarray | None = None
    L: np.ndarray | None = None
    Q_L: np.ndarray | None = None
    S_L: np.ndarray | None = None
    P_estimation: np.ndarray | None = None   # stationary Sigma_11 under (W, V)
    Sigma_table: np.ndarray | None = None    # Sigma^{(J)}, shape (J+N+1, 2n, 2n)
    Sigma_bar: np.ndarray | None = None      # (5.22)
    measurement_noise: dict | None = None
    input_mode: str = "probabilistic"     # §5.4.3 option for the input constraints

    FORMAT = "stochmpc.OutputFeedbackDesign/1"
    KNOWN_VARIANTS = ("of-fixed", "of-optimised")

    def sigma_matrices(self):
        """(Phi, Psi) of (5.9) with the constant gains (5.39) (open-loop input: §5.4.3's modified Phi)."""
        return sigma_dynamics(self.A, self.B, self.Bw, self.C, self.K, self.L, self.input_mode == "open-loop")

    def theorem1(self) -> dict:
        """Theorem 2's condition (5.26)-(5.27) and its asymptotic bound (5.28), for constant gains."""
        return theorem2_certificate(self)

    def summary(self) -> str:
        cert = self.theorem1()
        return "\n".join([
            f"output-feedback p-SMPC design ({'optimised' if self.variant == 'of-optimised' else 'constant'} gains, "
            f"{self.tightening} tightening, inputs {self.input_mode}), N = {self.N}",
            f"  K_bar = {np.array2string(self.K, precision=4)}",
            f"  L_bar = {np.array2string(self.L, precision=4)}",
            f"  spectral radius of Phi (5.39) = {spectral_radius(self.sigma_matrices()[0]):.4f}",
            f"  terminal set: {self.terminal_H.shape[0]} half-spaces, inner radius {cert['sigma_bar']:.4g}",
            f"  {'Corollary 1 (5.38)' if self.variant == 'of-optimised' else 'Theorem 2 (5.26)'}: "
            f"{'holds' if cert['holds'] else 'does not hold'} "
            f"(lhs {cert['lhs']:.4g} vs min(sigma_bar^2, lambda_min(Sigma_bar)) {cert['rhs']:.4g})",
            f"  asymptotic bound (5.28) on |x_bar|^2 + tr Sigma (rho -> 1): {cert['bound']:.4g}",
        ])

    __str__ = summary


def sigma_dynamics(A, B, Bw, C, K, L, open_loop_input: bool = False):
    """Phi, Psi of (5.9): sigma+ = Phi sigma + Psi [w; v].

    With ``open_loop_input`` (§5.4.3, third option) the plant gets u = u_bar while the observer is
    driven by u_hat = u_bar + K (x_hat - x_bar); then e+ = (A - L C) e - B K eps + Bw w - L v (the
    thesis prints +B K in that block; the sign follows from e = x - x_hat).
    """
    n = A.shape[0]
    Phi = np.block([[A - L @ C, -B @ K if open_loop_input else np.zeros((n, n))], [L @ C, A + B @ K]])
    Psi = np.block([[Bw, -L], [np.zeros((n, Bw.shape[1])), L]])
    return Phi, Psi


def assumption1_gains(A, B, Bw, C, Q, R, W_bar, V_bar):
    """K_bar, L_bar: steady-state LQG gains of (sqrt2 A, sqrt2 B, sqrt2 C) (Assumption 1).

    L_bar is the one-step predictor gain, matching the observer form (5.4).
    """
    s2 = np.sqrt(2.0)
    AD, BD, CD = s2 * A, s2 * B, s2 * C
    try:
        K, _ = lqr_gain(AD, BD, Q, R)
        P = sla.solve_discrete_are(AD.T, CD.T, Bw @ W_bar @ Bw.T, V_bar)
    except (np.linalg.LinAlgError, ValueError):
        raise InputError("system.C", "no stabilising LQG gains for the sqrt(2)-scaled system of Assumption 1 "
                         "((A, C) not detectable or (A, B) not stabilisable?)") from None
    L = AD @ P @ CD.T @ np.linalg.inv(CD @ P @ CD.T + V_bar)
    return K, L


def _lyap(M, Qm):
    X = sla.solve_discrete_lyapunov(M, Qm)
    return 0.5 * (X + X.T)


@horizon_alias
@accepts_state_space
def design_psmpc_of(system: LinearSystem, noise: NoiseModel, measurement_noise: NoiseModel,
                    constraints: list[ChanceConstraint], Q, R, N: int, tightening: str = "gaussian",
                    terminal_noise_scale: float = 1.0, Q_L=None,
                    input_bounds: str = "probabilistic") -> OutputFeedbackDesign:
    """Design output-feedback p-SMPC with constant gains (p-SMPCc, §5.4.2).

    Parameters
    ----------
    system : LinearSystem
        Needs ``C`` (y = C x + v, (5.1)).
    noise, measurement_noise : NoiseModel
        w (covariance W) and v (covariance V > 0).
    constraints : list of ChanceConstraint
        (5.2)-(5.3); output constraints act on C x.
    Q, R : array_like
        Weights of (5.15); ``Q_L`` weights the estimation error in (5.16) (default Q).
    N : int
        Horizon.
    tightening : {"gaussian", "cantelli", "quantile"}
        f(p) of (5.13); ``quantile`` needs Gaussian w and v (it is then exact).
    terminal_noise_scale : float
        W_bar = scale W, V_bar = 2 scale V (>= V^D of Assumption 1), scale >= 1.
    input_bounds : {"probabilistic", "null-gain", "open-loop"}
        The three options of §5.4.3 for the input constraints:
        - ``probabilistic``: chance constraints (5.3); use a small p for near-hard bounds;
        - ``null-gain``: K_bar with H K_bar = 0 (H = the input constraint rows), so H u_t = H u_bar_t
          and the input constraints hold with probability 1; needs a gain K = N_H K' (N_H spanning
          null(H)) that stabilises sqrt(2)(A + B K) (Assumption 1);
        - ``open-loop``: u_t = u_bar_t (no feedback on the plant input), H u_bar_t <= b; needs A stable.
    """
    check_dimensions(constraints, system, noise)
    if system.C is None:
        raise InputError("system.C", "output feedback needs the output matrix C")
    N = as_int("N", N, minimum=1)
    n, m, p_out = system.n, system.m, system.C.shape[0]
    from ..noise import NoiseModel

    if not isinstance(measurement_noise, NoiseModel):
        raise InputError("measurement_noise", "must be a noise model (stochmpc.make_noise)")
    if measurement_noise.dim != p_out:
        raise InputError("measurement_noise.cov", f"must be {p_out}x{p_out} to match C")
    V = measurement_noise.cov
    if np.linalg.eigvalsh(V).min() <= 0:
        raise InputError("measurement_noise.cov", "must be positive definite (V > 0 in (5.1))")
    check_dimensions(constraints, system)
    Q = weight_matrix("Q", Q, n, definite=True)
    R = weight_matrix("R", R, m, definite=True)
    Q_L = Q if Q_L is None else weight_matrix("Q_L", Q_L, n, definite=True)
    scale = as_scalar("terminal_noise_scale", terminal_noise_scale)
    if scale < 1:
        raise InputError("terminal_noise_scale", f"must be >= 1, got {scale:g}")
    if tightening not in ("gaussian", "cantelli", "quantile"):
        raise InputError("tightening", f"unknown rule {tightening!r}; one of gaussian, cantelli, quantile")
    gaussian_laws = isinstance(noise, GaussianNoise) and isinstance(measurement_noise, GaussianNoise)
    rule = "gaussian" if (tightening == "quantile" and gaussian_laws) else tightening   # exact in closed form
    if input_bounds not in ("probabilistic", "null-gain", "open-loop"):
        raise InputError("input_bounds", f"unknown option {input_bounds!r}; one of probabilistic, null-gain, open-loop")
    system.require_stabilisable()

    A, B, Bw, C = system.A, system.B, system.Bw, system.C
    W_bar, V_bar = scale * noise.cov, 2.0 * scale * V
    K, L = assumption1_gains(A, B, Bw, C, Q, R, W_bar, V_bar)
    H_in = np.array([c.a for c in constraints if c.kind == "input"]).reshape(-1, m)
    if input_bounds == "null-gain":
        K = _null_gain(A, B, Q, R, H_in)
    if input_bounds == "open-loop" and spectral_radius(A) >= 1:
        raise InputError("input_bounds", f"the open-loop option (u = u_bar) needs A stable (spectral radius "
                         f"{spectral_radius(A):.4g})")
    open_loop = input_bounds == "open-loop"
    Phi, Psi = sigma_dynamics(A, B, Bw, C, K, L, open_loop)
    if spectral_radius(Phi) >= 1:
        raise InputError("system.C", "the error system (5.9) is not stable with the Assumption 1 gains")
    Omega = sla.block_diag(noise.cov, V)
    Omega_bar = sla.block_diag(W_bar, V_bar)
    AL, AK = A - L @ C, A + B @ K
    P_est = _lyap(AL, Bw @ noise.cov @ Bw.T + L @ V @ L.T)                     # Sigma_11 fixed point
    Sigma_bar = _lyap(Phi, Psi @ Omega_bar @ Psi.T)                             # (5.22)
    # terminal weights (5.37), which imply (5.17) (Lemma 4)
    Qbar = Q if open_loop else Q + K.T @ R @ K       # with u = u_bar the input has no variance term
    S, S_L = _terminal_weights(AK, AL, B, C, K, L, Qbar, Q_L, open_loop)

    length = _table_length(Phi, N)
    Sig = np.zeros((length + N + 1, 2 * n, 2 * n))
    Sig[0][:n, :n] = P_est
    Wsig = Psi @ Omega @ Psi.T
    for J in range(length + N):
        Sig[J + 1] = Phi @ Sig[J] @ Phi.T + Wsig                                  # (5.39)
    II = np.hstack([np.eye(n), np.eye(n)])
    X_table = np.einsum("ij,tjk,lk->til", II, Sig, II)                          # (5.11)
    S22 = Sig[:, n:, n:]

    (Gs, hs, ps, srcs), (Cu, hu, pu, srcu) = _split_constraints(system, constraints)
    Ku = np.zeros_like(K) if open_loop else K          # the plant input's feedback gain
    Xbar = II @ Sigma_bar @ II.T                                                 # (5.24)
    Ubar = Ku @ Sigma_bar[n:, n:] @ Ku.T
    if rule == "quantile":
        # sigma-space rows: a' delta x = [a; a]' sigma (5.11), c' delta u = [0; K' c]' sigma (5.12)
        laws = (noise, measurement_noise, noise.scaled(scale), measurement_noise.scaled(2.0 * scale))
        T_s, term_s = _quantile_tables(np.hstack([Gs, Gs]), ps, Phi, Psi, AL, Bw, L, laws, length)
        T_u, term_u = _quantile_tables(np.hstack([np.zeros_like(Cu @ Ku), Cu @ Ku]), pu, Phi, Psi, AL, Bw, L,
                                       laws, length)
    else:
        fs = np.array([f_factor(rule, p) for p in ps])
        fu = np.array([f_factor(rule, p) for p in pu])
        var_s = np.einsum("ri,tij,rj->tr", Gs, X_table[: length + 1], Gs)
        var_u = np.einsum("si,tij,sj->ts", Cu @ Ku, S22[: length + 1], Cu @ Ku)      # (5.12)
        T_s = np.maximum.accumulate(fs * np.sqrt(np.maximum(var_s, 0)), axis=0)      # (5.13)
        T_u = np.maximum.accumulate(fu * np.sqrt(np.maximum(var_u, 0)), axis=0)
        term_s = fs * np.sqrt(np.einsum("ri,ij,rj->r", Gs, Xbar, Gs))                 # (5.23a)
        term_u = fu * np.sqrt(np.einsum("si,ij,sj->s", Cu, Ubar, Cu))                 # (5.23b)
    term_s, term_u = np.maximum(term_s, T_s[-1]), np.maximum(term_u, T_u[-1])
    Xf = _terminal_set(AK, K, Gs, hs - term_s, Cu, hu - term_u, srcs, srcu)

    Q_T = sla.block_diag(Q_L, Qbar)
    S_T = sla.block_diag(S_L, S)
    jv = np.array([sum(np.trace(Q_T @ Sig[min(J + k, len(Sig) - 1)]) for k in range(N))
                   + np.trace(S_T @ Sig[min(J + N, len(Sig) - 1)]) for J in range(length + 1)])   # (5.18)

    return OutputFeedbackDesign(
        variant="of-fixed", A=A.copy(), B=B.copy(), Bw=Bw.copy(), W=noise.cov.copy(), Q=Q, R=R, N=N,
        tightening=tightening, epsilon=0.0, terminal_noise_scale=scale, K=K, S=S, Xbar=Xbar,
        state_rows=Gs, state_bounds=hs, state_p=ps, state_source=srcs.astype(float),
        input_rows=Cu, input_bounds=hu, input_p=pu, input_source=srcu.astype(float),
        state_rhs=_as_table(hs[None, :] - T_s, length + 1, len(hs)),
        input_rhs=_as_table(hu[None, :] - T_u, length + 1, len(hu)),
        state_offset=np.zeros(0), state_slope=np.zeros(0), input_offset=np.zeros(0), input_slope=np.zeros(0),
        terminal_H=Xf.H.copy(), terminal_h=Xf.h.copy(), jv=jv, gains_s1=np.repeat(K[None], N, axis=0),
        cov_table=X_table, noise=noise.to_dict(),
        C=C.copy(), V=V.copy(), L=L, Q_L=Q_L, S_L=S_L, P_estimation=P_est, Sigma_table=Sig, Sigma_bar=Sigma_bar,
        measurement_noise=measurement_noise.to_dict(), input_mode=input_bounds)


def _quantile_tables(rows, ps, Phi, Psi, AL, Bw, L, laws, length):
    """Exact quantile tightenings (2.22) of r' sigma_J after J = 0..length steps since a reset, and at W_bar.

    sigma_0 = (e_0, 0) with e_0 = sum_{i>=0} AL^i (Bw w_{-i-1} - L v_{-i-1}) (stationary observer), so
    r' sigma_J = sum_i r' Phi^J [AL^i [Bw, -L]; 0] xi_{-i-1} + sum_{i<J} r' Phi^{J-1-i} Psi xi_i, with
    xi = (w, v) independent over time. Returns (table (length+1, rows), terminal (rows,)).
    """
    from ..chance.quantile import sum_quantile

    w_law, v_law, w_bar, v_bar = laws
    n, nw = AL.shape[0], Bw.shape[1]
    E0 = np.hstack([Bw, -L])
    T = np.zeros((length + 1, len(rows)))
    term = np.zeros(len(rows))

    def terms_of(coef_rows, wl, vl):
        out = []
        for c in coef_rows:
            out += wl.projection_terms(c[:nw]) + vl.projection_terms(c[nw:])
        return out

    AL_pows = [np.eye(n)]
    for _ in range(length - 1):
        AL_pows.append(AL @ AL_pows[-1])
    for j, (r, p) in enumerate(zip(rows, ps)):
        level = 1.0 - p
        PhiJ_r = r.copy()                   # r' Phi^J, built up over J
        post = []                           # coefficient rows of the post-reset noise
        for J in range(length + 1):
            g = PhiJ_r[:n]                  # weight of e_0 in r' sigma_J
            history = [E0.T @ (Ai.T @ g) for Ai in AL_pows]
            T[J, j] = sum_quantile(terms_of(history + post, w_law, v_law), level, 2**14).value
            post = [Psi.T @ PhiJ_r] + post   # the noise entering at the newest step
            PhiJ_r = Phi.T @ PhiJ_r
        # stationary sigma under (W_bar, V_bar): sum_{i>=0} Phi^i Psi xi_i (e_0 part has decayed)
        stat = []
        v_row = r.copy()
        for _ in range(2 * length):
            stat.append(Psi.T @ v_row)
            v_row = Phi.T @ v_row
        term[j] = sum_quantile(terms_of(stat, w_bar, v_bar), level, 2**14).value
    return np.maximum.accumulate(T, axis=0), term


def _null_gain(A, B, Q, R, H):
    """K = N_H K' with H K = 0 and sqrt(2)(A + B K) stable (§5.4.3, second option, with Assumption 1)."""
    if H.shape[0] == 0:
        raise InputError("input_bounds", "null-gain needs input constraints (their rows are H)")
    N_H = sla.null_space(H)
    n = A.shape[0]
    if N_H.shape[1] == 0:
        K = np.zeros((B.shape[1], n))
    else:
        BN = B @ N_H
        try:
            Kr, _ = lqr_gain(np.sqrt(2) * A, np.sqrt(2) * BN, Q, N_H.T @ R @ N_H)
        except (np.linalg.LinAlgError, ValueError):
            Kr = None
        K = None if Kr is None else N_H @ Kr
    if K is None or spectral_radius(np.sqrt(2) * (A + B @ K)) >= 1:
        raise InputError("input_bounds", "null-gain needs a gain K with H K = 0 that stabilises sqrt(2)(A + B K); "
                         "with these input constraints none exists (use 'probabilistic' with a small p)")
    return K


def _terminal_weights(AK, AL, B, C, K, L, Qbar, Q_L, open_loop: bool):
    """S, S_L with Q_bar_T - S_T + Phi' S_T Phi <= 0, S_T = diag(S_L, S), (5.17).

    Closed-loop input: the Lyapunov equalities (5.37) with the sqrt(2)-scaled matrices, which imply
    (5.17) by Lemma 4. Open-loop input (§5.4.3): Phi couples both ways, and the Lemma 4 route is
    too conservative, so (5.17) is solved directly as an LMI in (S_L, S), minimising tr S_T.
    """
    if not open_loop:
        S = _lyap(np.sqrt(2) * AK.T, Qbar)
        return S, _lyap(np.sqrt(2) * AL.T, Q_L + 2 * C.T @ L.T @ S @ L @ C)
    import cvxpy as cp

    n = AK.shape[0]
    Phi = np.block([[AL, -B @ K], [L @ C, AK]])
    SL, S = cp.Variable((n, n), symmetric=True), cp.Variable((n, n), symmetric=True)
    ST = cp.bmat([[SL, np.zeros((n, n))], [np.zeros((n, n)), S]])
    QT = sla.block_diag(Q_L, Qbar)
    M = ST - QT - Phi.T @ ST @ Phi
    margin = 1e-6 * max(1.0, float(np.trace(QT)))     # strict, so that solver tolerance cannot break (5.17)
    prob = cp.Problem(cp.Minimize(cp.trace(SL) + cp.trace(S)),
                      [0.5 * (M + M.T) >> margin * np.eye(2 * n), SL >> 0, S >> 0])
    import warnings

    try:
        with warnings.catch_warnings():     # an inaccurate solution is refused below: cvxpy's warning adds nothing
            warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
            prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        prob = None
    if prob is None or prob.status != cp.OPTIMAL:
        raise InputError("input_bounds", "the open-loop option admits no block-diagonal terminal weights "
                         "satisfying (5.17) with these gains")
    return 0.5 * (S.value + S.value.T), 0.5 * (SL.value + SL.value.T)


def theorem2_certificate(design) -> dict:
    """(5.26)-(5.28): (N + beta/alpha)/alpha tr(S_T Psi Omega Psi') < rho min(sigma_bar^2, l_min(Sigma_bar)).

    alpha = min(l_min(Q), tr(Q^{-1} + Q_L^{-1})^{-1}), beta = max(l_max(S), tr(S_T)) (5.27); as rho -> 1
    the asymptotic bound of (5.28) on |x_bar|^2 + tr Sigma is (N + beta/alpha) omega / alpha.
    """
    Phi, Psi = design.sigma_matrices()
    # Corollary 1 (5.38) for the optimised variant: Omega^D = diag(W, V^D) and Sigma_bar^D
    Omega = sla.block_diag(design.W, (2.0 if design.variant == "of-optimised" else 1.0) * design.V)
    S_T = sla.block_diag(design.S_L, design.S)
    alpha = min(float(np.linalg.eigvalsh(design.Q).min()),
                1.0 / float(np.trace(np.linalg.inv(design.Q) + np.linalg.inv(design.Q_L))))
    beta = max(float(np.linalg.eigvalsh(design.S).max()), float(np.trace(S_T)))
    omega = float(np.trace(S_T @ Psi @ Omega @ Psi.T))
    norms = np.linalg.norm(design.terminal_H, axis=1)
    sigma_bar = float(np.min(design.terminal_h / norms)) if len(norms) else np.inf
    rhs = min(sigma_bar**2, float(np.linalg.eigvalsh(design.Sigma_bar).min()))
    lhs = (design.N + beta / alpha) / alpha * omega
    return {"holds": bool(lhs < rhs), "lhs": lhs, "rhs": rhs, "rho_min": lhs / rhs if rhs > 0 else None,
            "sigma_bar": sigma_bar, "alpha": alpha, "beta": beta, "omega": omega, "bound": lhs / 1.0}


def sigma_d_step(A, B, Bw, C, K, L, W, V, S11, S22):
    """One step of the block-diagonal bound (5.29) (written as (5.58)-(5.59)); Lemma 3-I: it dominates (5.10)."""
    AL, AK = A - L @ C, A + B @ K
    S11n = 2 * AL @ S11 @ AL.T + Bw @ W @ Bw.T + 2 * L @ V @ L.T
    S22n = 2 * AK @ S22 @ AK.T + 2 * L @ C @ S11 @ C.T @ L.T + 2 * L @ V @ L.T
    return S11n, S22n


@horizon_alias
@accepts_state_space
def design_psmpc_of_lmi(system: LinearSystem, noise: NoiseModel, measurement_noise: NoiseModel,
                        constraints: list[ChanceConstraint], Q, R, N: int, tightening: str = "gaussian",
                        epsilon: float = 0.2, terminal_noise_scale: float = 1.0, Q_L=None) -> OutputFeedbackDesign:
    """Offline part of output-feedback p-SMPC with optimised gains, p-SMPCl (§5.4.1, §5.6).

    Assumption 1 gains, the block-diagonal terminal bound Sigma_bar^D of (5.33), the terminal set of
    (5.35) (linear forms with alpha_x = alpha_u = ``epsilon``), the weights (5.37), and the initial
    estimation-error bound P^D: the fixed point of (5.29a) with L_bar, which dominates the stationary
    estimation-error covariance (Lemma 3).
    """
    if tightening not in ("gaussian", "cantelli"):
        raise InputError("tightening", "the optimised-gain variant (psmpc-of) linearises f(p)^2 b'Xb and needs "
                         "'gaussian' or 'cantelli'")
    epsilon = as_scalar("epsilon", epsilon)
    if not 0 < epsilon <= 1:
        raise InputError("epsilon", f"must lie in (0, 1], got {epsilon:g}")
    d = design_psmpc_of(system, noise, measurement_noise, constraints, Q, R, N, tightening=tightening,
                        terminal_noise_scale=terminal_noise_scale, Q_L=Q_L)
    n = d.n
    s2 = np.sqrt(2.0)
    AD, BD, CD, VD = s2 * d.A, s2 * d.B, s2 * d.C, 2.0 * d.V
    W_bar, V_bar = d.terminal_noise_scale * d.W, 2.0 * d.terminal_noise_scale * d.V
    Phi_D = np.block([[AD - d.L @ CD, np.zeros((n, n))], [d.L @ CD, AD + BD @ d.K]])
    _, Psi = sigma_dynamics(d.A, d.B, d.Bw, d.C, d.K, d.L)
    Sigma_bar_D = _lyap(Phi_D, Psi @ sla.block_diag(W_bar, V_bar) @ Psi.T)                    # (5.33)
    S11_bar, S22_bar = Sigma_bar_D[:n, :n], Sigma_bar_D[n:, n:]
    P_D = _lyap(AD - d.L @ CD, d.Bw @ d.W @ d.Bw.T + d.L @ VD @ d.L.T)                        # (5.29a) fixed point
    offs, slopes = _linear_forms_checked(d.state_bounds, d.state_p, d.state_source, tightening, epsilon)
    offu, slopeu = _linear_forms_checked(d.input_bounds, d.input_p, d.input_source, tightening, epsilon)
    XbarD, UbarD = S11_bar + S22_bar, d.K @ S22_bar @ d.K.T
    term_s = offs - slopes * np.einsum("ri,ij,rj->r", d.state_rows, XbarD, d.state_rows)                # (5.35a)
    term_u = offu - slopeu * np.einsum("si,ij,sj->s", d.input_rows, UbarD, d.input_rows)               # (5.35b)
    Xf = _terminal_set(d.A + d.B @ d.K, d.K, d.state_rows, term_s, d.input_rows, term_u,
                       d.state_source, d.input_source)
    state_rhs0 = offs - slopes * np.einsum("ri,ij,rj->r", d.state_rows, P_D, d.state_rows)  # k = 0 of a reset
    import dataclasses

    return dataclasses.replace(
        d, variant="of-optimised", epsilon=epsilon, Xbar=XbarD,
        state_offset=offs, state_slope=slopes, input_offset=offu, input_slope=slopeu,
        terminal_H=Xf.H.copy(), terminal_h=Xf.h.copy(), Sigma_bar=Sigma_bar_D, P_estimation=P_D,
        state_rhs=_as_table(np.repeat(state_rhs0[None], N, axis=0), N, len(offs)),
        input_rhs=_as_table(np.repeat(offu[None], N, axis=0), N, len(offu)),
        jv=np.zeros(1), cov_table=np.zeros((1, n, n)), Sigma_table=np.zeros((1, 2 * n, 2 * n)))


def _linear_forms_checked(bounds, p, sources, rule, epsilon):
    from ..chance.tightening import linearised_bound

    if len(bounds) == 0:
        return np.zeros(0), np.zeros(0)
    pairs = []
    for b, pi, src in zip(bounds, p, sources):
        if b <= 0:
            raise InputError(f"constraints[{int(src)}].b", "the linearised tightening (5.32) needs a bound > 0")
        pairs.append(linearised_bound(b, f_factor(rule, pi), epsilon))
    return np.array([o for o, _ in pairs]), np.array([s for _, s in pairs])


def sigma_d_recursion(design, xbar0, S11, S22, ubar, gains_K, gains_L):
    """The bound recursion (5.29) along a plan: x_bar_k, Sigma^D_11,k, Sigma^D_22,k for k = 0..N."""
    s2 = np.sqrt(2.0)
    AD, BD, CD, VD = s2 * design.A, s2 * design.B, s2 * design.C, 2.0 * design.V
    Wx = design.Bw @ design.W @ design.Bw.T
    xs, S11s, S22s = [xbar0], [S11], [S22]
    for k in range(len(ubar)):
        K, L = gains_K[k], gains_L[k]
        AL, AK = AD - L @ CD, AD + BD @ K
        S11n = AL @ S11s[-1] @ AL.T + Wx + L @ VD @ L.T                                          # (5.29a)
        S22n = AK @ S22s[-1] @ AK.T + L @ CD @ S11s[-1] @ CD.T @ L.T + L @ VD @ L.T              # (5.29b)
        xs.append(design.A @ xs[-1] + design.B @ ubar[k])
        S11s.append(0.5 * (S11n + S11n.T))
        S22s.append(0.5 * (S22n + S22n.T))
    return np.array(xs), np.array(S11s), np.array(S22s)
