"""Blending matrices (Sommer et al., CVPR 2020, eq. 18–21) against closed forms and basic B-spline identities."""

from fractions import Fraction

import pytest
import torch

from torchspline import basis

ORDERS = range(2, 9)


def test_cubic_matrix_is_the_known_closed_form():
    # Qin 2000 / Sommer et al. (k = 4): (1/6) [[1, -3, 3, -1], [4, 0, -6, 3], [1, 3, 3, -3], [0, 0, 0, 1]]
    expected = torch.tensor([[1, -3, 3, -1], [4, 0, -6, 3], [1, 3, 3, -3], [0, 0, 0, 1]], dtype=torch.float64) / 6
    assert torch.equal(basis.blending_matrix(4), expected)
    cumulative = torch.tensor([[6, 0, 0, 0], [5, 3, -3, 1], [1, 3, 3, -2], [0, 0, 0, 1]], dtype=torch.float64) / 6
    assert torch.equal(basis.blending_matrix(4, cumulative=True), cumulative)


def test_linear_matrix():
    # k = 2: p(u) = (1 - u) p_0 + u p_1
    assert basis.blending_fractions(2) == ((1, -1), (0, 1))


@pytest.mark.parametrize("k", ORDERS)
def test_partition_of_unity_and_cumulative_first_row(k):
    m = basis.blending_fractions(k)
    # Σ_j b_j(u) = 1 for all u: column sums are e_0.
    assert [sum(m[j][n] for j in range(k)) for n in range(k)] == [1] + [0] * (k - 1)
    mc = basis.blending_fractions(k, cumulative=True)
    assert mc[0] == (Fraction(1),) + (Fraction(0),) * (k - 1)  # eq. 20
    # cumulative rows are suffix sums of the plain rows
    for j in range(k):
        assert mc[j] == tuple(sum((m[s][n] for s in range(j, k)), Fraction(0)) for n in range(k))


@pytest.mark.parametrize("k", ORDERS)
def test_weights_are_the_uniform_bspline_basis(k):
    """b_j(u) is the Cox–de Boor basis function with support [j, j + k], evaluated at k - 1 + u."""
    from scipy.interpolate import BSpline

    u = torch.linspace(0, 1, 23, dtype=torch.float64)
    w = basis.weights(u, k, 0, cumulative=False)[..., 0, :]
    for j in range(k):
        # The basis function starting at knot j of the knots 0..2k-1; segment [k-1, k] is where u lives.
        b = BSpline.basis_element(list(range(j, j + k + 1)), extrapolate=False)
        ref = torch.as_tensor(b((k - 1 + u).clamp(max=k - 1e-15).numpy()), dtype=torch.float64).nan_to_num(0.0)
        assert torch.allclose(w[:, j], ref, atol=1e-13), j


@pytest.mark.parametrize("k", ORDERS)
@pytest.mark.parametrize("cumulative", [False, True])
def test_derivative_weights_match_finite_differences(k, cumulative):
    u = torch.linspace(0.1, 0.9, 9, dtype=torch.float64)
    h = 1e-5
    w = basis.weights(u, k, 3, cumulative=cumulative)
    for r in range(1, 4):
        plus = basis.weights(u + h, k, r - 1, cumulative=cumulative)[..., r - 1, :]
        minus = basis.weights(u - h, k, r - 1, cumulative=cumulative)[..., r - 1, :]
        assert torch.allclose(w[..., r, :], (plus - minus) / (2 * h), atol=1e-6 * 10**r), r


def test_cache_per_dtype():
    a = basis.blending_matrix(5, dtype=torch.float32)
    assert a.dtype == torch.float32
    hits = basis._coefficient_stack.cache_info().hits
    assert torch.equal(basis.blending_matrix(5, dtype=torch.float32), a)
    assert basis._coefficient_stack.cache_info().hits == hits + 1
    assert basis.blending_matrix(5, dtype=torch.float64).dtype == torch.float64


def test_weights_gradient_is_finite_at_zero():
    u = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    basis.weights(u, 4, 2, cumulative=True).sum().backward()
    assert torch.isfinite(u.grad).all()


@pytest.mark.parametrize("bad", [1, 0, -3, 2.0, True, "4"])
def test_bad_order(bad):
    with pytest.raises(ValueError, match="order"):
        basis.blending_fractions(bad)


@pytest.mark.parametrize("cumulative", [False, True])
def test_weights_leading_is_weights_with_leading_dims(cumulative):
    """The kernels' component-major weights equal basis.weights moved to the front, for any batch shape."""
    u = torch.rand(2, 3, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for k in (2, 4, 6):
        coeffs = basis.coefficient_stack(k, 3, cumulative=cumulative, dtype=u.dtype, device=u.device)
        expected = basis.weights(u, k, 3, cumulative=cumulative).movedim((-2, -1), (0, 1))
        torch.testing.assert_close(basis.weights_leading(u, coeffs), expected, rtol=0, atol=1e-15)
