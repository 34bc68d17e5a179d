"""autodiff.linearize (torch.func.jacfwd with knot colouring) against the analytic blocks of
Residual.linearize, for every residual type × spline kind, through both derivative formulations."""

import pytest
import torch

from torchspline.estimation import autodiff

from .helpers import CASES, make_residual, make_spline, random_knots


@pytest.mark.parametrize("method", ["recursive", "product"])
@pytest.mark.parametrize("name,kind", CASES)
def test_autodiff_equals_analytic(name, kind, method):
    order = 5 if method == "product" else 4  # colouring with k = 4 and 5
    spline = make_spline(kind, random_knots(kind, order + 5, seed=31, rot_step=0.45, pos_step=0.6), order=order, dt=0.5, t0=0.2)
    g = torch.Generator().manual_seed(32)
    # Times spread over all segments, so every colour / window offset occurs.
    residual, params = make_residual(name, kind, spline, g, count=24, time_offset="tau", tau=0.003)
    assert len(set(spline.segment_start(residual.times + 0.003).tolist())) == spline.num_knots - order + 1
    analytic = residual.linearize(spline, params)
    auto = autodiff.linearize(residual, spline, params, method)
    assert torch.equal(auto.start_index, analytic.start_index)
    assert torch.allclose(auto.residual, analytic.residual, atol=1e-11, rtol=0)
    assert auto.knot_jacobian.shape == analytic.knot_jacobian.shape
    assert torch.allclose(auto.knot_jacobian, analytic.knot_jacobian, atol=1e-9, rtol=0), float(
        (auto.knot_jacobian - analytic.knot_jacobian).abs().max()
    )
    assert set(auto.parameter_jacobians) == set(analytic.parameter_jacobians) == set(residual.parameter_names())
    for pname, J in analytic.parameter_jacobians.items():
        assert auto.parameter_jacobians[pname].shape == J.shape, pname
        assert torch.allclose(auto.parameter_jacobians[pname], J, atol=1e-9, rtol=0), pname
    assert torch.equal(auto.information, analytic.information)


def test_autodiff_without_parameters():
    """No named parameters at all (jacfwd over the colours only)."""
    spline = make_spline("so3", random_knots("so3", 8, seed=2), order=4)
    residual, params = make_residual("orientation", "so3", spline, torch.Generator().manual_seed(3))
    assert residual.parameter_names() == [] and params == {}
    analytic = residual.linearize(spline, params)
    auto = autodiff.linearize(residual, spline, params)
    assert auto.parameter_jacobians == {}
    assert torch.allclose(auto.knot_jacobian, analytic.knot_jacobian, atol=1e-9, rtol=0)
