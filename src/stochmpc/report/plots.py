"""Figures (matplotlib, Agg backend): closed-loop runs with constraints and violations."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_runs(case_run, path, max_runs: int = 100) -> None:
    """State (or first two states in the plane), inputs, and violation rate per step."""
    res = case_run.result
    recs = [r for r in res.records if r.x is not None][:max_runs]
    sc = res.scenario
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    for r in recs:
        ax.plot(r.x[:, 0], r.x[:, 1] if r.x.shape[1] > 1 else np.zeros(len(r.x)), color="C0", alpha=0.25, lw=0.8)
    if recs:
        ax.plot(*recs[0].x[0, :2], "ko", label="x0")
    _draw_state_constraints(ax, sc, recs)
    ax.set_xlabel("x0")
    ax.set_ylabel("x1")
    ax.set_title(f"{case_run.case.name} / {case_run.method}: {len(recs)} runs")
    ax.legend(loc="best", fontsize=8)
    ax = axes[1]
    for r in recs:
        ax.step(np.arange(len(r.u)), r.u[:, 0], where="post", color="C1", alpha=0.25, lw=0.8)
    ax.set_xlabel("t")
    ax.set_ylabel("u0")
    ax.set_title("input")
    ax = axes[2]
    for row in case_run.document["constraints"]:
        ax.plot(row["violation_rate_by_step"], marker=".", label=f"{row['name']} (p={row['p']:g})")
        ax.axhline(row["p"], ls="--", lw=0.8, color="gray")
    ax.set_xlabel("t")
    ax.set_ylabel("violation frequency")
    ax.set_title("violations by step")
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _draw_state_constraints(ax, sc, recs) -> None:
    if not recs:
        return
    xs = np.concatenate([r.x[:, :2] for r in recs])
    lo, hi = xs.min(axis=0), xs.max(axis=0)
    pad = 0.1 * (hi - lo + 1e-9)
    gx = np.linspace(lo[0] - pad[0], hi[0] + pad[0], 200)
    owner = getattr(sc, "constraint_owner", None)     # a network: the plane is agent 0's own state
    for k, c in enumerate(sc.constraints):
        if c.kind == "input" or (owner is not None and owner[k] != 0):
            continue
        g = c.a if owner is not None else c.on_state(sc.system)
        if len(g) < 2 or np.any(g[2:]):
            continue
        if abs(g[1]) > 1e-12:
            ax.plot(gx, (c.b - g[0] * gx) / g[1], "r--", lw=1)
        else:
            ax.axvline(c.b / g[0], color="r", ls="--", lw=1)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
