"""Offline part of the two tube methods of §4.1: t-SMPC (§4.1.1) and av-SMPC (§4.1.2).

Both use the fixed-gain policy (4.2), u_{t+i} = v_{t+i} + K x_{t+i} with x_bar_t = x_t, bounded
noise |w_l| <= b_l and a tightening of each state row g' x <= h along the prediction.

**t-SMPC**, after Kouvaritakis, Cannon, Rakovic and Cheng (Automatica 46, 2010; thesis ref. [77]).
The tightening of prediction step i is (4.4)

    beta_1 = q_1(1 - p),   beta_i = beta_{i-1} + max_{w in W} g' Phi^{i-1} Bw w   (i >= 2),

i.e. probabilistic in the last disturbance and worst-case in the i-1 before it. This is the
smallest sequence with beta_1 = q_1 for which the shifted plan stays feasible for every w in W
(the recursive-feasibility argument of [77]); beta_i >= q_i(1 - p) holds because the quantile of
a sum is at most the quantile of one term plus the maxima of the others. The terminal set is the
dual-mode set (4.5): rows g' Phi^l x <= h - beta_{N+l} for l = 1..N_hat, and for l > N_hat the
limit beta_bar = lim beta_i. We impose the tail as Phi^{N_hat+1} x in T, T a robust invariant set
of z+ = Phi z + Phi^{N+N_hat+1} Bw w inside {g' z <= h - beta_bar}: with (4.5)'s tail alone the
shifted terminal state would lose the margin of the last disturbance, and this is the smallest
change that keeps (4.5) invariant. The cost (4.6) is the infinite-horizon expectation: with v = 0
after N it is the nominal cost with terminal weight P, Phi' P Phi - P = -(Q + K'RK), plus a constant.

**av-SMPC**, after Korda, Gondhalekar, Oldewurtel and Jones (CDC 2011, ref. [75]; TAC 2014,
ref. [76]). Only the first predicted state carries the chance constraint, at a level beta_t
that the violations so far allow (4.7); the rest of the prediction keeps the state in the
stochastic control-invariant set S (robust margins as above, at the floor level alpha). The
generalisation of [76] is offered as: a loss (``indicator``: counts violations; ``hinge``:
max(g'x - h, 0), an expected-value constraint), a forgetting factor gamma in the running
average, a cap xi_bar and a floor alpha on the one-step level, and at most n_s relaxed steps
r_t (the steps whose violation the budget already affords, so their rows are dropped).

Departures: [75]/[76] optimise affine disturbance feedback; we keep the fixed gain K of (4.2)
(a special case of it), which makes the on-line problem a QP whose only changing data are
vectors. Input constraints are imposed robustly (hard, as [76] allows) or, with
``inputs="ignore"``, left out as in the thesis' §4.1 ("the input is left unconstrained").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .._checks import InputError, as_flag, as_gain, as_int, as_scalar, horizon_alias, weight_matrix
from ..chance.quantile import LatticeSum
from ..chance.tightening import quantile_terms, tightening
from ..constraints import ChanceConstraint, check_dimensions
from ..model import LinearSystem, accepts_state_space, lqr_gain, lyapunov_cost, spectral_radius
from ..noise import NoiseModel, NormalLaw
from ..sets import EmptyTerminalSet, Polytope, maximal_robust_positive_invariant
from .io import PersistentDesign
from .robust import disturbance_bounds

RULES = ("quantile", "gaussian", "cantelli", "worst-case")
INPUT_MODES = ("robust", "chance", "ignore")
LOSSES = ("indicator", "hinge")
BUDGET_GRID = 101
MARGIN_TOL = 1e-12
MAX_TAIL = 100_000


@dataclass(frozen=True, eq=False)
class TubeDesign(PersistentDesign):
    """t-SMPC ingredients (§4.1.1): tightenings beta_i (4.4), dual-mode terminal set (4.5), weight P of (4.6).

    Attributes
    ----------
    state_tau : (r,) one-step tightening q_1(1 - p) of each state row (the level is ``state_p``).
    state_margin : (N+1, r) robust part of (4.4): row i holds sum_{l=1}^{i-1} max_w g' Phi^l Bw w.
        The tightening of step i is state_tau + state_margin[i].
    input_beta : (N, s) worst-case tightening of each input row at steps 0..N-1 (zero at step 0).
    """

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: int
    K: np.ndarray
    P: np.ndarray
    w_bounds: np.ndarray
    tightening: str
    inputs: str
    terminal_horizon: int
    state_rows: np.ndarray
    state_bounds: np.ndarray
    state_p: np.ndarray
    state_tau: np.ndarray
    state_margin: np.ndarray
    state_beta_bar: np.ndarray
    state_source: np.ndarray
    input_rows: np.ndarray
    input_bounds: np.ndarray
    input_beta: np.ndarray
    input_source: np.ndarray
    terminal_H: np.ndarray
    terminal_h: np.ndarray

    FORMAT = "stochmpc.TubeDesign/1"
    SCALAR_FIELDS = ("N", "tightening", "inputs", "terminal_horizon")
    ROW_FIELDS = {"state_rows": "n", "input_rows": "m", "terminal_H": "n"}

    @classmethod
    def _fix_shapes(cls, kwargs: dict) -> None:
        super()._fix_shapes(kwargs)
        kwargs["state_margin"] = kwargs["state_margin"].reshape(kwargs["N"] + 1, -1)
        kwargs["input_beta"] = kwargs["input_beta"].reshape(kwargs["N"], -1)

    def beta(self) -> np.ndarray:
        """(N+1, r) tightenings beta_i of (4.4) for i = 0..N (row 0 unused, zero)."""
        out = self.state_tau[None, :] + self.state_margin
        out[0] = 0.0
        return out

    def summary(self) -> str:
        b = self.beta()
        return (f"t-SMPC design (§4.1.1, [77]), N = {self.N}, {self.tightening} q_1; beta_1..beta_N of row 0: "
                f"{np.array2string(b[1:, 0], precision=4) if b.shape[1] else '[]'}, beta_bar "
                f"{np.array2string(self.state_beta_bar, precision=4)}; inputs {self.inputs}; terminal set (4.5) "
                f"with N_hat = {self.terminal_horizon}, {len(self.terminal_h)} half-spaces")

    __str__ = summary


@dataclass(frozen=True, eq=False)
class AverageViolationDesign(TubeDesign):
    """av-SMPC ingredients (§4.1.2): the t-SMPC tube at the floor level plus the one-step budget table.

    ``state_tau`` is the one-step tightening at the floor level ``floor`` (the set S); ``budget_tau[j]``
    is the one-step tightening at level ``budget_grid[j]`` (4.7), conservative between grid points.
    """

    loss: str = "indicator"
    target: np.ndarray = None
    floor: np.ndarray = None
    cap: float = 1.0
    forgetting: float = 1.0
    max_relaxed: int = 0
    budget_grid: np.ndarray = None
    budget_tau: np.ndarray = None

    FORMAT = "stochmpc.AverageViolationDesign/1"
    SCALAR_FIELDS = ("N", "tightening", "inputs", "terminal_horizon", "loss", "cap", "forgetting", "max_relaxed")

    @classmethod
    def _fix_shapes(cls, kwargs: dict) -> None:
        super()._fix_shapes(kwargs)
        kwargs["budget_tau"] = kwargs["budget_tau"].reshape(len(kwargs["budget_grid"]), -1)

    def summary(self) -> str:
        return (f"av-SMPC design (§4.1.2, [75, 76]), N = {self.N}, {self.loss} loss, target "
                f"{np.array2string(self.target, precision=3)}, floor {np.array2string(self.floor, precision=3)}, "
                f"cap {self.cap:g}, forgetting {self.forgetting:g}, at most {self.max_relaxed} relaxed steps; "
                f"inputs {self.inputs}; terminal set with {len(self.terminal_h)} half-spaces")

    __str__ = summary


# ---------------------------------------------------------------------------------------------- helpers
def _support_W(rows: np.ndarray, wb: np.ndarray) -> np.ndarray:
    """max_{|w| <= wb} rows @ w, row by row."""
    return np.abs(rows) @ wb


def _margins(rows: np.ndarray, Phi: np.ndarray, Bw: np.ndarray, wb: np.ndarray, first: int, count: int):
    """margin[i] = sum_{l=first}^{i-1} max_w rows Phi^l Bw w for i = 0..count, and the limit i -> inf."""
    r = rows.shape[0]
    out = np.zeros((count + 1, r))
    M = rows @ np.linalg.matrix_power(Phi, first)
    acc = np.zeros(r)
    for i in range(first + 1, count + 1):
        acc = acc + _support_W(M @ Bw, wb)
        out[i] = acc
        M = M @ Phi
    total, l = acc.copy(), count
    while r and l < MAX_TAIL:
        inc = _support_W(M @ Bw, wb)
        total += inc
        M = M @ Phi
        l += 1
        if inc.max() <= MARGIN_TOL * max(1.0, total.max()):
            break
    return out, total


def one_step_tightening(rule: str, row: np.ndarray, Bw: np.ndarray, noise: NoiseModel, level: float) -> float:
    """q_1(1 - level) of row' Bw w, by (2.22), (2.23) or (2.28); level in (0, 1)."""
    return float(tightening(rule, row, Bw, noise, level))


def levels_tightening(rule: str, row: np.ndarray, Bw: np.ndarray, noise: NoiseModel,
                      levels: np.ndarray) -> np.ndarray:
    """q_1(1 - level) of row' Bw w for many levels; the quantile rule builds its lattice (2.22) once."""
    if rule != "quantile":
        return np.array([one_step_tightening(rule, row, Bw, noise, lv) for lv in levels])
    terms = quantile_terms(row, Bw, noise)
    if not terms or all(isinstance(law, NormalLaw) for _, law in terms):
        return np.array([one_step_tightening(rule, row, Bw, noise, lv) for lv in levels])
    lattice = LatticeSum(terms)
    lattice.add(terms)
    return np.array([lattice.quantile(1.0 - lv).value for lv in levels])


def expected_excess_tightening(row: np.ndarray, Bw: np.ndarray, noise: NoiseModel, levels: np.ndarray,
                               points: int = 2**14) -> np.ndarray:
    """tau(beta) with E[max(e - tau, 0)] = beta for e = row' Bw w: the hinge-loss one-step tightening of [76].

    The law of e is put on a lattice (as for (2.22)); the result is shifted up by the lattice's
    conservative half-cell per term, so E[max(e - tau, 0)] <= beta holds.
    """
    terms = quantile_terms(row, Bw, noise)
    if not terms:
        return np.zeros(len(levels))
    lattice = LatticeSum(terms, points)
    lattice.add(terms)
    x, cdf = lattice.cdf_on_lattice()
    mass = np.diff(np.concatenate([[0.0], cdf]))
    # excess(tau) at the lattice points, decreasing in tau
    tail_mass = np.cumsum(mass[::-1])[::-1]
    tail_first = np.cumsum((x * mass)[::-1])[::-1]
    excess = tail_first - x * tail_mass
    slack = 0.5 * lattice.n_terms * lattice.h
    out = []
    for beta in levels:
        idx = int(np.searchsorted(-excess, -beta, side="left"))   # first x with excess <= beta
        out.append(x[min(idx, x.size - 1)] + slack)
    return np.array(out)


def _chance_input_margins(rule, rows, p, Phi, Bw, noise, wb, count) -> np.ndarray:
    """margin[k] = q_k(1 - p) of rows e_k, e_k = sum_{j<k} Phi^{k-1-j} Bw w_j (k = 0..count; 0 at k = 0)."""
    out = np.zeros((count + 1, rows.shape[0]))
    if rows.shape[0] == 0:
        return out
    blocks = []
    for k in range(1, count + 1):
        blocks = [Phi @ b for b in blocks] + [Bw]
        E_k = np.hstack(blocks)
        if rule == "worst-case":
            out[k] = np.abs(rows @ E_k) @ np.tile(wb, k)
        else:
            out[k] = [tightening(rule, r, E_k, noise, pi) for r, pi in zip(rows, p)]
    return np.maximum.accumulate(out, axis=0)


def _terminal_set(Phi, Bw, wb, N, L, rows, rhs_bounds, tau, margin_of):
    """(4.5) with the robust tail: rows Phi^l for l in 'steps', then Phi^{L+1} x in T."""
    n = Phi.shape[0]
    H_parts, h_parts = [], []
    for kind_rows, bounds, steps, t, margins in zip(rows, rhs_bounds, (range(1, L + 1), range(0, L + 1)), tau,
                                                    margin_of):
        if kind_rows.shape[0] == 0:
            continue
        for l in steps:
            H_parts.append(kind_rows @ np.linalg.matrix_power(Phi, l))
            h_parts.append(bounds - t - margins(N + l))
    tail_rows = np.vstack([r for r in rows if r.shape[0]]) if any(r.shape[0] for r in rows) else np.zeros((0, n))
    if tail_rows.shape[0] == 0:
        return Polytope(np.zeros((0, n)), np.zeros(0))
    tail_rhs = np.concatenate([b - t - margins(None) for b, t, margins, r in zip(rhs_bounds, tau, margin_of, rows)
                               if r.shape[0]])
    PhiL = np.linalg.matrix_power(Phi, L + 1)
    T = maximal_robust_positive_invariant(Phi, Polytope(tail_rows, tail_rhs),
                                          np.linalg.matrix_power(Phi, N + L + 1) @ Bw, wb)
    H_parts.append(T.H @ PhiL)
    h_parts.append(T.h)
    Xf = Polytope(np.vstack(H_parts), np.concatenate(h_parts))
    if Xf.is_empty():
        raise EmptyTerminalSet("terminal_set", "empty")
    return Xf.remove_redundancy()


def _validate_common(system, noise, constraints, Q, R, N, rule, inputs, terminal_horizon):
    N = as_int("N", N, minimum=1)
    L = as_int("terminal_horizon", terminal_horizon, minimum=0)
    check_dimensions(constraints, system, noise)
    Q = weight_matrix("Q", Q, system.n, definite=False)
    R = weight_matrix("R", R, system.m, definite=True)
    if rule not in RULES:
        raise InputError("tightening", f"unknown rule {rule!r}; one of {', '.join(RULES)}")
    if inputs not in INPUT_MODES:
        raise InputError("inputs", f"unknown mode {inputs!r}; one of {', '.join(INPUT_MODES)}")
    system.require_stabilisable()
    return N, L, Q, R


def _tube_core(system, noise, constraints, Q, R, N, rule, inputs, L, bound, tau_of, terminal=True, gain_R=None,
               K=None):
    """Everything t-SMPC and av-SMPC share; ``tau_of(i, g, p)`` is the one-step tightening of state row i."""
    terminal = as_flag("terminal", terminal)
    if K is None:
        R_K = R if gain_R is None else weight_matrix("gain_R", gain_R, system.m, definite=True)
        try:
            K, _ = lqr_gain(system.A, system.B, Q, R_K)
        except (np.linalg.LinAlgError, ValueError):
            raise InputError("Q", "the LQ problem has no stabilising solution ((Q, A) not detectable?)") from None
    K = as_gain("K", K, system.m, system.n)
    Phi = system.A + system.B @ K
    if spectral_radius(Phi) >= 1:
        raise InputError("K", f"A + B K is not stable (spectral radius {spectral_radius(Phi):.4g})")
    P = lyapunov_cost(Phi, Q + K.T @ R @ K)                  # (4.6) with v = 0 after N
    wb = disturbance_bounds(noise, bound)
    if rule == "worst-case":
        def tau_of(i, g, p):          # noqa: F811 - worst case over the stated box, not the noise's support
            return float(np.abs(g @ system.Bw) @ wb)
    state = [(c.on_state(system), c.b, c.p) for c in constraints if c.kind != "input"]
    srcs = np.array([i for i, c in enumerate(constraints) if c.kind != "input"], dtype=float)
    srcu = np.array([i for i, c in enumerate(constraints) if c.kind == "input"], dtype=float)
    if not state:
        raise InputError("constraints", "t-SMPC and av-SMPC need at least one state or output chance constraint")
    Gs = np.array([g for g, _, _ in state])
    hs = np.array([b for _, b, _ in state])
    ps = np.array([p for _, _, p in state])
    tau = np.array([tau_of(i, g, p) for i, (g, p) in enumerate(zip(Gs, ps))])
    count = N + L
    margin, beta_tail = _margins(Gs, Phi, system.Bw, wb, 1, count)
    if inputs in ("robust", "chance"):
        Cu = np.array([c.a for c in constraints if c.kind == "input"]).reshape(-1, system.m)
        hu = np.array([c.b for c in constraints if c.kind == "input"])
    else:
        Cu, hu, srcu = np.zeros((0, system.m)), np.zeros(0), np.zeros(0)
    umargin, ubeta_tail = _margins(Cu @ K, Phi, system.Bw, wb, 0, count)
    if inputs == "chance":
        # chance constraints on the inputs, tightened by the pure quantile q_k(1 - p^u) of c'K e_k (2.20),
        # as p-SMPC does: no worst-case margins, hence no robust recursive feasibility of these rows
        pu = np.array([c.p for c in constraints if c.kind == "input"])
        umargin = _chance_input_margins(rule, Cu @ K, pu, Phi, system.Bw, noise, wb, count)
        ubeta_tail = umargin[-1]
    if terminal and np.any(hs - tau - beta_tail <= 0):
        i = int(np.flatnonzero(hs - tau - beta_tail <= 0)[0])
        raise InputError("controller.disturbance_bound",
                         f"the mixed tightening of state row {i} reaches {tau[i] + beta_tail[i]:.4g} >= its bound "
                         f"{hs[i]:g}: no tube with this disturbance bound (reduce it, relax the constraint, or change the tube "
                         "gain with controller.gain_R)")
    if terminal and inputs == "chance":
        raise InputError("controller.tube_inputs", "\"chance\" input rows have no terminal ingredients: use it "
                         "with terminal_set = false, or tube_inputs = \"robust\"")
    if terminal and len(hu) and np.any(hu - ubeta_tail <= 0):
        i = int(np.flatnonzero(hu - ubeta_tail <= 0)[0])
        raise InputError("controller.tube_inputs",
                         f"the worst-case input tightening of input row {i} is {ubeta_tail[i]:.4g} >= its bound "
                         f"{hu[i]:g}: hard input constraints cannot be kept robustly; use tube_inputs = \"ignore\" "
                         "(the thesis' §4.1 simplification), a smaller disturbance bound, or a gentler tube gain "
                         "(a larger controller.gain_R)")
    Xf = Polytope(np.zeros((0, system.n)), np.zeros(0))
    if terminal:
        try:
            Xf = _terminal_set(Phi, system.Bw, wb, N, L, (Gs, Cu @ K), (hs, hu), (tau, np.zeros(len(hu))),
                               (lambda i: margin[i] if i is not None else beta_tail,
                                lambda i: umargin[i] if i is not None else ubeta_tail))
        except EmptyTerminalSet:
            raise InputError("controller.disturbance_bound", "the dual-mode terminal set (4.5) is empty for this "
                             "disturbance bound (reduce it, or change the tube gain with controller.gain_R)") from None
    return dict(A=system.A.copy(), B=system.B.copy(), Bw=system.Bw.copy(), Q=Q, R=R, N=N, K=K, P=P, w_bounds=wb,
                tightening=rule, inputs=inputs, terminal_horizon=L, state_rows=Gs, state_bounds=hs, state_p=ps,
                state_tau=tau, state_margin=margin[: N + 1].copy(), state_beta_bar=tau + beta_tail, state_source=srcs,
                input_rows=Cu, input_bounds=hu, input_beta=umargin[:N].copy(), input_source=srcu,
                terminal_H=Xf.H.copy(), terminal_h=Xf.h.copy())


# ---------------------------------------------------------------------------------------------- designs
@horizon_alias
@accepts_state_space
def design_tsmpc(system: LinearSystem, noise: NoiseModel, constraints: list[ChanceConstraint], Q: ArrayLike,
                 R: ArrayLike, N: int, tightening: str = "quantile", bound: ArrayLike | None = None,
                 inputs: str = "robust", terminal_horizon: int = 10, terminal: bool = True,
                 gain_R: ArrayLike | None = None, K: ArrayLike | None = None) -> TubeDesign:
    """Design stochastic tube MPC (§4.1.1, [77]).

    Parameters
    ----------
    system, noise, constraints, Q, R, N
        As for :func:`stochmpc.design_psmpc`; the noise must be bounded (or ``bound`` given).
    horizon : int, optional
        Another name for ``N`` (the case files' ``[controller] horizon``), keyword only; giving both with
        different values is a ``ValueError`` naming both.
    tightening : {"quantile", "gaussian", "cantelli"}
        How q_1(1 - p) of (4.3) is computed: exact quantile (2.22), Gaussian (2.23) or Cantelli (2.28).
    bound : float or array_like, optional
        The box W = {|w_l| <= bound_l}; the noise's own support by default.
    inputs : {"robust", "ignore"}
        Input constraints hard for every w in W, or left out (§4.1).
    terminal_horizon : int
        N_hat of (4.5).
    gain_R : array_like, optional
        R of the LQ problem that gives the tube gain K of (4.2) (default: R). A stronger gain narrows
        the worst-case margins of (4.4) at the price of wider input margins.
    terminal : bool
        ``False`` drops the terminal set (cases with time-varying offsets, whose equilibrium moves;
        recursive feasibility is then not guaranteed and fallbacks are counted).
    K : array_like, optional
        The tube gain itself (u = K x + c, (4.2)), instead of the LQ gain of ``gain_R``; e.g. the null gain
        of :func:`stochmpc.design.hard.null_gain` (no feedback on hard-limited inputs).

    Returns
    -------
    TubeDesign
        Tube gain K (u = K x + c), terminal weight P, the mixed tightenings beta_i (4.4) and the dual-mode
        terminal set (4.5); run it with :class:`TubeMPC`.

    Notes
    -----
    With ``tightening="worst-case"`` every step is worst-case: a robust tube MPC with fixed gain
    (the ``robust`` method's ``robust_policy = "tube"``).

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
    >>> design = sm.design_tsmpc(plant, noise, cons, Q=1.0, R=1.0, N=5)
    >>> ctrl = sm.TubeMPC(design)
    >>> ctrl.step([0.3, -0.2]).shape
    (1,)
    """
    N, L, Q, R = _validate_common(system, noise, constraints, Q, R, N, tightening, inputs, terminal_horizon)
    return TubeDesign(**_tube_core(system, noise, constraints, Q, R, N, tightening, inputs, L, bound,
                                   lambda i, g, p: one_step_tightening(tightening, g, system.Bw, noise, p),
                                   terminal=terminal, gain_R=gain_R, K=K))


@horizon_alias
@accepts_state_space
def design_avsmpc(system: LinearSystem, noise: NoiseModel, constraints: list[ChanceConstraint], Q: ArrayLike,
                  R: ArrayLike, N: int, tightening: str = "quantile", bound: ArrayLike | None = None,
                  inputs: str = "robust", terminal_horizon: int = 10, loss: str = "indicator",
                  floor: float | None = None, cap: float = 1.0, forgetting: float = 1.0,
                  max_relaxed: int | None = None, terminal: bool = True, gain_R: ArrayLike | None = None,
                  K: ArrayLike | None = None) -> AverageViolationDesign:
    """Design average-violation SMPC (§4.1.2, [75, 76]).

    The target average loss of each state row is its p (xi of [76]). The parameters not listed here are
    those of :func:`design_tsmpc`.

    Parameters
    ----------
    loss : {"indicator", "hinge"}
        ``indicator`` counts violations (the constraint is on their time average); ``hinge`` uses
        max(g'x - h, 0), a constraint on the time-averaged excess ([76]); its target is then p in
        the units of the constraint.
    floor : float, optional
        alpha: the smallest one-step level; the set S is built at this level. Defaults to p
        (the thesis' beta_t = max(p(t+1) - v_t, p)).
    cap : float
        xi_bar: the largest one-step level a fractional budget may allow (1 = no cap).
    forgetting : float
        gamma in (0, 1]: weight of past losses in the running average.
    max_relaxed : int, optional
        n_s: at most this many steps r_t whose violation the budget affords are relaxed (default N - 1).

    Returns
    -------
    AverageViolationDesign
        The tube data of :func:`design_tsmpc` with the violation budget's levels (4.7); run it with
        :class:`AverageViolationMPC`.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
    >>> design = sm.design_avsmpc(plant, noise, cons, Q=1.0, R=1.0, N=5)
    >>> ctrl = sm.AverageViolationMPC(design)
    >>> ctrl.step([0.3, -0.2]).shape
    (1,)
    """
    N, L, Q, R = _validate_common(system, noise, constraints, Q, R, N, tightening, inputs, terminal_horizon)
    if loss not in LOSSES:
        raise InputError("loss", f"unknown loss {loss!r}; one of {', '.join(LOSSES)}")
    cap = as_scalar("cap", cap)
    forgetting = as_scalar("forgetting", forgetting)
    if not 0 < forgetting <= 1:
        raise InputError("forgetting", f"must lie in (0, 1], got {forgetting:g}")
    max_relaxed = N - 1 if max_relaxed is None else as_int("max_relaxed", max_relaxed, minimum=0)
    max_relaxed = min(max_relaxed, N - 1)
    state_p = np.array([c.p for c in constraints if c.kind != "input"])
    floor_v = state_p.copy() if floor is None else np.full(len(state_p), as_scalar("floor", floor))
    if loss == "indicator":
        if np.any(floor_v <= 0) or np.any(floor_v >= 1):
            raise InputError("floor", "must lie in (0, 1) for the indicator loss")
        if cap < floor_v.max() or cap > 1:
            raise InputError("cap", f"must lie in [floor, 1], got {cap:g}")
    elif np.any(floor_v <= 0) or cap < floor_v.max():
        raise InputError("floor", "must be > 0 and <= cap")
    top = min(cap, 1.0 - 1e-9) if loss == "indicator" else cap
    grid = np.linspace(floor_v.min(), top, BUDGET_GRID)
    state_rows = [c.on_state(system) for c in constraints if c.kind != "input"]
    # one table per row: column r holds the one-step tightening at every grid level and at the row's floor
    levels = np.concatenate([grid, floor_v])
    if loss == "indicator":
        columns = [levels_tightening(tightening, g, system.Bw, noise, levels) for g in state_rows]
    else:
        columns = [expected_excess_tightening(g, system.Bw, noise, levels) for g in state_rows]
    full = np.column_stack(columns) if columns else np.zeros((len(levels), 0))
    core = _tube_core(system, noise, constraints, Q, R, N, tightening, inputs, L, bound,
                      lambda i, g, p: full[len(grid) + i, i], terminal=terminal, gain_R=gain_R, K=K)
    table = full[: len(grid)]
    table = np.maximum.accumulate(table[::-1], axis=0)[::-1]     # non-increasing in the level
    return AverageViolationDesign(**core, loss=loss, target=state_p, floor=floor_v, cap=cap, forgetting=forgetting,
                                  max_relaxed=max_relaxed, budget_grid=grid, budget_tau=table)
