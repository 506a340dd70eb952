"""Malformed case files, field by field: every mutation exits 0 or 2, with at most one stderr line (for 2, an
``error: <field>: ...`` line naming a field), no traceback, no warning, within 30 s.

Every built-in case is mutated at every leaf (constraints, couplings, agents, robots, noise, controller,
simulation, references; inside an array, its first number) with a number given as a string or a boolean, 1e300,
infinities and NaN, a negative, wrong shapes, empty lists and wrong types. Each variant runs ``stochmpc run`` for
2 runs of 3 steps in a child forked from this process (stochmpc is imported once). The default run takes a
fixed-seed sample per case; ``pytest -m mutation_full tests/test_input_mutation.py`` runs all ~14 000.
"""

from __future__ import annotations

import contextlib
import copy
import os
import random
import re
import signal
import sys
import tempfile
import time
import traceback
import warnings
from importlib import resources

import pytest

from stochmpc.cli import main

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

tomli_w = pytest.importorskip("tomli_w")

BUILTIN = sorted(p.name[:-5] for p in resources.files("stochmpc.cases").joinpath("builtin").iterdir()
                 if p.name.endswith(".toml"))
# the generated networks and fleets shrunk to a few agents, so that a mutation that goes ahead runs in seconds (the
# size fields themselves are still mutated); the building's horizon likewise
SHRINK = {"tank-grid-1024": {("network", "generator", "rows"): 2, ("network", "generator", "cols"): 2},
          "tank-chain-64": {("network", "generator", "agents"): 4},
          "fleet-swap-32": {("robots", "circle", "robots"): 6},
          "fleet-swap-16": {("robots", "circle", "robots"): 6},
          "building": {("controller", "horizon"): 12, ("building", "days"): 2}}
GENERIC = ["text", True, float("nan"), float("inf"), 1e300, -1e300, 0, -1, [], [[]], [1.0], [[1.0, 2.0, 3.0]],
           {"k": 1}, ["psmpc-fixed"], 2.5]
TIMEOUT_S = 30.0
ARGS = ["--runs", "2", "--steps", "3", "--quiet", "--workers", "1"]
WARNING = re.compile(r"\b\w*(Warning|warnings\.warn)\b")
SAMPLE_SEED = 23


def base_case(case: str) -> dict:
    d = tomllib.loads(resources.files("stochmpc.cases").joinpath("builtin", f"{case}.toml").read_text())
    for path, value in SHRINK.get(case, {}).items():
        d = mutated(d, path, value)
    return d


def leaves(d, path=()):
    """(path, value) of every leaf; an array of tables is a leaf itself and so is each of its tables' fields."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from leaves(v, path + (k,))
    elif isinstance(d, list) and d and all(isinstance(x, dict) for x in d):
        yield path, d
        for i, v in enumerate(d):
            yield from leaves(v, path + (i,))
    else:
        yield path, d


def mutated(base: dict, path: tuple, value):
    d = copy.deepcopy(base)
    target = d
    for p in path[:-1]:
        target = target[p]
    target[path[-1]] = value
    return d


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _first_number(v, path=()):
    """The index path of the first number inside nested lists, or None."""
    if _number(v):
        return path
    if isinstance(v, list):
        for i, x in enumerate(v):
            found = _first_number(x, path + (i,))
            if found is not None:
                return found
    return None


def malformed(v) -> list:
    """The malformed values of a leaf holding ``v``: a number as a string or a boolean, overflow, non-finite,
    negative, wrong shape, empty, wrong type; inside an array, its first number replaced by each of them."""
    out = []
    if _number(v):
        out += [str(v), True, 1e300, -1e300, float("inf"), float("nan"), -v if v else -1, [v, v], [], 2.5, 0]
    elif isinstance(v, bool):
        out += [str(v).lower(), int(v), [], "text"]
    elif isinstance(v, str):
        out += [1.0, True, f"no-such-{v}", "", [], [v]]
    elif isinstance(v, list):
        out += [[], "text", 1e300, True, [v]]
        at = _first_number(v)
        if at is not None:
            x = v
            for i in at:
                x = x[i]
            for bad in (str(x), True, False, 1e300, -1e300, float("inf"), float("nan"), -x if x else -1.0, [x], {"k": 1}):
                out.append(mutated(v, at, bad))
            if len(v) > 1:
                out.append(v[:-1])                      # one row or entry short
            out.append(v + [v[-1]])                     # one too many
            if isinstance(v[0], list) and len(v[0]) > 1:
                out.append([r[:-1] for r in v])         # a column short
                out.append([v[0][:-1]] + v[1:])         # ragged
    out += GENERIC
    seen, unique = set(), []
    for x in out:
        key = repr(x)
        if key not in seen:
            seen.add(key)
            unique.append(x)
    return unique


def mutations(case: str) -> list[tuple]:
    base = base_case(case)
    return [(path, value) for path, leaf in leaves(base) if path[0] not in ("name", "description", "section")
            for value in malformed(leaf)]


def run_forked(argv: list[str], timeout: float = TIMEOUT_S) -> tuple[int | None, str, float]:
    """``stochmpc.cli.main(argv)`` in a forked child (stochmpc imported once, by this process): (exit status or
    None on a hang, everything written to file descriptor 2, seconds)."""
    with tempfile.TemporaryFile() as err:
        start = time.monotonic()
        pid = os.fork()
        if pid == 0:                                      # the child: never returns into pytest
            code = 1
            try:
                os.dup2(err.fileno(), 2)
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 1)
                sys.stdout = open(1, "w", closefd=False)
                sys.stderr = open(2, "w", closefd=False)
                # what a fresh interpreter does with warnings (pytest records them instead): print them on stderr
                warnings.resetwarnings()
                for cat in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                    warnings.simplefilter("ignore", cat)
                warnings.showwarning = lambda m, c, f, n, file=None, line=None: sys.stderr.write(
                    warnings.formatwarning(m, c, f, n, line))
                code = main(argv)
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
            except BaseException:                         # noqa: BLE001 - a traceback is what the test looks for
                traceback.print_exc()
                code = 1
            finally:
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
                    sys.stderr.flush()
                os._exit(code)
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                rc = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() - start > timeout:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                rc = None
                break
            time.sleep(0.01)
        seconds = time.monotonic() - start
        err.seek(0)
        return rc, err.read().decode(errors="replace"), seconds


def verdict(rc, err: str) -> str | None:
    """None when the run behaved; else what is wrong."""
    lines = [line for line in err.splitlines() if line.strip()]
    if rc is None:
        return f"hang > {TIMEOUT_S:g} s"
    if "Traceback" in err:
        return "traceback"
    if WARNING.search(err):
        return "warning on stderr"
    if rc not in (0, 2):
        return f"exit {rc}"
    if len(lines) > 1:
        return f"{len(lines)} stderr lines"
    if rc == 2:
        if not lines or not lines[0].startswith("error: "):
            return "exit 2 without an error line"
        where = lines[0][len("error: "):].split(":", 1)[0]
        if where in ("input", "internal"):
            return f"names {where!r}, not a field"
    return None


def check_mutations(case: str, chosen: list[tuple], tmp_path) -> list:
    base = base_case(case)
    bad = []
    for k, (path, value) in enumerate(chosen):
        target = tmp_path / f"{case}-{k}.toml"
        try:
            target.write_text(tomli_w.dumps(mutated(base, path, value)))
        except (TypeError, ValueError):       # not expressible in TOML (e.g. a table where a list is)
            continue
        rc, err, _ = run_forked(["run", str(target), *ARGS])
        what = verdict(rc, err)
        if what is not None:
            bad.append((".".join(map(str, path)), repr(value)[:40], what, err.strip().splitlines()[-3:]))
    return bad


def sample(case: str, size: int) -> list[tuple]:
    everything = mutations(case)
    return random.Random(f"{SAMPLE_SEED}-{case}").sample(everything, min(size, len(everything)))


# per case, the mutations of the default run (a fixed-seed sample); the cases whose every run costs seconds get fewer
SAMPLE_SIZE = {"building": 16, "four-room": 12, "double-integrator": 16, "tank-chain-64": 16, "tank-grid-1024": 16,
               "fleet-swap-32": 16, "fleet-swap-16": 16, "unicycles-3": 16, "unicycles-swap": 16, "platoon-4": 24}


@pytest.mark.parametrize("case", BUILTIN)
def test_sampled_mutations_exit_0_or_2_with_one_line(tmp_path, case):
    """A fixed-seed sample of every built-in case's mutations (the full set: ``-m mutation_full``)."""
    bad = check_mutations(case, sample(case, SAMPLE_SIZE.get(case, 40)), tmp_path)
    assert not bad, bad[:5]


@pytest.mark.mutation_full
@pytest.mark.parametrize("case", BUILTIN)
def test_every_mutation_exits_0_or_2_with_one_line(tmp_path, case, request):
    """Every leaf of every built-in case, every malformed value: run with ``pytest -m mutation_full``."""
    if "mutation_full" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("the full mutation set runs with -m mutation_full")
    bad = check_mutations(case, mutations(case), tmp_path)
    assert not bad, bad[:10]


def test_a_forked_run_reports_warnings_and_hangs():
    """The harness itself: a warning on stderr and exit 1 are seen."""
    rc, err, _ = run_forked(["run", "no-such-case", "--quiet"])
    assert rc == 2 and verdict(rc, err) is None, err
    assert verdict(0, "x.py:1: RuntimeWarning: overflow encountered\n  y = x * x") == "warning on stderr"
    assert verdict(1, "error: internal: RuntimeError: x") == "exit 1"
    assert verdict(2, "error: input: x") == "names 'input', not a field"


def test_a_rounded_uniform_bound_is_the_same_law():
    import stochmpc as sm

    noise = sm.make_noise("uniform", cov=[[1e-4]], bound=0.0173)          # cov implies 0.017320...
    assert abs(noise.bound - 0.017320508) < 1e-8
    with pytest.raises(ValueError, match="^bound: 0.017 is inconsistent with cov for uniform noise"):
        sm.make_noise("uniform", cov=[[1e-4]], bound=0.017)              # 1.8 % off: another law


def test_absurd_numbers_are_named_not_crashed(tmp_path, capsys):
    from importlib import resources

    text = resources.files("stochmpc.cases").joinpath("builtin", "academic.toml").read_text()
    for old, new, where in (("bound = 0.2236", "bound = 1e300", "error: noise.bound: 1e+300 is beyond 1000 standard "
                                                                "deviations"),
                            ("horizon = 5", "horizon = 1e300", "error: controller.horizon: must be a whole number"),
                            ("horizon = 5", "horizon = 20000", "error: controller.horizon: must be <= 10000"),
                            ("Q = 1.0", "Q = 1e300", "error: controller.Q: entries beyond 1e+100 in magnitude"),
                            ('method = "psmpc-fixed"\nhorizon', 'method = ["psmpc-fixed"]\nhorizon',
                             "error: controller.method: unknown method ['psmpc-fixed']")):
        assert old in text
        path = tmp_path / "c.toml"
        path.write_text(text.replace(old, new, 1))
        assert main(["run", str(path), "--runs", "1", "--steps", "2", "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(where) and len(err.splitlines()) == 1, err


def test_tube_failures_name_the_tube_gain_knob():
    import stochmpc as sm

    case = sm.builtin_case("academic").with_controller(disturbance_bound=5.0)
    with pytest.raises(ValueError, match="gain_R"):
        sm.cases.runner.scenario_for(case, "tsmpc")
