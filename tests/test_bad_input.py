"""Hand-made bad case files (issue 23): each exits 2 with exactly one line that names the field, no warning, no
traceback; and the boundaries that must keep working (numpy arrays from Python, an infinite box side, a closed pipe).
"""

from __future__ import annotations

import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import stochmpc as sm
from stochmpc._checks import InputError, as_matrix, as_scalar, as_vector, check_covariance
from test_input_mutation import run_forked, verdict

FAST = ["--runs", "2", "--steps", "3", "--quiet", "--workers", "1"]


def builtin_text(name: str) -> str:
    return resources.files("stochmpc.cases").joinpath("builtin", f"{name}.toml").read_text()


def edited(tmp_path, name: str, old: str, new: str, count: int = 1) -> Path:
    text = builtin_text(name)
    assert old in text, old
    path = tmp_path / f"{name}-bad.toml"
    path.write_text(text.replace(old, new, count))
    return path


def refused(path, *extra, where: str, method: str | None = None) -> str:
    argv = ["run", str(path), *FAST, *extra] + (["--method", method] if method else [])
    rc, err, seconds = run_forked(argv, timeout=60)
    assert verdict(rc, err) is None, (rc, err)
    assert rc == 2, err
    assert seconds < 60
    line = err.strip()
    assert line.startswith(f"error: {where}: "), line
    return line


FLEET = """name = "fleet"
[robots]
plant = "linear"
tau = 1.0
radius = 1.5
noise = 0.01
u_max = 1.0
p_pair = 0.1
{extra}
[[robots.fleet]]
start = {start0}
goal = [20.0, 0.0]
[[robots.fleet]]
start = {start1}
goal = [-20.0, 0.0]
[controller]
method = "dpsmpc-tracking"
horizon = 10
T = 100.0
[simulation]
steps = 3
runs = 1
"""


def fleet(tmp_path, start0="[0.0, 0.0]", start1="[10.0, 0.0]", extra="") -> Path:
    path = tmp_path / "fleet.toml"
    path.write_text(FLEET.format(start0=start0, start1=start1, extra=extra))
    return path


# ------------------------------------------------------------------------------------------ 1. strict numbers
@pytest.mark.parametrize("old, new, where", [
    ("A = [[0.98, 0.0], [0.0, 0.97]]", 'A = [[0.98, "0.0"], [0.0, 0.97]]', "network.agents[0].A"),
    ("A = [[0.98, 0.0], [0.0, 0.97]]", "A = [[0.98, true], [0.0, 0.97]]", "network.agents[0].A"),
    ("A = [[0.0, 0.04], [0.0, 0.0]]", 'A = [[0.0, "0.04"], [0.0, 0.0]]', "network.couplings[0].A"),
])
def test_network_numbers_as_strings_or_booleans_are_refused(tmp_path, old, new, where):
    line = refused(edited(tmp_path, "four-tank", old, new), where=where)
    assert "must be a matrix of numbers" in line


def test_network_probability_and_covariance_as_strings_are_refused(tmp_path):
    refused(edited(tmp_path, "four-tank", "p = 0.2 }", 'p = "0.2" }'), where="network.agents[0].constraints[0].p")
    refused(edited(tmp_path, "four-tank", "cov = [[0.01, 0.0], [0.0, 0.01]]", 'cov = "0.01"'),
            where="network.agents[0].noise.cov")


@pytest.mark.parametrize("extra, where", [
    ('margin = "0.1"', "robots.margin"),
    ('area = ["100", 100]', "robots.area"),
    ("u_max = true", "robots.u_max"),
    ('[[robots.obstacles]]\ncentre = ["5.0", 30.0]\nradius = 1.0', "robots.obstacles[0].centre"),
])
def test_fleet_numbers_as_strings_are_refused(tmp_path, extra, where):
    text = FLEET.replace("u_max = 1.0\n", "") if extra.startswith("u_max") else FLEET
    path = tmp_path / "fleet.toml"
    if extra.startswith("[[robots.obstacles]]"):
        text = text.replace("[[robots.fleet]]", extra + "\n[[robots.fleet]]", 1)
        extra = ""
    path.write_text(text.format(start0="[0.0, 0.0]", start1="[10.0, 0.0]", extra=extra))
    refused(path, where=where)


@pytest.mark.parametrize("start1, where", [('["10.0", 0.0]', "robots.fleet[1].start"),
                                           ("[true, 0.0]", "robots.fleet[1].start")])
def test_fleet_positions_as_strings_or_booleans_are_refused(tmp_path, start1, where):
    refused(fleet(tmp_path, start1=start1), where=where)


def test_fleet_radius_noise_and_weights_as_strings_are_refused(tmp_path):
    for old, new, where in (("radius = 1.5", 'radius = "1.5"', "robots.radius"),
                            ("noise = 0.01", 'noise = "0.01"', "robots.noise"),
                            ("T = 100.0", 'T = "100.0"', "controller.T"),
                            ("T = 100.0", "T = 100.0\nQ = \"1.0\"", "controller.Q")):
        path = fleet(tmp_path)
        path.write_text(path.read_text().replace(old, new, 1))
        refused(path, where=where)


def test_single_system_boolean_bound_is_refused(tmp_path):
    line = refused(edited(tmp_path, "of-double-integrator", "upper = [1.0]", "upper = [true]"),
                   where="constraints[1].upper")
    assert "boolean" in line


def test_python_callers_keep_numpy_arrays_and_plain_numbers():
    assert as_matrix("A", np.eye(2, dtype=np.int64)).dtype == float
    assert as_matrix("A", [[1, 2.5], [np.float32(3), np.int16(4)]]).shape == (2, 2)
    assert as_vector("x", np.arange(3)).tolist() == [0.0, 1.0, 2.0]
    assert as_scalar("p", np.float64(0.5)) == 0.5 and as_scalar("p", np.array(2)) == 2.0
    assert check_covariance("W", np.diag([1.0, 2.0])).shape == (2, 2)
    system = sm.LinearSystem(np.array([[1.6, 1.1], [-0.7, 1.2]]), np.ones((2, 1)))
    assert system.n == 2
    for bad in ("0.5", True, np.array(["1"]), [[1.0, "2"]], [np.bool_(True)]):
        with pytest.raises(InputError):
            as_matrix("A", bad) if np.ndim(bad) == 2 else as_vector("x", bad)
    with pytest.raises(InputError, match="^p: must be a number; got a string"):
        as_scalar("p", "0.5")


# ------------------------------------------------------------------------------ 2. overflow, non-finite, warnings
def test_an_overflowing_coupling_is_refused_on_its_field_by_every_method(tmp_path):
    path = edited(tmp_path, "four-tank", "A = [[0.0, 0.04], [0.0, 0.0]]", "A = [[0.0, 1e300], [0.0, 0.0]]")
    for method in (None, "psmpc-fixed"):
        refused(path, where="network.couplings[0].A", method=method)
    path = edited(tmp_path, "four-tank", "A = [[0.0, 0.04], [0.0, 0.0]]", "A = [[0.0, 1e200], [0.0, 0.0]]")
    refused(path, where="network.couplings[0].A")


def test_a_strong_coupling_is_refused_on_the_gain_without_a_solver_warning(tmp_path):
    path = edited(tmp_path, "four-tank", "A = [[0.0, 0.04], [0.0, 0.0]]", "A = [[0.0, 5.0], [0.0, 0.0]]")
    refused(path, where="controller.gain")


@pytest.mark.parametrize("old, new, where", [
    ("cov = [[0.01, 0.0], [0.0, 0.01]]", "cov = 1e300", "noise.cov"),
    ("terminal_noise_scale = 1.2 ", "terminal_noise_scale = 1e300 ", "controller.terminal_noise_scale"),
    ("terminal_noise_scale = 1.2 ", "terminal_noise_scale = 1e100 ", "controller.terminal_noise_scale"),
])
def test_output_feedback_overflow_is_refused_where_it_enters(tmp_path, old, new, where):
    for method in ("psmpc-of-fixed", "psmpc-of"):
        refused(edited(tmp_path, "of-double-integrator", old, new), where=where, method=method)


def test_an_infinite_box_side_is_no_bound_not_an_internal_error(tmp_path):
    path = edited(tmp_path, "of-double-integrator", "upper = [1.0]", "upper = [inf]")
    rc, err, _ = run_forked(["run", str(path), *FAST], timeout=60)
    assert rc == 0 and verdict(rc, err) is None, err
    for method in ("psmpc-of", "psmpc-fixed"):
        rc, err, _ = run_forked(["run", str(path), *FAST, "--method", method], timeout=60)
        assert rc in (0, 2) and verdict(rc, err) is None, err


def test_a_published_violation_rate_beyond_one_is_refused(tmp_path):
    refused(edited(tmp_path, "four-room", "violation = 0.04", "violation = 1e300"), where="reference[0].violation")
    refused(edited(tmp_path, "four-room", "constraints = [0, 1]", "constraints = [true, 1]"),
            where="reference[0].constraints")


# ------------------------------------------------------------------------------------------------- 3. sizes
def test_a_listed_fleet_is_capped_like_a_generated_one(tmp_path):
    lines = ['name = "big"', "[robots]", 'plant = "linear"']
    for k in range(4097):
        lines += ["[[robots.fleet]]", f"start = [{10.0 * k}, 0.0]", f"goal = [{10.0 * k}, 5.0]"]
    path = tmp_path / "big.toml"
    path.write_text("\n".join(lines) + "\n")
    line = refused(path, where="robots.fleet")
    assert "at most 4096 robots, got 4097" in line


def test_start_overlaps_of_4096_robots_are_checked_in_under_a_second():
    from stochmpc.cases.tracking import _check_start_overlaps

    side = 64
    starts = [(np.array([10.0 * (k % side), 10.0 * (k // side)]), 1.0) for k in range(4096)]
    names = [f"r{k}" for k in range(4096)]
    t0 = time.perf_counter()
    _check_start_overlaps(starts, names)
    assert time.perf_counter() - t0 < 1.0
    starts[-1] = (np.array([0.5, 0.0]), 1.0)
    starts[-2] = (np.array([10.5, 0.0]), 1.0)
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"^robots\.fleet\[4094\]\.start: robot 'r4094' overlaps robot 'r1'"):
        _check_start_overlaps(starts, names)            # the first pair in listing order, as the O(M^2) loop had it
    assert time.perf_counter() - t0 < 1.0


# ------------------------------------------------------------------------------------------- 4. fields named
def test_a_start_inside_a_pairs_margin_names_the_start_and_the_distance_it_needs(tmp_path):
    line = refused(fleet(tmp_path, start1="[3.2, 0.0]"), where="robots.fleet[1].start")
    assert "need at least 3.2" in line and "from robot 'r1'" in line
    rc, err, _ = run_forked(["run", str(fleet(tmp_path, start1="[3.5, 0.0]")), *FAST], timeout=60)
    assert rc == 0 and verdict(rc, err) is None, err


def test_overlapping_starts_name_the_later_robot(tmp_path):
    line = refused(fleet(tmp_path, start1="[1.0, 0.0]"), where="robots.fleet[1].start")
    assert "overlaps robot 'r1'" in line


def test_compare_prints_every_methods_reason_when_all_fail():
    rc, err, _ = run_forked(["compare", "four-tank-unit-noise", "--methods", "dpsmpc,psmpc-fixed", *FAST], timeout=60)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 2, err
    assert lines[0].startswith("error: network.agents[0].constraints: dpsmpc: ")
    assert lines[1].startswith("error: constraints[3].p: psmpc-fixed: ")


def test_an_error_message_stays_on_one_line(tmp_path):
    path = edited(tmp_path, "building", "disturbance_bound = 2.0 ", "disturbance_bound = 3.0 ")
    line = refused(path, where="simulation.x0", method="robust")
    assert "robust" in line and "tsmpc" not in line


# ------------------------------------------------------------------------------------------------ 5. pipes
def test_a_closed_pipe_ends_quietly_with_the_sigpipe_status():
    exe = Path(sys.executable).with_name("stochmpc")
    if not exe.exists():
        pytest.skip("the stochmpc script is not installed beside this interpreter")
    out = subprocess.run(f"'{exe}' cases | head -1; echo \"status ${{PIPESTATUS[0]}}\"", shell=True,
                         executable="/bin/bash", capture_output=True, text=True, timeout=120)
    assert out.stdout.splitlines()[-1] == "status 141", out
    assert out.stderr == "", out.stderr


@pytest.mark.parametrize("name, old, new, where, start", [
    # checked with the case, whatever method runs (psmpc-fixed uses neither)
    ("academic", "scenario_confidence = 1e-6", "scenario_confidence = 2.0", "controller.scenario_confidence",
     "must lie in (0, 1), got 2"),
    ("building", "av_forgetting = 0.85", "av_forgetting = 2.0", "controller.av_forgetting", "must lie in (0, 1], got 2"),
    # a second row of the same name: tables and the CSV tell rows apart by name
    ("mass-spring-damper", "b = 0.3\np = 0.1\n", "b = 0.3\np = 0.1\nname = \"overshoot\"\n\n[[constraints]]\n"
     "kind = \"state\"\na = [-1.0, 0.0]\nb = 0.4\np = 0.1\nname = \"overshoot\"\n", "constraints[1].name",
     "a second row named 'overshoot' (as constraints[0]); give the rows distinct names"),
    ("robots-swap", 'name = "r2"', 'name = "r1"', "robots.fleet[1].name", "duplicate agent name 'r1'"),
    ("academic", "constraints_from = 1", "constraints_from = 1000", "simulation.constraints_from",
     "1000 leaves none of the run's 3 steps to count"),
])
def test_case_fields_are_checked_whatever_the_method(tmp_path, name, old, new, where, start):
    line = refused(edited(tmp_path, name, old, new), where=where)
    assert line.startswith(f"error: {where}: {start}"), line
