"""The building benchmark of §4.3: Figs. 4.11-4.14 and the energy/violation comparison (``building``)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..cases import builtin_case
from ..cases.building import E_AR, E_CONST, E_MA, STEPS_PER_HOUR, W_VAR
from ..cases.runner import run_case
from .base import Context, experiment, row, save_figure

METHODS = ("nominal", "robust", "tsmpc", "avsmpc", "psmpc-fixed", "ifsmpc", "rismpc")
THESIS_VIOLATION = {"avsmpc": 0.16, "psmpc-fixed": 0.10}      # §4.3.5
TITLES = {"nominal": "nominal MPC", "robust": "robust MPC (fixed-gain tube)", "tsmpc": "t-SMPC",
          "avsmpc": "av-SMPC", "psmpc-fixed": "p-SMPC (fixed gains)", "ifsmpc": "indirect-feedback SMPC",
          "rismpc": "recovery-initialisation SMPC"}
FIGURE_OF = {"robust": "fig-4.12", "avsmpc": "fig-4.13", "psmpc-fixed": "fig-4.14"}
TS_KWH = 1.0 / STEPS_PER_HOUR                                   # kW over one 20-minute step, in kWh


def _campaign(ctx: Context, method: str, case=None, key=None):
    key = key or ("building", method)
    if key not in ctx.cache:
        case = case or builtin_case("building")
        days = 2 if ctx.quick else 7
        ctx.cache[key] = run_case(case, method, runs=ctx.runs(20, 3), steps=days * 24 * STEPS_PER_HOUR,
                                  workers=ctx.workers, executor=ctx.executor, progress=ctx.progress,
                                  keep_trajectories=ctx.runs(20, 3))
    return ctx.cache[key]


def _comfort_violation(run) -> float:
    """Fraction of (run, zone, step) triples outside the comfort band of that step."""
    cons = run.document["constraints"][:6]
    return float(sum(c["violation_rate"] for c in cons) / 3)


def _energy_kwh(run) -> float:
    """Mean heating energy per run: sum of the three zones' powers over the steps."""
    U = np.array([r.u for r in run.result.records if r.u is not None])
    return float(U.sum(axis=(1, 2)).mean() * TS_KWH)


def exp_fig411(ctx: Context) -> dict:
    """The forecast-error model (4.20): one sample path and its stationary law."""
    rng = np.random.default_rng(np.random.SeedSequence(0).spawn(1)[0])
    steps = 15 * 24 * STEPS_PER_HOUR
    w = rng.normal(0.0, np.sqrt(W_VAR), steps + 1)
    e = np.zeros(steps + 1)
    for t in range(1, steps):
        e[t + 1] = E_CONST + E_AR * e[t] + E_MA * w[t - 1] + w[t]       # (4.20)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    axes[0].plot(np.arange(steps + 1) / (24 * STEPS_PER_HOUR), e, lw=0.6)
    axes[0].set_xlabel("day")
    axes[0].set_ylabel("forecast error e (C)")
    axes[1].hist(e[200:], bins=60, density=True, color="C1")
    axes[1].set_xlabel("e (C)")
    save_figure(fig, ctx.out / "fig-4.11.png")
    phi = E_AR
    mean = E_CONST / (1 - phi)
    var = W_VAR * (1 + E_MA**2 + 2 * phi * E_MA) / (1 - phi**2)              # ARMA(1,1) variance
    rows = [row("stationary mean of e (C)", float(np.mean(e[200:])), None, closed_form=mean),
            row("stationary std of e (C)", float(np.std(e[200:])), None, closed_form=float(np.sqrt(var)))]
    return experiment("fig-4.11", "Outside-temperature forecast error, model (4.20)", rows, ["fig-4.11.png"],
                      "15 days of (4.20) at the building's 20-minute step; the thesis' Fig. 4.11 shows measured "
                      "errors for Lausanne, 1-15 December 2013, which are not available.")


def _zones_figure(ctx: Context, method: str, name: str) -> dict:
    run = _campaign(ctx, method)
    case = run.case
    X = np.array([r.x for r in run.result.records if r.x is not None])
    steps = X.shape[1] - 1
    hours = np.arange(steps) / STEPS_PER_HOUR
    delta = case.preview.deltas(0, steps)
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for z, ax in enumerate(axes):
        for tr in X[:, :-1, 3 * z]:
            ax.plot(hours, tr, color="C0", alpha=0.25, lw=0.7)
        ax.plot(hours, 26.0 + delta[:, 2 * z], "r--", lw=1)
        ax.plot(hours, -(-22.0 + delta[:, 2 * z + 1]), "r--", lw=1)
        ax.set_ylabel(f"zone {z + 1} (C)")
    axes[-1].set_xlabel("hour")
    axes[0].set_title(f"Building, {TITLES[method]}: {len(X)} runs")
    save_figure(fig, ctx.out / f"{name}.png")
    rows = [row("comfort violation frequency", _comfort_violation(run), THESIS_VIOLATION.get(method), method=method,
                runs=run.result.runs),
            row("heating energy per run (kWh)", _energy_kwh(run), None, method=method)]
    return experiment(name, f"Building (§4.3): zone temperatures with {TITLES[method]}", rows, [f"{name}.png"], "")


def exp_building(ctx: Context) -> dict:
    rows = []
    for method in METHODS:
        run = _campaign(ctx, method)
        d = run.document
        rows.append(row("comfort violation frequency", _comfort_violation(run), THESIS_VIOLATION.get(method),
                        method=method, runs=run.result.runs, steps=run.result.scenario.steps))
        rows.append(row("heating energy per run (kWh)", _energy_kwh(run), None, method=method))
        rows.append(row("computation time per step", d["step_time_ms"]["median"] / 1e3, None, method=method,
                        unit="s", statistic="median"))
        rows.append(row("softened or infeasible steps", (d["softened_steps"] or 0) + d["infeasible_steps"], None,
                        method=method))
    cost_rule = _campaign(ctx, "psmpc-fixed", builtin_case("building").with_controller(reset_policy="cost"),
                          key=("building", "psmpc-fixed", "cost"))
    rows.append(row("comfort violation frequency", _comfort_violation(cost_rule), None, method="psmpc-fixed",
                    variant="reset_policy = cost (§3.2.4)"))
    return experiment("building", "Building (§4.3): violation frequency and energy per method", rows, [],
                      "p^x = 0.2 per comfort bound; every method on the same weather and forecast-error draws. "
                      "Robust, t-SMPC and av-SMPC assume |w| <= 2 C. The thesis reports 0.16 (av-SMPC) and 0.10 "
                      "(p-SMPC) on its OpenBuild model of a Lausanne building; ours is an RC model of our own.")


EXPERIMENTS = {"fig-4.11": exp_fig411, "building": exp_building,
               **{name: (lambda m, n: (lambda ctx: _zones_figure(ctx, m, n)))(method, name)
                  for method, name in FIGURE_OF.items()}}
