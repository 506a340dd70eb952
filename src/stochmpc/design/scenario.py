"""Offline part of scenario MPC with sample removal (s-SMPC, thesis §4.1.3, after Schildbach et al. 2014).

Only the first predicted step's constraint needs the sample-size guarantee. It depends on the
first input alone (support rank d = m), so N_s follows from the Campi-Garatti condition with N_r
removed samples: C(N_r + d - 1, N_r) * sum_{i < N_r + d} C(N_s, i) p^i (1-p)^(N_s-i) <= beta.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .._checks import InputError, as_int, as_scalar, horizon_alias, weight_matrix
from ..chance.scenario import scenario_sample_size
from ..constraints import ChanceConstraint, check_dimensions
from ..model import LinearSystem, accepts_state_space, lqr_gain
from ..noise import NoiseModel
from .io import PersistentDesign


@dataclass(frozen=True, eq=False)
class ScenarioDesign(PersistentDesign):
    """s-SMPC ingredients: horizon, weights, constraint rows and the scenario counts."""

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: int
    S: np.ndarray
    state_rows: np.ndarray
    state_bounds: np.ndarray
    input_rows: np.ndarray
    input_bounds: np.ndarray
    n_samples: int
    n_removed: int
    support_rank: int
    confidence: float
    p: float
    noise: dict

    FORMAT = "stochmpc.ScenarioDesign/1"
    SCALAR_FIELDS = ("N", "n_samples", "n_removed", "support_rank", "confidence", "p", "noise")
    JSON_FIELDS = ("noise",)

    def summary(self) -> str:
        return (f"scenario MPC design (§4.1.3), N = {self.N}: N_s = {self.n_samples} scenarios, N_r = {self.n_removed} "
                f"removed (support rank {self.support_rank}, p = {self.p:g}, beta = {self.confidence:g})")

    __str__ = summary


@horizon_alias
@accepts_state_space
def design_scenario(system: LinearSystem, noise: NoiseModel, constraints: list[ChanceConstraint], Q: ArrayLike,
                    R: ArrayLike, N: int, confidence: float = 1e-6, removed: int = 0) -> ScenarioDesign:
    """Design scenario MPC (s-SMPC, §4.1.3); the smallest p among the state/output constraints sets the sample size.

    Parameters
    ----------
    system : LinearSystem
    noise : NoiseModel
        The law the scenarios are drawn from (each controller draws from its own ``SeedSequence`` child).
    constraints : list of ChanceConstraint
    Q, R : array_like
        Weights (a number, a diagonal or a matrix).
    N : int
        Prediction horizon.
    horizon : int, optional
        Another name for ``N`` (the case files' ``[controller] horizon``), keyword only; giving both with
        different values is a ``ValueError`` naming both.
    confidence : float
        beta of the Campi-Garatti bound, in (0, 1).
    removed : int
        N_r: scenarios removed (greedily, by multiplier) after sampling.

    Returns
    -------
    ScenarioDesign
        The scenario program's data, with the sample size N_s (``n_samples``) from (2.30)/(2.31); run it
        with :class:`ScenarioMPC`.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> cons += sm.box_constraints("input", lower=[-2.0], upper=[2.0], p=0.1)
    >>> design = sm.design_scenario(plant, noise, cons, Q=1.0, R=1.0, N=5, confidence=1e-6, removed=59)
    >>> design.n_samples, design.n_removed            # the thesis' academic numbers (§4.2.1)
    (498, 59)
    """
    N = as_int("N", N, minimum=1)
    check_dimensions(constraints, system, noise)
    Q = weight_matrix("Q", Q, system.n, definite=False)
    R = weight_matrix("R", R, system.m, definite=True)
    confidence = as_scalar("scenario_confidence", confidence)
    if not 0 < confidence < 1:
        raise InputError("scenario_confidence", f"must lie in (0, 1), got {confidence:g}")
    removed = as_int("removed_samples", removed, minimum=0)
    system.require_stabilisable()
    state = [c for c in constraints if c.kind != "input"]
    if not state:
        raise InputError("constraints", "scenario MPC needs at least one state or output chance constraint")
    p = min(c.p for c in state)
    d = system.m
    n_samples = scenario_sample_size(d, p, confidence, removed)
    _, S = lqr_gain(system.A, system.B, Q, R)
    Gs = np.array([c.on_state(system) for c in state]).reshape(-1, system.n)
    hs = np.array([c.b for c in state])
    Cu = np.array([c.a for c in constraints if c.kind == "input"]).reshape(-1, system.m)
    hu = np.array([c.b for c in constraints if c.kind == "input"])
    return ScenarioDesign(A=system.A.copy(), B=system.B.copy(), Bw=system.Bw.copy(), Q=Q, R=R, N=N, S=S,
                          state_rows=Gs, state_bounds=hs, input_rows=Cu, input_bounds=hu, n_samples=n_samples,
                          n_removed=removed, support_rank=d, confidence=confidence, p=p, noise=noise.to_dict())
