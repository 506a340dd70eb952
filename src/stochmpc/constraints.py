"""Individual linear chance constraints P{a' v <= b} >= 1 - p, (3.2)-(3.3); v is x, u or y = C x."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import InputError, as_scalar, as_vector, check_probability
from .model import LinearSystem

KINDS = ("state", "input", "output")
LARGE = 1e100      # bounds and coefficients beyond this are no constraint, or overflow the tightening


@dataclass(frozen=True, eq=False)
class ChanceConstraint:
    """One scalar chance constraint P{a' v <= b} >= 1 - p on v = x (state), u (input) or y = C x (output)."""

    kind: str
    a: np.ndarray
    b: float
    p: float
    name: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise InputError("kind", f"unknown constraint kind {self.kind!r}; one of {', '.join(KINDS)}")
        a = as_vector("a", self.a)
        if not np.any(a):
            raise InputError("a", "must not be all zeros")
        if np.abs(a).max() > LARGE:
            raise InputError("a", f"entries beyond {LARGE:g} in magnitude overflow the tightening; scale the row")
        a.setflags(write=False)
        object.__setattr__(self, "a", a)
        b = as_scalar("b", self.b)
        if abs(b) > LARGE:
            raise InputError("b", f"{b:g} is beyond {LARGE:g} in magnitude: no constraint at all (remove it) or a "
                             "scaling mistake")
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "p", check_probability("p", self.p))
        if not self.name:
            object.__setattr__(self, "name", describe(self.kind, a, self.b))

    def on_state(self, system: LinearSystem) -> np.ndarray:
        """The state row g with g' x = a' v (state and output constraints)."""
        if self.kind == "state":
            return self.a
        if self.kind == "output":
            return system.C.T @ self.a
        raise InputError("kind", "an input constraint has no state row")

    def value(self, x: np.ndarray, u: np.ndarray, system: LinearSystem) -> np.ndarray:
        """a' v along trajectories (x: (..., n), u: (..., m))."""
        if self.kind == "input":
            return u @ self.a
        return x @ self.on_state(system)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "a": self.a.tolist(), "b": self.b, "p": self.p, "name": self.name}


def describe(kind: str, a: np.ndarray, b: float) -> str:
    """Readable name such as ``x0 + 0.1364 x1 <= 0.5``."""
    var = {"state": "x", "input": "u", "output": "y"}[kind]
    parts = []
    for i, c in enumerate(a):
        if c == 0:
            continue
        mag = abs(c)
        coef = "" if np.isclose(mag, 1.0) else f"{mag:g} "
        sign = "-" if c < 0 else "+"
        parts.append((sign, f"{coef}{var}{i}"))
    text = ("-" if parts[0][0] == "-" else "") + parts[0][1]
    for sign, term in parts[1:]:
        text += f" {sign} {term}"
    return f"{text} <= {b:g}"


def box_constraints(kind: str, lower, upper, p: float, size: int) -> list[ChanceConstraint]:
    """A box lower <= v <= upper as two scalar constraints per finite component (upper first)."""
    out = []
    lo = _bound_vector("lower", lower, size, -np.inf)
    up = _bound_vector("upper", upper, size, np.inf)
    if np.any(lo > up):
        raise InputError("lower", "must not exceed upper")
    for i in range(size):
        e = np.zeros(size)
        e[i] = 1.0
        if np.isfinite(up[i]):
            out.append(ChanceConstraint(kind, e, up[i], p))
        if np.isfinite(lo[i]):
            out.append(ChanceConstraint(kind, -e, -lo[i], p))
    return out


def _bound_vector(name: str, value, size: int, default: float) -> np.ndarray:
    if value is None:
        return np.full(size, default)
    return as_vector(name, value, size, finite=False)      # +-inf: no bound on that side


def check_dimensions(constraints: list[ChanceConstraint], system: LinearSystem) -> None:
    """Each constraint's a must match its variable's dimension."""
    for i, c in enumerate(constraints):
        size = {"state": system.n, "input": system.m,
                "output": None if system.C is None else system.C.shape[0]}[c.kind]
        if size is None:
            raise InputError(f"constraints[{i}].kind", "an output constraint needs system.C")
        if c.a.size != size:
            raise InputError(f"constraints[{i}].a", f"must have {size} entries for a {c.kind} constraint, has {c.a.size}")
