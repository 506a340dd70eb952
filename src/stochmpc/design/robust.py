"""Offline part of robust MPC with affine disturbance feedback (thesis §4.3.4, policy (2.13)).

Following Goulart, Kerrigan and Maciejowski (Automatica 2006): u_k = c_k + sum_{j<k} theta_{k,j} w_j,
with every constraint imposed for all w in the box W = {|w_l| <= b_l} (the user's bound). The
terminal set is an (epsilon-tightened maximal) robust positively invariant set of x+ = (A + B K) x
+ Bw w inside the constraints, K the LQ gain, which gives recursive feasibility.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .._checks import InputError, as_int, as_vector, horizon_alias, weight_matrix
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
        b = as_vector("disturbance_bound", np.atleast_1d(bound) if np.ndim(bound) == 0 else bound)
        b = np.full(noise.dim, float(b[0])) if b.size == 1 else as_vector("disturbance_bound", b, noise.dim)
        if np.any(b < 0) or not np.all(np.isfinite(b)):
            raise InputError("disturbance_bound", "must be finite and >= 0")
        return b
    b = noise.component_bounds()
    if not np.all(np.isfinite(b)):
        raise InputError("disturbance_bound", f"robust MPC needs a bound on w and {noise.kind} noise is unbounded: "
                         "state one (controller.disturbance_bound)")
    return b


@horizon_alias
@accepts_state_space
def design_robust(system: LinearSystem, noise: NoiseModel, constraints: list[ChanceConstraint], Q: ArrayLike,
                  R: ArrayLike, N: int, bound: ArrayLike | None = None) -> RobustDesign:
    """Design robust MPC with affine disturbance feedback (2.13), §4.3.4; the p of each constraint is ignored (p = 0).

    Parameters
    ----------
    system : LinearSystem
    noise : NoiseModel
        Its support (or ``bound``) gives the disturbance box every constraint must hold for.
    constraints : list of ChanceConstraint
    Q, R : array_like
        Weights (a number, a diagonal or a matrix).
    N : int
        Prediction horizon.
    horizon : int, optional
        Another name for ``N`` (the case files' ``[controller] horizon``), keyword only; giving both with
        different values is a ``ValueError`` naming both.
    bound : float or array_like, optional
        The box |w_l| <= bound_l; required for unbounded noise (e.g. Gaussian).

    Returns
    -------
    RobustDesign
        Gains, the tightened rows and the terminal set (an epsilon-tightened maximal robust invariant set);
        run it with :class:`RobustMPC`.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
    >>> design = sm.design_robust(plant, noise, cons, Q=1.0, R=1.0, N=5)
    >>> design.w_bounds.round(4).tolist()                 # the uniform noise's support
    [0.1443, 0.1443]
    """
    N = as_int("N", N, minimum=1)
    check_dimensions(constraints, system, noise)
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
