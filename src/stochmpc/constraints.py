"""Individual linear chance constraints P{a' v <= b} >= 1 - p, (3.2)-(3.3); v is x, u or y = C x."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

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
        if self.name is None:
            object.__setattr__(self, "name", "")
        if not isinstance(self.name, str):
            raise InputError("name", f"must be a string, got {type(self.name).__name__}")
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


def describe(kind: str, a: np.ndarray, b: float, names=None) -> str:
    """Readable name such as ``x0 + 0.1364 x1 <= 0.5``; with ``names`` (the signal names of the constrained
    vector, e.g. a :class:`LinearSystem`'s ``names_of(kind)``) ``position + 0.1364 velocity <= 0.5``."""
    var = {"state": "x", "input": "u", "output": "y"}[kind]
    names = [f"{var}{i}" for i in range(len(a))] if names is None else list(names)
    parts = []
    for i, c in enumerate(a):
        if c == 0:
            continue
        mag = abs(c)
        coef = "" if np.isclose(mag, 1.0) else f"{mag:g} "
        sign = "-" if c < 0 else "+"
        parts.append((sign, f"{coef}{names[i]}"))
    text = ("-" if parts[0][0] == "-" else "") + parts[0][1]
    for sign, term in parts[1:]:
        text += f" {sign} {term}"
    return f"{text} <= {b:g}"


def named_rows(constraints, system: LinearSystem) -> tuple[ChanceConstraint, ...]:
    """The constraints with their default names (``x0 <= 1``) written in the system's signal names
    (``position <= 1``) where it has them; explicitly given names, and every row of a system without names,
    stay as they are."""
    given = {"state": system.state_names, "input": system.input_names, "output": system.output_names}
    out = []
    for c in constraints:
        names = given.get(c.kind)
        if names is not None and len(names) == c.a.size and c.name == describe(c.kind, c.a, c.b):
            c = dataclasses.replace(c, name=describe(c.kind, c.a, c.b, names))
        out.append(c)
    return tuple(out)


def box_constraints(kind: str, lower: ArrayLike | None, upper: ArrayLike | None, p: float, size: int | None = None,
                    names: Sequence[str] | None = None) -> list[ChanceConstraint]:
    """A box lower <= v <= upper as two scalar chance constraints (3.2)-(3.3) per finite component (upper first).

    Parameters
    ----------
    kind : {"state", "input", "output"}
        The vector v the box acts on.
    lower, upper : array_like or None
        Bounds per component; ``-inf`` / ``inf`` (or ``None`` for a whole side) where there is none.
    p : float
        Allowed violation probability of every row, in (0, 1).
    size : int, optional
        Number of components. Taken from ``lower`` or ``upper`` when not given; when given, both must have it.
    names : sequence of str, optional
        The signal names the rows are named with (default ``x0``, ``u0``, ...).

    Returns
    -------
    list of ChanceConstraint
        For component i: ``v_i <= upper_i`` then ``-v_i <= -lower_i``, each with probability ``p``; infinite sides
        give no row.

    Examples
    --------
    >>> import stochmpc as sm
    >>> rows = sm.box_constraints("input", lower=[-1.0], upper=[2.0], p=0.1)
    >>> [(r.name, r.p) for r in rows]
    [('u0 <= 2', 0.1), ('-u0 <= 1', 0.1)]
    >>> len(sm.box_constraints("state", [-5.0, -float("inf")], [5.0, 3.0], 0.2))
    3
    """
    out = []
    size = _box_size(lower, upper, size)
    lo = _bound_vector("lower", lower, size, -np.inf)
    up = _bound_vector("upper", upper, size, np.inf)
    if np.any(lo > up):
        raise InputError("lower", "must not exceed upper")
    if names is not None:
        if isinstance(names, str) or len(names) != size:
            raise InputError("names", f"must name each of the {size} entries, got "
                             f"{1 if isinstance(names, str) else len(names)}")
    for i in range(size):
        e = np.zeros(size)
        e[i] = 1.0
        if np.isfinite(up[i]):
            out.append(ChanceConstraint(kind, e, up[i], p, "" if names is None else describe(kind, e, up[i], names)))
        if np.isfinite(lo[i]):
            out.append(ChanceConstraint(kind, -e, -lo[i], p,
                                        "" if names is None else describe(kind, -e, -lo[i], names)))
    return out


def _box_size(lower, upper, size) -> int:
    """The box's dimension: ``size`` if given, else the length of ``lower`` or ``upper`` (which must agree)."""
    from ._checks import as_int

    if size is not None:
        return as_int("size", size, minimum=1)
    given = {k: v for k, v in (("lower", lower), ("upper", upper)) if v is not None}
    if not given:
        raise InputError("size", "is needed when neither lower nor upper is given")
    lengths = {k: as_vector(k, v, finite=False).size for k, v in given.items()}
    if len(set(lengths.values())) > 1:
        raise InputError("upper", f"has {lengths['upper']} entries, lower has {lengths['lower']}: they must agree")
    return next(iter(lengths.values()))


def _bound_vector(name: str, value, size: int, default: float) -> np.ndarray:
    if value is None:
        return np.full(size, default)
    return as_vector(name, value, size, finite=False)      # +-inf: no bound on that side


_UNCHECKED = object()


def check_dimensions(constraints: list[ChanceConstraint], system: LinearSystem, noise=_UNCHECKED) -> None:
    """The problem's objects are of their kinds, each constraint's a matches its variable's dimension and, when
    ``noise`` is given, its dimension is the system's n_w (the columns of Bw)."""
    from .noise import NoiseModel

    if not isinstance(system, LinearSystem):
        raise InputError("system", "must be a LinearSystem (stochmpc.LinearSystem)")
    if noise is not _UNCHECKED:
        if not isinstance(noise, NoiseModel):
            raise InputError("noise", "must be a noise model (stochmpc.make_noise)")
        if noise.dim != system.nw:
            raise InputError("noise.cov", f"must be {system.nw}x{system.nw} to match Bw, is "
                             f"{noise.dim}x{noise.dim}")
    if not isinstance(constraints, (list, tuple)) or not all(isinstance(c, ChanceConstraint) for c in constraints):
        raise InputError("constraints", "must be a list of ChanceConstraint (stochmpc.ChanceConstraint, "
                         "stochmpc.box_constraints)")
    for i, c in enumerate(constraints):
        size = {"state": system.n, "input": system.m,
                "output": None if system.C is None else system.C.shape[0]}[c.kind]
        if size is None:
            raise InputError(f"constraints[{i}].kind", "an output constraint needs system.C")
        if c.a.size != size:
            raise InputError(f"constraints[{i}].a", f"must have {size} entries for a {c.kind} constraint, has {c.a.size}")
