"""Online controllers: small mutable state, ``step(x) -> u`` and an ``info`` record."""

from .base import Controller, InfeasibleStart, StepInfo
from .psmpc import FixedGainPSMPC, OptimisedGainPSMPC, Plan, make_psmpc_controller
from .qp import ParametricQP, condensed_cost, prediction_matrices

__all__ = ["Controller", "StepInfo", "InfeasibleStart", "FixedGainPSMPC", "OptimisedGainPSMPC", "Plan",
           "make_psmpc_controller", "ParametricQP", "condensed_cost", "prediction_matrices"]
