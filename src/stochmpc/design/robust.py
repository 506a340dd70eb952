"""Offline part of robust MPC with affine disturbance feedback (thesis §4.3.4, policy (2.13)).

Following Goulart, Kerrigan and Maciejowski (Automatica 2006): u_k = c_k + sum_{j<k} theta_{k,j} w_j,
with every constraint imposed for all w in the box W = {|w_l| <= b_l} (the user's bound). The
terminal set is an (epsilon-tightened maximal) robust positively invariant set of x+ = (A + B K) x
+ Bw w inside the constraints, K the LQ gain, which gives recursive feasibility.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._checks import InputError, as_int, as_vector, weight_matrix
from ..constraints import ChanceConstraint, check_dimensions
from ..model import LinearSystem, accepts_state_space, lqr_gain
from ..noise import NoiseModel
from ..sets import EmptyTerminalSet, Polytope, maximal_robust_positive_invariant
from .io import PersistentDesign


@dataclass(frozen=True, eq=False)
class RobustDesign(PersistentDesign):
    """Robust (worst-case) MPC ingredients: constraints for every w with |w_l| <= w_bounds_l."""

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: int
    K: np.ndarray
    S: np.ndarray
    w_bounds: np.ndarray
    state_rows: np.ndarray
    state_bounds: np.ndarray
    input_rows: np.ndarray
    input_bounds: np.ndarray
    terminal_H: np.ndarray
    terminal_h: np.ndarray

    FORMAT = "stochmpc.RobustDesign/1"
    SCALAR_FIELDS = ("N",)
    ROW_FIELDS = {"state_rows": "n", "input_rows": "m", "terminal_H": "n"}

    def summary(self) -> str:
        return (f"robust MPC design (§4.3.4, affine disturbance feedback), N = {self.N}, |w| <= "
                f"{np.array2string(self.w_bounds, precision=4)}; robust invariant terminal set with "
                f"{len(self.terminal_h)} half-spaces")

    __str__ = summary


def disturbance_bounds(noise: NoiseModel, bound=None) -> np.ndarray:
    """The box W: the user's ``bound`` (a number or one per component), else the noise's own support."""
    if bound is not None:
        b = np.atleast_1d(np.asarray(bound, dtype=float))
        b = np.full(noise.dim, float(b[0])) if b.size == 1 else as_vector("disturbance_bound", b, noise.dim)
        if np.any(b < 0) or not np.all(np.isfinite(b)):
            raise InputError("disturbance_bound", "must be finite and >= 0")
        return b
    b = noise.component_bounds()
    if not np.all(np.isfinite(b)):
        raise InputError("disturbance_bound", f"robust MPC needs a bound on w and {noise.kind} noise is unbounded: "
                         "state one (controller.disturbance_bound)")
    return b


@accepts_state_space
def design_robust(system: LinearSystem, noise: NoiseModel, constraints: list[ChanceConstraint], Q, R, N: int,
                  bound=None) -> RobustDesign:
    """Design robust MPC with affine disturbance feedback; the p of each constraint is ignored (p = 0)."""
    N = as_int("N", N, minimum=1)
    check_dimensions(constraints, system)
    Q = weight_matrix("Q", Q, system.n, definite=False)
    R = weight_matrix("R", R, system.m, definite=True)
    system.require_stabilisable()
    wb = disturbance_bounds(noise, bound)
    try:
        K, S = lqr_gain(system.A, system.B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        raise InputError("Q", "the LQ problem has no stabilising solution ((Q, A) not detectable?)") from None
    Gs = np.array([c.on_state(system) for c in constraints if c.kind != "input"]).reshape(-1, system.n)
    hs = np.array([c.b for c in constraints if c.kind != "input"])
    Cu = np.array([c.a for c in constraints if c.kind == "input"]).reshape(-1, system.m)
    hu = np.array([c.b for c in constraints if c.kind == "input"])
    H = np.vstack([Gs, Cu @ K])
    if H.shape[0] == 0:
        raise InputError("constraints", "robust MPC needs at least one constraint")
    try:
        Xf = maximal_robust_positive_invariant(system.A + system.B @ K, Polytope(H, np.concatenate([hs, hu])),
                                               system.Bw, wb)
    except EmptyTerminalSet:
        raise InputError("controller.disturbance_bound", "the worst-case disturbance exhausts the constraints: "
                         "no robust invariant terminal set exists (reduce the bound, relax the constraints, or use "
                         "robust_policy = \"tube\" with its tube gain controller.gain_R)") from None
    return RobustDesign(A=system.A.copy(), B=system.B.copy(), Bw=system.Bw.copy(), Q=Q, R=R, N=N, K=K, S=S,
                        w_bounds=wb, state_rows=Gs, state_bounds=hs, input_rows=Cu, input_bounds=hu,
                        terminal_H=Xf.H.copy(), terminal_h=Xf.h.copy())
