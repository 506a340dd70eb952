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
                      "far the zones lie outside their bands, times the step length.")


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


def _point(ctx: Context, case, method: str, knob):
    c = case.with_controller(disturbance_bound=knob) if method == "robust" else (
        case if knob is None else case.with_risk("output", knob))
    run = run_case(c, method, runs=ctx.runs(10, 2), workers=ctx.workers, executor=ctx.executor, progress=ctx.progress)
    return run.document


def exp_building_tradeoff(ctx: Context) -> dict:
    """Heating energy against comfort violation (kelvin-hours) for every method as its own knob sweeps: p^x for the
    stochastic methods, the assumed disturbance bound for robust MPC; every method with the same Q, R and gain K."""
    days = 3.0 if ctx.quick else TRADEOFF_DAYS
    case = _tradeoff_case(days)
    rows, fronts = [], {}
    for method in TRADEOFF_METHODS:
        pts = []
        for knob in _knobs(method, ctx.quick):
            knob_key = {"w_max": knob} if method == "robust" else ({"p": knob} if knob is not None else {})
            try:
                d = _point(ctx, case, method, knob)
            except InputError as err:       # a knob value the method has no design or start for: a finding
                rows.append(row("heating energy per run (kWh)", None, None, method=method,
                                status=" ".join(str(err).split())[:160], **knob_key))
                continue
            b = d["building"]
            e, kh = b["heating_energy_kwh"], b["comfort_violation_kelvin_hours"]
            rows.append(row("heating energy per run (kWh)", e["mean"], None, method=method, ci=e["ci95"], unit="kWh",
                            runs=e["runs"], **knob_key))
            rows.append(row("comfort violation per run (K h)", kh["mean"], None, method=method, ci=kh["ci95"], unit="K h",
                            **knob_key))
            rows.append(row("comfort violation frequency", b["comfort_violation_frequency"], None, method=method,
                            ci=b["comfort_violation_frequency_per_run"]["ci95"], **knob_key))
            zone_steps = b["comfort_violation_frequency"] * 3 * d["steps"]
            rows.append(row("mean depth of a violation (K)", kh["mean"] / (zone_steps * b["step_hours"])
                            if zone_steps else None, None, method=method, unit="K", **knob_key))
            rows.append(row("fallback or infeasible steps", d["fallback_steps"] + d["infeasible_steps"], None,
                            method=method, **knob_key))
            pts.append((e["mean"], kh["mean"], knob))
        fronts[method] = pts
    # robust MPC's front: its points by energy, with nominal MPC as its w_max = 0 end; a stochastic point above it
    # (more K h at the same kWh) is dominated by some robust tuning
    front = sorted(fronts.get("robust", []) + fronts.get("nominal", []))
    for method in ("psmpc-fixed", "ifsmpc", "tsmpc", "avsmpc"):
        for e_, kh_, knob in fronts.get(method, []):
            if len(front) >= 2 and front[0][0] <= e_ <= front[-1][0]:
                ref = float(np.interp(e_, [f[0] for f in front], [f[1] for f in front]))
                rows.append(row("K h above robust MPC's front at the same energy", kh_ - ref, None, method=method,
                                p=knob, unit="K h", on_or_below=int(kh_ <= ref)))
    # the shared tube gain: how deep violations go, and what heating costs, as K stiffens (p = 0.2)
    gain_days = 2.0 if ctx.quick else 5.0
    gain_case = _tradeoff_case(gain_days).with_risk("output", 0.2)
    for g in (0.3, 0.1, 0.03):
        for method in ("ifsmpc", "psmpc-fixed"):
            d = run_case(gain_case.with_controller(gain_R=g * np.eye(3)), method, runs=ctx.runs(6, 2),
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
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for i, (method, pts) in enumerate(fronts.items()):
        xs, ys = [p[0] for p in pts], [p[1] for p in pts]
        ax.plot(xs, ys, "o-" if len(pts) > 1 else "s", color=f"C{i}", label=TITLES.get(method, method))
        for x_, y_, k in pts:
            if k is not None:
                ax.annotate(f"{'w' if method == 'robust' else 'p'}={k:g}", (x_, y_), fontsize=7,
                            textcoords="offset points", xytext=(4, 3), color=f"C{i}")
    ax.set_xlabel(f"heating energy per run (kWh, {days:g} days)")
    ax.set_ylabel("comfort violation per run (K h)")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_title("Building: energy against comfort, same Q, R and gain for every method")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, ctx.out / "building-tradeoff.png")
    c = case.controller
    notes = (f"{ctx.runs(10, 2)} runs per point over {days:g} days of the December weather (with the 24 h horizon "
             "the forecasts reach the end of the 14-day excerpt); identical weather and forecast-error draws for every "
             f"point. Every method: Q = C'C, R = {float(c.R[0, 0]):g} I, fixed gain K = LQ(A, B, Q, gain_R = "
             f"{float(c.gain_R[0, 0]) if c.gain_R is not None else float(c.R[0, 0]):g} I); p-SMPC uses reset_policy = "
             f"{c.reset_policy}. The stochastic methods sweep p^x, robust MPC its assumed |w| <= w_max (t-SMPC and "
             "av-SMPC keep w_max = 2). Energy is the sum of |u| (kW) over zones and 20-minute steps; K h is the sum "
             "over zones and steps of how far a zone lies outside its band, times the step length. Robust MPC's front "
             "runs through its w_max points, with nominal MPC as its w_max = 0 end; the rows 'K h above robust MPC's "
             "front' compare every stochastic point inside that energy range. Findings (full run, 10 runs x 12.9 "
             "days):\n"
             "* p-SMPC lies below the front at every p in range. At p = 0.3 and 0.4 it uses less energy than nominal "
             "MPC, outside the range. Its measured frequency is within its interval of p at p = 0.2 and 0.3 (the "
             "Gaussian factor is exact and the rows bind), below p otherwise.\n"
             "* t-SMPC and av-SMPC are below the front for p <= 0.1 and above it beyond. Their p sets only the "
             "first predicted step's tightening; every later step keeps worst-case margins for |w| <= 2 (4.4). So "
             "the heating plan hardly changes with p (their energy moves by about 11 kWh over the sweep, p-SMPC's "
             "by 20), while the first-step violations grow with it.\n"
             "* ifsmpc is above the front for p >= 0.1, while its frequency stays below p at every point (its "
             "guarantee). At a given frequency its violations go deeper than the others' (rows 'mean depth'). The "
             "cause is the indirect feedback: the nominal is never re-planned from the measured state, so a realised "
             "error is corrected by the fixed gain K alone. The 'tube-gain check' rows show it: with a stiffer K "
             "(gain_R from 0.3 to 0.1 and 0.03, p = 0.2), ifsmpc's violations get shallower and its heating drops. "
             "p-SMPC gains too. The gain_R = 0.3 shared by every method, chosen for the tube methods, is a poor "
             "gain for the methods that lean on K, and worth sweeping on a user's own building.")
    return experiment("building-tradeoff", "Building: the energy-comfort trade-off of every method (beyond §4.3)",
                      rows, ["building-tradeoff.png"], notes)


EXPERIMENTS["building-tradeoff"] = exp_building_tradeoff
