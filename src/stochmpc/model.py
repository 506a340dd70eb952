"""Linear plant with additive noise, x+ = A x + B u + Bw w,  y = C x  (thesis (2.3), (3.1))."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ._checks import InputError, as_matrix


@dataclass(frozen=True, eq=False)
class LinearSystem:
    """Discrete-time linear system (3.1) with additive noise.

    Parameters
    ----------
    A, B : array_like
        State and input matrices (n x n, n x m).
    Bw : array_like, optional
        Noise input matrix (n x n_w); identity of size n by default.
    C : array_like, optional
        Output matrix (p x n), needed by output constraints and output-feedback methods.
    """

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray | None = None
    C: np.ndarray | None = None

    def __post_init__(self):
        A = as_matrix("A", self.A)
        n = A.shape[0]
        if A.shape[1] != n:
            raise InputError("A", f"must be square, got {A.shape[0]}x{A.shape[1]}")
        B = as_matrix("B", self.B, n, None)
        Bw = np.eye(n) if self.Bw is None else as_matrix("Bw", self.Bw, n, None)
        C = None if self.C is None else as_matrix("C", self.C, None, n)
        for k, v in {"A": A, "B": B, "Bw": Bw, "C": C}.items():
            if v is not None:
                v.setflags(write=False)
            object.__setattr__(self, k, v)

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
