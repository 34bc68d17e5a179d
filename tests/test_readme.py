"""The README's usage example runs as written and prints what its comments say."""

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_usage_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(blocks[0], "README.md", "exec"), {})
    lines = printed.getvalue().splitlines()
    assert lines[:3] == ["torch.Size([3, 1000, 4, 4])", "torch.Size([3, 1000, 6])", "torch.Size([3, 1000, 6])"]
    assert lines[3] == "True"
    assert "1.5708" in lines[4] and "0.7071" in lines[5]


def test_gradient_example_fits_the_trajectory():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(blocks[1], "README.md", "exec"), {})
    error = float(re.search(r"max angle error ([0-9.]+) rad", printed.getvalue()).group(1))
    assert error < 0.03  # measured 0.0124; the perturbed start is ~0.5 rad off


def test_estimation_example_recovers_bias_and_offset():
    blocks = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S) if "torchspline.estimation" in b]
    assert blocks, "README has no estimation example"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(blocks[0], "README.md", "exec"), {})
    lines = printed.getvalue().splitlines()
    assert lines == ["True True", "[ 0.01 -0.02  0.03] [-0.005]"]


def _example(marker):
    blocks = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S) if marker in b]
    assert blocks, f"README has no example with {marker!r}"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(blocks[0], "README.md", "exec"), {})
    return printed.getvalue().splitlines()


def test_spline_layer_example_trains_through_the_layer():
    assert _example("ts.SplineLayer(") == ["(16, 32, 4, 4) (16, 32, 6)", "True"]


def test_kinematics_example_twist_matches_finite_differences():
    assert _example("kinematics.load_arm6()") == ["(50, 4, 4) (50, 6)", "True", "50"]


def test_priors_example():
    assert _example("ts.priors.quadratic_integral_matrix(") == ["(2,)", "True", "True", "True"]


def test_fitting_example_recovers_velocities():
    assert _example("ts.fitting.fit(") == ["0.4 True 1.7", "True"]


def test_online_example_keeps_the_curve():
    assert _example("spline.pop_front(1)") == ["3 0.6", "1 0.1", "True"]
