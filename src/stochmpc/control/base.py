"""The online controller interface: parameters in the constructor, work in ``step``.

``step(x) -> u`` computes and returns the input for the current measurement; the record of
what happened (strategy, fallback, infeasibility, cost) is in ``info``. ``reset()`` starts a
new closed loop at time 0. Distributed schemes run one such object per agent.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class StepInfo:
    """What one control step did.

    Attributes
    ----------
    strategy : str or None
        ``"reset"`` (S1, (x_bar, X) = (x_t, 0)) or ``"predict"`` (S2) for the p-SMPC family.
    fallback : bool
        The solver failed and the shifted previous solution (the recursive-feasibility
        candidate of §3.4.1) was applied.
    infeasible : bool
        No admissible input was found by the method's own problem.
    cost : float
        Optimal value J = J_m + J_v (3.17) of the plan applied (nan if none).
    softened : bool
        Soft-constrained methods (``nominal``): the plan needed slack on its state constraints.
    """

    strategy: str | None = None
    fallback: bool = False
    infeasible: bool = False
    cost: float = float("nan")
    softened: bool = False


@runtime_checkable
class Controller(Protocol):
    """What the simulator needs from a controller."""

    info: StepInfo

    def reset(self) -> None:
        """Forget the past; the next ``step`` is at time 0."""

    def step(self, x: np.ndarray) -> np.ndarray:
        """Input u_t for the measured state x_t."""


class SetpointSchedule:
    """Piecewise-constant set-points [(step, value), ...] from step 0 on, for the tracking agents (Chapters 7-8)."""

    def __init__(self, setpoints, size: int, who: str):
        from .._checks import InputError

        sp = sorted((int(k), np.asarray(y, dtype=float).reshape(-1)) for k, y in setpoints)
        if not sp or sp[0][0] != 0:
            raise InputError("setpoints", f"{who}: the first set-point must start at step 0")
        for _, y in sp:
            if y.size != size:
                raise InputError("setpoints", f"{who}: a set-point has {y.size} entries, it has {size} outputs")
        self.items = sp

    def at(self, t: int) -> np.ndarray:
        """The set-point in force at step t."""
        sp = self.items
        k = len(sp) - 1
        while sp[k][0] > t:
            k -= 1
        return sp[k][1]


class RemoteStep:
    """``step_record`` for agents run remotely (Dask actors): one call returns the input, the outbox, the step's
    info as a plain tuple and the seconds the step took on the worker."""

    def step_record(self, x, inbox):
        """``step`` for a remote caller: (u, outbox, (strategy, fallback, infeasible, cost), seconds)."""
        import time

        t0 = time.perf_counter()
        u, out = self.step(x, inbox)
        dt = time.perf_counter() - t0
        i = self.info
        return u, out, (i.strategy, i.fallback, i.infeasible, i.cost), dt


class InfeasibleStart(ValueError):
    """The method's problem has no solution at the initial state (time 0)."""


def accept_design(design, kind: type, hint: str):
    """The boundary check every controller makes: ``design`` must be a ``kind`` (else ``ValueError`` naming it)."""
    from .._checks import InputError

    if not isinstance(design, kind):
        raise InputError("design", f"must be a {kind.__name__} (see {hint})")
    return design


# offline data of controllers, per (design object, kind): built by the first controller on a design
_OFFLINE: dict[tuple[int, str], tuple[weakref.ref, dict]] = {}


def adopt_offline(controller, kind: str, build: Callable[[], None]) -> None:
    """Give ``controller`` the offline attributes ``build`` sets, building them once per design object.

    A Monte Carlo campaign builds one controller per run (so that every run starts from the same
    state whatever the executor); the matrices of its problem depend on the design alone and are
    computed by the first controller on a design, then shared, read-only, by the next ones.
    ``build`` must set only attributes that depend on ``controller.design`` and nothing else.
    """
    design = controller.design
    key = (id(design), kind)
    entry = _OFFLINE.get(key)
    if entry is not None and entry[0]() is design:
        controller.__dict__.update(entry[1])
        return
    before = set(controller.__dict__)
    build()
    built = {name: value for name, value in controller.__dict__.items() if name not in before}
    # the entry goes with its design (ids are reused, so the weak reference also guards lookups)
    _OFFLINE[key] = (weakref.ref(design, lambda _ref, key=key: _OFFLINE.pop(key, None)), built)


# mutable solver objects of controllers (cvxpy problems and their parameters), per design object and thread
_PER_THREAD: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def per_thread(design, kind: str, build: Callable[[], Any]):
    """``build()`` once per design object, ``kind`` and thread, looked up in the calling thread.

    A campaign builds one controller per run; a parametric problem that costs a second to build and compile is
    worth sharing between them. Its parameters are written before each solve and read right after, so controllers
    that take turns in one thread may share it; controllers stepped at the same time in different threads must not,
    whichever thread built them: the lookup is by the thread that solves, at the time it solves.
    """
    store = _PER_THREAD.get(design)
    if store is None:
        store = _PER_THREAD.setdefault(design, {})
    key = (kind, threading.get_ident())
    entry = store.get(key)
    if entry is None:
        entry = store[key] = build()
    return entry


def agent_state(x, n: int, who: str) -> np.ndarray:
    """An agent's measured local state as a flat float array.

    A column ``(n, 1)`` means the same as ``(n,)``; any other shape is refused naming ``x`` and the agent
    (``who``, e.g. ``"robot 'r1'"``), so a user of a network or fleet learns which agent was fed what.
    """
    from .._checks import InputError, measured_state

    try:
        shape = np.shape(x)
    except ValueError:              # ragged nested lists
        raise InputError("x", f"{who} measures {n} states, got a ragged list") from None
    if shape not in ((n,), (n, 1)):
        raise InputError("x", f"{who} measures {n} states, got shape {shape}")
    return measured_state("x", x, n)
