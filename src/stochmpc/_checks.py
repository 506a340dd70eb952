"""Boundary validation: every public entry point turns user input into checked arrays here.

Errors are ``ValueError`` whose message starts with the offending argument's name, so the
case-file layer and the CLI can forward them as ``error: <where>: <what>``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class InputError(ValueError):
    """A user's mistake: ``where`` names the argument (Python) or field (case file)."""

    def __init__(self, where: str, what: str):
        super().__init__(f"{where}: {what}")
        self.where = where
        self.what = what

    def __reduce__(self):
        # picklable, so that one raised in a worker process reaches the caller as itself
        return type(self), (self.where, self.what)


MAGNITUDE_LIMIT = 1e100       # entries of matrices and vectors: beyond this, products and squares overflow


def is_number(value: Any) -> bool:
    """A real number: a Python/NumPy int or float, never a bool or a string (``"0.2"`` in a case file is a typo)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _describe(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return f"a boolean ({'true' if value else 'false'})"
    if isinstance(value, str):
        return f"a string ({value[:20]!r})" if len(value) <= 20 else "a string"
    if isinstance(value, dict):
        return "a table"
    if value is None:
        return "nothing"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, (int, float, np.number)):
        return f"the number {value!r}"
    kind = type(value).__name__
    return f"{'an' if kind[:1].lower() in 'aeiou' else 'a'} {kind}"


def strict_numbers(name: str, value: Any, what: str) -> None:
    """Refuse ``value`` unless it is a number or (nested) lists/arrays of numbers: no strings, booleans or tables.

    ``np.array(["0.2", True], dtype=float)`` converts silently; this is the one strict reading of numbers that every
    converter below applies first. NumPy arrays of integer or float dtype pass at once.
    """
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, np.ndarray):
            if v.dtype.kind in "iuf":
                continue
            if v.dtype.kind == "O":
                stack.extend(v.ravel().tolist())
                continue
            raise InputError(name, f"{what}; got an array of {v.dtype} values")
        if isinstance(v, (list, tuple)):
            kinds = set(map(type, v))
            if kinds <= {float, int}:
                continue
            stack.extend(v)
            continue
        if not is_number(v):
            raise InputError(name, f"{what}; got {_describe(v)}")


def _finite_bounded(name: str, arr: np.ndarray, limit: float | None) -> None:
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "must contain only finite numbers")
    if limit is not None and arr.size and np.abs(arr).max() > limit:
        raise InputError(name, f"entries beyond {limit:g} in magnitude (got {np.abs(arr).max():.3g}) overflow every "
                         "product and square of the design; scale the model")


def as_matrix(name: str, value: Any, rows: int | None = None, cols: int | None = None, *,
              limit: float | None = MAGNITUDE_LIMIT) -> np.ndarray:
    """Return ``value`` as a finite 2-D float array with the given shape (``None`` = any), entries within ``limit``."""
    strict_numbers(name, value, "must be a matrix of numbers (a list of rows)")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InputError(name, "must be a matrix of numbers (a list of rows of equal length)") from None
    if arr.ndim == 1 and arr.size > 0 and cols is not None and cols == 1 and rows == arr.size:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise InputError(name, f"must be a matrix (list of rows), got an array of {arr.ndim} dimension(s)")
    _finite_bounded(name, arr, limit)
    if rows is not None and arr.shape[0] != rows:
        raise InputError(name, f"must have {rows} row(s), has {arr.shape[0]}")
    if cols is not None and arr.shape[1] != cols:
        raise InputError(name, f"must have {cols} column(s), has {arr.shape[1]}")
    return arr


def as_vector(name: str, value: Any, size: int | None = None, *, limit: float | None = MAGNITUDE_LIMIT,
              finite: bool = True) -> np.ndarray:
    """Return ``value`` as a finite 1-D float array of the given size (``None`` = any), entries within ``limit``.

    ``finite=False`` lets +-inf through (a box side without a bound); NaN never passes.
    """
    strict_numbers(name, value, "must be a list of numbers")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InputError(name, "must be a list of numbers") from None
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise InputError(name, "must be a list of numbers (a vector)")
    if finite:
        _finite_bounded(name, arr, limit)
    else:
        if np.any(np.isnan(arr)):
            raise InputError(name, "must not contain NaN")
        _finite_bounded(name, arr[np.isfinite(arr)], limit)
    if size is not None and arr.size != size:
        raise InputError(name, f"must have {size} entries, has {arr.size}")
    return arr


def as_scalar(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False) -> float:
    """Return ``value`` as a finite float, optionally required to be (non)negative."""
    if not is_number(value) and not (isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"):
        raise InputError(name, f"must be a number; got {_describe(value)}")
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(name, "must be a number") from None
    if not np.isfinite(x):
        raise InputError(name, "must be finite")
    if positive and x <= 0:
        raise InputError(name, f"must be > 0, got {x:g}")
    if nonnegative and x < 0:
        raise InputError(name, f"must be >= 0, got {x:g}")
    return x


def as_int(name: str, value: Any, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """Return ``value`` as an int (no silent truncation of 2.5), in [``minimum``, ``maximum``].

    A float is taken only where it is a whole number that floats represent exactly (|x| <= 2^53): 1e300
    is no horizon.
    """
    if isinstance(value, bool) or not (isinstance(value, (int, np.integer)) or
                                       (isinstance(value, float) and value.is_integer() and abs(value) <= 2.0**53)):
        raise InputError(name, "must be a whole number")
    v = int(value)
    if minimum is not None and v < minimum:
        raise InputError(name, f"must be >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise InputError(name, f"must be <= {maximum}, got {v}")
    return v


MAX_HORIZON = 10_000          # prediction horizons (a condensed QP of N = 10^4 is already far beyond real time)
MAX_STEPS = 10_000_000        # closed-loop steps per run
MAX_RUNS = 100_000_000        # Monte Carlo runs
MAX_SEED = 2**63 - 1


def check_probability(name: str, p: Any) -> float:
    """A violation probability must lie in the open interval (0, 1)."""
    x = as_scalar(name, p)
    if not 0.0 < x < 1.0:
        raise InputError(name, f"must lie in (0, 1), got {x:g}")
    return x


def check_covariance(name: str, value: Any, size: int | None = None) -> np.ndarray:
    """A covariance must be square, symmetric and positive semidefinite."""
    strict_numbers(name, value, "must be a number, a list (the diagonal) or a matrix of numbers")
    try:
        np.ndim(value)
    except ValueError:
        raise InputError(name, "must be a matrix of numbers (a list of rows of equal length)") from None
    if np.ndim(value) == 0 and size is not None:
        value = float(as_scalar(name, value)) * np.eye(size)
    elif np.ndim(value) == 1 and size is not None:
        value = np.diag(as_vector(name, value, size))
    m = as_matrix(name, value, size, size)
    if m.shape[0] != m.shape[1]:
        raise InputError(name, f"must be square, got {m.shape[0]}x{m.shape[1]}")
    scale = max(1.0, float(np.max(np.abs(m))))
    if not np.allclose(m, m.T, atol=1e-10 * scale, rtol=0):
        raise InputError(name, "must be symmetric")
    m = 0.5 * (m + m.T)
    lam = np.linalg.eigvalsh(m)
    if lam.min() < -1e-10 * scale:
        raise InputError(name, f"must be positive semidefinite (smallest eigenvalue {lam.min():.3g})")
    return m


WEIGHT_LIMIT = 1e100


def weight_matrix(name: str, value: Any, size: int, *, definite: bool) -> np.ndarray:
    """A weight given as a number (times identity), a list (its diagonal) or a matrix."""
    m = check_covariance(name, value, size)
    if np.abs(m).max(initial=0.0) > WEIGHT_LIMIT:
        raise InputError(name, f"entries beyond {WEIGHT_LIMIT:g} in magnitude leave no meaningful design (the "
                         "Riccati and Lyapunov equations overflow); scale the weights")
    if definite and np.linalg.eigvalsh(m).min() <= 1e-12 * max(1.0, np.abs(m).max()):
        raise InputError(name, "must be positive definite")
    return m


MAX_NOISE_SCALE = 1e6          # W_bar = scale W of (3.23): beyond 10^6 W it is no margin but another noise


def check_noise_scale(name: str, value: Any) -> float:
    """``terminal_noise_scale``: W_bar = scale W with 1 <= scale <= MAX_NOISE_SCALE (beyond, the designs' Riccati
    equations overflow before they can say that the noise leaves no terminal set)."""
    x = as_scalar(name, value)
    if x < 1:
        raise InputError(name, f"must be >= 1 (W_bar >= W), got {x:g}")
    if x > MAX_NOISE_SCALE:
        raise InputError(name, f"must be <= {MAX_NOISE_SCALE:g} (W_bar = scale W: a larger W_bar is another noise; "
                         f"give it in [noise] cov), got {x:g}")
    return x


def as_gain(name: str, value: Any, m: int, n: int) -> np.ndarray:
    """A feedback gain u = K x of shape (m, n), finite; a flat row of n numbers is taken for one input (m = 1)."""
    if m == 1 and isinstance(value, (list, tuple, np.ndarray)):
        try:
            if np.ndim(value) == 1:
                value = [list(value)]
            elif np.shape(value) == (n, 1) and n > 1:          # a column of the one input's gains
                value = np.asarray(value).T
        except ValueError:          # ragged: as_matrix names it
            pass
    return as_matrix(name, value, m, n)


def as_flag(name: str, value: Any) -> bool:
    """A yes/no argument: ``True`` or ``False`` only (a string such as ``"no"`` is truthy in Python, so it is
    refused rather than read as yes).

    Examples
    --------
    >>> as_flag("terminal", np.True_)
    True
    >>> try:
    ...     as_flag("terminal", "no")
    ... except ValueError as err:
    ...     print(err)
    terminal: must be True or False; got a string ('no')
    """
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):      # 0 and 1 as C and MATLAB users write them
        return bool(value)
    raise InputError(name, f"must be True or False; got {_describe(value)}")


def measured_state(name: str, value: Any, size: int) -> np.ndarray:
    """:func:`as_state` with a fast path for what a closed loop passes: a float array of shape ``(size,)``, taken
    as it is once it is finite (a sum of its entries, about 0.2 us; NaN or inf would otherwise come back as an input of
    NaN or, through a solver, a finite input that answers nothing). Anything else goes through :func:`as_state`:
    strings, booleans, columns, lists.

    Examples
    --------
    >>> measured_state("x", np.array([0.3, -0.2]), 2)
    array([ 0.3, -0.2])
    >>> try:
    ...     measured_state("x", np.array([0.3, np.nan]), 2)
    ... except ValueError as err:
    ...     print(err)
    x: must contain only finite numbers
    """
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,):
        # the sum is finite unless an entry is not (or the sum overflows, then the entries decide); for the few
        # entries of a state, a Python sum of the list is ~0.2 us where any numpy reduction costs 0.6-3 us
        total = sum(value.tolist()) if size <= 64 else float(value.dot(np.ones(size)))
        if math.isfinite(total) or np.isfinite(value).all():
            return value
        raise InputError(name, "must contain only finite numbers")
    return as_state(name, value, size)


def as_state(name: str, value: Any, size: int) -> np.ndarray:
    """Return a state (or measurement) vector of ``size`` entries as a 1-D float array.

    A column of shape ``(size, 1)`` is taken as well as a flat ``(size,)`` array: python-control and
    MATLAB habits write states as columns, and the meaning is the same. Any other shape is refused,
    naming ``name``.

    Examples
    --------
    >>> as_state("x", [[0.3], [-0.2]], 2)
    array([ 0.3, -0.2])
    >>> try:
    ...     as_state("x", [[0.3, -0.2]], 2)
    ... except ValueError as err:
    ...     print(err)
    x: must have shape (2,) or (2, 1), got shape (1, 2)
    """
    if isinstance(value, (str, bytes, dict)) or value is None:
        raise InputError(name, f"must be a list of numbers; got {_describe(value)}")
    try:
        shape = np.shape(value)
    except ValueError:          # ragged nested lists
        raise InputError(name, "must be a list of numbers") from None
    if shape == (size, 1):
        value = np.asarray(value)[:, 0]
    elif shape != (size,) and not (shape == () and size == 1):
        raise InputError(name, f"must have shape ({size},) or ({size}, 1), got shape {shape}")
    return as_vector(name, value, size)       # the numbers themselves: strict, finite, within bounds


def horizon_alias(func):
    """Let a function with a prediction-horizon parameter ``N`` also take it as ``horizon=`` (the case files' name).

    ``N`` keeps its place and meaning; ``horizon`` is keyword-only. Both given and different is a ``ValueError``
    naming both.
    """
    import functools
    import inspect

    sig = inspect.signature(func)
    params = list(sig.parameters.values())
    alias = inspect.Parameter("horizon", inspect.Parameter.KEYWORD_ONLY, default=None, annotation="int | None")
    at = next((i for i, p in enumerate(params) if p.kind == inspect.Parameter.VAR_KEYWORD), len(params))
    shown = sig.replace(parameters=params[:at] + [alias] + params[at:])

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        if "horizon" in kwargs:
            horizon = kwargs.pop("horizon")
            bound = sig.bind_partial(*args, **kwargs)
            if horizon is not None:
                if "N" in bound.arguments and bound.arguments["N"] is not None and bound.arguments["N"] != horizon:
                    raise InputError("horizon", f"is another name for N; both given and different "
                                     f"(N={bound.arguments['N']!r}, horizon={horizon!r}): give one")
                if "N" not in bound.arguments:
                    kwargs["N"] = horizon
        return func(*args, **kwargs)

    wrapper.__signature__ = shown
    return wrapper
