"""The command lines as a user meets them: help texts, one-line errors with exit code 2 (and the
traceback under --debug), paths relative to the caller's directory through run.sh, and plain
progress lines (no carriage returns) when stderr is a log file."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import torchspline as ts
from torchspline import _cli
from torchspline.progress import PlainProgress, progress
from train import cli, fit_imu

ROOT = Path(__file__).resolve().parents[2]
JOBS = [
    "train.fit_imu",
    "train.convert",
    "train.fit_camera_imu",
    "train.calibrate_camera",
    "train.detect_corners",
    "train.fit_simulated",
    "train.learn_layer",
    "train.robot_reach",
    "train.simulate_imu",
    "train.sliding_window",
    "benchmarks.speed",
    "benchmarks.learning_step",
    "benchmarks.fit_scaling",
    "benchmarks.backward",
    "benchmarks.load",
    "benchmarks.derivatives",
    "benchmarks.checks",
    "torchspline.demo",
]


def _parser_of(module_name: str, monkeypatch) -> argparse.ArgumentParser:
    """The ArgumentParser a job builds (caught at its construction, then --help stops the job)."""
    made = []
    original = _cli.parser

    def recording(*args, **kwargs):
        made.append(original(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(_cli, "parser", recording)
    monkeypatch.setattr(cli, "parser", recording)
    module = importlib.import_module(module_name)
    entry = getattr(module, "parse_args", None) or module.main
    with contextlib.redirect_stdout(io.StringIO()), pytest.raises(SystemExit):
        entry(["--help"])
    return made[-1]


@pytest.mark.parametrize("module_name", JOBS)
def test_every_option_has_help_and_says_its_default_once(module_name, monkeypatch):
    p = _parser_of(module_name, monkeypatch)
    assert p.prog == f"python -m {module_name}"  # not "fit_imu.py"
    formatter = p._get_formatter()
    for action in p._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help, f"{module_name} {name} has no help text"
        text = formatter._expand_help(action)
        assert text.count("(default") <= 1, f"{module_name} {name}: {text}"
        assert "/work/" not in text and str(ROOT) not in text, f"{module_name} {name} shows a machine's path: {text}"
    assert any(a.dest == "debug" for a in p._actions)


def test_the_demo_describes_itself():
    assert not ts.demo.__doc__.lower().startswith("the main job")


def _run_fit(argv: list[str], cwd: Path, monkeypatch, capsys) -> tuple[int, str, str]:
    """fit_imu as its command line runs it (run_job, argparse's exits), in this process, from ``cwd``:
    (exit code, stdout, stderr)."""
    monkeypatch.chdir(cwd)
    try:
        code = _cli.run_job(fit_imu.main, "train.fit_imu", argv)
    except SystemExit as exit:  # argparse refuses an option before the job starts
        code = exit.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_a_missing_file_is_one_line_naming_where_it_looked(tmp_path, monkeypatch, capsys):
    code, _, err = _run_fit(["--data", "mine/run.bag"], tmp_path, monkeypatch, capsys)
    assert code == 2 and "Traceback" not in err
    assert f"no such file or folder: mine/run.bag (looked in {tmp_path})" in err.splitlines()[-1]


def test_a_broken_file_is_one_line_and_debug_shows_the_traceback(tmp_path, monkeypatch, capsys):
    (tmp_path / "broken.csv").write_text("t_s,gyr_x_rad_s\n0.0,1.0\n")
    code, _, err = _run_fit(["--data", "broken.csv", "--no-plots"], tmp_path, monkeypatch, capsys)
    assert code == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("python -m train.fit_imu: error: broken.csv:1:"), last
    with pytest.raises(ts.io.FormatError, match="broken.csv:1:"):  # --debug: the exception itself, traceback and all
        _cli.run_job(fit_imu.main, "train.fit_imu", ["--data", "broken.csv", "--no-plots", "--debug"])


def test_bad_values_are_refused_before_any_work(tmp_path, monkeypatch, capsys):
    for option, value, message in (
        ("--dt", "0", "must be 'auto' or a positive number, got '0'"),
        ("--dt", "abc", "must be 'auto' or a positive number, got 'abc'"),
        ("--export-rate", "x", "'x' is not a number"),
    ):
        code, out, err = _run_fit([option, value], tmp_path, monkeypatch, capsys)
        assert code == 2 and f"argument {option}: {message}" in err
        assert "IMU samples" not in out  # nothing was loaded or fitted


def test_dt_is_auto_by_default_or_a_positive_number():
    assert fit_imu.parse_args([]).dt == "auto"
    assert fit_imu.parse_args(["--dt", "AUTO"]).dt == "auto"
    assert fit_imu.parse_args(["--dt", "0.02"]).dt == 0.02


def test_run_job_turns_expected_errors_into_exit_code_2(capsys):
    def failing(error):
        def main(argv):
            raise error

        return main

    assert _cli.run_job(failing(ts.io.FormatError("f.csv:3: bad")), "x.y", []) == 2
    assert capsys.readouterr().err == "python -m x.y: error: f.csv:3: bad\n"
    assert _cli.run_job(failing(cli.JobError("the clocks do not overlap")), "x.y", []) == 2
    assert capsys.readouterr().err.endswith("error: the clocks do not overlap\n")
    with pytest.raises(ts.io.FormatError):
        _cli.run_job(failing(ts.io.FormatError("f.csv:3: bad")), "x.y", ["--debug"])
    with pytest.raises(KeyError):  # a bug keeps its traceback
        _cli.run_job(failing(KeyError("bug")), "x.y", [])
    assert _cli.run_job(lambda argv: None, "x.y", []) == 0


def _run_sh(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    """run.sh with this interpreter's environment as it is (no set-up step)."""
    env = dict(os.environ, TORCHSPLINE_VENV=sys.prefix, TORCHSPLINE_NO_SETUP="1")
    return subprocess.run(["bash", str(ROOT / "run.sh"), *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_run_sh_resolves_paths_against_the_callers_directory(tmp_path):
    done = _run_sh("convert", "--to", "tum", "--out", "mine/poses.txt", "--duration", "0.5", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "mine" / "poses.txt").is_file()
    assert len(ts.io.read_tum(tmp_path / "mine" / "poses.txt").poses) > 100
    missing = _run_sh("fit", "--data", "mine/run.bag", cwd=tmp_path)
    assert missing.returncode == 2
    assert missing.stderr.strip().splitlines()[-1] == (
        f"run.sh fit: error: argument --data: no such file or folder: mine/run.bag (looked in {tmp_path})"
    )


def test_run_sh_test_takes_test_paths_relative_to_the_caller():
    done = _run_sh("test", "--collect-only", "-q", "test_targets.py", cwd=ROOT / "tests")
    assert done.returncode == 0, done.stdout + done.stderr
    assert re.search(r"^\d+ tests? collected", done.stdout, re.M), done.stdout


def test_plain_progress_lines_carry_their_own_step():
    out = io.StringIO()
    bar = PlainProgress(3, "LM", unit="it", every=1, file=out)
    for cost in (3.0, 2.0, 1.0):
        bar.update(1)
        bar.set_postfix(cost=cost)
    bar.close()
    lines = out.getvalue().splitlines()
    assert [re.sub(r", [\d.]+ s", "", line) for line in lines] == [
        "LM: 1/3 it, cost=3.0",
        "LM: 2/3 it, cost=2.0",
        "LM: 3/3 it, cost=1.0",
    ]
    sparse = io.StringIO()
    bar = PlainProgress(100, "Adam", file=sparse)
    for _ in range(95):
        bar.update(1)
    bar.close()
    counts = [int(re.search(r"(\d+)/100", line).group(1)) for line in sparse.getvalue().splitlines()]
    assert counts == [10, 20, 30, 40, 50, 60, 70, 80, 90, 95]  # a line per tenth, and the last one


def test_progress_is_plain_when_stderr_is_not_a_terminal(capsys, tmp_path):
    assert isinstance(progress(5, "x"), PlainProgress)  # pytest's captured stderr is no terminal
    fit_imu.main(["--duration", "1", "--no-plots", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    iterations = [line for line in err.splitlines() if line.startswith("Levenberg–Marquardt (analytic): ")]
    assert len(iterations) >= 2 and all(re.search(r": \d+/30 it, [\d.]+ s, cost=", line) for line in iterations), err
