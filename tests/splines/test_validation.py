"""Every bad input named in the Core issue raises a ValueError/TypeError that names the problem."""

import math

import pytest
import torch

import torchspline as ts

from ..conftest import KINDS, SPLINE_CLASSES, random_spline, random_walk_knots

F64 = torch.float64


def rotations(n=6, batch=()):
    return random_walk_knots("so3", n, batch)[0]


def transforms(n=6):
    return random_walk_knots("se3", n)[0]


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: ts.RdSpline(torch.zeros(6, dtype=F64)), r"\(\*B, N, d\)"),
        (lambda: ts.SO3Spline(torch.zeros(6, 3, 4, dtype=F64)), r"\(\*B, N, 3, 3\), got \(6, 3, 4\)"),
        (lambda: ts.SO3Spline(torch.eye(3, dtype=F64)), r"\(\*B, N, 3, 3\), got \(3, 3\)"),
        (lambda: ts.SE3Spline(rotations()), r"\(\*B, N, 4, 4\), got \(6, 3, 3\)"),
        (lambda: ts.SO3xR3Spline(rotations(), torch.zeros(6, 2, dtype=F64)), r"positions must have shape"),
        (lambda: ts.SO3xR3Spline(rotations(), torch.zeros(5, 3, dtype=F64)), r"same batch shape and number"),
        (lambda: ts.SO3xR3Spline(rotations(batch=(2,)), torch.zeros(3, 6, 3, dtype=F64)), r"same batch shape"),
        (lambda: ts.SE2Spline(torch.zeros(6, 2, 2, dtype=F64)), r"\(\*B, N, 3, 3\), got \(6, 2, 2\)"),
        (lambda: ts.SE2Spline(transforms()), r"\(\*B, N, 3, 3\), got \(6, 4, 4\)"),
        (lambda: ts.SO2Spline(rotations()), r"\(\*B, N, 2, 2\), got \(6, 3, 3\)"),
        (lambda: ts.SO2Spline(torch.zeros(6, 2, dtype=F64)), r"\(\*B, N, 2, 2\), got \(6, 2\)"),
    ],
)
def test_wrong_knot_shapes(build, match):
    with pytest.raises(ValueError, match=match):
        build()


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 4, 7])
def test_too_few_knots(kind, k):
    knots = random_walk_knots(kind, k - 1)
    cls = SPLINE_CLASSES[kind]
    with pytest.raises(ValueError, match=f"order {k} needs at least {k} knots, got N = {k - 1}"):
        cls(*knots, order=k)
    cls(*random_walk_knots(kind, k), order=k)  # exactly k knots is fine: one segment


@pytest.mark.parametrize("order", [1, 0, -2, 4.0, True, None])
def test_bad_order(order):
    with pytest.raises(ValueError, match="order must be an integer >= 2"):
        ts.SO3Spline(rotations(), order=order)


ORDER_LIMIT = r"order must be at most 32 \(k = degree \+ 1\), got {}: the blending matrices are computed exactly"


@pytest.mark.parametrize(
    "build",
    [
        lambda k: ts.RdSpline(torch.zeros(k, 2, dtype=F64), order=k),
        lambda k: ts.SO3Spline(rotations(), order=k),  # refused before the knots are counted
        lambda k: ts.SO3xR3Spline(rotations(), torch.zeros(6, 3, dtype=F64), order=k),
        lambda k: ts.SplineLayer("so3", num_knots=k, order=k),
        lambda k: ts.basis.blending_matrix(k),
        lambda k: ts.basis.weights(torch.zeros(2, dtype=F64), k, 0, cumulative=True),
        lambda k: ts.splines.TimeGrid(k, 0.1, 0.0, k),
    ],
    ids=["RdSpline", "SO3Spline", "SO3xR3Spline", "SplineLayer", "blending_matrix", "weights", "TimeGrid"],
)
@pytest.mark.parametrize("order", [33, 1000])
def test_orders_above_32_are_refused(build, order):
    """The exact-fraction blending matrices cost ~k⁴ (k = 1000: hours): orders stop at 32."""
    with pytest.raises(ValueError, match=ORDER_LIMIT.format(order)):
        build(order)


def test_order_32_is_accepted_and_its_blending_is_cheap():
    """The largest order: built in well under a second from a cold cache (measured ~0.05 s for
    both stacks r = 0..3; the bound leaves room for slow machines), and a working spline."""
    import time

    assert ts._validation.MAX_SPLINE_ORDER == 32
    ts.basis._blending_fractions.cache_clear()
    start = time.perf_counter()
    for cumulative in (False, True):
        ts.basis.coefficient_stack(32, 3, cumulative=cumulative, dtype=F64, device="cpu")
    assert time.perf_counter() - start < 2.0
    spline = ts.RdSpline(torch.ones(33, 2, dtype=F64), order=32, dt=0.1, trainable=False)
    out = spline.evaluate(torch.tensor([spline.t0, 0.05, spline.t_max], dtype=F64), 2)
    assert torch.allclose(out.value, torch.ones(3, 2, dtype=F64), atol=1e-12)  # partition of unity
    assert float(out.acceleration.abs().max()) < 1e-9
    # Derivatives of order ≥ k vanish, and are not built as a stack of r + 1 matrices.
    assert torch.equal(ts.basis.blending_matrix(4, derivative=10**9), torch.zeros(4, 4, dtype=F64))


@pytest.mark.parametrize(
    "dt, exc, match",
    [
        (0.0, ValueError, "dt must be > 0"),
        (-1.0, ValueError, "dt must be > 0"),
        (math.nan, ValueError, "dt must be finite"),
        (math.inf, ValueError, "dt must be finite"),
        ("1", TypeError, "dt must be a real number"),
        (torch.tensor([1.0, 2.0]), ValueError, "dt must be a scalar"),
    ],
)
def test_bad_dt(dt, exc, match):
    with pytest.raises(exc, match=match):
        ts.RdSpline(torch.zeros(6, 2, dtype=F64), dt=dt)


def test_bad_t0():
    with pytest.raises(ValueError, match="t0 must be finite"):
        ts.RdSpline(torch.zeros(6, 2, dtype=F64), t0=math.nan)
    assert ts.RdSpline(torch.zeros(6, 2, dtype=F64), dt=torch.tensor(0.5), t0=torch.tensor(2.0)).t0 == 2.0


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_knots(kind, bad):
    knots = [k.clone() for k in random_walk_knots(kind, 6)]
    knots[-1][2, 0, ...] = bad
    cls = SPLINE_CLASSES[kind]
    with pytest.raises(ValueError, match="non-finite"):
        cls(*knots)


def test_non_orthonormal_rotation():
    R = rotations()
    R[3] = R[3] * 1.001
    with pytest.raises(ValueError, match=r"not rotation matrices: max \|RᵀR - I\| = 0.002"):
        ts.SO3Spline(R)
    R = rotations()
    R[1, 0, 1] += 1e-3
    with pytest.raises(ValueError, match="not rotation matrices"):
        ts.SO3Spline(R)


def test_reflection():
    R = rotations()
    R[2] = -R[2]  # orthonormal, det = -1
    with pytest.raises(ValueError, match="reflections"):
        ts.SO3Spline(R)
    with pytest.raises(ValueError, match="reflections"):
        ts.SO3xR3Spline(R, torch.zeros(6, 3, dtype=F64))


def test_planar_reflection_last_row_and_rotation_block():
    """SO(2): a reflection is diag(1, -1)·R (-R is the half turn, a rotation); SE(2): the last row
    [0, 0, 1] and the rotation block."""
    R = random_walk_knots("so2", 6)[0].clone()
    R[2] = torch.diag(torch.tensor([1.0, -1.0], dtype=F64)) @ R[2]
    with pytest.raises(ValueError, match="reflections"):
        ts.SO2Spline(R)
    ts.SO2Spline(-random_walk_knots("so2", 6)[0])  # -R: every knot turned by π, still rotations
    R = random_walk_knots("so2", 6)[0].clone()
    R[3] = R[3] * 1.001
    with pytest.raises(ValueError, match=r"not rotation matrices: max \|RᵀR - I\| = 0.002"):
        ts.SO2Spline(R)
    T = random_walk_knots("se2", 6)[0].clone()
    T[4, 2, 0] = 0.1
    with pytest.raises(ValueError, match=r"last row differs from \[0, 0, 1\]"):
        ts.SE2Spline(T)
    T = random_walk_knots("se2", 6)[0].clone()
    T[1, :2, :2] *= 1.01
    with pytest.raises(ValueError, match="rotation blocks are not rotation matrices"):
        ts.SE2Spline(T)


def test_se3_last_row_and_rotation_block():
    T = transforms()
    T[4, 3, 0] = 0.1
    with pytest.raises(ValueError, match=r"last row differs from \[0, 0, 0, 1\]"):
        ts.SE3Spline(T)
    T = transforms()
    T[4, 3, 3] = 2.0
    with pytest.raises(ValueError, match="last row"):
        ts.SE3Spline(T)
    T = transforms()
    T[1, :3, :3] *= 1.01
    with pytest.raises(ValueError, match="rotation blocks are not rotation matrices"):
        ts.SE3Spline(T)


def test_manifold_tolerance_depends_on_dtype():
    R = rotations()
    R[3] = ts.so3.project(R[3]) * (1 + 2e-5)  # 4e-5 off: fine in float32, not in float64
    ts.SO3Spline(R.float())
    with pytest.raises(ValueError, match="not rotation matrices"):
        ts.SO3Spline(R)
    assert ts.manifold_tolerance(torch.float64) < ts.manifold_tolerance(torch.float32)


def test_project_cleans_noisy_rotations():
    R = rotations() + 1e-3 * torch.randn(6, 3, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    ts.SO3Spline(ts.so3.project(R))


@pytest.mark.parametrize(
    "knots, exc",
    [
        (torch.zeros(6, 2, dtype=torch.int64), TypeError),
        (torch.zeros(6, 2, dtype=torch.float16), TypeError),
        ([[0.0, 1.0]] * 6, TypeError),
    ],
)
def test_bad_knot_types(knots, exc):
    with pytest.raises(exc, match="knots must be"):
        ts.RdSpline(knots)


@pytest.mark.parametrize("kind", KINDS)
def test_times_outside_the_valid_range(kind):
    spline = random_spline(kind, order=4, num_knots=7, dt=0.5, t0=2.0)
    assert spline.t_max == 4.0
    for t in ([1.99, 3.0], [3.0, 4.0 + 1e-9], [-1e9]):
        with pytest.raises(ValueError, match=r"\[t0, t_max\] = \[2.0, 4.0\]"):
            spline.evaluate(torch.tensor(t, dtype=F64))
    spline.evaluate(torch.tensor([2.0, 4.0], dtype=F64))  # both ends are valid


def test_float32_ends_of_the_range_are_valid():
    spline = random_spline("so3", order=4, num_knots=10, dt=0.1, t0=0.3, dtype=torch.float32)
    out = spline.evaluate(torch.tensor([spline.t0, spline.t_max], dtype=torch.float32))
    assert torch.isfinite(out.velocity).all()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_times(bad):
    spline = random_spline("se3")
    with pytest.raises(ValueError, match="query times t contains non-finite values"):
        spline.evaluate(torch.tensor([0.0, bad], dtype=F64))


def test_times_with_another_dtype_or_device():
    spline = random_spline("so3")
    with pytest.raises(TypeError, match=r"query times t \(torch.float32\) must have the same dtype as the knots"):
        spline.evaluate(torch.zeros(3, dtype=torch.float32))
    with pytest.raises(TypeError, match="floating-point"):
        spline.evaluate(torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match="same device"):
        spline.evaluate(torch.zeros(3, dtype=F64, device="meta"))


def test_times_that_do_not_broadcast():
    spline = random_spline("so3", batch=(2,))
    with pytest.raises(ValueError, match=r"batch shapes do not broadcast: knots \(2,\) vs query times \(3,\)"):
        spline.evaluate(torch.zeros(3, 4, dtype=F64) + spline.t0)


def test_scalar_times():
    spline = random_spline("rd")
    with pytest.raises(ValueError, match="0-d"):
        spline.evaluate(torch.tensor(0.0, dtype=F64))
    # Python sequences are converted to the knots' dtype and device.
    assert spline.evaluate([0.0, 0.5]).value.dtype == F64


@pytest.mark.parametrize("derivatives", [-1, 4, 1.0, True])
def test_bad_derivative_count(derivatives):
    with pytest.raises(ValueError, match="derivatives must be an integer in 0..3"):
        random_spline("so3").evaluate(torch.zeros(1, dtype=F64), derivatives=derivatives)


def test_bad_method():
    with pytest.raises(ValueError, match="method must be one of"):
        random_spline("so3").evaluate(torch.zeros(1, dtype=F64), method="fast")


def test_so3xr3_mixed_dtypes():
    with pytest.raises(TypeError, match="positions .* same dtype as rotations"):
        ts.SO3xR3Spline(rotations(), torch.zeros(6, 3, dtype=torch.float32))


def test_so3xr3_errors_name_the_argument():
    p = torch.zeros(6, 3, dtype=F64)
    p[2, 1] = math.nan
    with pytest.raises(ValueError, match="positions contains non-finite"):
        ts.SO3xR3Spline(rotations(), p)
    R = rotations()
    R[1] *= 1.01
    with pytest.raises(ValueError, match="rotations are not rotation matrices"):
        ts.SO3xR3Spline(R, torch.zeros(6, 3, dtype=F64))


def test_float32_times_that_cannot_resolve_u():
    """float32 near t = 1e5 s has a resolution of ~8 ms: with dt = 1 ms, u would be meaningless."""
    R = rotations(10).float()
    with pytest.raises(ValueError, match="cannot resolve the segment position"):
        ts.SO3Spline(R, dt=1e-3, t0=1e5).evaluate(torch.tensor([1e5], dtype=torch.float32))
    ts.SO3Spline(R.double(), dt=1e-3, t0=1e5).evaluate(torch.tensor([1e5 + 1e-3], dtype=F64))


def test_order_accepts_numpy_integers():
    import numpy as np

    assert ts.RdSpline(torch.zeros(6, 2, dtype=F64), order=np.int64(5)).order == 5


@pytest.mark.parametrize("derivatives", [3, -1, 2.0, True])
def test_bad_jacobian_derivative_count(derivatives):
    with pytest.raises(ValueError, match="derivatives must be an integer in 0..2"):
        random_spline("so3").jacobians(torch.zeros(1, dtype=F64), derivatives=derivatives)


def test_bad_backward_choice():
    with pytest.raises(ValueError, match="backward must be one of"):
        random_spline("so3")(torch.zeros(1, dtype=F64), 2, "recursive", "numeric")
