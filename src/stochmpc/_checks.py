"""Boundary validation: every public entry point turns user input into checked arrays here.

Errors are ``ValueError`` whose message starts with the offending argument's name, so the
case-file layer and the CLI can forward them as ``error: <where>: <what>``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class InputError(ValueError):
    """A user's mistake: ``where`` names the argument (Python) or field (case file)."""

    def __init__(self, where: str, what: str):
        super().__init__(f"{where}: {what}")
        self.where = where
        self.what = what


def as_matrix(name: str, value: Any, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite 2-D float array with the given shape (``None`` = any)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(name, "must be a matrix of numbers (a list of rows)") from None
    if arr.ndim == 1 and arr.size > 0 and cols is not None and cols == 1 and rows == arr.size:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise InputError(name, f"must be a matrix (list of rows), got an array of {arr.ndim} dimension(s)")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "must contain only finite numbers")
    if rows is not None and arr.shape[0] != rows:
        raise InputError(name, f"must have {rows} row(s), has {arr.shape[0]}")
    if cols is not None and arr.shape[1] != cols:
        raise InputError(name, f"must have {cols} column(s), has {arr.shape[1]}")
    return arr


def as_vector(name: str, value: Any, size: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite 1-D float array of the given size (``None`` = any)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(name, "must be a list of numbers") from None
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise InputError(name, "must be a list of numbers (a vector)")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "must contain only finite numbers")
    if size is not None and arr.size != size:
        raise InputError(name, f"must have {size} entries, has {arr.size}")
    return arr


def as_scalar(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False) -> float:
    """Return ``value`` as a finite float, optionally required to be (non)negative."""
    if isinstance(value, bool):
        raise InputError(name, "must be a number")
    try:
        x = float(value)
    except (TypeError, ValueError):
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
