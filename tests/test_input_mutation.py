"""Malformed case files, field by field: every mutation exits 0 or 2 with one ``error: <field>: ...`` line, never 1.

Each built-in case is mutated at every leaf field (constraints, couplings, agents, noise, controller,
simulation, references) with wrong types, NaN, infinities, 1e300, empty and mis-shaped lists and unknown
names; the CLI runs each variant for one short run.
"""

from __future__ import annotations

import contextlib
import copy
import io
import sys
import warnings

import pytest

from stochmpc.cli import main

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

tomli_w = pytest.importorskip("tomli_w")

VALUES = ["text", True, float("nan"), float("inf"), 1e300, -1e300, 0, -1, [], [[]], [1.0], [[1.0, 2.0, 3.0]],
          {"k": 1}, ["psmpc-fixed"], 2.5]


def leaves(d, path=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from leaves(v, path + (k,))
    elif isinstance(d, list) and d and isinstance(d[0], dict):
        for i, v in enumerate(d):
            yield from leaves(v, path + (i,))
    else:
        yield path


def mutated(base: dict, path: tuple, value):
    d = copy.deepcopy(base)
    target = d
    for p in path[:-1]:
        target = target[p]
    target[path[-1]] = value
    return d


@pytest.mark.slow
@pytest.mark.parametrize("case", ["academic", "four-tank"])
def test_every_mutation_exits_0_or_2_with_one_line(tmp_path, case):
    from importlib import resources

    base = tomllib.loads(resources.files("stochmpc.cases").joinpath("builtin", f"{case}.toml").read_text())
    paths = [p for p in leaves(base) if p[0] not in ("name", "description", "section")]
    path_file = tmp_path / "case.toml"
    tried, bad = 0, []
    for path in paths:
        for value in VALUES:
            try:
                path_file.write_text(tomli_w.dumps(mutated(base, path, value)))
            except (TypeError, ValueError):       # not expressible in TOML (e.g. a table where a list is)
                continue
            err = io.StringIO()
            # a numerical warning would be a second line on the user's terminal: count it as a failure
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), \
                    warnings.catch_warnings():
                warnings.simplefilter("error", RuntimeWarning)
                rc = main(["run", str(path_file), "--runs", "1", "--steps", "2", "--quiet", "--workers", "1"])
            lines = [line for line in err.getvalue().splitlines() if line.strip()]
            tried += 1
            if rc not in (0, 2) or (rc == 2 and (len(lines) != 1 or not lines[0].startswith("error: "))):
                bad.append((path, value, rc, lines[:2]))
    assert tried > 400
    assert not bad, bad[:5]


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
