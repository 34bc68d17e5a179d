"""The structure every spline kind shares: its kind object, one time grid (saved with the module),
and the kernel interface that evaluation, backward and Jacobians go through."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

import torchspline as ts
from torchspline.splines import base as spline_base
from torchspline.splines.kernels import SplineKernel

from ..conftest import KINDS, random_spline

F64 = torch.float64


# ---- kinds ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ts.splines.kind_names())
def test_every_registered_kind_builds_its_spline_and_round_trips_by_name(name):
    kind = ts.kind_by_name(name, 3)
    assert kind.name == name and ts.kind_by_name(kind) is kind
    tangents = 0.3 * torch.randn(7, kind.tangent_dim, generator=torch.Generator().manual_seed(1), dtype=F64)
    knots = kind.from_tangents(tangents.cumsum(0))
    assert knots.shape == (7, *kind.value_shape)
    spline = kind.make_spline(knots, order=4, dt=0.2, trainable=False)
    assert spline.kind == kind and spline.tangent_dim == kind.tangent_dim
    torch.testing.assert_close(spline.knots, knots, rtol=0, atol=1e-15)
    assert pickle.loads(pickle.dumps(kind)) == kind  # kinds pickle by name (they hold modules)
    # The error of a value against itself is zero, and its Jacobian there is the identity.
    e = kind.error(knots, knots)
    assert e.shape == (7, kind.tangent_dim) and float(e.abs().max()) < 1e-12
    torch.testing.assert_close(kind.error_jacobian(e), torch.eye(kind.tangent_dim, dtype=F64).expand(7, -1, -1))


def test_unknown_kind_names_and_bad_dims_raise():
    with pytest.raises(ValueError, match="kind must be one of"):
        ts.kind_by_name("sim3")
    with pytest.raises(ValueError, match="dim = d ≥ 1"):
        ts.kind_by_name("rd")
    assert ts.kind_by_name("rd", 5).value_shape == (5,)


@pytest.mark.parametrize("name", ts.splines.kind_names())
def test_finite_velocity_and_left_velocity_agree_with_the_spline(name):
    """kind.finite_velocity of two nearby values ≈ the spline's velocity; kind.left_velocity is the
    rate of the left error, checked by a central difference of kind.error."""
    kind = ts.kind_by_name(name, 3)
    g = torch.Generator().manual_seed(2)
    spline = kind.make_spline(
        kind.from_tangents((0.4 * torch.randn(8, kind.tangent_dim, generator=g, dtype=F64)).cumsum(0)),
        order=5,
        dt=0.3,
        trainable=False,
    )
    t = torch.tensor([0.41, 0.77], dtype=F64)
    h = 1e-5
    out = spline.evaluate(t, 1)
    before, after = spline.evaluate(t - h, 0).value, spline.evaluate(t + h, 0).value
    fd = kind.finite_velocity(before, after, torch.full((2,), 2 * h, dtype=F64))
    torch.testing.assert_close(fd, out.velocity, rtol=1e-6, atol=1e-6)
    rate = (kind.error(after, out.value) - kind.error(before, out.value)) / (2 * h)
    torch.testing.assert_close(kind.left_velocity(out.value, out.velocity), rate, rtol=1e-6, atol=1e-6)


# ---- one time grid ----------------------------------------------------------------------------------
def test_time_grid_state_and_errors():
    grid = ts.TimeGrid(4, 0.1, 2.0, 10)
    assert (grid.t0, grid.t_max, grid.num_segments) == (2.0, 2.0 + 7 * 0.1, 7)
    grid.shift_start(3)
    grid.num_knots = 7
    assert grid.t0 == 2.0 + 3 * 0.1 and grid.t_max == pytest.approx(2.3 + 4 * 0.1, abs=1e-15)
    other = ts.TimeGrid(2, 1.0, 0.0, 5)
    other.load_state(grid.state())
    assert other.state() == grid.state() and other.t0 == grid.t0
    with pytest.raises(ValueError, match="at least 4 knots"):
        grid.num_knots = 3
    with pytest.raises(ValueError, match="not a saved time grid"):
        grid.load_state({"order": 4})
    with pytest.raises(ValueError, match="query times must lie in"):
        grid.check_times(torch.tensor([0.0], dtype=F64), F64, torch.device("cpu"), ())


@pytest.mark.parametrize("kind", KINDS)
def test_pop_front_then_save_and_load_into_a_fresh_module_gives_the_same_trajectory(kind):
    """The bug this grid fixes: t0 after pop_front used to be missing from state_dict."""
    s = random_spline(kind, order=4, num_knots=12, dt=0.1, t0=0.0, seed=3)
    s.pop_front(3)
    fresh = random_spline(kind, order=4, num_knots=9, dt=0.1, t0=0.0, seed=3)  # built like a new one
    fresh.load_state_dict(s.state_dict())
    t = torch.linspace(s.t0, s.t_max, 17, dtype=F64)
    assert fresh.t0 == s.t0 == pytest.approx(0.3)
    torch.testing.assert_close(fresh.evaluate(t, 2).value, s.evaluate(t, 2).value, rtol=0, atol=0)


def test_the_split_spline_and_its_parts_share_one_grid_also_after_copies():
    s = random_spline("so3xr3", order=4, num_knots=9)
    assert s.rotation.grid is s.grid is s.position.grid
    for clone in (copy.deepcopy(s), pickle.loads(pickle.dumps(s))):
        assert clone.rotation.grid is clone.grid is clone.position.grid and clone.grid is not s.grid
    s.pop_front(2)
    s.extend_to(s.t_max + 0.5)
    assert s.rotation.t0 == s.position.t0 == s.t0 and s.rotation.num_knots == s.position.num_knots == s.num_knots


# ---- the kernel interface -----------------------------------------------------------------------------
class _Recording:
    """A kernel that delegates to another and records which interface methods were called."""

    def __init__(self, kernel, calls: list[str]) -> None:
        self._kernel, self._calls, self.order = kernel, calls, kernel.order

    def __getattr__(self, name):
        attr = getattr(self._kernel, name)
        if name in ("prepare", "forward", "backward", "jacobians", "differentiable", "forward_per_second", "backward_per_second"):

            def recorded(*args, **kwargs):
                self._calls.append(name)
                return attr(*args, **kwargs)

            return recorded
        return attr


@pytest.mark.parametrize("kind", KINDS)
def test_evaluation_backward_and_jacobians_go_through_the_kernel_interface(kind, monkeypatch):
    spline = random_spline(kind, order=4, trainable=True, seed=4)
    assert isinstance(spline.kernel, SplineKernel)
    calls: list[str] = []
    real = spline_base.kernel_for
    monkeypatch.setattr(spline_base, "kernel_for", lambda k, order: _Recording(real(k, order), calls))
    t = torch.linspace(spline.t0, spline.t_max, 11, dtype=F64).requires_grad_()
    out = spline.evaluate(t, 2)
    (out.velocity.sum() + out.acceleration.square().sum()).backward()
    # The native kernels (and the split kernel over them) have per-second entry points; the torch
    # kernels are called in u and the chain rule is applied around them (kernels.forward_per_second).
    per_second = hasattr(real(spline.kind, spline.order), "forward_per_second")
    expected = ["prepare", "forward_per_second", "backward_per_second"] if per_second else ["prepare", "forward", "backward"]
    assert calls == expected and t.grad is not None
    calls.clear()
    spline.jacobians(t.detach(), 2)
    assert calls == ["prepare", "jacobians"]


@pytest.mark.parametrize("backend", ts.splines.kernels.BACKENDS)
@pytest.mark.parametrize("name", ts.splines.kind_names())
def test_every_backend_provides_a_kernel_for_every_kind(name, backend):
    kernel = ts.kind_by_name(name, 3).make_kernel(4, backend)
    assert isinstance(kernel, SplineKernel) and kernel.order == 4


def test_solvers_step_the_knots_through_the_public_retraction():
    """apply_knot_step_ is X ← Exp(δ) X (projected); stepped_knot_tensors the same, differentiable."""
    s = random_spline("se3", order=4, num_knots=8, trainable=True, seed=5)
    with torch.no_grad():
        s.delta.normal_(0, 0.1, generator=torch.Generator().manual_seed(6))
    delta = 0.2 * torch.randn(8, 6, generator=torch.Generator().manual_seed(7), dtype=F64)
    expected = ts.se3.exp(delta) @ s.knots.detach()
    (stepped,) = s.stepped_knot_tensors(delta)
    torch.testing.assert_close(stepped, expected, rtol=1e-13, atol=1e-13)
    s.apply_knot_step_(delta)
    torch.testing.assert_close(s.knots, expected, rtol=1e-13, atol=1e-13)
    assert not s.delta.any()  # the pending step was folded in first
