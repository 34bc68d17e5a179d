"""ts.priors: closed-form integrals of R^d splines against scipy, the block-banded quadratic form
against autograd Hessians, Gauss–Legendre integrals on Lie groups against dense quadrature of
the product-rule derivatives, and the solver prior."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.interpolate
import torch

import torchspline as ts
import torchspline.estimation as est
from tests.conftest import LIE_KINDS, random_spline, single_threaded
from torchspline import priors


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with single_threaded():
        yield


def rd_spline(order, num_knots=12, dim=2, batch=(), seed=0, trainable=False):
    g = torch.Generator().manual_seed(seed)
    knots = torch.randn(*batch, num_knots, dim, generator=g, dtype=torch.float64)
    return ts.RdSpline(knots, order=order, dt=0.7, t0=-1.3, trainable=trainable)


def scipy_spline(spline, knots=None):
    """The same curve as a scipy BSpline (the convention: knot vector t0 + dt·(arange(N + k) − (k − 1)))."""
    k, N = spline.order, spline.num_knots
    vector = spline.t0 + spline.dt * (np.arange(N + k) - (k - 1))
    c = (spline.knots if knots is None else knots).detach().numpy()
    return scipy.interpolate.BSpline(vector, c, k - 1), vector


W2 = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)


@pytest.mark.parametrize("order", range(2, 8))
@pytest.mark.parametrize("interval", [(None, None), (-1.0, 2.1), (0.2, 0.5), (2.0, -0.9)])
def test_integral_matches_scipy(order, interval):
    spline = rd_spline(order)
    b, _ = scipy_spline(spline)
    a, c = (spline.t0 if interval[0] is None else interval[0]), (spline.t_max if interval[1] is None else interval[1])
    expected = b.integrate(a, c)
    torch.testing.assert_close(priors.integral(spline, *interval), torch.from_numpy(expected), atol=1e-13, rtol=0)


def test_integral_batched_and_vector_ends():
    spline = rd_spline(5, batch=(2, 3), dim=3)
    starts = torch.tensor([-1.3, 0.0, 0.4], dtype=torch.float64)
    ends = torch.tensor([2.9, 0.0, 1.37], dtype=torch.float64)
    result = priors.integral(spline, starts, ends)
    assert result.shape == (2, 3, 3, 3)
    for i in range(2):
        for j in range(3):
            b, _ = scipy_spline(spline, spline.knots[i, j])
            expected = np.stack([b.integrate(float(s), float(e)) for s, e in zip(starts, ends)])
            torch.testing.assert_close(result[i, j], torch.from_numpy(expected), atol=1e-13, rtol=0)
    assert priors.integral(spline, 0.3, 0.3).abs().max() == 0


def test_integral_gradients():
    spline = rd_spline(4, num_knots=8, trainable=True)
    t_end = torch.tensor(1.1, dtype=torch.float64, requires_grad=True)
    value = priors.integral(spline, -0.5, t_end)
    (grad_t,) = torch.autograd.grad(value.sum(), t_end)
    with torch.no_grad():  # d/dt_end ∫ p = p(t_end)
        p = spline.evaluate(t_end.detach().reshape(1), 0).value[0]
    assert float(grad_t) == pytest.approx(float(p.sum()), abs=1e-12)
    assert torch.autograd.gradcheck(
        lambda d: _with_delta(spline, d, lambda: priors.integral(spline, -0.5, 1.1)),
        (torch.zeros_like(spline.delta, requires_grad=True),),
    )


def _with_delta(spline, delta, f):
    """f() with the spline's trainable delta replaced by the given tensor (for gradcheck)."""
    saved = spline.delta
    try:
        del spline.delta
        spline.delta = delta
        return f()
    finally:
        del spline.delta
        spline.delta = saved


def _quad(fn, a, b, breaks):
    """∫_a^b fn by adaptive quadrature between the knot breaks (piecewise smooth integrand)."""
    points = [a] + [x for x in breaks if a < x < b] + [b]
    return sum(
        scipy.integrate.quad(fn, lo, hi, epsabs=1e-13, epsrel=1e-13, limit=200)[0] for lo, hi in zip(points[:-1], points[1:])
    )


@pytest.mark.parametrize("order", range(2, 8))
@pytest.mark.parametrize("interval", [(None, None), (-0.99, 2.31), (0.1, 0.3)])
def test_quadratic_integral_matches_scipy_quadrature(order, interval):
    spline = rd_spline(order)
    b, breaks = scipy_spline(spline)
    a, c = (spline.t0 if interval[0] is None else interval[0]), (spline.t_max if interval[1] is None else interval[1])
    for r in range(order):
        d = b.derivative(r) if r else b
        expected = _quad(lambda t: d(t) @ W2.numpy() @ d(t), a, c, breaks)
        value = float(priors.quadratic_integral(spline, r, W2, *interval))
        assert value == pytest.approx(expected, rel=1e-12, abs=1e-14), r


def test_quadratic_form_is_block_banded_and_matches_autograd_hessian():
    spline = rd_spline(5, num_knots=11, dim=2, trainable=True)
    d, k, N = 2, 5, 11
    for r in range(k):
        Q = priors.quadratic_integral_matrix(spline, r, W2, -0.4, 3.3)
        dense = Q.dense()
        assert Q.blocks.shape == (N - k + 1, k, k, d, d) and dense.shape == (N * d, N * d)
        torch.testing.assert_close(dense, dense.T, atol=0, rtol=0)
        band = (torch.arange(N)[:, None] - torch.arange(N)[None, :]).abs().repeat_interleave(d, 0).repeat_interleave(d, 1)
        assert float(dense[band >= k].abs().max()) == 0  # knots ≥ k apart never share a segment
        knots = spline.knots.detach()
        assert float(Q.value(knots)) == pytest.approx(
            float(priors.quadratic_integral(spline, r, W2, -0.4, 3.3).detach()), rel=1e-13
        )
        hessian = torch.autograd.functional.hessian(
            lambda c: _with_delta(spline, c.view(N, d), lambda: priors.quadratic_integral(spline, r, W2, -0.4, 3.3)),
            torch.zeros(N * d, dtype=torch.float64),
        )
        torch.testing.assert_close(hessian, 2 * dense, atol=1e-10, rtol=1e-10)
        assert float(dense.abs().max()) > 0


def _dense_simpson(spline, r, W, a, b, per_segment=400):
    """∫ xᵀWx by composite Simpson on every segment, x from the product-rule derivatives."""
    total = torch.zeros(spline.batch_shape, dtype=torch.float64)
    edges = spline.t0 + spline.dt * np.arange(spline.num_knots - spline.order + 2)
    points = [a] + [x for x in edges if a < x < b] + [b]
    for lo, hi in zip(points[:-1], points[1:]):
        # Just inside the segment: derivatives of order ≥ k − 1 jump at knots, and a sample exactly
        # on a knot would take the next segment's value.
        t = torch.linspace(lo + 1e-12, hi - 1e-12, 2 * per_segment + 1, dtype=torch.float64)
        out = spline.evaluate(t, derivatives=r, method="product")
        x = (out.velocity, out.acceleration, out.jerk)[r - 1]
        f = torch.einsum("...ma,ab,...mb->...m", x, W, x)
        h = (hi - lo) / (2 * per_segment)
        total = total + h / 3 * (f[..., 0] + f[..., -1] + 4 * f[..., 1:-1:2].sum(-1) + 2 * f[..., 2:-1:2].sum(-1))
    return total


# The accuracy stated in priors.DEFAULT_LIE_NODES (measured worst cases, relative), per (r, k).
LIE_TOLERANCE = {(1, 3): 3e-7, (1, 4): 3e-8, (1, 5): 1e-9, (2, 3): 1e-4, (2, 4): 1e-5, (2, 5): 4e-7, (3, 4): 1e-3, (3, 5): 5e-5}


@pytest.mark.parametrize("kind", LIE_KINDS)
@pytest.mark.parametrize("order", [3, 4, 5])
@pytest.mark.parametrize("step", [0.6, 2.5])
def test_lie_quadratic_integral_accuracy(kind, order, step):
    spline = random_spline(kind, order=order, num_knots=10, step=step, seed=order, batch=(2,))
    D = spline.tangent_dim
    W = torch.diag(torch.linspace(0.5, 2.0, D, dtype=torch.float64))
    a, b = spline.t0 + 0.13, spline.t_max - 0.41
    for r in range(1, min(3, order - 1) + 1):
        reference = _dense_simpson(spline, r, W, a, b)
        value = priors.quadratic_integral(spline, r, W, a, b)
        assert value.shape == (2,)
        error = float(((value - reference).abs() / reference).max())
        assert error <= LIE_TOLERANCE[r, order], (r, error)
        more = priors.quadratic_integral(spline, r, W, a, b, nodes=order + 10)
        assert float(((more - reference).abs() / reference).max()) < 1e-9  # converges to the reference


@pytest.mark.parametrize("kind", LIE_KINDS)
def test_lie_quadratic_integral_gradient(kind):
    spline = random_spline(kind, order=4, num_knots=6, seed=2, trainable=True)
    parts = [spline.rotation, spline.position] if kind == "so3xr3" else [spline]
    value = priors.quadratic_integral(spline, 2)
    grads = torch.autograd.grad(value, [p.delta for p in parts])
    for part, grad in zip(parts, grads):
        direction = torch.randn_like(part.delta)
        h = 1e-6
        with torch.no_grad():
            part.delta.add_(h * direction)
            plus = float(priors.quadratic_integral(spline, 2))
            part.delta.sub_(2 * h * direction)
            minus = float(priors.quadratic_integral(spline, 2))
            part.delta.add_(h * direction)
        fd = (plus - minus) / (2 * h)
        assert float((grad * direction).sum()) == pytest.approx(fd, rel=1e-6, abs=1e-8)


def test_motion_prior_in_the_solver_is_the_quadratic_form():
    """On R^d the prior's Gauss–Newton matrix equals the closed-form Q; its cost is ½ ∫."""
    spline = rd_spline(4, num_knots=12, dim=2)
    for r in (0, 1, 2):
        prior = priors.motion_prior(spline, r, W2, -0.7, 3.9)
        problem = est.Problem(spline, [prior])
        cost, normal = problem.linearize()
        Q = priors.quadratic_integral_matrix(spline, r, W2, -0.7, 3.9)
        torch.testing.assert_close(normal.dense(), Q.dense(), atol=1e-12, rtol=1e-12)
        assert cost == pytest.approx(0.5 * float(priors.quadratic_integral(spline, r, W2, -0.7, 3.9)), rel=1e-12)


def test_smoothing_fit_with_the_prior_is_the_linear_least_squares_solution():
    """LM on noisy positions + an acceleration prior lands on (AᵀA + λQ) c = Aᵀy from scipy's design matrix."""
    g = torch.Generator().manual_seed(5)
    spline = rd_spline(4, num_knots=14, dim=2, seed=1)
    t = torch.linspace(spline.t0, spline.t_max, 60, dtype=torch.float64)
    y = torch.sin(3 * t)[:, None] * torch.tensor([1.0, -0.5], dtype=torch.float64) + 0.05 * torch.randn(
        60, 2, generator=g, dtype=torch.float64
    )
    lam = 0.01
    est.solve(est.Problem(spline, [est.PositionResidual(t, y), priors.motion_prior(spline, 2, lam)]))
    _, vector = scipy_spline(spline)
    A = scipy.interpolate.BSpline.design_matrix(t.numpy(), vector, spline.order - 1).toarray()
    Q = priors.quadratic_integral_matrix(spline, 2).dense().numpy()[::2, ::2]  # W = I: the same per axis
    c = np.linalg.solve(A.T @ A + lam * Q, A.T @ y.numpy())
    torch.testing.assert_close(spline.knots, torch.from_numpy(c), atol=1e-8, rtol=0)


def test_lie_motion_prior_cost_is_half_the_integral():
    spline = random_spline("se3", order=5, num_knots=9, seed=3)
    for r in (1, 2):
        prior = priors.motion_prior(spline, r, 2.0)
        cost = est.Problem(spline, [prior]).cost()
        assert cost == pytest.approx(0.5 * float(priors.quadratic_integral(spline, r, 2.0)), rel=1e-12)


def test_quadrature_nodes_integrate_polynomials_exactly():
    spline = rd_spline(4)
    times, weights = priors.quadrature_nodes(spline, -0.9, 2.2, 3)  # exact to degree 5 per segment
    for p in range(6):
        assert float((weights * times**p).sum()) == pytest.approx((2.2 ** (p + 1) - (-0.9) ** (p + 1)) / (p + 1), rel=1e-12)
    assert bool((times >= -0.9).all() and (times <= 2.2).all())


def test_errors():
    so3 = random_spline("so3")
    rd = rd_spline(4)
    with pytest.raises(TypeError, match="RdSpline"):
        priors.integral(so3)
    with pytest.raises(TypeError, match="RdSpline"):
        priors.quadratic_integral_matrix(so3)
    with pytest.raises(ValueError, match="0 ≤ r ≤ k − 1"):
        priors.quadratic_integral(rd, 4)
    with pytest.raises(ValueError, match=r"1 ≤ r ≤ min\(3, k − 1\)"):
        priors.quadratic_integral(so3, 0)
    with pytest.raises(ValueError, match="out of range"):
        priors.quadratic_integral(random_spline("so3", order=2), 2)
    with pytest.raises(ValueError, match="valid range"):
        priors.quadratic_integral(rd, 1, t_start=rd.t0 - 0.5)
    with pytest.raises(ValueError, match="must not exceed"):
        priors.quadratic_integral(rd, 1, 0.5, 1.0, 0.0)
    with pytest.raises(ValueError, match="weight must be"):
        priors.quadratic_integral(rd, 1, torch.ones(3))
    with pytest.raises(ValueError, match="symmetric"):
        priors.quadratic_integral(rd, 1, torch.tensor([[1.0, 2.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="exact"):
        priors.quadratic_integral(rd, 1, nodes=3)
    with pytest.raises(ValueError, match="r = 1, 2"):
        priors.motion_prior(so3, 0)
    with pytest.raises(ValueError, match="positive int"):
        priors.quadratic_integral(so3, 1, nodes=0)


def test_rd_quadratic_integral_gradcheck():
    spline = rd_spline(4, num_knots=7, trainable=True)
    for r in (0, 1, 3):
        assert torch.autograd.gradcheck(
            lambda d: _with_delta(spline, d, lambda: priors.quadratic_integral(spline, r, W2, -0.6, 1.3)),
            (torch.randn_like(spline.delta).requires_grad_(),),
        )
