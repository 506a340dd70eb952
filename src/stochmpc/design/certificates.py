"""Certificates of a p-SMPC design: Theorem 1, condition (3.29) and the bound on E||x||^2."""

from __future__ import annotations

import numpy as np


def theorem1_certificate(design) -> dict:
    """Evaluate (3.29): (N + l_max(S)/l_min(Q)) / l_min(Q) tr(S Bw W Bw') < rho min(sigma_bar^2, l_min(X_bar)).

    The condition holds for some rho in (0, 1) iff lhs < min(sigma_bar^2, l_min(X_bar)); the
    smallest admissible rho is lhs / rhs. Theorem 1's asymptotic bound is
    (1 / (rho l_min(Q))) (N + l_max(S)/l_min(Q)) tr(S Bw W Bw') = lhs / rho; as rho -> 1 it is lhs,
    which we report as ``bound_mean_square`` (with ``rho_min`` for the strictest reading).
    sigma_bar is the radius of the largest origin-centred ball in X_f.
    """
    lmin_Q = float(np.linalg.eigvalsh(design.Q).min())
    lmax_S = float(np.linalg.eigvalsh(design.S).max())
    tr = float(np.trace(design.S @ design.Bw @ design.W @ design.Bw.T))
    norms = np.linalg.norm(design.terminal_H, axis=1)
    sigma_bar = float(np.min(design.terminal_h / norms)) if len(norms) else np.inf
    lmin_X = float(np.linalg.eigvalsh(design.Xbar).min())
    rhs = min(sigma_bar**2, lmin_X)
    if lmin_Q <= 0:
        return {"holds": False, "lhs": np.inf, "rhs": rhs, "rho_min": None, "sigma_bar": sigma_bar,
                "lambda_min_Xbar": lmin_X, "bound_mean_square": np.inf, "trace_SBwWBw": tr}
    lhs = (design.N + lmax_S / lmin_Q) / lmin_Q * tr
    holds = bool(lhs < rhs)
    return {"holds": holds, "lhs": lhs, "rhs": rhs, "rho_min": lhs / rhs if rhs > 0 else None,
            "sigma_bar": sigma_bar, "lambda_min_Xbar": lmin_X, "bound_mean_square": lhs,
            "trace_SBwWBw": tr}
