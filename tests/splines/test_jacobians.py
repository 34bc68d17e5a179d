"""Jacobian blocks w.r.t. the k active knots: against central finite differences of left knot
perturbations and against autograd through the product-rule baseline."""

import pytest
import torch

from ..conftest import KINDS
from .gradient_helpers import TANGENT, knot_configuration, left_error, perturbed_knots, spline_from

F64 = torch.float64


def _blocks(J, derivatives):
    return [J.value, J.velocity, J.acceleration][: derivatives + 1]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 3, 4, 6])
def test_blocks_match_finite_differences(kind, k):
    N, D = k + 2, TANGENT[kind]
    base = knot_configuration(kind, N, "random", seed=k)
    spline = spline_from(kind, base, k)
    t = spline.t0 + torch.tensor([0.0, 0.23, 1.0 - 1e-9, 1.61, 2.5], dtype=F64) * spline.dt
    J = spline.jacobians(t, derivatives=2)
    assert J.start_index.tolist() == [0, 0, 0, 1, 2]
    assert J.value.shape == (5, k, D, D) and J.acceleration.shape == (5, k, D, D)
    ref = spline.evaluate(t, 2)
    h = 1e-6
    queries = torch.arange(5)
    # Every query m gets its own knot set with knot start_m + j moved by ±h e_b: the 2 × 5 sets are
    # one batched spline (batch (2, 5), sign × query) evaluated at per-trajectory times t_m.
    t_each = t.view(1, 5, 1).expand(2, 5, 1)
    for j in range(k):
        for b in range(D):
            delta = torch.zeros(2, 5, N, D, dtype=F64)
            delta[0, queries, J.start_index + j, b] = h
            delta[1, queries, J.start_index + j, b] = -h
            out = spline_from(kind, perturbed_knots(kind, base, delta), k).evaluate(t_each, 2)
            value, vel, acc = (x[:, :, 0] for x in (out.value, out.velocity, out.acceleration))  # (2, 5, ·)
            fd_value = (left_error(kind, value[0], ref.value) - left_error(kind, value[1], ref.value)) / (2 * h)
            fd_vel = (vel[0] - vel[1]) / (2 * h)
            fd_acc = (acc[0] - acc[1]) / (2 * h)
            for fd, block in ((fd_value, J.value), (fd_vel, J.velocity), (fd_acc, J.acceleration)):
                assert torch.allclose(block[:, j, :, b], fd, atol=2e-6, rtol=1e-6), (j, b)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 4, 5, 6])
@pytest.mark.parametrize("config", ["random", "near_pi", "identity"])
def test_blocks_match_autograd_through_the_product_rule(kind, k, config):
    """Dense autograd Jacobian of the product-rule outputs w.r.t. all N knot tangents: inside the
    window it equals the blocks, outside it is zero."""
    N, D, M = k + 3, TANGENT[kind], 7
    base = knot_configuration(kind, N, config, seed=40 + k)
    spline = spline_from(kind, base, k)
    t = torch.linspace(spline.t0, spline.t_max, M, dtype=F64)
    J = spline.jacobians(t, derivatives=2)
    reference = spline.evaluate(t, 2, method="product")

    def outputs(delta):
        out = spline_from(kind, perturbed_knots(kind, base, delta), k).evaluate(t, 2, method="product")
        return left_error(kind, out.value, reference.value), out.velocity, out.acceleration

    dense = torch.autograd.functional.jacobian(outputs, torch.zeros(N, D, dtype=F64), vectorize=True)  # (M, D_out, N, D)
    for block, full in zip(_blocks(J, 2), dense):
        for m in range(M):
            i = int(J.start_index[m])
            assert torch.allclose(block[m].permute(1, 0, 2), full[m, :, i : i + k, :], atol=1e-10)
            outside = torch.cat((full[m, :, :i, :], full[m, :, i + k :, :]), dim=1)
            assert torch.count_nonzero(outside) == 0


@pytest.mark.parametrize("kind", KINDS)
def test_batched_blocks_with_per_trajectory_times(kind):
    """*B = (2,) knots with per-trajectory times (2, M): each trajectory's blocks equal those of the
    trajectory alone."""
    g = torch.Generator().manual_seed(5)
    k, N = 4, 8
    bases = [knot_configuration(kind, N, "random", seed=s) for s in (1, 2)]
    stacked = tuple(torch.stack(parts) for parts in zip(*bases))
    spline = spline_from(kind, stacked, k)
    t = spline.t0 + torch.rand(2, 6, generator=g, dtype=F64) * (spline.t_max - spline.t0)
    J = spline.jacobians(t, 2)
    assert J.start_index.shape == (2, 6) and J.velocity.shape == (2, 6, k, TANGENT[kind], TANGENT[kind])
    for b in range(2):
        alone = spline_from(kind, bases[b], k).jacobians(t[b], 2)
        assert torch.equal(J.start_index[b], alone.start_index)
        for x, y in zip(_blocks(J, 2), _blocks(alone, 2)):
            assert torch.allclose(x[b], y, atol=1e-13)


def test_derivative_count_and_scaling():
    base = knot_configuration("so3", 6, "random")
    t = torch.tensor([0.5, 1.2], dtype=F64)
    J0 = spline_from("so3", base, 4).jacobians(t, 0)
    assert J0.velocity is None and J0.acceleration is None
    J1 = spline_from("so3", base, 4).jacobians(t, 1)
    assert J1.acceleration is None
    # dt scaling: velocity blocks scale with 1/dt, acceleration with 1/dt² (same u)
    fast = spline_from("so3", base, 4, dt=0.35, t0=0.3).jacobians(0.3 + (t - 0.3) / 2, 2)
    slow = spline_from("so3", base, 4, dt=0.7, t0=0.3).jacobians(t, 2)
    assert torch.allclose(fast.value, slow.value, atol=1e-13)
    assert torch.allclose(fast.velocity, 2 * slow.velocity, atol=1e-12)
    assert torch.allclose(fast.acceleration, 4 * slow.acceleration, atol=1e-11)
    with pytest.raises(ValueError, match="0..2"):
        spline_from("so3", base, 4).jacobians(t, 3)
