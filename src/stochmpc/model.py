"""Linear plant with additive noise, x+ = A x + B u + Bw w,  y = C x  (thesis (2.3), (3.1))."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ._checks import InputError, as_matrix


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
        Sample time (kept from a python-control ``StateSpace``; informative only).
    """

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray | None = None
    C: np.ndarray | None = None
    dt: float | None = None

    def __post_init__(self):
        A = as_matrix("A", self.A)
        n = A.shape[0]
        if A.shape[1] != n:
            raise InputError("A", f"must be square, got {A.shape[0]}x{A.shape[1]}")
        B = as_matrix("B", self.B, n, None)
        Bw = np.eye(n) if self.Bw is None else as_matrix("Bw", self.Bw, n, None)
        C = None if self.C is None else as_matrix("C", self.C, None, n)
        if self.dt is not None:
            from ._checks import as_scalar

            object.__setattr__(self, "dt", as_scalar("dt", self.dt, positive=True))
        for k, v in {"A": A, "B": B, "Bw": Bw, "C": C}.items():
            if v is not None:
                v.setflags(write=False)
            object.__setattr__(self, k, v)


    def step(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """One step of (3.1)."""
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


def as_linear_system(system, name: str = "system") -> LinearSystem:
    """A :class:`LinearSystem`, or a discrete-time python-control ``StateSpace`` turned into one (dt kept).

    python-control is not a dependency: any object with ``A, B, C, D`` and a sample time ``dt`` is taken.
    A continuous-time system (dt = 0) is refused, and so is direct feedthrough (outputs here are y = C x).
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
    C = np.asarray(system.C, dtype=float)
    return LinearSystem(np.asarray(system.A, dtype=float), np.asarray(system.B, dtype=float),
                        C=C if C.size else None, dt=None if dt is True else float(dt))


def accepts_state_space(design):
    """Let a design function take a python-control ``StateSpace`` wherever it takes a ``LinearSystem``."""
    import functools

    @functools.wraps(design)
    def wrapper(system, *args, **kwargs):
        return design(as_linear_system(system), *args, **kwargs)

    return wrapper


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon LQ gain with the sign convention u = K x (so A + B K is stable).

    Returns ``(K, P)`` with P the stabilising solution of the discrete algebraic Riccati equation.
    """
    P = sla.solve_discrete_are(A, B, Q, R)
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
