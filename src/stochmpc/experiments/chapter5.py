"""Chapter 5 experiments on the output-feedback double integrator of §5.7: Figs. 5.1-5.3, Table 5.1."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..cases import builtin_case
from ..cases.runner import run_case
from ..control.psmpc import feasible_initial_states
from .base import Context, experiment, row, save_figure

# (label, method, tightening): (1) Gaussian, (2) distribution unknown (Cantelli)
VARIANTS = (("p-SMPCc (1)", "psmpc-of-fixed", "gaussian"), ("p-SMPCc (2)", "psmpc-of-fixed", "cantelli"))
THESIS_TABLE51 = {
    "p-SMPCc (1)": (-0.3395, 0.0608, -0.0125, 0.3298, 0.0358, 0.0058),
    "p-SMPCc (2)": (-0.3395, 0.0608, -0.0125, 0.3298, 0.0358, 0.0058),
    "p-SMPCl (1)": (-0.2615, 0.0505, -0.0102, 0.2521, 0.0355, 0.0080),
    "p-SMPCl (2)": (-0.2649, 0.0535, -0.0106, 0.2498, 0.0354, 0.0080),
}
QUANTITIES = ("overshoot on E{x1(k)}", "overshoot on E{x2(k)}", "overshoot on E{u(k)}",
              "max variance of x1(k)", "max variance of x2(k)", "max variance of u(k)")


def _case(tightening: str):
    return builtin_case("of-double-integrator").with_controller(tightening=tightening)


def _campaign(ctx: Context, label: str, method: str, tightening: str):
    key = ("of", label)
    if key not in ctx.cache:
        ctx.cache[key] = run_case(_case(tightening), method, runs=ctx.runs(200, 40), workers=ctx.workers,
                                  executor=ctx.executor, progress=ctx.progress, keep_trajectories=10**6)
    return ctx.cache[key]


def overshoot(mean: np.ndarray) -> float:
    """Extreme of a mean trajectory beyond 0, opposite in sign to its largest excursion and after it (0 if none)."""
    k = int(np.argmax(np.abs(mean)))
    after = mean[k:]
    return float(min(after.min(), 0.0)) if mean[k] > 0 else float(max(after.max(), 0.0))


def _trajectories(run):
    X = np.array([r.x[:-1] for r in run.result.records])
    U = np.array([r.u for r in run.result.records])
    return X, U


def exp_fig51(ctx: Context) -> dict:
    from ..cases.methods import get_method

    fig, ax = plt.subplots(figsize=(6, 5))
    rows = []
    for (label, method, tight), style in zip(VARIANTS, ("b-", "r--")):
        case = _case(tight)
        _, factory = get_method(method).build(case)
        ctrl = factory()
        V = feasible_initial_states(ctrl._inner)
        ax.fill(V[:, 0], V[:, 1], alpha=0.15, color=style[0])
        ax.plot(np.append(V[:, 0], V[0, 0]), np.append(V[:, 1], V[0, 1]), style, label=label)
        area = 0.5 * abs(np.dot(V[:, 0], np.roll(V[:, 1], 1)) - np.dot(V[:, 1], np.roll(V[:, 0], 1)))
        rows.append(row("area of the feasible set of x_hat_0", area, None, method=method, variant=label))
        rows.append(row("x0 = (5, -1.5) is feasible (1 = yes)", _inside(V, np.array([5.0, -1.5])), True,
                        method=method, variant=label))
    ax.plot(5, -1.5, "ko", label="x0 of Figs. 5.2-5.3")
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, ctx.out / "fig-5.1.png")
    return experiment("fig-5.1", "Feasible sets of output-feedback p-SMPC", rows, ["fig-5.1.png"],
                      "Computed as the exact projection onto x_hat_0 of the S1 problem's constraint polytope at t = 0 "
                      "(support LPs in 90 directions), with Sigma_0 = diag(P, 0), P the stationary estimation error "
                      "covariance. (1) Gaussian tightening, (2) Cantelli. The p-SMPCl variants are not implemented yet.")


def _inside(V: np.ndarray, p: np.ndarray) -> bool:
    edges = np.roll(V, -1, axis=0) - V
    cross = edges[:, 0] * (p[1] - V[:, 1]) - edges[:, 1] * (p[0] - V[:, 0])
    return bool(np.all(cross >= -1e-9) or np.all(cross <= 1e-9))


def _band_plot(ax, series: np.ndarray, title: str):
    t = np.arange(series.shape[1])
    for s in series[:200]:
        ax.plot(t, s, color="0.8", lw=0.5)
    mean, std = series.mean(axis=0), series.std(axis=0)
    ax.plot(t, mean, "k-", lw=1.5, label="mean")
    ax.plot(t, mean + std, ":", color="0.3", label="mean ± std")
    ax.plot(t, mean - std, ":", color="0.3")
    ax.plot(t, series.max(axis=0), "--", color="0.4", label="min / max")
    ax.plot(t, series.min(axis=0), "--", color="0.4")
    ax.set_title(title)
    ax.set_xlabel("k")


def exp_fig52(ctx: Context) -> dict:
    fig, axes = plt.subplots(len(VARIANTS), 2, figsize=(11, 3.6 * len(VARIANTS)), squeeze=False)
    rows = []
    for i, (label, method, tight) in enumerate(VARIANTS):
        run = _campaign(ctx, label, method, tight)
        X, _ = _trajectories(run)
        _band_plot(axes[i, 0], X[:, :, 0], f"{label}: x1")
        _band_plot(axes[i, 1], X[:, :, 1], f"{label}: x2")
        axes[i, 1].axhline(2.0, color="r", ls="--", lw=0.8)
        rows.append(row("violation frequency of x2 <= 2", run.document["constraints"][0]["violation_rate"], None,
                        method=method, variant=label, ci=run.document["constraints"][0]["violation_ci95"], p=0.1))
    axes[0, 0].legend(fontsize=8)
    save_figure(fig, ctx.out / "fig-5.2.png")
    return experiment("fig-5.2", "State trajectories, 200 runs from (5, -1.5)", rows, ["fig-5.2.png"],
                      "Light: runs; solid: sample mean; dotted: mean ± sample std; dashed: min/max.")


def exp_fig53(ctx: Context) -> dict:
    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(5.5 * len(VARIANTS), 3.6), squeeze=False)
    rows = []
    for i, (label, method, tight) in enumerate(VARIANTS):
        run = _campaign(ctx, label, method, tight)
        _, U = _trajectories(run)
        _band_plot(axes[0, i], U[:, :, 0], f"{label}: u")
        for b in (1.0, -1.0):
            axes[0, i].axhline(b, color="r", ls="--", lw=0.8)
        rows += [row("violation frequency of " + c["name"], c["violation_rate"], None, method=method, variant=label,
                     ci=c["violation_ci95"], p=c["p"]) for c in run.document["constraints"][1:]]
    axes[0, 0].legend(fontsize=8)
    save_figure(fig, ctx.out / "fig-5.3.png")
    return experiment("fig-5.3", "Input trajectories, 200 runs from (5, -1.5)", rows, ["fig-5.3.png"], "")


def exp_table51(ctx: Context) -> dict:
    rows = []
    for label, method, tight in VARIANTS:
        run = _campaign(ctx, label, method, tight)
        X, U = _trajectories(run)
        ours = (overshoot(X[:, :, 0].mean(axis=0)), overshoot(X[:, :, 1].mean(axis=0)), overshoot(U[:, :, 0].mean(axis=0)),
                X[:, :, 0].var(axis=0).max(), X[:, :, 1].var(axis=0).max(), U[:, :, 0].var(axis=0).max())
        for q, o, t in zip(QUANTITIES, ours, THESIS_TABLE51[label]):
            rows.append(row(q, o, t, method=method, variant=label))
    for label in ("p-SMPCl (1)", "p-SMPCl (2)"):
        for q, t in zip(QUANTITIES, THESIS_TABLE51[label]):
            rows.append(row(q, None, t, method="psmpc-of", variant=label, status="not implemented yet"))
    return experiment("table-5.1", "Dynamic behaviour of output-feedback p-SMPC (§5.7)", rows, [],
                      "Overshoot: the extreme of the sample-mean trajectory beyond 0, opposite in sign to its largest "
                      "excursion and after it. Variances are sample variances over the runs at each k, maximised over k.")


EXPERIMENTS = {"fig-5.1": exp_fig51, "fig-5.2": exp_fig52, "fig-5.3": exp_fig53, "table-5.1": exp_table51}
