"""CLI and case files: exact exit codes and one-line errors naming the field."""

import json

import pytest

from stochmpc.cli import BENCH_PARTS, main

GOOD = """
name = "my-plant"
[system]
A = [[1.2, 0.4], [0.0, 0.9]]
B = [[0.0], [1.0]]
[noise]
distribution = "uniform"
cov = [[0.01, 0.0], [0.0, 0.01]]
[[constraints]]
kind = "state"
a = [1.0, 0.0]
b = 1.0
p = 0.2
[[constraints]]
kind = "input"
lower = [-3.0]
upper = [3.0]
p = 0.1
[controller]
method = "psmpc-fixed"
horizon = 6
Q = 1.0
R = 1.0
tightening = "cantelli"
[simulation]
x0 = [0.5, 0.0]
steps = 10
runs = 6
"""


def _run(tmp_path, capsys, text, *extra):
    path = tmp_path / "case.toml"
    path.write_text(text)
    code = main(["run", str(path), "--quiet", "--workers", "1", *extra])
    return code, capsys.readouterr()


def test_good_case_runs_and_writes_document(tmp_path, capsys):
    out = tmp_path / "r.json"
    code, cap = _run(tmp_path, capsys, GOOD, "--json", str(out))
    assert code == 0, cap.err
    doc = json.loads(out.read_text())
    assert doc["case"] == "my-plant" and doc["method"] == "psmpc-fixed" and len(doc["constraints"]) == 3


@pytest.mark.parametrize("old,new,where", [
    ('p = 0.2', 'p = 1.5', "constraints[0].p"),
    ('cov = [[0.01, 0.0], [0.0, 0.01]]', 'cov = [[0.01, 0.02], [0.02, 0.01]]', "noise.cov"),
    ('A = [[1.2, 0.4], [0.0, 0.9]]', 'A = [[1.2, 0.0], [0.0, 0.9]]', "system.B"),
    ('B = [[0.0], [1.0]]', 'B = [[0.0, 1.0]]', "system.B"),
    ('method = "psmpc-fixed"', 'method = "magic"', "controller.method"),
    ('horizon = 6', 'horizon = 6\ncolour = "red"', "controller.colour"),
    ('x0 = [0.5, 0.0]', 'x0 = [0.5]', "simulation.x0"),
    ('b = 1.0', 'b = 0.001', "constraints[0].p"),
])
def test_bad_fields_exit_2_with_one_line(tmp_path, capsys, old, new, where):
    code, cap = _run(tmp_path, capsys, GOOD.replace(old, new, 1))
    assert code == 2
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {where}: "), cap.err


def test_unknown_case_and_method(capsys):
    assert main(["run", "nope"]) == 2
    assert capsys.readouterr().err.startswith("error: CASE: ")
    assert main(["compare", "academic", "--methods", "psmpc-fixed,foo", "--quiet"]) == 2
    assert capsys.readouterr().err.startswith("error: --methods: unknown method 'foo'")


def test_lists(capsys):
    assert main(["cases"]) == 0
    assert "academic" in capsys.readouterr().out
    assert main(["methods"]) == 0
    out = capsys.readouterr().out
    assert "psmpc-fixed" in out and "psmpc " in out


def test_compare_document(tmp_path, capsys):
    out = tmp_path / "c.json"
    code = main(["compare", "academic", "--methods", "psmpc-fixed", "--runs", "3", "--steps", "5", "--workers", "1",
                 "--quiet", "--json", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["case"] == "academic" and doc["results"][0]["method"] == "psmpc-fixed"


def test_reproduce_chapter2_writes_report(tmp_path, capsys):
    assert main(["reproduce", "2.3.1", "fig-2.6", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    ids = [e["id"] for e in res["experiments"]]
    assert ids == ["2.3.1", "fig-2.6"]
    assert (tmp_path / "report.md").exists() and (tmp_path / "fig-2.6.png").exists()
    assert "data:image/png;base64" in (tmp_path / "report.html").read_text()


def test_plot_is_written(tmp_path, capsys):
    png = tmp_path / "runs.png"
    assert main(["run", "academic", "--runs", "3", "--steps", "6", "--workers", "1", "--quiet", "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unknown_experiment_and_bad_option(capsys):
    assert main(["reproduce", "fig-9.9"]) == 2
    assert capsys.readouterr().err.startswith("error: EXPERIMENT: unknown experiment 'fig-9.9'")
    with pytest.raises(SystemExit) as exc:
        main(["run", "academic", "--runs", "many"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.startswith("error: --runs: invalid int value")


def test_bad_runs_and_workers_are_named(capsys):
    assert main(["run", "academic", "--runs", "0", "--quiet"]) == 2
    assert capsys.readouterr().err.startswith("error: --runs: must be >= 1")
    assert main(["run", "academic", "--workers", "0", "--quiet"]) == 2
    assert capsys.readouterr().err.startswith("error: --workers: must be >= 1")


def test_bench_parts_are_named_sections(capsys):
    from stochmpc import bench

    assert main(["bench", "--parts", "batch,fleet"]) == 2          # no timing starts: the list is checked first
    assert capsys.readouterr().err == ("error: --parts: unknown section 'fleet'; one of latency, peers, memory, "
                                       "throughput, batch, batch-building, scaling, scaling-network, tracking, "
                                       "fleets, psmpc-of\n")
    assert main(["bench", "--parts", " , "]) == 2
    assert capsys.readouterr().err == "error: --parts: names no section\n"
    # every section the CLI offers is one run_bench knows (its default runs them all)
    import inspect

    assert inspect.signature(bench.run_bench).parameters["parts"].default == BENCH_PARTS


def test_invalid_toml_is_one_line(tmp_path, capsys):
    path = tmp_path / "broken.toml"
    path.write_text("name = \n")
    assert main(["run", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: broken.toml: not valid TOML") and err.count("\n") == 1


def test_save_trajectories(tmp_path, capsys):
    import numpy as np

    out = tmp_path / "traj.npz"
    assert main(["compare", "academic", "--methods", "psmpc-fixed,nominal", "--runs", "3", "--steps", "5",
                 "--workers", "1", "--quiet", "--save-trajectories", str(out)]) == 0
    with np.load(out) as z:
        assert z["x_psmpc-fixed"].shape == (3, 6, 2) and z["u_nominal"].shape == (3, 5, 1)
        assert z["violations_nominal"].shape == (3, 1, 5)
        np.testing.assert_allclose(z["x_psmpc-fixed"][:, 0], [[-5.0, 60.0]] * 3)


def test_reproduce_academic_fig41_rows(tmp_path, capsys):
    assert main(["reproduce", "fig-4.1", "--quick", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "results.json").read_text())["experiments"][0]["rows"]
    gains = [r["ours"] for r in rows if r["quantity"].startswith("LQ gain")]
    assert gains == pytest.approx([1.041, 1.047], abs=5e-4)                  # the thesis' LQ gain
    assert [r["ours"] for r in rows if r["quantity"].startswith("fraction")] == [1.0]


def test_compare_prints_the_thesis_table_beside_ours_and_reports_methods_without_design(tmp_path, capsys):
    out = tmp_path / "cmp.json"
    code = main(["compare", "four-room", "--methods", "tsmpc,robust", "--runs", "2", "--steps", "5", "--workers", "1",
                 "--json", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "robust: no design on this case (controller.disturbance_bound:" in text
    assert "beside thesis Table 4.2:" in text and "violation (all steps) of x0 <= 5 or -x0 <= 5" in text
    doc = json.loads(out.read_text())
    assert [r["method"] for r in doc["results"]] == ["tsmpc"]
    assert doc["skipped"][0]["method"] == "robust"
    tsmpc = next(r for r in doc["reference"] if r["method"] == "tsmpc")
    assert tsmpc["thesis"] == 0.04 and tsmpc["thesis_step_time_s"] == 1.56 and tsmpc["ours"] is not None
    ssmpc = next(r for r in doc["reference"] if r["method"] == "ssmpc")
    assert ssmpc["ours"] is None                    # not run: shown with the thesis' value only


def test_compare_of_only_undesignable_methods_is_a_user_error(capsys):
    assert main(["compare", "four-room", "--methods", "robust", "--runs", "1", "--steps", "2"]) == 2
    assert capsys.readouterr().err.strip().startswith("error: controller.disturbance_bound:")


def test_reference_tables_are_validated(tmp_path, capsys):
    bad = GOOD + '\n[[reference]]\nmethod = "psmpc-fixed"\nconstraints = [7]\n'
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    assert main(["run", str(path), "--runs", "1"]) == 2
    assert capsys.readouterr().err.strip().startswith("error: reference[0].constraints:")


@pytest.mark.parametrize("extra,where", [
    ('reset_policy = "sometimes"', "controller.reset_policy"),
    ('qp_formulation = "banded"', "controller.qp_formulation"),
    ('tube_inputs = "soft"', "controller.tube_inputs"),
    ('terminal_set = "no"', "controller.terminal_set"),
    ('gain_R = -1.0', "controller.gain_R"),
    ('robust_policy = "tube"\n[controller.overrides.magic]\nR = 2.0', "controller.overrides.magic"),
    ('[controller.overrides.nominal]\nR = -3.0', "controller.overrides.nominal.R"),
])
def test_chapter4_controller_keys_are_validated(tmp_path, capsys, extra, where):
    text = GOOD.replace('tightening = "cantelli"', 'tightening = "cantelli"\n' + extra, 1)
    code, cap = _run(tmp_path, capsys, text)
    assert code == 2
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {where}: "), cap.err


def test_avsmpc_parameters_are_checked_when_the_method_is_built(tmp_path, capsys):
    text = GOOD.replace('tightening = "cantelli"', 'tightening = "cantelli"\nav_cap = 0.1', 1)
    code, cap = _run(tmp_path, capsys, text, "--method", "avsmpc")
    assert code == 2 and cap.err.strip().startswith("error: controller.av_cap: must lie in [floor, 1]"), cap.err


def test_building_table_is_validated(tmp_path, capsys):
    text = ('name = "b"\n[building]\ndays = 30\n[controller]\nhorizon = 72\n[simulation]\nruns = 1\n')
    path = tmp_path / "b.toml"
    path.write_text(text)
    assert main(["run", str(path), "--quiet"]) == 2
    assert capsys.readouterr().err.strip().startswith("error: building.days: the weather excerpt holds 14 days")


FAST_RUN = ["--runs", "2", "--steps", "3", "--quiet", "--workers", "1"]


@pytest.mark.parametrize("argv, line", [
    (["compare", "academic", "--methods", ""], "error: --methods: names no method (''); see stochmpc methods"),
    (["compare", "academic", "--methods", " , "], "error: --methods: names no method (' , '); see stochmpc methods"),
    (["compare", "academic", "--methods", "psmpc-fixed,nominal,psmpc-fixed"],
     "error: --methods: names psmpc-fixed twice"),
    (["run", "academic", "--method", ""], "error: --method: is empty; see stochmpc methods"),
    (["compare", "academic", "--methods", "psmpc-fixed,nominal", "--batch", "0"], "error: --batch: must be >= 1, got 0"),
    (["run", "academic", "--csv", ""], "error: --csv: is an empty path; give the file to write"),
    (["run", "academic", "--plot", "{tmp}/x.out"], "error: --plot: unknown image format 'out'; one of "),
    (["run", "academic", "--plot", "{tmp}"], "error: --plot: {tmp} is a directory; give the file to write in it"),
    (["run", "academic", "--save-trajectories", "{tmp}"],
     "error: --save-trajectories: {tmp} is a directory; give the file to write in it"),
    (["run", "academic", "--json", "{tmp}/file/r.json"], "error: --json: cannot write {tmp}/file/r.json ("),
    (["run", "robots-swap", "--animate", "{tmp}/a.xyz"],
     "error: --animate: writes .gif (or .mp4 where ffmpeg is installed), not '.xyz'"),
    (["run", "academic", "--scheduler", "notanaddress"], "error: --scheduler: cannot connect to notanaddress ("),
    (["compare", "academic", "--methods", "psmpc-fixed,nominal", "--steps", "1"],
     "error: simulation.constraints_from: 1 leaves none of the run's 1 steps to count"),
])
def test_bad_options_are_refused_once_before_any_run(tmp_path, capsys, argv, line):
    """A bad option is one line naming it, exit 2, before a case is designed: once, even for several methods."""
    (tmp_path / "file").write_text("a file, not a directory")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code = main(argv + (FAST_RUN if "--steps" not in argv else ["--runs", "2", "--quiet", "--workers", "1"]))
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.strip().startswith(line.replace("{tmp}", str(tmp_path))), err


@pytest.mark.parametrize("argv, line", [
    (["reproduce", "--quick", "--quiet", "--workers", "0", "fig-2.1"], "error: --workers: must be >= 1, got 0"),
    (["reproduce", "--quick", "--quiet", "--out", "", "fig-2.1"],
     "error: --out: is an empty path; give the report's directory"),
    (["reproduce", "--quick", "--quiet", "--out", "{tmp}/file", "fig-2.1"],
     "error: --out: cannot make the directory {tmp}/file ("),
    (["bench", "--quick", "--parts", "latency", "--json", "{tmp}"],
     "error: --json: {tmp} is a directory; give the file to write in it"),
])
def test_reproduce_and_bench_refuse_bad_outputs_before_measuring(tmp_path, capsys, argv, line):
    (tmp_path / "file").write_text("a file, not a directory")
    code = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and err.strip().startswith(line.replace("{tmp}", str(tmp_path))), err
