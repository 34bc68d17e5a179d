"""RdSpline against scipy.interpolate.BSpline (the DESIGN knot vector) in values and derivatives."""

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline

import torchspline as ts

from ..conftest import ORDERS


@pytest.mark.parametrize("k", ORDERS)
@pytest.mark.parametrize("method", ["recursive", "product"])
def test_matches_scipy(k, method):
    g = torch.Generator().manual_seed(k)
    N, dt, t0 = 11, 0.37, -2.1
    P = torch.randn(N, 3, generator=g, dtype=torch.float64)
    spline = ts.RdSpline(P, order=k, dt=dt, t0=t0)
    t = torch.cat(
        (torch.linspace(spline.t0, spline.t_max, 97, dtype=torch.float64), torch.tensor([spline.t_max], dtype=torch.float64))
    )
    ref = BSpline(t0 + dt * (np.arange(N + k) - (k - 1)), P.numpy(), k - 1)
    out = spline.evaluate(t, derivatives=3, method=method)
    s = (t - t0) / dt
    off_knot = (s - s.round()).abs() > 1e-9
    for r, name in enumerate(("value", "velocity", "acceleration", "jerk")):
        expected = torch.as_tensor(ref(t.numpy(), nu=r))
        got = getattr(out, name)
        if r == k - 1:
            # The (k-1)-th derivative is piecewise constant and jumps at knots, where rounding of t
            # decides the segment differently in scipy and here: compare off the knots only.
            expected, got = expected[off_knot], got[off_knot]
        scale = 1 + expected.abs().max()
        assert torch.allclose(got, expected, atol=1e-12 * scale, rtol=0), (name, k)


def test_t_max_is_the_end_of_the_last_segment():
    spline = ts.RdSpline(torch.arange(6.0, dtype=torch.float64)[:, None] ** 2, order=3, dt=2.0, t0=1.0)
    assert spline.t_max == 1.0 + (6 - 3 + 1) * 2.0
    # scipy: the last valid point of this knot vector.
    ref = BSpline(1.0 + 2.0 * (np.arange(9) - 2), spline.knots.detach().numpy(), 2)
    out = spline.evaluate(torch.tensor([spline.t_max], dtype=torch.float64), derivatives=1)
    assert torch.allclose(out.value[0], torch.as_tensor(ref(spline.t_max)), atol=1e-12)


def test_batched_knots_and_per_trajectory_times():
    g = torch.Generator().manual_seed(5)
    P = torch.randn(3, 1, 2, 8, 4, generator=g, dtype=torch.float64)
    spline = ts.RdSpline(P, order=4, dt=0.5)
    t = torch.rand(3, 1, 2, 6, generator=g, dtype=torch.float64) * spline.t_max
    out = spline.evaluate(t, derivatives=2)
    assert out.value.shape == (3, 1, 2, 6, 4) and out.acceleration.shape == (3, 1, 2, 6, 4)
    for idx in np.ndindex(3, 1, 2):
        single = ts.RdSpline(P[idx], order=4, dt=0.5).evaluate(t[idx], derivatives=2)
        assert torch.allclose(out.value[idx], single.value, atol=1e-13, rtol=0)
        assert torch.allclose(out.acceleration[idx], single.acceleration, atol=1e-12, rtol=0)
