"""Linear plant with additive noise, x+ = A x + B u + Bw w,  y = C x  (thesis (2.3), (3.1))."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla

from ._checks import InputError, as_matrix, as_scalar

MAX_NAME_LENGTH = 200      # a signal name is a label for tables and axes, not a document


class Dimensions:
    """n, m and n_w of anything holding A, B and Bw (plants, subsystems, designs)."""

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.B.shape[1]

    @property
    def nw(self) -> int:
        """Noise dimension."""
        return self.Bw.shape[1]


@dataclass(frozen=True, eq=False)
class LinearSystem(Dimensions):
    """Discrete-time linear system (3.1) with additive noise.

    Parameters
    ----------
    A, B : array_like
        State and input matrices (n x n, n x m).
    Bw : array_like, optional
        Noise input matrix (n x n_w); identity of size n by default.
    C : array_like, optional
        Output matrix (p x n), needed by output constraints and output-feedback methods.
    dt : float, optional
        Sample time in seconds (> 0, finite). It changes no computation: documents and figures then give time in
        seconds instead of steps. None (the default): time is counted in steps.
    state_names, input_names, output_names : sequence of str, optional
        Signal names (unique, non-empty), used in constraint names, tables, figures and messages. None (the
        default): ``x0, x1, ...``, ``u0, ...``, ``y0, ...`` as before. ``output_names`` needs ``C``.

    Notes
    -----
    The matrices are validated (shapes, finite entries) and stored read-only. A discrete-time
    python-control ``StateSpace`` can be used wherever a ``LinearSystem`` is taken (see
    :func:`as_linear_system`).

    Examples
    --------
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])    # the academic example, §4.2.1
    >>> plant.n, plant.m, plant.nw
    (2, 1, 2)
    >>> plant.is_stabilisable()
    True
    >>> try:
    ...     sm.LinearSystem(A=[[1.0, 0.0]], B=[[1.0]])
    ... except ValueError as err:
    ...     print(err)
    A: must be square, got 1x2
    """

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray | None = None
    C: np.ndarray | None = None
    dt: float | None = None
    state_names: tuple[str, ...] | None = None
    input_names: tuple[str, ...] | None = None
    output_names: tuple[str, ...] | None = None

    def __post_init__(self):
        A = as_matrix("A", self.A)
        n = A.shape[0]
        if n == 0:
            raise InputError("A", "a system needs at least one state")
        if A.shape[1] != n:
            raise InputError("A", f"must be square, got {A.shape[0]}x{A.shape[1]}")
        B = as_matrix("B", self.B, n, None)
        Bw = np.eye(n) if self.Bw is None else as_matrix("Bw", self.Bw, n, None)
        C = None if self.C is None else as_matrix("C", self.C, None, n)
        if self.dt is not None:
            object.__setattr__(self, "dt", as_scalar("dt", self.dt, positive=True))
        sizes = {"state_names": n, "input_names": B.shape[1], "output_names": None if C is None else C.shape[0]}
        for k, size in sizes.items():
            if getattr(self, k) is not None:
                if size is None:
                    raise InputError(k, "output names need the output matrix C")
                object.__setattr__(self, k, check_names(k, getattr(self, k), size))
        if self.state_names is not None and self.input_names is not None:
            # a row "position <= 1" must say which signal it bounds
            for i, v in enumerate(self.input_names):
                if v in self.state_names:
                    raise InputError(f"input_names[{i}]", f"{v!r} is also a state's name; inputs and states need "
                                     "distinct names")
        for k, v in {"A": A, "B": B, "Bw": Bw, "C": C}.items():
            if v is not None:
                v.setflags(write=False)
            object.__setattr__(self, k, v)

    @property
    def states(self) -> tuple[str, ...]:
        """The state names: ``state_names``, or ``x0, x1, ...`` when none were given."""
        return self.state_names or default_names("x", self.n)

    @property
    def inputs(self) -> tuple[str, ...]:
        """The input names: ``input_names``, or ``u0, u1, ...``."""
        return self.input_names or default_names("u", self.m)

    @property
    def outputs(self) -> tuple[str, ...]:
        """The output names: ``output_names``, or ``y0, y1, ...`` (empty without C)."""
        return self.output_names or default_names("y", 0 if self.C is None else self.C.shape[0])

    def names_of(self, kind: str) -> tuple[str, ...]:
        """The names of the signal a ``kind`` ("state", "input", "output") constraint acts on."""
        return {"state": self.states, "input": self.inputs, "output": self.outputs}[kind]

    @property
    def signals(self) -> dict:
        """What was given of ``dt`` and the names, as JSON-ready values (empty when nothing was): the fields a
        result document or a saved design adds."""
        out = {"dt": self.dt, "state_names": self.state_names, "input_names": self.input_names,
               "output_names": self.output_names}
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items() if v is not None}

    @classmethod
    def from_control(cls, sys, name: str = "sys") -> LinearSystem:
        """A discrete-time python-control ``StateSpace`` as a :class:`LinearSystem`, with its sample time and
        signal names (see :func:`as_linear_system`)."""
        return as_linear_system(sys, name)

    def to_dict(self) -> dict:
        """JSON-ready matrices, with ``dt`` and the names where given (no pickle)."""
        out = {"A": self.A.tolist(), "B": self.B.tolist(), "Bw": self.Bw.tolist(),
               "C": None if self.C is None else self.C.tolist()}
        return {**out, **self.signals}

    @classmethod
    def from_dict(cls, data: dict) -> LinearSystem:
        """The inverse of :meth:`to_dict`."""
        if not isinstance(data, dict):
            raise InputError("system", "must be a table of A, B, Bw, C, dt and names")
        known = {"A", "B", "Bw", "C", "dt", "state_names", "input_names", "output_names"}
        for k in data:
            if k not in known:
                raise InputError(f"system.{k}", f"unknown key (allowed: {', '.join(sorted(known))})")
        return cls(**{k: data.get(k) for k in known})


    def step(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """One step of (3.1): the next state x+ = A x + B u + Bw w.

        Parameters
        ----------
        x, u, w : array_like
            State (n,), input (m,) and noise (n_w,); a column ((n, 1), ...) is taken as well.

        Returns
        -------
        numpy.ndarray
            The next state, shape (n,) (also for column arguments).

        Examples
        --------
        >>> import stochmpc as sm
        >>> plant = sm.LinearSystem(A=[[1.0, 1.0], [0.0, 1.0]], B=[[0.5], [1.0]])
        >>> plant.step([1.0, 0.0], [2.0], [0.0, 0.0])
        array([2., 2.])
        >>> plant.step([[1.0], [0.0]], [[2.0]], [[0.0], [0.0]])     # columns mean the same
        array([2., 2.])
        """
        from ._checks import measured_state

        # a (n, 1) column would otherwise broadcast to (n, n); NaN would come back as a NaN state
        x, u, w = measured_state("x", x, self.n), measured_state("u", u, self.m), measured_state("w", w, self.nw)
        return self.advance(x, u, w)

    def advance(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """:meth:`step` on flat float arrays the caller vouches for (a simulator's own states, inputs its
        controllers admitted, its noise draws): the same arithmetic, without the boundary checks."""
        return self.A @ x + self.B @ u + self.Bw @ w

    def is_stabilisable(self, tol: float = 1e-9) -> bool:
        """Hautus test: rank [A - lambda I, B] = n for every eigenvalue with |lambda| >= 1."""
        n = self.n
        for lam in np.linalg.eigvals(self.A):
            if abs(lam) >= 1.0 - tol:
                M = np.hstack([self.A - lam * np.eye(n), self.B])
                if np.linalg.matrix_rank(M, tol=1e-8 * max(1.0, np.abs(M).max())) < n:
                    return False
        return True

    def require_stabilisable(self) -> None:
        """Raise ``ValueError`` naming ``B`` when (A, B) is not stabilisable."""
        if not self.is_stabilisable():
            raise InputError("B", "(A, B) is not stabilisable: an unstable mode is not reachable from the input")


def default_names(prefix: str, size: int) -> tuple[str, ...]:
    """``x0, x1, ...``: the names signals have when none are given."""
    return tuple(f"{prefix}{i}" for i in range(size))


def check_names(where: str, value, size: int) -> tuple[str, ...]:
    """``value`` as a tuple of ``size`` unique, non-empty strings; ``InputError`` naming ``where`` otherwise."""
    if isinstance(value, str) or not isinstance(value, (list, tuple, np.ndarray)):
        raise InputError(where, f"must be a list of {size} names (strings)")
    names = tuple(value)
    if len(names) != size:
        raise InputError(where, f"expected {size} names, got {len(names)}")
    seen = set()
    for i, v in enumerate(names):
        if not isinstance(v, str) or not v.strip():
            raise InputError(f"{where}[{i}]", f"must be a non-empty string, got {v!r}")
        if len(v) > MAX_NAME_LENGTH or not v.isprintable():
            raise InputError(f"{where}[{i}]", f"must be one printable line of at most {MAX_NAME_LENGTH} characters")
        if v in seen:
            raise InputError(f"{where}[{i}]", f"duplicate name {v!r}")
        seen.add(v)
    return names


def _control_labels(system, attr: str, prefix: str, size: int) -> tuple[str, ...] | None:
    """python-control's signal labels, or None where they are its defaults ``x[0], x[1], ...`` (no names given)."""
    labels = getattr(system, attr, None)
    if labels is None:
        return None
    labels = [str(v) for v in labels]
    if len(labels) != size or labels == [f"{prefix}[{i}]" for i in range(size)]:
        return None
    return tuple(labels)


def as_linear_system(system: Any, name: str = "system") -> LinearSystem:
    """A :class:`LinearSystem`, or a discrete-time python-control ``StateSpace`` turned into one.

    python-control is not a dependency: any object with ``A, B, C, D`` and a sample time ``dt`` is taken.
    A continuous-time system (dt = 0) is refused, and so is direct feedthrough (outputs here are y = C x).
    A sample time in seconds is kept as ``dt``; ``dt = True`` (discrete, sample time unspecified) gives
    ``dt = None`` (time in steps). The labels ``state_labels``, ``input_labels``, ``output_labels`` become the
    signal names, unless they are python-control's defaults ``x[0], u[0], y[0], ...`` (then the defaults here).
    """
    if isinstance(system, LinearSystem):
        return system
    if not all(hasattr(system, k) for k in ("A", "B", "C", "D", "dt")):
        raise InputError(name, "must be a LinearSystem or a discrete-time python-control StateSpace")
    dt = system.dt
    if dt is None or dt is False or (not isinstance(dt, bool) and float(dt) == 0.0):
        raise InputError(name, "is a continuous-time (or timebase-free) StateSpace: discretise it first, e.g. "
                         "control.c2d(sys, Ts), or give dt")
    D = np.asarray(system.D, dtype=float)
    if D.size and np.any(D):
        raise InputError(f"{name}.D", "direct feedthrough (D != 0) is not supported: outputs are y = C x")
    A, B, C = (np.asarray(getattr(system, k), dtype=float) for k in ("A", "B", "C"))
    C = C if C.size else None
    n, m = A.shape[0], (B.shape[1] if B.ndim == 2 else 0)
    p = 0 if C is None else C.shape[0]
    try:
        return LinearSystem(A, B, C=C, dt=None if dt is True else float(dt),
                            state_names=_control_labels(system, "state_labels", "x", n),
                            input_names=_control_labels(system, "input_labels", "u", m),
                            output_names=_control_labels(system, "output_labels", "y", p) if p else None)
    except InputError as err:
        raise InputError(f"{name}.{err.where}", err.what) from None


def accepts_state_space(design):
    """Let a design function take a python-control ``StateSpace`` wherever it takes a ``LinearSystem``; the
    design it returns keeps the system's ``dt`` and signal names (``design.signals``, saved with it)."""
    import functools

    @functools.wraps(design)
    def wrapper(system, *args, **kwargs):
        system = as_linear_system(system)
        out = design(system, *args, **kwargs)
        if system.signals and hasattr(out, "with_signals"):
            out.with_signals(system.signals)
        return out

    return wrapper


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete-time LQ gain, with the sign convention u = K x (so A + B K is stable).

    The sign is the thesis' (K_bar of (3.6), u = K_bar x + v) and that of every gain in stochmpc (``K=`` of the
    design functions, ``design.K``). python-control's ``control.dlqr`` returns the opposite sign, for u = -K x:
    ``lqr_gain(A, B, Q, R)[0] == -control.dlqr(A, B, Q, R)[0]``.

    Parameters
    ----------
    A, B : array_like
        State (n x n) and input (n x m) matrices.
    Q, R : array_like
        State (n x n, positive semidefinite) and input (m x m, positive definite) weights of
        sum_t x' Q x + u' R u.

    Returns
    -------
    K : numpy.ndarray
        The gain (m x n) of u = K x: K = -(R + B' P B)^{-1} B' P A.
    P : numpy.ndarray
        The stabilising solution (n x n) of the discrete algebraic Riccati equation.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> K, P = sm.lqr_gain(np.eye(1), np.eye(1), np.eye(1), np.eye(1))
    >>> print(np.round(K, 4), np.round(P, 4))          # the golden ratio: P = 1.618, K = -1/P
    [[-0.618]] [[1.618]]
    >>> bool(abs(1 + K[0, 0]) < 1)                      # A + B K is stable
    True
    """
    from ._checks import weight_matrix

    A = as_matrix("A", A)
    n = A.shape[0]
    if A.shape != (n, n):
        raise InputError("A", f"must be square, has shape {A.shape}")
    B = as_matrix("B", B, n)
    Q = weight_matrix("Q", Q, n, definite=False)
    R = weight_matrix("R", R, B.shape[1], definite=True)
    try:
        P = sla.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        raise InputError("Q", "the LQ problem has no stabilising solution: (A, B) not stabilisable or (Q, A) "
                         "not detectable") from None
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


def lyapunov_cost(Phi: np.ndarray, Qbar: np.ndarray) -> np.ndarray:
    """S with Phi' S Phi - S = -Qbar, thesis (3.15) with Qbar = Q + K' R K."""
    S = sla.solve_discrete_lyapunov(Phi.T, Qbar)
    return 0.5 * (S + S.T)


def stationary_covariance(Phi: np.ndarray, Wx: np.ndarray) -> np.ndarray:
    """X with X = Phi X Phi' + Wx, thesis (3.23) with Wx = Bw Wbar Bw'."""
    X = sla.solve_discrete_lyapunov(Phi, Wx)
    return 0.5 * (X + X.T)


def spectral_radius(M: np.ndarray) -> float:
    """Largest eigenvalue modulus."""
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


@dataclass(frozen=True, eq=False)
class Preview:
    """What is known in advance: x_{t+1} = A x_t + B u_t + offset_t + Bw w_t, and time-varying bounds.

    ``offset[t]`` is the known additive term of step t (e.g. B_d d_bar_t of (4.17), forecasts and
    schedules); ``bound_delta[t, i]`` is added to the bound of scalar constraint i at time t (e.g.
    the nightly relaxation of (4.18)). Beyond the last row the last row is held.
    """

    offset: np.ndarray        # (T, n)
    bound_delta: np.ndarray   # (T, n_constraints)

    def __post_init__(self):
        off = np.atleast_2d(np.asarray(self.offset, dtype=float))
        bd = np.asarray(self.bound_delta, dtype=float)
        bd = bd.reshape(off.shape[0], -1) if bd.size else np.zeros((off.shape[0], 0))
        if bd.shape[0] != off.shape[0]:
            raise InputError("preview.bound_delta", f"must have {off.shape[0]} rows like preview.offset")
        if not (np.all(np.isfinite(off)) and np.all(np.isfinite(bd))):
            raise InputError("preview", "offsets and bound changes must be finite")
        off.setflags(write=False)
        bd.setflags(write=False)
        object.__setattr__(self, "offset", off)
        object.__setattr__(self, "bound_delta", bd)

    @property
    def length(self) -> int:
        return self.offset.shape[0]

    def offsets(self, t: int, count: int) -> np.ndarray:
        """offset_t .. offset_{t+count-1}, (count, n)."""
        idx = np.minimum(np.arange(t, t + count), self.length - 1)
        return self.offset[idx]

    def deltas(self, t: int, count: int) -> np.ndarray:
        """bound_delta at times t .. t+count-1, (count, n_constraints)."""
        idx = np.minimum(np.arange(t, t + count), self.length - 1)
        return self.bound_delta[idx]
