"""Run a method on a case: design once, Monte Carlo on identical noise draws, the result document."""

from __future__ import annotations

from dataclasses import dataclass

from .._checks import InputError, as_int
from ..control.base import InfeasibleStart
from ..sim import MonteCarloResult, Scenario, monte_carlo
from .methods import get_method
from .spec import Case


@dataclass
class CaseRun:
    """A finished campaign: the design, the raw Monte Carlo result and the contract's document."""

    case: Case
    method: str
    design: object
    result: MonteCarloResult
    document: dict


def scenario_for(case: Case, method: str, steps: int | None = None):
    """(design, Scenario) of ``method`` on ``case``."""
    m = get_method(method, "--method")
    design, factory = m.build(case)
    sim = case.simulation
    scenario = Scenario(case.system, case.noise, case.constraints, factory, sim.x0,
                        sim.steps if steps is None else as_int("--steps", steps, minimum=1),
                        case.controller.Q, case.controller.R, sim.constraints_from, case.measurement_noise)
    return design, scenario


def run_case(case: Case, method: str | None = None, *, runs: int | None = None, steps: int | None = None,
             seed: int | None = None, workers: int | None = None, executor=None, progress: bool = False,
             keep_trajectories: int = 0) -> CaseRun:
    """Closed-loop Monte Carlo of one method on one case (``stochmpc run``)."""
    method = method or case.controller.method
    design, scenario = scenario_for(case, method, steps)
    _check_start(scenario)
    runs = case.simulation.runs if runs is None else as_int("--runs", runs, minimum=1)
    seed = case.simulation.seed if seed is None else as_int("--seed", seed, minimum=0)
    result = monte_carlo(scenario, runs, seed, workers=workers, executor=executor, progress=progress,
                         keep_trajectories=keep_trajectories)
    family = get_method(method).family
    doc = result.document(case.name, method, strategies=family == "psmpc", softened=family == "nominal")
    return CaseRun(case, method, design, result, doc)


def compare_case(case: Case, methods: list[str], **kwargs) -> list[CaseRun]:
    """``stochmpc compare``: every method on the same seeds, hence the same noise draws."""
    if not methods:
        raise InputError("--methods", "give at least one method")
    for m in methods:
        get_method(m, "--methods")
    return [run_case(case, m, **kwargs) for m in methods]


def _check_start(scenario: Scenario) -> None:
    """Fail early, as a user error, when the problem is infeasible at x0."""
    ctrl = scenario.controller_factory()
    first = scenario.x0 if getattr(ctrl, "measures", "state") == "state" else scenario.system.C @ scenario.x0
    try:
        ctrl.step(first)
    except InfeasibleStart as err:
        raise InputError("simulation.x0", str(err).split(": ", 1)[-1]) from None
