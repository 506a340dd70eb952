"""One closed-loop run: the plant (3.1) driven by a controller and a pre-drawn noise sequence."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._checks import MAX_STEPS, InputError, as_int, as_state, weight_matrix
from ..constraints import ChanceConstraint, check_dimensions, named_rows
from ..control.base import Controller
from ..model import LinearSystem, Preview, as_linear_system
from ..noise import NoiseModel

# a value within the solvers' feasibility tolerance of its bound counts as satisfied: an input the
# QP put exactly on u_max must not be reported as a violation of u <= u_max
VIOLATION_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything a Monte Carlo run needs; picklable, so it can be shipped to workers.

    ``controller_factory`` is a picklable callable returning a fresh :class:`Controller`
    (for instance ``functools.partial(FixedGainPSMPC, design, constraints_from=1)``; a lambda is fine
    in-process, ``workers > 1`` needs it picklable).

    Parameters
    ----------
    system : LinearSystem
        The plant (3.1) (a discrete-time python-control ``StateSpace`` is converted).
    noise : NoiseModel
        The true process noise w_t.
    constraints : tuple of ChanceConstraint
        The rows whose violations are counted.
    controller_factory : callable
        Returns a fresh controller with ``reset()``, ``step(measurement) -> u`` and ``info``.
    x0 : array_like, shape (n,) or (n, 1)
        Initial state of every run (for output feedback: the observer's initial estimate).
    steps : int
        Closed-loop steps per run.
    Q, R : numpy.ndarray
        Weights of the reported cost sum_t (x'Qx + u'Ru).
    constraints_from : int
        First step at which state and output rows are counted (input rows: from 0).
    measurement_noise : NoiseModel, optional
        Output-feedback methods: the noise v_t of y = C x + v.
    preview : Preview, optional
        Known offsets and time-varying bounds.
    input_limits : tuple of numpy.ndarray, optional
        Hard actuator limits (lower, upper): the plant receives the input clipped to them.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=1.0, N=5, tightening="quantile")
    >>> scenario = sm.Scenario(plant, noise, tuple(cons), lambda: sm.FixedGainPSMPC(design),
    ...                        x0=[0.3, -0.2], steps=20, Q=np.eye(2), R=np.eye(1))
    >>> record = sm.simulate(scenario, np.random.SeedSequence(0), keep_trajectory=True)
    >>> record.x.shape, record.u.shape, record.violations.shape        # (steps + 1, n), (steps, m), (rows, steps)
    ((21, 2), (20, 1), (1, 20))
    """

    system: LinearSystem
    noise: NoiseModel
    constraints: tuple[ChanceConstraint, ...]
    controller_factory: Callable[[], Controller]
    x0: np.ndarray
    steps: int
    Q: np.ndarray
    R: np.ndarray
    constraints_from: int = 0
    measurement_noise: NoiseModel | None = None
    preview: Preview | None = None     # known offsets (forecasts) and time-varying bounds
    # hard actuator limits (lower, upper), each (m,) with +-inf where none: the plant receives the input
    # clipped to them, whatever the controller asked for (an actuator cannot exceed its range)
    input_limits: tuple[np.ndarray, np.ndarray] | None = None

    def __post_init__(self):
        object.__setattr__(self, "system", as_linear_system(self.system, "system"))
        # rows named by default (x0 <= 1) read in the system's signal names where it has them (position <= 1)
        object.__setattr__(self, "constraints", named_rows(self.constraints, self.system))
        # a (n, 1) column start is the same state; any other shape is refused here, not deep inside a run
        object.__setattr__(self, "x0", as_state("x0", self.x0, self.system.n))
        check_dimensions(self.constraints, self.system, self.noise)
        if not callable(self.controller_factory):
            raise InputError("controller_factory", "must be a function that returns a fresh controller")
        object.__setattr__(self, "steps", as_int("steps", self.steps, minimum=1, maximum=MAX_STEPS))
        object.__setattr__(self, "constraints_from", as_int("constraints_from", self.constraints_from, minimum=0))
        n, m = self.system.n, self.system.m
        object.__setattr__(self, "Q", weight_matrix("Q", self.Q, n, definite=False))
        object.__setattr__(self, "R", weight_matrix("R", self.R, m, definite=False))
        if self.measurement_noise is not None and not isinstance(self.measurement_noise, NoiseModel):
            raise InputError("measurement_noise", "must be a noise model (stochmpc.make_noise) or None")
        if self.preview is not None and not isinstance(self.preview, Preview):
            raise InputError("preview", "must be a stochmpc.Preview or None")
        if self.input_limits is not None:
            lo, hi = (np.broadcast_to(np.asarray(v, dtype=float), (self.system.m,)).copy() for v in self.input_limits)
            if np.any(lo > hi):
                raise InputError("input_limits", "a lower limit lies above its upper limit")
            object.__setattr__(self, "input_limits", (lo, hi))

    def run(self, seed: np.random.SeedSequence, keep_trajectory: bool = False) -> RunRecord:
        """One closed loop (what a Monte Carlo batch calls; a network scenario has its own)."""
        return simulate(self, seed, keep_trajectory)


@dataclass
class RunRecord:
    """The reduced outcome of one run (what the Monte Carlo keeps)."""

    violations: np.ndarray        # (n_constraints, steps) bool
    counts: dict                  # reset / predict / fallback / infeasible
    step_times: np.ndarray        # (steps,) seconds
    cost: float
    input_abs_sum: float
    mean_square_state: float
    x: np.ndarray | None = None   # (steps + 1, n) if trajectories are kept
    u: np.ndarray | None = None   # (steps, m)
    run_index: int = -1           # set by the Monte Carlo
    agent_step_times: np.ndarray | None = None   # networks: every agent's step, (steps * M,) seconds
    messages: int = 0                            # networks: messages routed
    message_floats: int = 0                      # networks: numbers they carried
    excess: np.ndarray | None = None             # (n_constraints,): sum over counted steps of max(0, a'v - b_t)
    saturated: np.ndarray | None = None          # (m,): steps at which the plant got the input clipped to its limits
    strategy_steps: np.ndarray | None = None     # (steps,) int8: STRATEGY_CODES of the initialisation used at t


# per-step initialisation of the p-SMPC family: S1 (restart from the measurement) and S2 (the previous plan)
STRATEGY_CODES = {"reset": 1, "predict": 2}


def counted_from(scenario) -> np.ndarray:
    """First counted step of every constraint: 0 for input rows, ``constraints_from`` for the others."""
    first = getattr(scenario, "constraints_from", 0)
    return np.array([0 if c.kind == "input" else first for c in scenario.constraints], dtype=int)


def noise_sequence(noise: NoiseModel, seed: np.random.SeedSequence, steps: int) -> np.ndarray:
    """The run's process noise, drawn up front from its own seed so every method sees the same draws."""
    return noise.sample(np.random.default_rng(seed), steps)


def stationary_estimation_error(AL, Bw, L, noise: NoiseModel, measurement_noise: NoiseModel,
                                rng: np.random.Generator, history: int) -> np.ndarray:
    """e_0 = sum_{i<history} AL^i (Bw w_{-i-1} - L v_{-i-1}): the observer's stationary error, drawn from the noise laws."""
    w = noise.sample(rng, history)
    v = measurement_noise.sample(rng, history)
    e = np.zeros(AL.shape[0])
    for i in range(history):
        e = AL @ e + Bw @ w[i] - L @ v[i]
    return e


def noise_sequences(scenario: Scenario, seed: np.random.SeedSequence):
    """(w, v): process noise first, then measurement noise from the same stream.

    Drawing w first keeps w identical to a state-feedback run of the same seed, so state- and
    output-feedback methods are compared on the same process noise.
    """
    rng = np.random.default_rng(seed)
    w = scenario.noise.sample(rng, scenario.steps)
    v = scenario.measurement_noise.sample(rng, scenario.steps) if scenario.measurement_noise is not None else None
    return w, v, rng


def simulate(scenario: Scenario, seed: np.random.SeedSequence, keep_trajectory: bool = False) -> RunRecord:
    """Run one closed loop from ``scenario.x0`` for ``scenario.steps`` steps.

    Parameters
    ----------
    scenario : Scenario
        Plant, noise, controller factory, start and length.
    seed : numpy.random.SeedSequence
        The run's seed: its stream gives the process noise (then the measurement noise), drawn up front so
        that every method sees the same draws for the same seed.
    keep_trajectory : bool
        Keep the states and inputs in the record.

    Returns
    -------
    RunRecord
        Violation flags per constraint and step, strategy counts, step times, cost; with
        ``keep_trajectory``, the states ``x`` (steps + 1, n) and inputs ``u`` (steps, m).

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=1.0, N=5, tightening="quantile")
    >>> scenario = sm.Scenario(plant, noise, tuple(cons), lambda: sm.FixedGainPSMPC(design),
    ...                        x0=[0.3, -0.2], steps=20, Q=np.eye(2), R=np.eye(1))
    >>> a = sm.simulate(scenario, np.random.SeedSequence(7), keep_trajectory=True)
    >>> b = sm.simulate(scenario, np.random.SeedSequence(7), keep_trajectory=True)
    >>> bool(np.array_equal(a.x, b.x))                      # same seed, same run
    True
    >>> a.counts["reset"] + a.counts["predict"]             # p-SMPC: S1 or S2 at every step
    20
    """
    sc = scenario
    w, v, rng = noise_sequences(sc, seed)
    ctrl = sc.controller_factory()
    if hasattr(ctrl, "seed"):
        # randomised controllers (scenario MPC) draw from their own child of the run's seed
        ctrl.seed(np.random.SeedSequence(seed.entropy, spawn_key=tuple(seed.spawn_key) + (1,)))
    ctrl.reset()
    output_feedback = getattr(ctrl, "measures", "state") == "output"
    if output_feedback and (v is None or sc.system.C is None):
        raise ValueError("measurement_noise: an output-feedback method needs system.C and [measurement_noise]")
    x0 = np.asarray(sc.x0, dtype=float)
    if output_feedback:
        # x0 is the controller's initial estimate; the true state differs from it by the observer's
        # stationary error, which is what the design assumes (Sigma_0 = diag(P, 0), (5.25))
        AL, L, history = ctrl.estimation_error_dynamics()
        x0 = x0 + stationary_estimation_error(AL, sc.system.Bw, L, sc.noise, sc.measurement_noise, rng, history)
    n, m = sc.system.n, sc.system.m
    x = np.zeros((sc.steps + 1, n))
    u = np.zeros((sc.steps, m))
    x[0] = x0
    times = np.zeros(sc.steps)
    counts = {"reset": 0, "predict": 0, "fallback": 0, "infeasible": 0, "softened": 0}
    clock = time.perf_counter
    limits = sc.input_limits
    saturated = np.zeros(m, dtype=np.int64) if limits is not None else None
    strategy_steps = np.zeros(sc.steps, dtype=np.int8)
    for t in range(sc.steps):
        measurement = sc.system.C @ x[t] + v[t] if output_feedback else x[t]   # (5.1)
        t0 = clock()
        u[t] = ctrl.step(measurement)
        times[t] = clock() - t0
        if limits is not None:
            applied = np.clip(u[t], limits[0], limits[1])
            # a solver's -1e-14 at a bound of 0 is round-off, not a request the actuator refused
            saturated += np.abs(applied - u[t]) > 1e-9 * np.maximum(1.0, np.abs(applied))
            u[t] = applied          # costs, energy and the input rows all see what the plant received
        info = ctrl.info
        if info.strategy in counts:
            counts[info.strategy] += 1
            strategy_steps[t] = STRATEGY_CODES.get(info.strategy, 0)
        counts["fallback"] += bool(info.fallback)
        counts["infeasible"] += bool(info.infeasible)
        counts["softened"] += bool(getattr(info, "softened", False))
        x[t + 1] = sc.system.advance(x[t], u[t], w[t])          # (3.1); x, u and w are this loop's own arrays
        if sc.preview is not None:
            x[t + 1] += sc.preview.offset[min(t, sc.preview.length - 1)]
    delta = (sc.preview.deltas(0, sc.steps).T if sc.preview is not None
             else np.zeros((len(sc.constraints), sc.steps)))
    over = np.array([c.value(x[:-1], u, sc.system) - c.b - delta[i]
                     for i, c in enumerate(sc.constraints)]).reshape(len(sc.constraints), sc.steps)
    viol = over > VIOLATION_TOL * np.maximum(1.0, np.abs([c.b for c in sc.constraints]))[:, None]
    # how far the violations went (e.g. kelvin-steps below a comfort bound), from the first counted step
    counted = np.arange(sc.steps)[None, :] >= counted_from(sc)[:, None]
    excess = np.where(counted, np.maximum(over, 0.0), 0.0).sum(axis=1)
    cost = float(np.einsum("ti,ij,tj->", x[:-1], sc.Q, x[:-1]) + np.einsum("ti,ij,tj->", u, sc.R, u))
    half = sc.steps // 2
    mss = float(np.mean(np.sum(x[half:sc.steps] ** 2, axis=1))) if sc.steps else float("nan")
    return RunRecord(viol, counts, times, cost, float(np.abs(u).sum()), mss,
                     x if keep_trajectory else None, u if keep_trajectory else None, excess=excess,
                     saturated=saturated, strategy_steps=strategy_steps if strategy_steps.any() else None)
