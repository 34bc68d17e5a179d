"""ts.fitting: least-squares fits from samples (R^d against scipy, Lie groups recovering a spline
of the same order and spacing), the smoothness prior, and the dt suggestions."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.interpolate
import torch

import torchspline as ts
from tests.conftest import KINDS, LIE_KINDS, random_spline, single_threaded, tangent_difference
from torchspline import fitting, priors


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with single_threaded():
        yield


def samples_of(spline, count=300, seed=0):
    """Samples of a spline at random times covering its whole range (the ends included)."""
    g = torch.Generator().manual_seed(seed)
    t = spline.t0 + (spline.t_max - spline.t0) * torch.rand(count, generator=g, dtype=torch.float64)
    t = torch.cat([t, torch.tensor([spline.t0, spline.t_max], dtype=torch.float64)])
    with torch.no_grad():
        return t, spline.evaluate(t, 0).value


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("order", [3, 4, 5])
def test_fit_recovers_a_spline_of_the_same_order_and_spacing(kind, order):
    truth = random_spline(kind, order=order, num_knots=15, dt=0.2, t0=1.0, step=0.5, seed=order)
    t, values = samples_of(truth)
    result = fitting.fit(t, values, kind, order=order, dt=0.2)
    spline = result.spline
    assert (spline.num_knots, spline.t0, spline.dt, spline.order) == (15, 1.0, 0.2, order)
    assert result.converged and result.rms < 1e-9
    torch.testing.assert_close(spline.knots, truth.knots, atol=1e-8, rtol=0)
    # The derivatives come along: the point of resampling.
    probe = torch.linspace(truth.t0, truth.t_max, 57, dtype=torch.float64)
    fit_out, true_out = spline.evaluate(probe, 2), truth.evaluate(probe, 2)
    torch.testing.assert_close(fit_out.velocity, true_out.velocity, atol=1e-7, rtol=0)
    torch.testing.assert_close(fit_out.acceleration, true_out.acceleration, atol=1e-6, rtol=0)


def test_rd_fit_matches_scipy_least_squares_spline():
    """Noisy samples, per-sample weights: the same knots as scipy's make_lsq_spline on our knot vector."""
    g = torch.Generator().manual_seed(1)
    t = torch.sort(10 * torch.rand(400, generator=g, dtype=torch.float64)).values
    y = torch.stack([torch.sin(t), torch.cos(0.7 * t)], -1) + 0.05 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    w = 0.5 + torch.rand(400, generator=g, dtype=torch.float64)
    result = fitting.fit(t, y, "rd", order=4, dt=0.5, weights=w)
    spline = result.spline
    k, N = spline.order, spline.num_knots
    vector = spline.t0 + spline.dt * (np.arange(N + k) - (k - 1))
    reference = scipy.interpolate.make_lsq_spline(t.numpy(), y.numpy(), vector, k - 1, w=np.sqrt(w.numpy()))
    torch.testing.assert_close(spline.knots, torch.from_numpy(reference.c), atol=1e-10, rtol=0)
    assert 0.06 < result.rms < 0.075  # the noise level: 0.05 per axis, 0.071 in norm


def test_rd_smoothing_solves_the_penalized_normal_equations():
    g = torch.Generator().manual_seed(2)
    t = torch.linspace(0, 4, 120, dtype=torch.float64)
    y = torch.sin(2 * t)[:, None] + 0.1 * torch.randn(120, 1, generator=g, dtype=torch.float64)
    lam = 1e-3
    for r in (1, 2, 3):
        spline = fitting.fit(t, y, "rd", order=4, dt=0.1, smoothness=lam, smoothness_order=r).spline
        vector = spline.t0 + spline.dt * (np.arange(spline.num_knots + 4) - 3)
        A = scipy.interpolate.BSpline.design_matrix(t.numpy(), vector, 3).toarray()
        Q = priors.quadratic_integral_matrix(spline, r).dense().numpy()
        c = np.linalg.solve(A.T @ A + lam * Q, A.T @ y.numpy())
        torch.testing.assert_close(spline.knots, torch.from_numpy(c), atol=1e-9, rtol=0)
    rough = fitting.fit(t, y, "rd", order=4, dt=0.1).spline
    smooth = fitting.fit(t, y, "rd", order=4, dt=0.1, smoothness=lam).spline
    assert float(priors.quadratic_integral(smooth, 2)) < 0.1 * float(priors.quadratic_integral(rough, 2))


@pytest.mark.parametrize("kind", LIE_KINDS)
def test_lie_fit_of_noisy_samples_with_smoothness(kind):
    truth = random_spline(kind, order=4, num_knots=12, dt=0.25, t0=0.0, step=0.4, seed=7)
    t, values = samples_of(truth, count=400, seed=3)
    g = torch.Generator().manual_seed(4)
    noise = 0.01 * torch.randn(len(t), truth.tangent_dim, generator=g, dtype=torch.float64)
    if kind in ("so3", "se3", "se2", "so2"):
        noisy = getattr(ts, kind).exp(noise) @ values
    else:
        noisy = ts.se3.from_rotation_translation(ts.so3.exp(noise[:, 3:]) @ values[:, :3, :3], values[:, :3, 3] + noise[:, :3])
    result = fitting.fit(t, noisy, kind, order=4, dt=0.25)
    smoothed = fitting.fit(t, noisy, kind, order=4, dt=0.25, smoothness=1e-4, smoothness_order=2)
    assert result.converged and smoothed.converged
    dim = truth.tangent_dim
    assert 0.8 * 0.01 * dim**0.5 < result.rms < 1.2 * 0.01 * dim**0.5  # the noise level
    probe = torch.linspace(truth.t0, truth.t_max, 200, dtype=torch.float64)
    for fit in (result, smoothed):
        true, fitted = truth.evaluate(probe, 0).value, fit.spline.evaluate(probe, 0).value
        # SE(3), SE(2): the left (world-frame) error that the noise and the fit's cost use.
        if kind in ("se3", "se2"):
            error = getattr(ts, kind).log(fitted @ getattr(ts, kind).inverse(true))
        else:
            error = tangent_difference(kind, true, fitted)
        # Averaging 400 samples over 12 knots: the curve's error is well below the samples' noise.
        assert float(error.norm(dim=-1).square().mean().sqrt()) < 0.35 * 0.01 * dim**0.5
    assert float(priors.quadratic_integral(smoothed.spline, 2)) < float(priors.quadratic_integral(result.spline, 2))
    assert result.rms_rotation is not None
    if kind not in ("so3", "so2"):  # the kinds with a position
        assert result.rms_position is not None


def test_fit_grid_and_errors():
    t = torch.linspace(0.05, 1.0, 50, dtype=torch.float64)
    y = torch.stack([t, t**2], -1)
    spline = fitting.fit(t, y, "rd", order=4, dt=0.3).spline
    assert spline.t0 == 0.05 and spline.t_max >= 1.0 and spline.num_knots == 4 + 3 - 1 + 1
    assert fitting.fit(t, y, "rd", order=4, dt=0.3, t0=0.0).spline.t0 == 0.0
    with pytest.raises(ValueError, match="after the first sample"):
        fitting.fit(t, y, "rd", t0=0.5)
    with pytest.raises(ValueError, match="under-determined"):
        fitting.fit(t[:5], y[:5], "rd", order=4, dt=0.01)
    assert fitting.fit(t[:5], y[:5], "rd", order=4, dt=0.01, smoothness=1e-6).spline.num_knots > 5
    with pytest.raises(ValueError, match="kind must be"):
        fitting.fit(t, y, "sim3")
    with pytest.raises(ValueError, match=r"\(M, 3, 3\)"):
        fitting.fit(t, y, "so3")
    with pytest.raises(ValueError, match="50 times but 49 values"):
        fitting.fit(t, y[:-1], "rd")
    bad = y.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        fitting.fit(t, bad, "rd")
    with pytest.raises(ValueError, match="rotation"):
        fitting.fit(t, 2 * torch.eye(3, dtype=torch.float64).expand(50, 3, 3), "so3")
    with pytest.raises(ValueError, match="weights"):
        fitting.fit(t, y, "rd", weights=-torch.ones(50, dtype=torch.float64))
    with pytest.raises(ValueError, match="smoothness must be"):
        fitting.fit(t, y, "rd", smoothness=-1.0)


@pytest.mark.parametrize("kind", ["rd", "so3", "so3xr3", "se3"])
@pytest.mark.parametrize("margin", [0.12, (0.0, 0.25), 0.2])
def test_fit_with_a_margin_covers_it_and_keeps_the_fit_on_the_data(kind, margin):
    """The valid range covers [first − margin, last + margin] in whole segments of dt; on the data
    the curve is the fit without a margin (the data's segments keep their knots); the knots past
    the data are copies of the end knots."""
    truth = random_spline(kind, order=4, num_knots=12, dt=0.2, t0=0.3, step=0.4, seed=3)
    t, values = samples_of(truth, count=200, seed=1)
    g = torch.Generator().manual_seed(2)
    if kind == "rd":
        values = values + 0.01 * torch.randn(values.shape, generator=g, dtype=torch.float64)
    plain = fitting.fit(t, values, kind, order=4, dt=0.1)
    wide = fitting.fit(t, values, kind, order=4, dt=0.1, margin=margin)
    before, after = margin if isinstance(margin, tuple) else (margin, margin)
    first, last = float(t.min()), float(t.max())
    s, p = wide.spline, plain.spline
    assert s.t0 <= first - before + 1e-12 and s.t_max >= last + after - 1e-12
    # The fewest whole segments: one fewer would not cover the margin.
    n_before, n_after = round((p.t0 - s.t0) / 0.1), round((s.t_max - p.t_max) / 0.1)
    assert (n_before, n_after) == (int(np.ceil(before / 0.1 - 1e-9)), int(np.ceil(after / 0.1 - 1e-9)))
    assert s.dt == p.dt and s.num_knots == p.num_knots + n_before + n_after and wide.rms == plain.rms
    torch.testing.assert_close(s.knots[n_before : n_before + p.num_knots], p.knots, atol=0, rtol=0)
    assert torch.equal(s.knots[:n_before], p.knots[:1].expand_as(s.knots[:n_before]))
    assert torch.equal(s.knots[s.num_knots - n_after :], p.knots[-1:].expand_as(s.knots[s.num_knots - n_after :]))
    inside = torch.linspace(p.t0, p.t_max, 97, dtype=torch.float64)
    a, b = s.evaluate(inside, derivatives=2), p.evaluate(inside, derivatives=2)
    torch.testing.assert_close(a.value, b.value, atol=1e-12, rtol=0)
    torch.testing.assert_close(a.acceleration, b.acceleration, atol=1e-8, rtol=0)
    # The whole margin evaluates (an error would raise), and the curve there is finite.
    ends = torch.tensor([first - before, last + after], dtype=torch.float64)
    assert bool(torch.isfinite(s.evaluate(ends, derivatives=2).acceleration).all())


def test_fit_margin_errors():
    t = torch.linspace(0, 1, 30, dtype=torch.float64)
    y = t[:, None].expand(30, 2).clone()
    for bad in (-0.1, float("nan"), (0.1,), (0.1, -1.0), "0.1", True):
        with pytest.raises(ValueError, match="margin must be seconds"):
            fitting.fit(t, y, "rd", dt=0.1, margin=bad)


def test_grid_spanning_is_whole_segments_over_the_span():
    # The oracle: the hand formula (segments = max(1, round(span / dt)), dt = span / segments).
    for t_begin, t_end, dt, order in ((0.0, 10.0, 0.3, 4), (-1.25, 3.5, 0.05, 5), (2.0, 2.04, 0.1, 3), (0.0, 1.0, 7.0, 2)):
        span = t_end - t_begin
        segments = max(1, round(span / dt))
        t0, dt_out, num_knots = fitting.grid_spanning(t_begin, t_end, dt, order)
        assert (t0, num_knots) == (t_begin, segments + order - 1)
        assert dt_out == pytest.approx(span / segments, rel=1e-15)
        spline = ts.RdSpline(torch.zeros(num_knots, 1, dtype=torch.float64), order=order, dt=dt_out, t0=t0)
        assert spline.t0 == t_begin and spline.t_max == pytest.approx(t_end, rel=0, abs=1e-12)
    assert fitting.grid_spanning(0.0, 10.0, 0.3, 4) == (0.0, 10.0 / 33, 36)  # 33.3 segments → 33
    with pytest.raises(ValueError, match="t_end > t_begin"):
        fitting.grid_spanning(1.0, 1.0, 0.1, 4)
    with pytest.raises(ValueError, match="t_end must be finite"):
        fitting.grid_spanning(0.0, float("inf"), 0.1, 4)
    with pytest.raises(ValueError, match="dt"):
        fitting.grid_spanning(0.0, 1.0, 0.0, 4)
    with pytest.raises(ValueError):
        fitting.grid_spanning(0.0, 1.0, 0.1, 1)
    with pytest.raises(ValueError, match="knots"):
        fitting.grid_spanning(0.0, 1e9, 1e-6, 4)


def test_suggest_dt_by_validation_finds_the_generating_spacing():
    """Samples of a spline with dt = 0.2: coarser grids miss the motion, finer ones gain nothing."""
    for kind in ("rd", "so3xr3"):
        truth = random_spline(kind, order=4, num_knots=20, dt=0.2, t0=0.0, step=0.5, seed=1)
        t, values = samples_of(truth, count=400)
        suggestion = fitting.suggest_dt(t, values, kind, candidates=[0.05, 0.1, 0.2, 0.4, 0.8])
        assert suggestion.dt == 0.2, suggestion
        assert suggestion.errors[2] < 1e-6 < suggestion.errors[3]


def test_suggest_dt_by_spectrum_follows_the_bandwidth():
    t = torch.arange(0, 20, 0.01, dtype=torch.float64)
    for f in (0.5, 2.0):
        y = torch.stack([torch.sin(2 * torch.pi * f * t), torch.cos(2 * torch.pi * 0.3 * f * t)], -1)
        suggestion = fitting.suggest_dt(t, y, "rd", method="spectrum")
        assert suggestion.cutoff_hz == pytest.approx(f, rel=0.05)
        assert suggestion.dt == pytest.approx(1 / (4 * f), rel=0.05)
        # And the suggested spacing does fit the signal to a few percent of its amplitude.
        assert fitting.fit(t, y, "rd", dt=suggestion.dt).rms < 0.03
    noisy = y + 0.05 * torch.randn(y.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert fitting.suggest_dt(t, noisy, "rd", method="spectrum").dt == pytest.approx(0.02)  # the 2-spacing floor
    assert fitting.suggest_dt(t, noisy, "rd", candidates=[0.02, 0.05, 0.1, 0.2]).dt >= 0.05
    with pytest.raises(ValueError, match="near-uniform"):
        fitting.suggest_dt(t**1.5, y, "rd", method="spectrum")
    with pytest.raises(ValueError, match="method must be"):
        fitting.suggest_dt(t, y, "rd", method="magic")


def test_spline_error_fraction_is_what_a_least_squares_fit_misses():
    """The closed-form error kernel against real fits of a sinusoid (interior samples, away from the ends)."""
    t = torch.linspace(0, 20, 8001, dtype=torch.float64)
    for order, nu in ((3, 0.25), (4, 0.35), (5, 0.45)):
        y = torch.sin(2 * torch.pi * nu / 0.1 * t + 0.3)[:, None]
        spline = fitting.fit(t, y, "rd", order=order, dt=0.1).spline
        with torch.no_grad():
            missed = (spline.evaluate(t[1000:-1000], 0).value - y[1000:-1000]).square().mean() / 0.5
        assert float(missed) == pytest.approx(float(fitting.spline_error_fraction(order, nu)), rel=0.02)
    assert fitting.spline_error_fraction(5, 0.3) < fitting.spline_error_fraction(3, 0.3)  # higher order, sharper


def _imu_signal(f_max, seconds=30.0, rate=200.0, noise=0.01, seed=0):
    """Times (M,) and (M, 3) sums of unit sinusoids at 1, 2, …, f_max Hz (random phases) plus white noise."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(0, seconds, 1 / rate, dtype=torch.float64)
    x = torch.zeros(len(t), 3, dtype=torch.float64)
    for f in range(1, f_max + 1):
        x += torch.sin(2 * torch.pi * f * t[:, None] + 6.3 * torch.rand(3, generator=g, dtype=torch.float64))
    return t, x + noise * torch.randn(x.shape, generator=g, dtype=torch.float64)


def test_suggest_imu_dt_follows_the_bandwidth():
    t, slow = _imu_signal(3)
    _, fast = _imu_signal(8, seed=1)
    a = fitting.suggest_imu_dt(t, slow, max_dt=1.0)  # 3 Hz needs about 0.12 s, beyond the default 0.1 s
    b = fitting.suggest_imu_dt(t, fast)
    assert a.method == "imu" and 2.8 < a.cutoff_hz < 3.3 and 7.6 < b.cutoff_hz < 8.5
    assert b.dt < a.dt
    # dt = nu / f_c with nu where the order-4 rate spline (k = 5) misses the tolerance of a sinusoid's power.
    assert fitting.spline_error_fraction(4, a.dt * a.cutoff_hz) == pytest.approx(fitting.IMU_DT_TOLERANCE, rel=1e-3)
    assert "gyroscope 3" in a.reason and f"dt = {a.dt:.4g} s" in a.reason and "clamped" not in a.reason
    assert fitting.suggest_imu_dt(t, slow).dt == fitting.IMU_MAX_DT
    # The accelerometer (an order k − 2 spline) with the wider band sets dt, and says so.
    both = fitting.suggest_imu_dt(t, slow, fast)
    assert both.dt == pytest.approx(both.sensors["accelerometer"]["dt"]) and "from the accelerometer" in both.reason
    assert both.dt < b.dt  # the same bandwidth needs finer knots in the second derivative
    # A higher order follows the same band with coarser knots; the clamps hold and are reported.
    assert fitting.suggest_imu_dt(t, fast, order=7).dt > b.dt
    clamped = fitting.suggest_imu_dt(t, fast, max_dt=0.01)
    assert clamped.dt == 0.01 and "clamped" in clamped.reason
    assert fitting.suggest_imu_dt(t, fast, min_dt=0.2, max_dt=0.3).dt == 0.2


def test_suggest_imu_dt_with_gaps_jitter_and_no_motion():
    t, x = _imu_signal(5)
    reference = fitting.suggest_imu_dt(t, x)
    keep = (t < 9.0) | (t > 14.0)  # a 5 s dropout
    assert fitting.suggest_imu_dt(t[keep], x[keep]).cutoff_hz == pytest.approx(reference.cutoff_hz, rel=0.05)
    jitter = t + 0.0005 * torch.rand(len(t), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert fitting.suggest_imu_dt(jitter, x).cutoff_hz == pytest.approx(reference.cutoff_hz, rel=0.05)
    # White noise alone and a sensor at rest (a bias, gravity) do not move: the coarsest spacing, with a reason.
    g = torch.Generator().manual_seed(3)
    noise = 0.01 * torch.randn(len(t), 3, generator=g, dtype=torch.float64)
    still = fitting.suggest_imu_dt(t, noise, noise.flip(0) + torch.tensor([0.0, 0.0, 9.81], dtype=torch.float64))
    assert still.dt == fitting.IMU_MAX_DT and still.cutoff_hz is None and "no motion" in still.reason
    assert not still.sensors["gyroscope"]["moving"] and not still.sensors["accelerometer"]["moving"]
    assert fitting.suggest_imu_dt(t, torch.zeros_like(x), max_dt=0.05).dt == 0.05
    # Only the moving sensor counts.
    one = fitting.suggest_imu_dt(t, x, noise)
    assert one.dt == pytest.approx(reference.dt) and "accelerometer not moving" in one.reason


def test_suggest_imu_dt_rejects_bad_input():
    t, x = _imu_signal(3, seconds=2.0)
    cases = [
        ((t[:40], x[:40]), {}, ValueError, "at least 64 samples"),
        ((t.flip(0), x), {}, ValueError, "strictly increasing"),
        ((t + (torch.arange(len(t)) // 50).double(), x), {}, ValueError, "without gaps"),  # a 1 s gap every 50 samples
        (
            (torch.tensor([0.006, 0.006, 0.004], dtype=torch.float64).repeat(len(t) // 3 + 1)[: len(t)].cumsum(0), x),
            {},
            ValueError,
            "too irregular",
        ),
        ((t, x[:, :2]), {}, ValueError, "gyro must have shape"),
        ((t, x, x[:-1]), {}, ValueError, "accel must have shape"),
        ((t, x.numpy()), {}, TypeError, "gyro must be a torch.Tensor"),
        ((t, x, x), {"order": 2}, ValueError, "order must be ≥ 3"),
        ((t, x), {"energy": 1.5}, ValueError, "energy must be in"),
        ((t, x), {"tolerance": "small"}, TypeError, "tolerance must be a number"),
        ((t, x), {"max_dt": -1.0}, ValueError, "max_dt must be"),
        ((t, x), {"min_dt": 0.5, "max_dt": 0.1}, ValueError, "must not exceed max_dt"),
    ]
    for args, kwargs, error, message in cases:
        with pytest.raises(error, match=message):
            fitting.suggest_imu_dt(*args, **kwargs)
    bad = x.clone()
    bad[5, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        fitting.suggest_imu_dt(t, bad)


def test_resampled_motion_capture_matches_the_gyroscope():
    """Real data: angular velocity from a fit of 5 s of BROAD mocap poses against the IMU's gyroscope
    (an independent sensor; its stamps are 3.8 ms late, see train/RESULTS.md)."""
    from pathlib import Path

    from train.broad import load_trial

    trial = load_trial(Path(__file__).resolve().parents[1] / "data" / "broad" / "broad_10_slow_translation_A_30s.csv")
    trial = trial.window(40.0, 5.0)
    ok = trial.mocap_valid
    poses = ts.se3.from_rotation_translation(ts.so3.project(ts.so3.from_quaternion(trial.quaternion[ok])), trial.position[ok])
    t = trial.time[ok]
    fit = fitting.fit(t, poses, "so3xr3", order=5, dt=0.025, smoothness=1e-7)
    inside = (trial.time > t[0] + 0.05) & (trial.time < t[-1] - 0.05)
    omega = fit.spline.evaluate(trial.time[inside] - 0.0038, 1).velocity[:, 3:]
    gyro = trial.gyro[inside]
    difference = float((omega - gyro).norm(dim=-1).square().mean().sqrt())
    assert float(gyro.norm(dim=-1).square().mean().sqrt()) > 0.5  # the IMU does rotate
    assert difference < 0.08  # measured 0.053 rad/s (gyroscope noise ≈ 0.02)
    assert fit.rms_rotation < 1e-3 and fit.rms_position < 1e-4  # mocap noise level (rad, m)
    # The same grid without the prior: knots in the 33-row dropout gap see no samples.
    with pytest.raises(ValueError, match="see no samples"):
        fitting.fit(t, poses, "so3xr3", order=5, dt=0.0125)
