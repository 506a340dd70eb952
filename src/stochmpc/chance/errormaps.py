"""Error maps E_i of e_{t+i} = E_i w_t for the three control strategies of Section 2.2.2.

Each function returns an array ``E`` of shape (N, n, N n_w): ``E[i-1]`` is E_i of (2.11), the
map from the stacked disturbance w_t = [w_t; ...; w_{t+N-1}] to the error i steps ahead.
"""

from __future__ import annotations

import numpy as np

from .._checks import InputError, as_int, as_matrix


def _check(A, B, Bw, N):
    A = as_matrix("A", A)
    n = A.shape[0]
    B = as_matrix("B", B, n, None)
    Bw = as_matrix("Bw", Bw, n, None)
    return A, B, Bw, as_int("N", N, minimum=1)


def open_loop_error_maps(A, Bw, N) -> np.ndarray:
    """Open-loop strategy u = u_bar (2.12): E_i is the i-th block row of [A^{i-1-j} Bw]."""
    A = as_matrix("A", A)
    Bw = as_matrix("Bw", Bw, A.shape[0], None)
    return state_feedback_error_maps(A, np.zeros((A.shape[0], 1)), Bw, np.zeros((1, A.shape[0])), N)


def state_feedback_error_maps(A, B, Bw, K, N) -> np.ndarray:
    """State feedback (2.14)/(2.16): e_{k+1} = Phi_k e_k + Bw w_k, matrix (2.15).

    ``K`` is one gain (fixed, (2.16)) or a sequence of N gains K_{t..t+N-1} (time-varying, (2.14)).
    """
    A, B, Bw, N = _check(A, B, Bw, N)
    gains = np.asarray(K, dtype=float)
    if gains.ndim == 2:
        gains = np.repeat(gains[None], N, axis=0)
    if gains.shape != (N, B.shape[1], A.shape[0]):
        raise InputError("K", f"must be {B.shape[1]}x{A.shape[0]} or a sequence of N={N} such gains")
    n, nw = Bw.shape
    E = np.zeros((N, n, N * nw))
    for i in range(1, N + 1):
        M = Bw.copy()
        for j in range(i - 1, -1, -1):       # contribution of w_{t+j} to e_{t+i}
            E[i - 1, :, j * nw:(j + 1) * nw] = M
            if j > 0:
                M = (A + B @ gains[j]) @ M
    return E


def disturbance_feedback_error_maps(A, B, Bw, Theta, N) -> np.ndarray:
    """Affine disturbance feedback u = c + Theta w (2.13): E = (open-loop map) + (input map) Theta.

    ``Theta`` is the (N m) x (N n_w) strictly block-lower-triangular gain of (2.13).
    """
    A, B, Bw, N = _check(A, B, Bw, N)
    m, nw = B.shape[1], Bw.shape[1]
    Theta = as_matrix("Theta", Theta, N * m, N * nw)
    for i in range(N):
        if np.any(Theta[i * m:(i + 1) * m, i * nw:]):
            raise InputError("Theta", "must be strictly block-lower-triangular (causality)")
    Ew = open_loop_error_maps(A, Bw, N)
    Eu = open_loop_error_maps(A, B, N)
    return Ew + np.einsum("inj,jk->ink", Eu, Theta)


def theta_from_state_feedback(A, B, Bw, K, N) -> np.ndarray:
    """The disturbance-feedback gain that reproduces fixed-gain state feedback u = K e (cf. [55]).

    theta_{k,j} = K Phi^{k-1-j} Bw for j < k, Phi = A + B K.
    """
    A, B, Bw, N = _check(A, B, Bw, N)
    K = as_matrix("K", K, B.shape[1], A.shape[0])
    m, nw = B.shape[1], Bw.shape[1]
    Phi = A + B @ K
    Theta = np.zeros((N * m, N * nw))
    for k in range(1, N):
        M = Bw.copy()
        for j in range(k - 1, -1, -1):
            Theta[k * m:(k + 1) * m, j * nw:(j + 1) * nw] = K @ M
            M = Phi @ M
    return Theta


def accumulated_error_rows(Phi: np.ndarray, Bw: np.ndarray, a: np.ndarray, steps: int) -> list[np.ndarray]:
    """Rows a' Phi^i Bw, i = 0..steps-1: the weights of w after ``steps`` closed-loop steps."""
    rows, v = [], np.asarray(a, dtype=float)
    for _ in range(steps):
        rows.append(Bw.T @ v)
        v = Phi.T @ v
    return rows


__all__ = [
    "open_loop_error_maps", "state_feedback_error_maps", "disturbance_feedback_error_maps",
    "theta_from_state_feedback", "accumulated_error_rows"
]
