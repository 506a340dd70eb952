"""On-line output-feedback p-SMPC with constant gains, p-SMPCc (``psmpc-of-fixed``, thesis §5.3-§5.4.2).

The observer (5.4) supplies x_hat_t; the p-SMPC problem is the fixed-gain QP of Chapter 3 with
the output-feedback tables of :func:`stochmpc.design.output_feedback.design_psmpc_of`:

* S1 (reset, (5.25)): (x_bar_t, Sigma_t) = (x_hat_t, diag(Sigma_11, 0)), the table row J = 0;
* S2 (prediction): (x_bar_{t|t-1}, Sigma_{t|t-1}), row J + 1,

chosen by the same sequential procedure. The control law is (5.5), u = u_bar + K_bar (x_hat - x_bar).
"""

from __future__ import annotations

import numpy as np

from .._checks import InputError, as_vector
from ..design.output_feedback import OutputFeedbackDesign
from .base import StepInfo
from .psmpc import FixedGainPSMPC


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

    def step(self, y) -> np.ndarray:
        """u_t from the measurement y_t; then the observer update (5.4) gives x_hat_{t+1}."""
        d = self.design
        y = as_vector("y", y, d.C.shape[0])
        u = self._inner.step(self._x_hat)                                              # (5.5)
        self._x_hat = d.A @ self._x_hat + d.B @ u + d.L @ (y - d.C @ self._x_hat)       # (5.4)
        return u
