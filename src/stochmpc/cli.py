"""Command line: ``stochmpc cases | methods | run | compare | reproduce | bench``.

Exit status 0 done, 2 bad input (one line ``error: <where>: <what>``), 1 internal error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ._checks import InputError


class _Refusals(Exception):
    """Several user errors at once (``compare`` where no method has a design): one ``error:`` line each."""

    def __init__(self, errors: list[tuple[str, str]]):
        super().__init__("; ".join(f"{w}: {m}" for w, m in errors))
        self.errors = errors


def _one_line(text) -> str:
    """A message on one line (a wrapped array, a solver's multi-line text): the contract's single stderr line."""
    return " ".join(str(text).split())


def _stdout_closed() -> bool:
    """Whether standard output is a pipe whose reader has gone (``stochmpc cases | head -1``)."""
    try:
        import select

        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0))
    except (OSError, ValueError, AttributeError):
        return True


EXIT_PIPE = 128 + 13      # what a shell reports for a program ended by SIGPIPE (as ``yes | head -1``)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as the contract says
        where = "arguments"
        if message.startswith("argument "):
            where, _, message = message[len("argument "):].partition(": ")
            where = where.split("/")[-1]
        sys.stderr.write(f"error: {where}: {message}\n")
        raise SystemExit(2)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="stochmpc", description="Stochastic MPC of linear systems with chance constraints.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("cases", help="list the built-in cases")
    sub.add_parser("methods", help="list the controller methods")
    for name in ("run", "compare"):
        q = sub.add_parser(name, help="closed-loop Monte Carlo" + (" of several methods" if name == "compare" else ""))
        q.add_argument("case", metavar="CASE", help="built-in case name or path to a .toml case file")
        if name == "run":
            q.add_argument("--method", help="controller method (default: the case's)")
        else:
            q.add_argument("--methods", required=True, help="comma-separated methods")
        q.add_argument("--runs", type=int)
        q.add_argument("--steps", type=int)
        q.add_argument("--seed", type=int)
        q.add_argument("--json", metavar="PATH", help="write the result document")
        q.add_argument("--plot", metavar="PATH", help="write a PNG of the runs")
        q.add_argument("--save-trajectories", metavar="PATH", dest="save_trajectories",
                       help="write every run's states and inputs as a compressed .npz")
        q.add_argument("--workers", type=int, help="local worker processes (default: number of cores)")
        q.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (tcp://host:8786)")
        q.add_argument("--quiet", action="store_true", help="no progress bar")
        q.add_argument("--agents-on-dask", action="store_true", dest="agents_on_dask",
                       help="network cases: every agent of a closed loop as its own Dask actor (on --scheduler, "
                            "else a local cluster); results identical to in-process")
        q.add_argument("--animate", metavar="PATH", help="fleet cases: an animation of one run")
    r = sub.add_parser("reproduce", help="run thesis experiments and write a report")
    r.add_argument("experiments", nargs="*", metavar="EXPERIMENT")
    r.add_argument("--quick", action="store_true", help="fewer Monte Carlo runs")
    r.add_argument("--out", default="out", metavar="DIR")
    r.add_argument("--workers", type=int)
    r.add_argument("--scheduler", metavar="ADDRESS")
    r.add_argument("--quiet", action="store_true")
    b = sub.add_parser("bench", help="per-step latency against reference implementations")
    b.add_argument("--json", metavar="PATH")
    b.add_argument("--quick", action="store_true", help="fewer repetitions")
    return p


def _executor(address):
    if not address:
        return None
    try:
        from distributed import Client
    except ImportError:
        raise InputError("--scheduler", "needs Dask distributed (pip install 'stochmpc[dask]')") from None
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError) as err:
        raise InputError("--scheduler", f"cannot connect to {address} ({err})") from None


def _actor_client(address):
    """(client, cluster): the scheduler's, or a local cluster's (closed by the caller)."""
    if address:
        return _executor(address), None
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--agents-on-dask", "needs Dask distributed (pip install 'stochmpc[dask]')") from None
    cluster = LocalCluster(n_workers=min(2, os.cpu_count() or 1), threads_per_worker=1, processes=True,
                           dashboard_address=None)
    return Client(cluster), cluster


def _progress_wanted(args) -> bool:
    return not args.quiet and sys.stderr.isatty()


def _cmd_cases(args) -> None:
    from .cases import BUILTIN, builtin_table

    for name in BUILTIN:          # the tables' own words: no need to build a 1024-agent network to list it
        t = builtin_table(name)
        print(f"{name:20s} §{str(t.get('section', '')):10s} {t.get('description', '')}")


def _cmd_methods(args) -> None:
    from .cases import METHODS

    for m in METHODS.values():
        print(f"{m.name:15s} {m.section:22s} {m.assumptions}")


def _run_like(args, methods: list[str]) -> None:
    from .cases import get_method, resolve_case
    from .cases.runner import run_case

    for m in methods:
        get_method(m, "--methods" if args.command == "compare" else "--method")
    case = resolve_case(args.case)
    if args.animate and (case.tracking is None or (case.tracking.plant != "unicycle" and case.tracking.fleet is None)):
        raise InputError("--animate", f"case {case.name!r} has no robots to animate (fleet cases of Chapters 7-8)")
    actors, cluster = None, None
    if args.agents_on_dask:
        if case.network is None and case.tracking is None:
            raise InputError("--agents-on-dask", f"case {case.name!r} is not a network case: it has no agents")
        actors, cluster = _actor_client(args.scheduler)
    executor = None if actors is not None else _executor(args.scheduler)
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", f"must be >= 1, got {args.workers}")
    keep = 10**9 if args.save_trajectories else (100 if args.plot else (1 if args.animate else 0))
    runs, skipped = [], []
    try:
        for m in methods:
            try:
                runs.append(run_case(case, m, runs=args.runs, steps=args.steps, seed=args.seed,
                                     workers=args.workers, executor=executor, progress=_progress_wanted(args),
                                     keep_trajectories=keep,
                                     agents_on_dask=actors if get_method(m).family in ("network", "tracking", "fleet") else None))
            except InputError as err:
                # compare: a method without a design on this case is a result, not a failure of the others
                if args.command != "compare":
                    raise
                skipped.append({"method": m, "field": err.where, "reason": err.what})
                if not runs and len(skipped) == len(methods):       # every method failed: every reason
                    if len(skipped) == 1:
                        raise
                    raise _Refusals([(s["field"], f"{s['method']}: {s['reason']}") for s in skipped]) from None
    finally:
        if executor is not None:
            executor.close()
        if actors is not None:
            actors.close()
        if cluster is not None:
            cluster.close()
    print(format_table([r.document for r in runs]))
    for s in skipped:
        print(f"{s['method']}: no design on this case ({s['field']}: {s['reason']})")
    references = []
    if args.command == "compare" and case.reference:
        from .cases.runner import reference_rows

        references = reference_rows(case, runs)
        print(format_reference(references))
    if args.json:
        doc = runs[0].document if args.command == "run" else {"case": case.name, "results": [r.document for r in runs]}
        if args.command == "compare":
            if skipped:
                doc["skipped"] = skipped
            if references:
                doc["reference"] = references
        _write(args.json, json.dumps(doc, indent=2))
    if args.save_trajectories:
        _save_trajectories(args.save_trajectories, runs)
    if args.animate:
        from .report.animate import animate_robots

        written = animate_robots(runs[0].result.records[0], runs[0].result.scenario, args.animate)
        print(f"animation: {written}")
    if args.plot:
        from .report import plot_runs

        path = Path(args.plot)
        for r in runs:
            target = path if len(runs) == 1 else path.with_name(f"{path.stem}-{r.method}{path.suffix}")
            plot_runs(r, target)


def _save_trajectories(path, runs) -> None:
    """x_<method>: (runs, steps + 1, n), u_<method>: (runs, steps, m), violations_<method>: (runs, constraints, steps)."""
    import numpy as np

    arrays = {}
    for r in runs:
        recs = r.result.records
        arrays[f"x_{r.method}"] = np.array([rec.x for rec in recs])
        arrays[f"u_{r.method}"] = np.array([rec.u for rec in recs])
        arrays[f"violations_{r.method}"] = np.array([rec.violations for rec in recs])
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **arrays)
    except OSError as err:
        raise InputError("--save-trajectories", f"cannot write {path} ({err.strerror})") from None


def _write(path, text) -> None:
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)
    except OSError as err:
        raise InputError("--json", f"cannot write {path} ({err.strerror})") from None


def _rate(v) -> str:
    """A rate with enough digits to tell a small bound from zero."""
    if v is None or v != v:
        return "-"
    return f"{v:.4f}" if v == 0 or v >= 1e-3 else f"{v:.1e}"


def _interval(ci) -> str:
    return f"[{_rate(ci[0])}, {_rate(ci[1])}]" if ci else "-"


def format_table(docs: list[dict]) -> str:
    """The summary table printed by ``run`` and ``compare`` (fits 100 columns).

    Per constraint: the pooled rate with its run-clustered interval, and the worst counted step with its interval
    over runs (what a per-step chance constraint bounds). A worst step above p is marked ``*``; ``holds`` is "no"
    when even the step's simultaneous lower bound lies above p.
    """
    head = (f"{'method':11s} {'constraint':22s} {'p':>5s} {'pooled':>6s} {'95% CI (runs)':>16s} "
            f"{'worst':>7s} {'t':>3s} {'95% CI':>16s} {'holds':>5s}")
    lines = [f"case {docs[0]['case']}: {docs[0]['runs']} runs x {docs[0]['steps']} steps, seed {docs[0]['seed']}",
             head, "-" * len(head)]
    flagged = False
    for d in docs:
        for i, c in enumerate(d["constraints"]):
            w = c.get("worst_step")
            above = w is not None and w["rate"] > c["p"]
            flagged |= above
            worst = f"{_rate(w['rate'])}{'*' if above else ' '}" if w else "-"
            holds = {True: "yes", False: "NO", None: "-"}[c.get("holds")]
            lines.append(f"{d['method'][:11] if i == 0 else '':11s} {c['name'][:22]:22s} {c['p']:5.3g} "
                         f"{_rate(c['violation_rate']):>6s} {_interval(c['violation_ci95']):>16s} {worst:>7s} "
                         f"{w['step'] if w else '-':>3} {_interval(w['ci95'] if w else None):>16s} {holds:>5s}")
        lines.append("  " + _run_summary(d))
    if flagged:
        lines.append("* worst step above p (each step's rate over runs is what the chance constraint bounds); "
                     "holds: no step's\n  simultaneous 95 % lower bound (Bonferroni over the counted steps) "
                     "above p")
    return "\n".join(lines)


def _run_summary(d: dict) -> str:
    """The method's line under its constraints: infeasible and fallback steps, strategies, step time, cost."""
    parts = [f"infeasible {d['infeasible_steps']}", f"fallback {d['fallback_steps']}"]
    sc = d.get("strategy_counts")
    if sc:
        parts.append(f"reset/predict {sc['reset']}/{sc['predict']}")
    if d.get("saturated_steps") is not None:
        parts.append(f"saturated {'/'.join(str(k) for k in d['saturated_steps'])}")
    st = d.get("step_time_ms")
    if st:
        parts.append(f"step {st['median']:.3f}/{st['p95']:.3f} ms (med/p95)")
    parts.append(f"cost {d['cost_mean']:.4g}")
    return ", ".join(parts)


def format_reference(rows: list[dict]) -> str:
    """Ours beside the published values of the case's ``[[reference]]`` tables."""
    def num(v, fmt):
        return format(v, fmt) if v is not None else "-"

    source = next((r["source"] for r in rows if r["source"]), "reference")
    head = f"{'method':14s} {'quantity':44s} {'ours':>8s} {'thesis':>8s} {'ours s/step':>12s} {'thesis s/step':>13s}"
    lines = ["", f"beside {source}:", head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['method']:14s} {r['quantity'][:44]:44s} {num(r['ours'], '8.3f')} {num(r['thesis'], '8.3f')} "
                     f"{num(r['ours_step_time_s'], '12.2e')} {num(r['thesis_step_time_s'], '13.3g')}")
    return "\n".join(lines)


def _cmd_reproduce(args) -> None:
    from .experiments import reproduce

    executor = _executor(args.scheduler)
    try:
        report = reproduce(args.experiments, quick=args.quick, out=args.out, workers=args.workers,
                           executor=executor, progress=_progress_wanted(args))
    finally:
        if executor is not None:
            executor.close()
    print(f"report written to {report}")


def _cmd_bench(args) -> None:
    from .bench import run_bench

    run_bench(args.json, quick=args.quick)


COMMANDS = {"cases": _cmd_cases, "methods": _cmd_methods, "reproduce": _cmd_reproduce, "bench": _cmd_bench,
            "run": lambda a: _run_like(a, [a.method] if a.method else [None]),
            "compare": lambda a: _run_like(a, [m.strip() for m in a.methods.split(",") if m.strip()])}


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import warnings

    # a numerical warning on the way to a refusal says nothing the one error line does not (an overflow, a solver's
    # "inaccurate"): refused input ends with that line alone; otherwise the warnings are shown, after the output
    with warnings.catch_warnings(record=True) as caught:
        code = _main(args)
    if code != 2 or os.environ.get("STOCHMPC_DEBUG"):
        for w in caught:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno, w.file, w.line)
    return code


def _main(args) -> int:
    try:
        if args.command == "run" and not args.method:
            from .cases import resolve_case

            args.method = resolve_case(args.case).controller.method
        COMMANDS[args.command](args)
        sys.stdout.flush()          # a closed pipe is seen here, not in the interpreter's last flush
    except InputError as err:
        sys.stderr.write(f"error: {_one_line(err.where)}: {_one_line(err.what)}\n")
        return 2
    except _Refusals as err:
        for where, what in err.errors:
            sys.stderr.write(f"error: {_one_line(where)}: {_one_line(what)}\n")
        return 2
    except ValueError as err:  # a library ValueError reaching here is still the user's input
        sys.stderr.write(f"error: input: {_one_line(err)}\n")
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        if not _stdout_closed():
            sys.stderr.write("error: internal: BrokenPipeError\n")
            return 1
        # the reader of our output has gone (``| head``): end quietly, as a program killed by SIGPIPE does; stdout
        # goes to /dev/null so that the interpreter's last flush does not complain either
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_PIPE
    except Exception as err:  # noqa: BLE001 - the contract's exit 1
        if os.environ.get("STOCHMPC_DEBUG"):
            raise
        sys.stderr.write(f"error: internal: {type(err).__name__}: {_one_line(err)}\n")
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
