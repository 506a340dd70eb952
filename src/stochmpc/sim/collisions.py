"""Distances along the continuous path between samples, in closed form.

Under a zero-order hold the linear fleet model (8.1) is a double integrator per axis: within a sample
interval s in [0, tau] a robot's position is p + v s + a s^2 / 2 (a the held acceleration), and the noise
enters as a jump at the next sample. The difference of two such paths (or of a path and a fixed obstacle
centre) is again d(s) = c0 + c1 s + c2 s^2, so ||d(s)||^2 is a quartic whose minimum on [0, tau] lies at an
end or at a real root of its derivative, a cubic. The roots are taken from the cubic's companion matrix,
batched over every pair and step at once; no sub-sampling, so a pass between two samples is never missed.
"""

from __future__ import annotations

import numpy as np


def _cubic_roots_real_part(a3, a2, a1, a0) -> np.ndarray:
    """(P, 3) real parts of the roots of a3 s^3 + a2 s^2 + a1 s + a0, NaN where a root does not exist.

    Complex roots contribute their real part: evaluating the quartic there can only add a candidate point,
    never lower the minimum below its true value, so no case analysis of the discriminant is needed.
    """
    P = a3.shape[0]
    out = np.full((P, 3), np.nan)
    scale = np.maximum.reduce([np.abs(a3), np.abs(a2), np.abs(a1), np.abs(a0)])
    scale = np.where(scale > 0, scale, 1.0)
    b3, b2, b1, b0 = a3 / scale, a2 / scale, a1 / scale, a0 / scale
    cubic = np.abs(b3) > 1e-12
    if cubic.any():
        c = np.zeros((int(cubic.sum()), 3, 3))
        c[:, 0, 0], c[:, 0, 1], c[:, 0, 2] = -b2[cubic] / b3[cubic], -b1[cubic] / b3[cubic], -b0[cubic] / b3[cubic]
        c[:, 1, 0] = c[:, 2, 1] = 1.0
        out[cubic] = np.linalg.eigvals(c).real
    quad = ~cubic & (np.abs(b2) > 1e-12)
    if quad.any():
        disc = b1[quad] ** 2 - 4 * b2[quad] * b0[quad]
        sq = np.sqrt(np.maximum(disc, 0.0))
        out[quad, 0] = (-b1[quad] + sq) / (2 * b2[quad])
        out[quad, 1] = (-b1[quad] - sq) / (2 * b2[quad])
    lin = ~cubic & ~quad & (np.abs(b1) > 1e-12)
    if lin.any():
        out[lin, 0] = -b0[lin] / b1[lin]
    return out


def path_min_distance(c0: np.ndarray, c1: np.ndarray, c2: np.ndarray, tau: float) -> np.ndarray:
    """min over s in [0, tau] of ||c0 + c1 s + c2 s^2||, row by row.

    Parameters
    ----------
    c0, c1, c2 : (..., 2) arrays
        Coefficients of the relative position: offset, relative velocity and half the relative acceleration.
    tau : float
        Length of the interval.

    Returns
    -------
    (...) array
        The exact minimum distance on the interval (to the round-off of a 3 x 3 eigenvalue problem).
    """
    c0, c1, c2 = (np.asarray(c, dtype=float) for c in (c0, c1, c2))
    shape = c0.shape[:-1]
    c0, c1, c2 = (c.reshape(-1, c.shape[-1]) for c in (c0, c1, c2))
    # d/ds ||d||^2 / 2 = (c0 + c1 s + c2 s^2) . (c1 + 2 c2 s)
    a3 = 2 * np.einsum("ij,ij->i", c2, c2)
    a2 = 3 * np.einsum("ij,ij->i", c1, c2)
    a1 = np.einsum("ij,ij->i", c1, c1) + 2 * np.einsum("ij,ij->i", c0, c2)
    a0 = np.einsum("ij,ij->i", c0, c1)
    roots = _cubic_roots_real_part(a3, a2, a1, a0)
    s = np.concatenate([np.zeros((len(c0), 1)), np.full((len(c0), 1), float(tau)),
                        np.clip(np.nan_to_num(roots, nan=0.0), 0.0, tau)], axis=1)       # (P, 5) candidates
    d = c0[:, None, :] + c1[:, None, :] * s[..., None] + c2[:, None, :] * s[..., None] ** 2
    return np.sqrt(np.min(np.einsum("psk,psk->ps", d, d), axis=1)).reshape(shape)
