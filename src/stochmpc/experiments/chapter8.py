"""Chapter 8 experiments: probabilistic obstacle avoidance (§8.4.1, Fig. 8.1), collision avoidance between two
robots (§8.4.2, Figs. 8.2-8.3), the parking task (§8.5, Fig. 8.7), and fleets beyond the thesis (circle swaps,
message loss)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..cases import builtin_case, builtin_table, case_from_dict
from ..cases.runner import run_case
from ..report.animate import animate_robots
from ..report.plots import plot_fleet
from .base import Context, experiment, row, save_figure

NOTES = (
    "Choices. The sample time, the horizon and the faces are not printed: tau = 0.5 s (robot-obstacle), 1 s "
    "(robots-swap, parking, fleets), N = 10, r = 16 faces set half a sector off the axes (a robot heading straight "
    "at an obstacle along an axis or a diagonal then meets an edge, and the face of largest margin (8.31) tilts "
    "its row instead of stopping it), lambda = 0.99, K_bar and P by LQ of (Q, R) as printed. The plant is the "
    "linear model (8.1) with w ~ N(0, W) unless the row says 'unicycle': then (7.49) behind the linearising loop of "
    "Chapter 7, w added to (x, x', y, y') at every sample, collisions checked at every integration step. "
    "Collision frequency = fraction of runs with at least one collision (as the thesis counts), with its "
    "Clopper-Pearson interval; 'per step' = the largest over t of the fraction of runs in collision at t, which is "
    "what the chance constraints (8.29), (8.35) bound.")


def _run(ctx: Context, name: str, runs, plant: str | None = None, tau: float | None = None, keep: int = 0,
         gains: str | None = None, **robots):
    key = (name, runs, plant, tau, keep, gains, tuple(sorted(robots.items())))
    if key not in ctx.cache:
        t = builtin_table(name)
        if gains is not None:
            t["controller"]["gains"] = gains
        if plant is not None:
            t["robots"]["plant"] = plant
        if tau is not None:
            t["robots"]["tau"] = tau
            t["simulation"]["steps"] = int(round(t["simulation"]["steps"] * t_tau(name) / tau))
        t["robots"].update(robots)
        case = case_from_dict(t, name)
        ctx.cache[key] = run_case(case, "dpsmpc-tracking", runs=runs, workers=ctx.workers, executor=ctx.executor,
                                  progress=ctx.progress, keep_trajectories=keep)
    return ctx.cache[key]


def t_tau(name: str) -> float:
    return float(builtin_table(name)["robots"]["tau"])


def _per_step(run, kinds=("coupling", "obstacle")) -> tuple[float, list]:
    """The largest per-step violation rate over the collision rows, with its interval."""
    from ..sim.stats import clopper_pearson

    best, ci = 0.0, [0.0, 0.0]
    for r in run.document["constraints"]:
        if r["kind"] in kinds:
            rates = np.array(r["violation_rate_by_step"])
            k = int(np.argmax(rates))
            if rates[k] >= best:
                best = float(rates[k])
                ci = list(clopper_pearson(int(round(rates[k] * run.result.runs)), run.result.runs))
    return best, ci


def exp_fig_8_1(ctx: Context) -> dict:
    runs = ctx.runs(100, 40)
    run = _run(ctx, "robot-obstacle", runs, keep=runs)
    plot_fleet(run.result.records, run.result.scenario, ctx.out / "fig-8.1.png",
               f"Fig. 8.1: probabilistic obstacle avoidance, {runs} runs (p^o = 0.2)")
    c = run.document["collisions"][0]
    rows = [row("collision frequency (runs with a collision)", c["collision_rate"], 0.17, method="dpsmpc-tracking",
                ci=c["collision_rate_ci95"], runs=runs, tau=0.5)]
    ps, pci = _per_step(run)
    rows.append(row("largest per-step collision rate (what (8.29) bounds by p^o = 0.2)", ps, None,
                    method="dpsmpc-tracking", ci=pci, runs=runs, tau=0.5))
    inp = run.document["constraints"][0]
    rows.append(row("input row |u|_inf <= 1, violation rate (p^u = 0.1)", inp["violation_rate"], None,
                    method="dpsmpc-tracking", ci=inp["violation_ci95"]))
    for tau in (0.25, 1.0):
        r = _run(ctx, "robot-obstacle", ctx.runs(100, 30), tau=tau)
        cc = r.document["collisions"][0]
        rows.append(row("collision frequency (runs with a collision)", cc["collision_rate"], 0.17,
                        method="dpsmpc-tracking", ci=cc["collision_rate_ci95"], tau=tau))
        ps, pci = _per_step(r)
        rows.append(row("largest per-step collision rate", ps, None, method="dpsmpc-tracking", ci=pci, tau=tau))
    u = _run(ctx, "robot-obstacle", ctx.runs(100, 30), plant="unicycle")
    cu = u.document["collisions"][0]
    rows.append(row("collision frequency on the unicycle (7.49)", cu["collision_rate"], 0.17, method="dpsmpc-tracking",
                    ci=cu["collision_rate_ci95"], tau=0.5, plant="unicycle"))
    return experiment("fig-8.1", "Probabilistic obstacle avoidance of one robot (§8.4.1)", rows, ["fig-8.1.png"],
                      "Finding: the chance constraint (8.29) bounds the collision probability at each step; the "
                      "thesis compares p^o with the fraction of runs that collide at least once. Near the obstacle "
                      "the robot spends one to a few steps on the tightened boundary, so the per-run frequency grows "
                      "with the number of such steps: with tau = 1, 0.5, 0.25 s it is below, near or above p^o while "
                      "the per-step rate stays at or below p^o. The thesis does not print its tau; its 0.17 fits a "
                      "tau between our 0.5 and 1 s. " + NOTES)


def exp_fig_8_3(ctx: Context) -> dict:
    runs = ctx.runs(250, 60)
    run = _run(ctx, "robots-swap", runs, keep=runs)
    sc = run.result.scenario
    plot_fleet(run.result.records[:1], sc, ctx.out / "fig-8.2.png",
               "Fig. 8.2: one run, predicted plans (red dashed) and the robots (grey) at four instants", plans_of=0)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for rec in run.result.records:
        y = rec.extras["y"]
        ax.plot(np.arange(len(y)) * sc.tau, np.linalg.norm(y[:, :2] - y[:, 2:4], axis=1), color="tab:blue", lw=0.4,
                alpha=0.3)
    ax.axhline(3.0, color="r", ls=":", label="minimum distance 3 (r1 + r2)")
    ax.set_ylim(0, 20)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance between the robots")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(f"Fig. 8.3: relative distance, {runs} runs (p_12 = 0.3)")
    save_figure(fig, ctx.out / "fig-8.3.png")
    c = run.document["collisions"][0]
    rows = [row("collision frequency (runs with a collision)", c["collision_rate"], 0.29, method="dpsmpc-tracking",
                ci=c["collision_rate_ci95"], runs=runs)]
    ps, pci = _per_step(run)
    rows.append(row("largest per-step collision rate (what (8.35) bounds by p_12 = 0.3)", ps, None,
                    method="dpsmpc-tracking", ci=pci, runs=runs))
    rows.append(row("fallback steps", run.document["fallback_steps"], None, method="dpsmpc-tracking"))
    rows.append(row("numbers sent per step", run.document["message_floats_per_step"], None, method="dpsmpc-tracking"))
    u = _run(ctx, "robots-swap", ctx.runs(250, 40), plant="unicycle")
    cu = u.document["collisions"][0]
    rows.append(row("collision frequency on the unicycle (7.49)", cu["collision_rate"], 0.29, method="dpsmpc-tracking",
                    ci=cu["collision_rate_ci95"], plant="unicycle"))
    # between samples a double integrator leaves the chord of its sampled positions by at most a tau^2 / 8: the
    # design's discs widened by that much per robot cover the inter-sample approach the sampled rows cannot see
    spec = builtin_table("robots-swap")["robots"]
    margin = spec["u_max"] * spec["tau"] ** 2 / 8
    um = _run(ctx, "robots-swap", ctx.runs(250, 40), plant="unicycle", margin=margin)
    cm = um.document["collisions"][0]
    rows.append(row("collision frequency on the unicycle (7.49), discs widened by u_max tau^2 / 8 per robot",
                    cm["collision_rate"], 0.29, method="dpsmpc-tracking", ci=cm["collision_rate_ci95"],
                    plant="unicycle", margin=margin))
    # optimised gains (8.22) beside fixed (8.48) on the same draws (the first runs of the same seed)
    k = ctx.runs(20, 2)
    opt = _run(ctx, "robots-swap", k, gains="optimised")
    fix = _run(ctx, "robots-swap", k)
    co = opt.document["collisions"][0]
    rows.append(row("collision frequency, optimised gains (8.22)", co["collision_rate"], 0.29,
                    method="dpsmpc-tracking", ci=co["collision_rate_ci95"], gains="optimised", runs=k))
    rows.append(row("mean closed-loop cost, optimised / fixed gains (same draws)",
                    opt.document["cost_mean"] / fix.document["cost_mean"], None, method="dpsmpc-tracking", runs=k))
    rows.append(row("agent step, median, optimised gains (S2 an SDP, Clarabel)",
                    opt.document["agent_step_time_ms"]["median"] / 1e3, None, method="dpsmpc-tracking", unit="s"))
    rows.append(row("agent step, median, fixed gains (one QP per initialisation)",
                    fix.document["agent_step_time_ms"]["median"] / 1e3, None, method="dpsmpc-tracking", unit="s"))
    return experiment("fig-8.3", "Probabilistic collision avoidance of two robots (§8.4.2)", rows,
                      ["fig-8.2.png", "fig-8.3.png"],
                      "Our collision frequency is well below the thesis' 0.29 (and below p_12). The robots meet head "
                      "on with y differing by 1; the tightened rows (8.38) already separate their plans by the "
                      "f(0.3) sqrt(h' (Z_1 + Z_2) h) margin several steps ahead, and the fixed LQ gain keeps the "
                      "realised distance close to the planned one, so few steps sit on the boundary. The thesis' "
                      "higher frequency points to a shorter tau or a smaller margin (neither is printed). On the unicycle "
                      "the rows hold at the samples only, while collisions are checked at every integration step: "
                      "robots closing head on at several m/s meet between samples, and the linearising loop does "
                      "not follow the double integrator exactly, so the frequency rises above p_12. Widening each "
                      "disc by u_max tau^2 / 8 (robots.margin; the largest distance by which a double integrator "
                      "with |u| <= u_max leaves the chord of its sampled positions; the chance rows allow |u| > "
                      "u_max with probability p^u, so the margin is not a bound) lowers it to about p_12. The "
                      "case's goal tolerance is 2 m: the stationary position spread under W = 0.1 I_4 has a "
                      "standard deviation of 0.47 m per axis, so at 1 m one robot in ten would end 'off its goal' "
                      "by noise alone. " + NOTES)


def exp_fig_8_7(ctx: Context) -> dict:
    runs = ctx.runs(50, 10)
    run = _run(ctx, "robots-parking", runs, keep=runs)
    sc = run.result.scenario
    plot_fleet(run.result.records, sc, ctx.out / "fig-8.7.png",
               f"Fig. 8.7: three robots to their parking spots past two virtual obstacles, {runs} runs")
    animate_robots(run.result.records[0], sc, ctx.out / "robots-parking.gif")
    doc = run.document
    rows = [row(f"collision frequency {c['between'][0]}-{c['between'][1]} (unicycle, every integration step)",
                c["collision_rate"], None, method="dpsmpc-tracking", ci=c["collision_rate_ci95"], p=c["p"])
            for c in doc["collisions"]]
    rows.append(row("runs in which every robot parks (within 1.5 cm)", doc["all_goals_reached"], None,
                    method="dpsmpc-tracking"))
    lin = _run(ctx, "robots-parking", runs, plant="linear")
    worst = max(lin.document["collisions"], key=lambda c: c["collision_rate"])
    rows.append(row("largest collision frequency on the linear model (samples)", worst["collision_rate"], None,
                    method="dpsmpc-tracking", ci=worst["collision_rate_ci95"], plant="linear"))
    return experiment("fig-8.7", "Parking three robots past virtual obstacles (§8.5)", rows,
                      ["fig-8.7.png", "robots-parking.gif"],
                      "W is the matrix identified in §8.5. The chance rows hold at samples; between samples a robot "
                      "rounding an obstacle cuts the chord and leaves it along its parabola, which the design "
                      "covers by a 0.8 cm margin on every radius (derived in the case file). Two robots closing "
                      "head-on at twice the speed cut a chord four times deeper; those grazes, where they happen, "
                      "are between samples. The start is symmetric about y = 40 (r3 on the axis, r1 and r2 and the "
                      "obstacles mirrored), so at t = 0 two faces of r3's pairs tie exactly and (8.31) does not say "
                      "which to take. The agents keep the tied face clockwise of the pair's difference (margins "
                      "within 1e-9 m count as equal): r3 sets off towards one side, meets r2 closer, and the pair "
                      "grazes between samples in about one run in eight (up to 0.6 cm deep). The counter-clockwise "
                      "face, or the face of lower index, give the same rate (for r1-r3 or r2-r3). An earlier "
                      "version, whose last bit of arithmetic broke the tie, had no graze in 50 runs. At the "
                      "samples, on the linear model, there is none either way. " + NOTES)


def _fleet_runs(ctx: Context, n: int, runs: int, **robots):
    return _run(ctx, f"fleet-swap-{n}", runs, **robots)


def _engaged(run, contact: float) -> tuple[int, int]:
    """(collisions, pair-steps) over the pair-steps whose plan at t put the pair within ``contact`` at t + 1: the
    steps at which (8.35) is active, where the realised collision frequency can be compared with p_ij."""
    hits = total = 0
    for rec in run.result.records:
        plans, y = rec.extras["plans"], rec.extras["y"]
        M = plans.shape[1]
        iu = np.triu_indices(M, 1)
        for t in range(len(plans)):
            planned = np.linalg.norm(plans[t][iu[0], 1] - plans[t][iu[1], 1], axis=1)
            real = y[t + 1].reshape(M, 2)
            dist = np.linalg.norm(real[iu[0]] - real[iu[1]], axis=1)
            near = planned < contact
            total += int(near.sum())
            hits += int(np.sum(dist[near] < 3.0))
    return hits, total


SWIRL = 30.0          # the right-hand rule of the swirl rows (degrees)


def _swirl_rows(ctx: Context, n: int, worst_pairs: dict) -> list:
    """The same swap with the right-hand rule (robots.swirl): the per-run collision frequencies, goals, deadlocks."""
    from ..sim.stats import clopper_pearson

    runs = ctx.runs({8: 40, 16: 20, 32: 30}[n], {8: 4, 16: 2, 32: 1}[n])
    doc = _fleet_runs(ctx, n, runs, swirl=SWIRL).document
    worst = max(doc["collisions"], key=lambda c: c["collision_rate"])
    worst_pairs[f"swirl = {SWIRL:g} deg"].append((worst["collision_rate"], worst["collision_rate_ci95"]))
    busiest = max((r for r in doc["constraints"] if r["kind"] == "coupling"), key=lambda r: r["violation_rate"])
    hit = round(doc["runs_with_any_collision"]["rate"] * runs)
    kw = dict(method="dpsmpc-tracking", robots=n, p=0.1, swirl=SWIRL)
    times = list(doc.get("time_to_goal_s", {}).values())
    slowest = None if not times or any(t is None for t in times) else max(times)
    return [row("largest per-pair collision frequency", worst["collision_rate"], None, ci=worst["collision_rate_ci95"],
                runs=runs, **kw),
            row("largest per-pair collision rate per step (over all runs and steps)", busiest["violation_rate"], None,
                ci=busiest["violation_ci95"], **kw),
            row("runs with any collision", hit / runs, None, ci=clopper_pearson(hit, runs), runs=runs, **kw),
            row("runs in which every robot reaches its goal", doc["all_goals_reached"], None, **kw),
            row("runs with a deadlock", doc["deadlocks"]["runs_with_deadlock"], None, **kw),
            row("fallback steps (shifted plan)", doc["fallback_steps"], None, **kw),
            row("time until every robot is at its goal (slowest run)", slowest, None, unit="s", **kw)]


def exp_fleets(ctx: Context) -> dict:
    from ..sim.stats import clopper_pearson

    rows, sizes, net_ms, worst_pairs = [], [], [], {"thesis aim": [], f"swirl = {SWIRL:g} deg": []}
    for n, full, quick in ((8, 20, 4), (16, 10, 2), (32, 5, 1)):
        runs = ctx.runs(full, quick)
        run = _fleet_runs(ctx, n, runs, keep=runs)
        doc = run.document
        worst = max(doc["collisions"], key=lambda c: c["collision_rate"])
        worst_pairs["thesis aim"].append((worst["collision_rate"], worst["collision_rate_ci95"]))
        rows.append(row("largest per-pair collision frequency", worst["collision_rate"], None, method="dpsmpc-tracking",
                        ci=worst["collision_rate_ci95"], robots=n, p=0.1, runs=run.result.runs))
        pair_rows = [r for r in doc["constraints"] if r["kind"] == "coupling"]
        busiest = max(pair_rows, key=lambda r: r["violation_rate"])
        rows.append(row("largest per-pair collision rate per step (over all runs and steps)", busiest["violation_rate"],
                        None, method="dpsmpc-tracking", ci=busiest["violation_ci95"], robots=n, p=0.1))
        hits, total = _engaged(run, 6.0)
        if total:
            rows.append(row("collision frequency over the pair-steps planned within 6 (where (8.35) is active)",
                            hits / total, None, method="dpsmpc-tracking", ci=clopper_pearson(hits, total), robots=n,
                            p=0.1, pair_steps=total))
        rows.append(row("runs in which every robot reaches its goal", doc["all_goals_reached"], None,
                        method="dpsmpc-tracking", robots=n))
        rows.append(row("runs with a deadlock", doc["deadlocks"]["runs_with_deadlock"], None, method="dpsmpc-tracking",
                        robots=n))
        st = doc["network_step_time_ms"]["median"]
        rows.append(row("network step, median (agents in sequence)", st / 1e3, None, method="dpsmpc-tracking",
                        unit="s", robots=n))
        rows.append(row("faster than real time (tau / network step)", 1.0 / (st / 1e3), None, method="dpsmpc-tracking",
                        robots=n))
        sizes.append(n)
        net_ms.append(st)
        rows += _swirl_rows(ctx, n, worst_pairs)
        if n == 8:
            span = max(float(np.linalg.norm(rec.extras["plans"][:, :, -1] - rec.extras["plans"][:, :, 0], axis=-1).max())
                       for rec in run.result.records)
    losses = (0.0, 0.05, 0.2)
    rates, cis = [], []
    for q in losses:
        r = _fleet_runs(ctx, 8, ctx.runs(120, 4), message_loss=q)
        any_c = r.document["runs_with_any_collision"]
        rates.append(any_c["rate"])
        cis.append(any_c["ci95"])
        rows.append(row("runs with any collision", any_c["rate"], None, method="dpsmpc-tracking", ci=any_c["ci95"],
                        robots=8, message_loss=q, stale_share=0.0))
        rows.append(row("fallback steps (shifted plan)", r.document["fallback_steps"], None, method="dpsmpc-tracking",
                        robots=8, message_loss=q, stale_share=0.0))
    # a finite radio range: robots first hear each other with plans made without each other
    rows.append(row("longest plan (distance from its first to its last mean position)", span, None,
                    method="dpsmpc-tracking", robots=8))
    for reach in (30.0, 60.0):
        r = _fleet_runs(ctx, 8, ctx.runs(40, 4), comm_range=reach)
        any_c = r.document["runs_with_any_collision"]
        rows.append(row("runs with any collision", any_c["rate"], None, method="dpsmpc-tracking", ci=any_c["ci95"],
                        robots=8, comm_range=reach))
        rows.append(row("fallback steps (shifted plan)", r.document["fallback_steps"], None, method="dpsmpc-tracking",
                        robots=8, comm_range=reach))
    plain = _fleet_runs(ctx, 8, ctx.runs(120, 4), message_loss=0.2, stale_share=0.5)   # an older plan taken as new
    rows.append(row("runs with any collision", plain.document["runs_with_any_collision"]["rate"], None,
                    method="dpsmpc-tracking", ci=plain.document["runs_with_any_collision"]["ci95"], robots=8,
                    message_loss=0.2, stale_share=0.5))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    axes[0].loglog(sizes, net_ms, "o-")
    axes[0].set_xticks(sizes, [str(n) for n in sizes])
    axes[0].xaxis.set_minor_locator(plt.NullLocator())
    axes[0].set_xlabel("robots")
    axes[0].set_ylabel("network step, median (ms)")
    axes[0].grid(alpha=0.3, which="both")
    lo = [r - c[0] for r, c in zip(rates, cis)]
    hi = [c[1] - r for r, c in zip(rates, cis)]
    axes[1].errorbar(losses, rates, yerr=[lo, hi], fmt="o-", capsize=4)
    axes[1].set_xlabel("probability q that a message is lost")
    axes[1].set_ylabel("runs with any collision (8-robot swap)")
    axes[1].grid(alpha=0.3)
    for k, (label, pts) in enumerate(worst_pairs.items()):
        r_ = np.array([q for q, _ in pts])
        ci = np.array([c for _, c in pts])
        axes[2].errorbar(np.array(sizes) * (1 + 0.03 * k), r_, yerr=[r_ - ci[:, 0], ci[:, 1] - r_], fmt="o-",
                         capsize=4, label=label)
    axes[2].axhline(0.1, color="k", ls=":", lw=1, label="p_ij = 0.1")
    axes[2].set_xticks(sizes)
    axes[2].set_xlabel("robots")
    axes[2].set_ylabel("largest per-pair collision frequency (runs)")
    axes[2].legend(fontsize=8)
    axes[2].grid(alpha=0.3)
    save_figure(fig, ctx.out / "fleets.png")
    return experiment("fleets", "Circle swaps of 8, 16 and 32 robots, and lost messages (beyond the thesis)", rows,
                      ["fleets.png"],
                      "Every robot goes to the antipodal point, so all meet in the middle; p_ij = 0.1 per pair and "
                      "step, W = 0.01 I_4, all-to-all messages. Findings: (1) the guarantee is per step; in a jam "
                      "pairs sit on their tightened boundaries for many steps, so the per-run frequency of a pair "
                      "exceeds p_ij. Over the pair-steps at which a pair's plan brings it within 6 (the steps at which "
                      "(8.35) is active) the realised collision frequency is below p_ij; the per-step rows treat "
                      "steps as independent, which in a jam they are not, so their intervals are too narrow; (2) the "
                      "larger swaps end in deadlocks (the "
                      "robots block each other in the middle) that the result documents list; (3) with a finite "
                      "radio range (robots.comm_range) two robots can first hear each other when their plans, made "
                      "without each other, already conflict: (8.38) then has no candidate and the shifted plan is "
                      "applied. The rows with comm_range show it: a range shorter than a plan is long (30 m against "
                      "plans of about 40 m) makes first contacts conflict and fall back; at 1.5 plans (60 m) no "
                      "step falls back, because two plans that start 60 m apart rarely meet before the next "
                      "messages. How often first contacts conflict depends on how the crowd sets off: the circle's "
                      "start is symmetric, two faces of a pair tie exactly at t = 0, and (8.31) does not say which "
                      "to take. The agents keep the tied face clockwise of the pair's difference (margins within "
                      "1e-9 m count as equal; the counter-clockwise one jams the 8-robot swap with swirl = 30 in "
                      "every run); an earlier version, whose last bit of arithmetic broke the tie, gave 0.475 "
                      "[0.32, 0.64] runs with a collision and 142 shifted-plan steps at 30 m over 40 runs. So "
                      "choose comm_range above "
                      "the distance two plans can close, at most twice a plan's length; the swaps use all-to-all "
                      "messages; (4) a lost message leaves the "
                      "receiver with "
                      "the sender's plan of an earlier step, shifted, while the sender used the receiver's newest: "
                      "the two halves of (8.38) no longer add up. So a robot takes none of a pair's slack while it "
                      "holds only an older plan of the other (it may not approach it), and the other's half keeps the "
                      "pair apart. Collisions still rise with q, and the shifted plan is needed more often. The rows "
                      "with stale_share = 0.5 show the same swap when the older plan is taken as new; (5) the jam is a "
                      "matter of aim, not of the rows: with the right-hand rule (robots.swirl = 30, beyond the "
                      "thesis: farther than swirl_radius = 10 from its goal a robot aims at the goal turned 30 "
                      "degrees clockwise about itself) the crowd turns about the centre instead of stopping in it. "
                      "The rows, the chance constraints and the recursive feasibility are those of (8.48); only the "
                      "cost's target moves. The rows marked swirl show every robot reaching its goal, no deadlock, "
                      "and per-pair collision frequencies per run at or below p_ij, because no pair sits on its "
                      "boundary for long. " + NOTES)


def exp_platoon(ctx: Context) -> dict:
    """The general algorithm of §8.1-8.2 on independent subsystems with linear coupling chance constraints (8.3c):
    a platoon whose spacing rows bind."""
    from ..sim.stats import clopper_pearson

    case = builtin_case("platoon-4")
    R = ctx.runs(200, 40)
    run = run_case(case, "dpsmpc-tracking", runs=R, workers=ctx.workers, executor=ctx.executor,
                   progress=ctx.progress, keep_trajectories=min(R, 40))
    d, sc = run.document, run.result.scenario
    X = np.array([r.x for r in run.result.records])
    tau = case.tracking.tau
    t = np.arange(X.shape[1]) * tau
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for i, name in enumerate(sc.network.names):
        axes[0].plot(t, X[0, :, 2 * i], color=f"C{i}", label=name)
        axes[0].axhline(sc.setpoints[i][0][1][0], color=f"C{i}", ls=":", lw=0.8)
    axes[0].set_xlabel("t (s)")
    axes[0].set_ylabel("position (m); goals dotted")
    axes[0].legend(fontsize=8)
    gaps = X[:, :, 0:-2:2] - X[:, :, 2::2]
    for k in range(gaps.shape[2]):
        for g in gaps[:, :, k]:
            axes[1].plot(t, g, color=f"C{k}", alpha=0.08, lw=0.6)
        axes[1].plot(t, gaps[:, :, k].mean(axis=0), color=f"C{k}", label=f"v{k + 1} - v{k + 2}")
    axes[1].axhline(5.0, color="k", ls="--", lw=0.8, label="5 m")
    axes[1].set_ylim(4.0, 11.0)
    axes[1].set_xlabel("t (s)")
    axes[1].set_ylabel("gap (m)")
    axes[1].legend(fontsize=8)
    rows = []
    coupling = [i for i, c in enumerate(sc.constraints) if c.kind == "coupling"]
    window = slice(sc.steps - 40, sc.steps)
    for k, i in enumerate(coupling):
        counts = run.result.violation_counts[i]
        axes[2].plot(np.arange(sc.steps) * tau, counts / R, color=f"C{k}", lw=0.8, label=sc.constraints[i].name)
        seg = counts[window]
        lows = [clopper_pearson(int(c), R, 1 - 0.05 / sc.steps)[0] for c in counts]
        rows.append(row("violation frequency, last 40 steps", float(seg.sum() / (R * 40)), None,
                        method="dpsmpc-tracking", constraint=sc.constraints[i].name, p=sc.constraints[i].p, runs=R,
                        steps_with_ci_above_p=int(sum(lo > sc.constraints[i].p for lo in lows))))
    axes[2].axhline(0.1, color="k", ls=":", label="p = 0.1")
    axes[2].set_xlabel("t (s)")
    axes[2].set_ylabel(f"violation frequency over {R} runs")
    axes[2].legend(fontsize=7)
    fig.suptitle("platoon-4: four vehicles keep 5 m apart w.p. 0.9 while their goals crowd them")
    save_figure(fig, ctx.out / "platoon.png")
    final_gaps = gaps[:, -40:, :].mean(axis=(0, 1))
    rows += [row("mean final gap (m)", float(g), None, method="dpsmpc-tracking", pair=f"v{k + 1}-v{k + 2}")
             for k, g in enumerate(final_gaps)]
    rows += [row("fallback steps", d["fallback_steps"], None, method="dpsmpc-tracking"),
             row("agent step (median)", d["agent_step_time_ms"]["median"], None, method="dpsmpc-tracking", unit="ms"),
             row("messages per network step", d["messages_per_step"], None, method="dpsmpc-tracking"),
             row("numbers per network step", d["message_floats_per_step"], None, method="dpsmpc-tracking"),
             row("leader at its goal (fraction of runs)", d["goal_reached"]["v1"], None, method="dpsmpc-tracking")]
    notes = ("Beyond the thesis, which shows its general algorithm only on robots. The goals (60, 58, 56, 54 m) are "
             "closer than the 5 m the rows keep. The leader parks; each follower queues where the spacing row holds "
             "with equality in its tightened form, so the rows are active and their violation frequency sits at p "
             "(Gaussian noise, exact factor). The per-step frequencies are binomial counts over independent runs; "
             "steps_with_ci_above_p counts the steps whose Clopper-Pearson interval (Bonferroni over the steps) lies "
             "above p. The followers are reported as stalled short of their goals (deadlocks): they are blocked by the "
             "rows, as they should be.")
    return experiment("platoon", "General Chapter 8 case: linear coupling chance constraints (8.3c) on a platoon",
                      rows, ["platoon.png"], notes)


EXPERIMENTS = {"fig-8.1": exp_fig_8_1, "fig-8.3": exp_fig_8_3, "fig-8.7": exp_fig_8_7, "fleets": exp_fleets,
               "platoon": exp_platoon}


def orca_swap(n: int, runs: int = 5, seed: int = 0, max_speed: float = 3.0, substeps: int = 4) -> dict | None:
    """ORCA (the RVO2 library through ``pyrvo``) on ``fleet-swap-n`` with the same noise draws as dpsmpc-tracking.

    Each robot prefers the velocity towards its goal (capped at ``max_speed``); every tau the same w as in the fleet
    runs is added to its position and velocity. Returns collisions (fraction of runs, per pair at most), the time
    until every robot is within the goal tolerance, and the step time; None when pyrvo is not installed.
    """
    try:
        import pyrvo
    except ImportError:
        return None
    import time

    t = builtin_table(f"fleet-swap-{n}")
    case = case_from_dict(t)
    spec = case.tracking
    fo = spec.fleet
    M = spec.network.M
    starts = spec.x0.reshape(M, 4)[:, [0, 2]]
    goals = np.array([s[-1][1] for s in spec.setpoints])
    radius = float(fo["radii"][0])
    tau = spec.tau
    steps = case.simulation.steps
    L = np.linalg.cholesky(fo["W"] + 1e-15 * np.eye(4))
    hit_runs, done_times, step_times = 0, [], []
    for k in range(runs):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k,)))
        w = np.stack([rng.standard_normal((steps, 4)) @ L.T for _ in range(M)], axis=1)   # as simulate_fleet draws
        sim = pyrvo.RVOSimulator(tau / substeps, 15.0, 10, 5.0, 5.0, radius, max_speed)
        for p in starts:
            sim.add_agent((float(p[0]), float(p[1])))
        collided, done = False, None
        for s in range(steps):
            t0 = time.perf_counter()
            for _ in range(substeps):
                for i in range(M):
                    pos = sim.get_agent_position(i)
                    d = goals[i] - np.array([pos.x, pos.y])
                    dist = np.hypot(*d)
                    v = d / dist * min(max_speed, dist / tau) if dist > 1e-9 else np.zeros(2)
                    sim.set_agent_pref_velocity(i, (float(v[0]), float(v[1])))
                sim.do_step()
            step_times.append(time.perf_counter() - t0)
            P = np.array([[sim.get_agent_position(i).x, sim.get_agent_position(i).y] for i in range(M)])
            V = np.array([[sim.get_agent_velocity(i).x, sim.get_agent_velocity(i).y] for i in range(M)])
            P += w[s][:, [0, 2]]
            V += w[s][:, [1, 3]]
            for i in range(M):
                sim.set_agent_position(i, (float(P[i, 0]), float(P[i, 1])))
                sim.set_agent_velocity(i, (float(V[i, 0]), float(V[i, 1])))
            gaps = np.linalg.norm(P[:, None] - P[None], axis=2) + np.eye(M) * 1e9
            collided |= bool(np.any(gaps < 2 * radius))
            if done is None and np.all(np.linalg.norm(P - goals, axis=1) <= spec.goal_tolerance):
                done = (s + 1) * tau
        hit_runs += collided
        done_times.append(done)
    reached = [d for d in done_times if d is not None]
    return {"robots": n, "runs": runs, "runs_with_any_collision": hit_runs / runs,
            "all_at_goal_runs": len(reached) / runs, "time_all_at_goal_s": float(np.median(reached)) if reached else None,
            "step_ms_median": 1e3 * float(np.median(step_times))}


def fleet_bench(quick: bool = False) -> list[dict]:
    """``stochmpc bench`` part 'fleets': dpsmpc-tracking on the circle swaps (agent step, network step, real-time
    factor, collisions) beside ORCA on the same swaps and noise draws (when pyrvo is installed)."""
    out = []
    for name in ("robot-obstacle", "robots-swap"):           # the thesis' own cases: one and two robots
        doc = run_case(builtin_case(name), "dpsmpc-tracking", runs=2 if quick else 10, workers=1).document
        out.append({"case": name, "agent_step_ms_median": doc["agent_step_time_ms"]["median"],
                    "agent_step_ms_p95": doc["agent_step_time_ms"]["p95"],
                    "network_step_ms_median": doc["network_step_time_ms"]["median"]})
    for n in (8, 16, 32):
        runs = 1 if quick else 3
        doc = run_case(builtin_case(f"fleet-swap-{n}"), "dpsmpc-tracking", runs=runs).document
        net = doc["network_step_time_ms"]["median"]
        out.append({"robots": n, "runs": runs, "agent_step_ms_median": doc["agent_step_time_ms"]["median"],
                    "network_step_ms_median": net, "real_time_factor": 1e3 / net,
                    "runs_with_any_collision": doc["runs_with_any_collision"]["rate"],
                    "all_goals_reached": doc["all_goals_reached"],
                    "runs_with_deadlock": doc["deadlocks"]["runs_with_deadlock"],
                    "orca": orca_swap(n, runs=runs)})
    return out
