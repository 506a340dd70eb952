"""The building benchmark of §4.3: Figs. 4.11-4.14 and the energy/violation comparison (``building``)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .._checks import InputError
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
    """Mean heating energy per run (kWh): sum over zones and steps of |u| times the step length."""
    return run.document["building"]["heating_energy_kwh"]["mean"]


def _kelvin_hours(run) -> float:
    """Mean comfort violation per run (K h): how far the zones lie outside their bands, times the step length."""
    return run.document["building"]["comfort_violation_kelvin_hours"]["mean"]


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
    axes[0].set_xlabel("t (days)")
    axes[0].set_ylabel("forecast error e (C)")
    axes[0].set_title("one sample path of (4.20), 20-minute steps")
    axes[1].hist(e[200:], bins=60, density=True, color="C1")
    axes[1].set_xlabel("forecast error e (C)")
    axes[1].set_ylabel("probability density (1/C)")
    axes[1].set_title("its histogram after the first 200 steps")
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
        ax.plot(hours, 26.0 + delta[:, 2 * z], "r--", lw=1, label="comfort band (day and night)")
        ax.plot(hours, -(-22.0 + delta[:, 2 * z + 1]), "r--", lw=1)
        ax.set_ylabel(f"zone {z + 1} temperature (C)")
    axes[0].plot([], [], color="C0", alpha=0.5, lw=0.7, label=f"zone temperature, {len(X)} runs")
    axes[0].legend(fontsize=8, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2, frameon=False)  # above the panel
    axes[-1].set_xlabel("t (h)")
    axes[0].set_title(f"Building, {TITLES[method]}: {len(X)} runs", loc="left")
    save_figure(fig, ctx.out / f"{name}.png")
    rows = [row("comfort violation frequency", _comfort_violation(run), THESIS_VIOLATION.get(method), method=method,
                runs=run.result.runs),
            row("heating energy per run (kWh)", _energy_kwh(run), None, method=method, unit="kWh"),
            row("comfort violation per run (K h)", _kelvin_hours(run), None, method=method, unit="K h")]
    return experiment(name, f"Building (§4.3): zone temperatures with {TITLES[method]}", rows, [f"{name}.png"], "")


def exp_building(ctx: Context) -> dict:
    rows = []
    for method in METHODS:
        run = _campaign(ctx, method)
        d = run.document
        rows.append(row("comfort violation frequency", _comfort_violation(run), THESIS_VIOLATION.get(method),
                        method=method, runs=run.result.runs, steps=run.result.scenario.steps))
        rows.append(row("heating energy per run (kWh)", _energy_kwh(run), None, method=method, unit="kWh",
                        ci=d["building"]["heating_energy_kwh"]["ci95"]))
        rows.append(row("comfort violation per run (K h)", _kelvin_hours(run), None, method=method, unit="K h",
                        ci=d["building"]["comfort_violation_kelvin_hours"]["ci95"]))
        rows.append(row("computation time per step", d["step_time_ms"]["median"] / 1e3, None, method=method,
                        unit="s", statistic="median"))
        rows.append(row("softened or infeasible steps", (d["softened_steps"] or 0) + d["infeasible_steps"], None,
                        method=method))
        sat = d.get("saturated_steps")
        rows.append(row("heater-steps with the input clipped to the heaters' range (fraction)",
                        sum(sat) / (run.result.runs * run.result.scenario.steps * len(sat)) if sat is not None
                        else None, None, method=method, per_heater=d["building"].get("saturated_step_fraction")))
    cost_rule = _campaign(ctx, "psmpc-fixed", builtin_case("building").with_controller(reset_policy="cost"),
                          key=("building", "psmpc-fixed", "cost"))
    rows.append(row("comfort violation frequency", _comfort_violation(cost_rule), None, method="psmpc-fixed",
                    variant="reset_policy = cost (§3.2.4)"))
    rows.append(row("comfort violation per run (K h)", _kelvin_hours(cost_rule), None, method="psmpc-fixed",
                    variant="reset_policy = cost (§3.2.4)", unit="K h"))
    # the thesis' own weights: R = 100 for the stochastic methods, 10 for nominal and robust (§4.3.3-§4.3.5)
    split = builtin_case("building").with_controller(R=100.0 * np.eye(3))
    for method in ("psmpc-fixed", "ifsmpc", "tsmpc", "avsmpc"):
        run = _campaign(ctx, method, split, key=("building", method, "R100"))
        rows.append(row("comfort violation frequency", _comfort_violation(run), THESIS_VIOLATION.get(method),
                        method=method, variant="thesis weights: R = 100 (nominal, robust: R = 10)"))
        rows.append(row("heating energy per run (kWh)", _energy_kwh(run), None, method=method, unit="kWh",
                        variant="thesis weights: R = 100 (nominal, robust: R = 10)"))
        rows.append(row("comfort violation per run (K h)", _kelvin_hours(run), None, method=method, unit="K h",
                        variant="thesis weights: R = 100 (nominal, robust: R = 10)"))
    return experiment("building", "Building (§4.3): violation frequency and energy per method", rows, [],
                      "p^x = 0.2 per comfort bound; every method on the same weather and forecast-error draws, with "
                      "the same Q = C'C, R = 10 I and fixed gain K (LQ of gain_R = 0.3 I), unless a row names the "
                      "thesis' weights. Robust, t-SMPC and av-SMPC assume |w| <= 2 C. The thesis reports 0.16 (av-SMPC) "
                      "and 0.10 (p-SMPC) on its OpenBuild model of a Lausanne building; ours is an RC model of our own. "
                      "Energy: the sum over zones and 20-minute steps of |u| (kW) times the step; comfort in K h: how "
                      "far the zones lie outside their bands, times the step length. The heaters' limits 0 <= u <= "
                      "(10, 3, 10) kW are the plant's ([building] heaters = 'chance', the thesis' formulation): the "
                      "methods design with the heater rows as they treat input rows, and the simulator clips every "
                      "method's input to the range (energy and comfort "
                      "see the applied input); 'heater-steps with the input clipped' counts how often a method "
                      "asked for more, or for cooling.")


EXPERIMENTS = {"fig-4.11": exp_fig411, "building": exp_building,
               **{name: (lambda m, n: (lambda ctx: _zones_figure(ctx, m, n)))(method, name)
                  for method, name in FIGURE_OF.items()}}


# ------------------------------------------------------------------------------------- the trade-off front
TRADEOFF_P = (0.05, 0.1, 0.2, 0.3, 0.4)             # p^x of every comfort bound: the stochastic methods' knob
TRADEOFF_WMAX = (0.5, 1.0, 1.5, 2.0, 3.0)           # |w| <= w_max: robust MPC's knob (C)
TRADEOFF_METHODS = ("psmpc-fixed", "ifsmpc", "tsmpc", "avsmpc", "robust", "nominal")
TRADEOFF_DAYS = 12.9                                # + the 24 h horizon: all 14 days of the weather excerpt


def _tradeoff_case(days: float):
    from ..cases import builtin_table, case_from_dict

    table = builtin_table("building")
    table["building"] = {**table["building"], "days": days}
    table.get("controller", {}).pop("overrides", None)
    return case_from_dict(table, default_name="building")


def _knobs(method: str, quick: bool):
    if method == "nominal":
        return [None]
    values = TRADEOFF_WMAX if method == "robust" else TRADEOFF_P
    return [values[1], values[2], values[4]] if quick else list(values)


TRADEOFF_WHY = (
    "\nWhy, where the rows show it (properties of the methods, not measurements): t-SMPC's p sets only the first "
    "predicted step's tightening, later steps keep worst-case margins for |w| <= 2 (4.4), so its margin above the front "
    "grows with p; ifsmpc corrects a realised error with the fixed gain K alone, and K ignores the heaters' range, so its "
    "asked input can leave that range; its violation frequency is what its guarantee bounds, not "
    "their depth (the 'tube-gain check' rows: a stiffer K, gain_R from 0.3 to 0.03 at p = 0.2).")


def _ci_text(ci) -> str:
    return "[n/a]" if ci is None or any(np.isnan(ci)) else f"[{ci[0]:.3g}, {ci[1]:.3g}]"


def paired_domination(points: dict, by: str, label: str) -> tuple[np.ndarray, np.ndarray, int]:
    """Run by run on the paired draws, ``by`` minus ``label``: energy and K h differences, and in how many runs
    ``by`` dominates (no more of either, less of one)."""
    de, dk = points[by][2] - points[label][2], points[by][3] - points[label][3]
    return de, dk, int(np.sum((de <= 0) & (dk <= 0) & ((de < 0) | (dk < 0))))


def tradeoff_findings(points: dict, dominated: dict, margins: dict, clipped: dict) -> str:
    """The findings of this sweep, from its own numbers: every dominated point with the paired differences to the
    point nearest in energy that dominates it (t-intervals over the runs, and in how many runs the domination holds
    run by run), every stochastic point's margin to robust MPC's front, and the methods that asked for inputs beyond
    the heaters' range.

    ``points``, ``dominated`` and ``margins`` as :func:`dominance_and_margins` takes and returns them; ``clipped``:
    {label: fraction of heater-steps whose asked input left the range}.
    """
    lines = []
    for label, (method, _knob, _e, _kh) in points.items():
        if label not in dominated:
            if method not in ("robust", "nominal"):
                lines.append(f"* {label} is dominated by no point of the sweep.")
            continue
        by = dominated[label][0]
        de, dk, both = paired_domination(points, by, label)
        lines.append(f"* {label} is dominated by {by}: {by} minus {label} is {de.mean():.3g} kWh {_ci_text(_t_interval(de))} "
                     f"and {dk.mean():.3g} K h {_ci_text(_t_interval(dk))}; dominated run by run in {both} of {de.size} runs.")
    for label, mg in margins.items():
        lines.append(f"* {label} lies {mg['mean']:+.3g} K h {_ci_text(mg['ci95'])} from robust MPC's front at its energy "
                     f"(below it in {mg['runs_below']} of {mg['runs']} runs).")
    over = {k: v for k, v in clipped.items() if v}
    counted = any(v is not None for v in clipped.values())
    lines.append("* Asked beyond the heaters' range (fraction of heater-steps): " + (
        ", ".join(f"{k} {v:.3g}" for k, v in over.items()) if over else
        "no point, at any step" if counted else "not counted (the simulator had no heater limits)") + ".")
    return "\nFindings of this run (computed from the rows above; intervals: t over the paired runs):\n" + "\n".join(lines)


TRADEOFF_RUNS = (6, 2)                              # paired runs per point (full, quick): identical draws at every point
GAIN_CHECK_RUNS, GAIN_CHECK_DAYS = (6, 2), (5.0, 1.0)   # the tube-gain check (full, quick)
TRADEOFF_QUICK_DAYS = 2.0                           # the quick variant's sweep (full: TRADEOFF_DAYS)


def _point(ctx: Context, case, method: str, knob):
    """One point of the sweep: its document and the per-run (energy kWh, K h) on the shared draws."""
    c = case.with_controller(disturbance_bound=knob) if method == "robust" else (
        case if knob is None else case.with_risk("output", knob))
    run = run_case(c, method, runs=ctx.runs(*TRADEOFF_RUNS), workers=ctx.workers, executor=ctx.executor,
                   progress=ctx.progress)
    info, res = c.building, run.result
    energy = res.input_abs_sum * info["step_hours"]
    kh = res.excess[:, info["comfort_rows"]].sum(axis=1) * info["step_hours"]
    return run.document, np.asarray(energy, dtype=float), np.asarray(kh, dtype=float)


def _label(method: str, knob) -> str:
    return method if knob is None else f"{method} {'w' if method == 'robust' else 'p'}={knob:g}"


def _dominates(a, b) -> bool:
    """a dominates b in (energy, K h): both lower or equal, one strictly lower (on the means over the paired runs)."""
    return a[0] <= b[0] and a[1] <= b[1] and (a[0] < b[0] or a[1] < b[1])


def _t_interval(v: np.ndarray) -> list[float]:
    """95 % Student-t interval of the mean over runs (runs are the independent unit); [nan, nan] for one run."""
    from scipy.stats import t as student

    v = np.asarray(v, dtype=float)
    if v.size < 2:
        return [float("nan"), float("nan")]
    half = float(student.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size))
    return [float(v.mean() - half), float(v.mean() + half)]


def non_dominated_front(points: list) -> list:
    """The points (energy, K h, ...) no other of them dominates, sorted by energy (K h then falls along it)."""
    keep = [p for p in points if not any(_dominates(q, p) for q in points if q is not p)]
    return sorted(keep, key=lambda p: (p[0], p[1]))


def _front_at(front_e: np.ndarray, front_kh: np.ndarray, e: float) -> float:
    """Robust MPC's front at energy e: linear between its points, and along its end segment just outside them
    (a run whose energy falls a little outside the front's range in that run)."""
    if e <= front_e[0]:
        i = 0
    elif e >= front_e[-1]:
        i = front_e.size - 2
    else:
        return float(np.interp(e, front_e, front_kh))
    slope = (front_kh[i + 1] - front_kh[i]) / (front_e[i + 1] - front_e[i])
    return float(front_kh[i] + slope * (e - front_e[i]))


def dominance_and_margins(points: dict) -> tuple[dict, list, dict]:
    """From the sweep's points {label: (method, knob, energy per run, K h per run)}: which point dominates which
    (on the means), robust MPC's non-dominated front, and every stochastic point's margin to it.

    Returns (dominated: {label: [dominating labels, nearest in energy first]}, front: [labels by energy],
    margins: {label: dict}). A margin is K h above the front at the point's own energy, computed run by run on
    the paired draws (that run's front through the front's robust points, at that run's energy), so its
    interval is a t-interval over the runs."""
    means = {k: (float(v[2].mean()), float(v[3].mean()), k) for k, v in points.items()}
    dominated = {}
    for k, a in means.items():
        by = [q[2] for q in means.values() if q is not a and _dominates(q, a)]
        if by:
            dominated[k] = sorted(by, key=lambda j: abs(means[j][0] - a[0]))
    robust = [means[k] for k, v in points.items() if v[0] == "robust"]
    front = [f[2] for f in non_dominated_front(robust)]
    margins = {}
    if len(front) >= 2:
        lo_e, hi_e = means[front[0]][0], means[front[-1]][0]
        fe = np.array([points[k][2] for k in front])          # (front points, runs)
        fk = np.array([points[k][3] for k in front])
        for k, (method, _knob, e, kh) in points.items():
            if method in ("robust", "nominal") or not lo_e <= means[k][0] <= hi_e:
                continue
            per_run = np.array([kh[r] - _front_at(fe[:, r], fk[:, r], e[r]) for r in range(e.size)])
            ref = float(np.interp(means[k][0], [means[f][0] for f in front], [means[f][1] for f in front]))
            margins[k] = {"mean": float(per_run.mean()), "ci95": _t_interval(per_run),
                          "range": [float(per_run.min()), float(per_run.max())], "runs": int(per_run.size),
                          "runs_below": int(np.sum(per_run < 0)), "of_means": means[k][1] - ref}
    return dominated, front, margins


def _tradeoff_axes(ax, points: dict, dominated: dict, front: list) -> None:
    """The trade-off plot: each method's sweep in its own colour, robust MPC's non-dominated front as a line,
    nominal MPC as a point of its own, every dominated point hollow."""
    from matplotlib.lines import Line2D

    methods = list(dict.fromkeys(v[0] for v in points.values()))
    for i, method in enumerate(methods):
        colour = f"C{i}"
        labels = [k for k, v in points.items() if v[0] == method]
        xy = {k: (float(points[k][2].mean()), float(points[k][3].mean())) for k in labels}
        marker = "s" if method == "nominal" else ("D" if method == "robust" else "o")
        if method == "robust":
            ax.plot([xy[k][0] for k in front], [xy[k][1] for k in front], "-", color=colour, lw=1.6)
        elif len(labels) > 1:                          # the sweep of p, in order (no front claimed)
            ax.plot([xy[k][0] for k in labels], [xy[k][1] for k in labels], ":", color=colour, lw=1.0)
        for k in labels:
            hollow = k in dominated
            ax.plot(*xy[k], marker, color=colour, ms=7, mfc="none" if hollow else colour, mew=1.4)
            knob = points[k][1]
            if knob is not None:
                ax.annotate(f"{'w' if method == 'robust' else 'p'}={knob:g}", xy[k], fontsize=7,
                            textcoords="offset points", xytext=(4, 3), color=colour)
    handles = [Line2D([], [], color=f"C{i}", marker="s" if m == "nominal" else ("D" if m == "robust" else "o"),
                      ls="-" if m == "robust" else (":" if m != "nominal" else "none"),
                      label=("robust MPC; line: its non-dominated front" if m == "robust" else TITLES.get(m, m)))
               for i, m in enumerate(methods)]
    handles.append(Line2D([], [], color="k", marker="o", mfc="none", ls="none",
                          label="hollow: dominated (another point\nhas no more kWh and no more K h)"))
    ax.set_yscale("symlog", linthresh=1.0)
    lo, hi = ax.get_ylim()             # plain numbers as ticks: symlog's own are powers of ten only
    ticks = [v for v in (0, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000) if lo <= v <= hi]
    ax.set_yticks(ticks, [f"{v:g}" for v in ticks])
    ax.minorticks_off()
    ax.legend(handles=handles, fontsize=7.5, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)


def exp_building_tradeoff(ctx: Context) -> dict:
    """Heating energy against comfort violation (kelvin-hours) for every method as its own knob sweeps: p^x for the
    stochastic methods, the assumed disturbance bound for robust MPC; every method with the same Q, R and gain K,
    and the heaters' range applied to every method's input by the simulator."""
    days = TRADEOFF_QUICK_DAYS if ctx.quick else TRADEOFF_DAYS
    case = _tradeoff_case(days)
    rows, fronts, points, docs = [], {}, {}, {}
    for method in TRADEOFF_METHODS:
        pts = []
        for knob in _knobs(method, ctx.quick):
            try:
                d, e_runs, kh_runs = _point(ctx, case, method, knob)
            except InputError as err:       # a knob value the method has no design or start for: a finding
                knob_key = {"w_max": knob} if method == "robust" else ({"p": knob} if knob is not None else {})
                rows.append(row("heating energy per run (kWh)", None, None, method=method,
                                status="no design: " + " ".join(str(err).split())[:160], **knob_key))
                continue
            points[_label(method, knob)] = (method, knob, e_runs, kh_runs)
            docs[_label(method, knob)] = d
            pts.append((float(e_runs.mean()), float(kh_runs.mean()), knob))
        fronts[method] = pts
    dominated, front, margins = dominance_and_margins(points)
    clipped = {}
    for label, (method, knob, _e, _kh) in points.items():
        d = docs[label]
        b = d["building"]
        e, kh = b["heating_energy_kwh"], b["comfort_violation_kelvin_hours"]
        key = {"w_max": knob} if method == "robust" else ({"p": knob} if knob is not None else {})
        key["dominated_by"] = dominated[label][0] if label in dominated else None
        if method == "robust":
            key["on_front"] = int(label in front)
        rows.append(row("heating energy per run (kWh)", e["mean"], None, method=method, ci=e["ci95"], unit="kWh",
                        runs=e["runs"], **key))
        rows.append(row("comfort violation per run (K h)", kh["mean"], None, method=method, ci=kh["ci95"], unit="K h",
                        **key))
        rows.append(row("comfort violation frequency", b["comfort_violation_frequency"], None, method=method,
                        ci=b["comfort_violation_frequency_per_run"]["ci95"], **key))
        zone_steps = b["comfort_violation_frequency"] * 3 * d["steps"]
        rows.append(row("mean depth of a violation (K)", kh["mean"] / (zone_steps * b["step_hours"])
                        if zone_steps else None, None, method=method, unit="K", **key))
        rows.append(row("fallback or infeasible steps", d["fallback_steps"] + d["infeasible_steps"], None,
                        method=method, **key))
        sat = d.get("saturated_steps")
        clipped[label] = sum(sat) / (e["runs"] * d["steps"] * len(sat)) if sat is not None else None
        rows.append(row("heater-steps with the input clipped to the heaters' range (fraction)", clipped[label], None,
                        method=method, per_heater=b.get("saturated_step_fraction"), **key))
        if label in dominated:
            # the evidence, run by run on the paired draws: dominating minus dominated
            by = dominated[label][0]
            de, dk, both = paired_domination(points, by, label)
            common = {"dominated_by": by, "dominated_by_all": ", ".join(dominated[label]), **{
                k_: v_ for k_, v_ in key.items() if k_ != "dominated_by"}}
            rows.append(row("paired difference in energy, dominating - dominated (kWh)", float(de.mean()), None,
                            method=method, ci=_t_interval(de), unit="kWh", range=[float(de.min()), float(de.max())],
                            runs=int(de.size), runs_dominated=both, **common))
            rows.append(row("paired difference in K h, dominating - dominated (K h)", float(dk.mean()), None,
                            method=method, ci=_t_interval(dk), unit="K h", range=[float(dk.min()), float(dk.max())],
                            runs=int(dk.size), runs_dominated=both, **common))
    # margins to robust MPC's non-dominated front (nominal MPC is its own point, not the front's w = 0 end)
    front_text = ", ".join(front)
    for label, mg in margins.items():
        method, knob = points[label][0], points[label][1]
        rows.append(row("K h above robust MPC's front at the same energy", mg["mean"], None, method=method, p=knob,
                        ci=mg["ci95"], unit="K h", range=mg["range"], runs=mg["runs"], runs_below=mg["runs_below"],
                        on_or_below=int(mg["mean"] <= 0), front=front_text, of_means=mg["of_means"],
                        dominated_by=dominated[label][0] if label in dominated else None))
    # the old construction, for comparison only: nominal as the front's w = 0 end (nominal is dominated)
    old = sorted(fronts.get("robust", []) + fronts.get("nominal", []))
    for method in ("psmpc-fixed", "ifsmpc", "tsmpc", "avsmpc"):
        for e_, kh_, knob in fronts.get(method, []):
            if len(old) >= 2 and old[0][0] <= e_ <= old[-1][0]:
                ref = float(np.interp(e_, [f[0] for f in old], [f[1] for f in old]))
                rows.append(row("K h above robust MPC's front at the same energy", kh_ - ref, None, method=method,
                                p=knob, unit="K h", variant="superseded: front through nominal as its w = 0 end"))
    # the shared tube gain: how deep violations go, and what heating costs, as K stiffens (p = 0.2)
    gain_days = GAIN_CHECK_DAYS[1] if ctx.quick else GAIN_CHECK_DAYS[0]
    gain_case = _tradeoff_case(gain_days).with_risk("output", 0.2)
    for g in (0.3, 0.1, 0.03):
        for method in ("ifsmpc", "psmpc-fixed"):
            d = run_case(gain_case.with_controller(gain_R=g * np.eye(3)), method, runs=ctx.runs(*GAIN_CHECK_RUNS),
                         workers=ctx.workers, executor=ctx.executor, progress=ctx.progress).document
            b = d["building"]
            zone_steps = b["comfort_violation_frequency"] * 3 * d["steps"]
            key = {"gain_R": g, "p": 0.2, "days": gain_days}
            rows.append(row("heating energy per run (kWh)", b["heating_energy_kwh"]["mean"], None, method=method,
                            unit="kWh", variant="tube-gain check", **key))
            rows.append(row("comfort violation per run (K h)", b["comfort_violation_kelvin_hours"]["mean"], None,
                            method=method, unit="K h", variant="tube-gain check", **key))
            rows.append(row("mean depth of a violation (K)", b["comfort_violation_kelvin_hours"]["mean"] /
                            (zone_steps * b["step_hours"]) if zone_steps else None, None, method=method, unit="K",
                            variant="tube-gain check", **key))
    fig, ax = plt.subplots(figsize=(11.5, 5.8))
    _tradeoff_axes(ax, points, dominated, front)
    ax.set_xlabel(f"heating energy per run (kWh, {days:g} days)")
    ax.set_ylabel("comfort violation per run (K h; linear below 1, log above)")
    ax.set_title("Building: energy against comfort, same Q, R and gain for every method")
    save_figure(fig, ctx.out / "building-tradeoff.png")
    c = case.controller
    summary = "; ".join(f"{k} by {v[0]}" for k, v in dominated.items()) or "none"
    notes = (f"{ctx.runs(*TRADEOFF_RUNS)} paired runs per point over {days:g} days of the December weather (with the "
             "24 h horizon the forecasts reach the end of the 14-day excerpt): identical weather and forecast-error "
             f"draws for every point. Every method: Q = C'C, R = {float(c.R[0, 0]):g} I, fixed gain K = LQ(A, B, Q, "
             f"gain_R = {float(c.gain_R[0, 0]) if c.gain_R is not None else float(c.R[0, 0]):g} I); p-SMPC uses "
             f"reset_policy = {c.reset_policy}. The heaters' range 0 <= u <= (10, 3, 10) kW is the plant's: the simulator "
             "clips every method's input to them before the plant step (energy, K h and costs see the applied "
             "input); the rows 'heater-steps with the input clipped' count how often a method asked for more (or for "
             "cooling), over heaters, runs and steps (per_heater: each heater's share). The stochastic methods "
             "sweep p^x, robust MPC its assumed |w| <= w_max (t-SMPC and av-SMPC keep w_max = 2). Energy is the sum "
             "of the applied u (kW) over zones and 20-minute steps; K h is the sum over zones and steps of how far a "
             "zone lies outside its band, times the step length.\n"
             "A point is dominated when another point of the sweep uses no more energy and violates no more K h "
             "(means over the paired runs), one of them strictly less; the table flags it (key dominated_by: the "
             "dominating point nearest in energy; dominated_by_all: every one) with the paired differences run by "
             "run (t-interval over runs, their range, and in how many runs the domination holds run-wise); the "
             "figure draws it hollow. Robust MPC's front is the line through its non-dominated w_max points only; "
             "nominal MPC is a point of its own, not the front's w = 0 end. 'K h above robust MPC's front at the "
             "same energy' is computed run by run (that run's front at that run's energy, so the paired draws cancel "
             "the weather), with a t-interval over the runs; it is given for every stochastic point inside the "
             "front's energy range. The 'superseded' rows repeat the old construction (nominal as the w = 0 end) "
             f"for comparison only.\nDominated in this run: {summary}. Front: {front_text or 'fewer than two points'}."
             f"{tradeoff_findings(points, dominated, margins, clipped)}{TRADEOFF_WHY}")
    return experiment("building-tradeoff", "Building: the energy-comfort trade-off of every method (beyond §4.3)",
                      rows, ["building-tradeoff.png"], notes)


EXPERIMENTS["building-tradeoff"] = exp_building_tradeoff
