"""Offline part of certainty-equivalent (nominal) MPC, thesis §4.3.3.

The nominal prediction x_bar+ = A x_bar + B u_bar (4.21) starts at the measured state; the cost
is (4.22) with terminal weight S, the LQ cost-to-go. Practitioners soften the state constraints
(the plan may become infeasible under noise), with an exact l1 penalty: with ``penalty`` above
the multipliers of the hard problem, the softened problem returns the hard solution whenever
that one exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._checks import InputError, as_int, as_scalar, weight_matrix
from ..constraints import ChanceConstraint, check_dimensions
from ..model import LinearSystem, accepts_state_space, lqr_gain
from .io import PersistentDesign


@dataclass(frozen=True, eq=False)
class NominalDesign(PersistentDesign):
    """Certainty-equivalent MPC ingredients (§4.3.3)."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: int
    K: np.ndarray
    S: np.ndarray
    state_rows: np.ndarray
    state_bounds: np.ndarray
    state_source: np.ndarray
    input_rows: np.ndarray
    input_bounds: np.ndarray
    input_source: np.ndarray
    penalty: float

    FORMAT = "stochmpc.NominalDesign/1"
    SCALAR_FIELDS = ("N", "penalty")

    def summary(self) -> str:
        return (f"nominal MPC design (§4.3.3), N = {self.N}: {len(self.state_bounds)} softened state rows "
                f"(l1 penalty {self.penalty:g}), {len(self.input_bounds)} hard input rows")

    __str__ = summary


@accepts_state_space
def design_nominal(system: LinearSystem, constraints: list[ChanceConstraint], Q, R, N: int,
                   penalty: float = 1e4) -> NominalDesign:
    """Design certainty-equivalent MPC: the p of each constraint is ignored (no tightening)."""
    N = as_int("N", N, minimum=1)
    check_dimensions(constraints, system)
    Q = weight_matrix("Q", Q, system.n, definite=False)
    R = weight_matrix("R", R, system.m, definite=True)
    penalty = as_scalar("penalty", penalty, positive=True)
    system.require_stabilisable()
    try:
        K, S = lqr_gain(system.A, system.B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        raise InputError("Q", "the LQ problem has no stabilising solution ((Q, A) not detectable?)") from None
    state = [(i, c.on_state(system), c.b) for i, c in enumerate(constraints) if c.kind != "input"]
    inputs = [(i, c.a, c.b) for i, c in enumerate(constraints) if c.kind == "input"]

    def pack(items, dim):
        if not items:
            return np.zeros((0, dim)), np.zeros(0), np.zeros(0)
        idx, rows, b = zip(*items)
        return np.array(rows, float), np.array(b, float), np.array(idx, float)

    Gs, hs, ss = pack(state, system.n)
    Cu, hu, su = pack(inputs, system.m)
    return NominalDesign(A=system.A.copy(), B=system.B.copy(), Q=Q, R=R, N=N, K=K, S=S, state_rows=Gs,
                         state_bounds=hs, state_source=ss, input_rows=Cu, input_bounds=hu, input_source=su,
                         penalty=penalty)
