"""SE3Spline and SO3xR3Spline take the same knot forms: poses (*B, N, 4, 4), rotations with
positions, or a (rotations, positions) pair, with order, dt, t0 and trainable positional or by
keyword; where the two kinds coincide (order 2 at the knot times, and any order while the
rotation is constant) the same knots give the same trajectory."""

import pytest
import torch

import torchspline as ts

F64 = torch.float64


def _knots(n=7, batch=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    R = ts.so3.exp(0.4 * torch.randn(*batch, n, 3, generator=g, dtype=F64))
    p = torch.randn(*batch, n, 3, generator=g, dtype=F64)
    return R, p, ts.se3.from_rotation_translation(R, p)


@pytest.mark.parametrize("cls", [ts.SE3Spline, ts.SO3xR3Spline])
@pytest.mark.parametrize("batch", [(), (2,)])
def test_every_form_gives_the_same_knots(cls, batch):
    R, p, T = _knots(batch=batch)
    forms = [
        cls(T, 4, 0.1, 0.5, False),
        cls(T, order=4, dt=0.1, t0=0.5, trainable=False),
        cls(R, p, 4, 0.1, 0.5, False),
        cls(R, positions=p, order=4, dt=0.1, t0=0.5, trainable=False),
        cls((R, p), order=4, dt=0.1, t0=0.5, trainable=False),
        cls([R, p], 4, 0.1, 0.5),
        ts.kind_by_name(cls.kind.name).make_spline(T, order=4, dt=0.1, t0=0.5),
        ts.kind_by_name(cls.kind.name).make_spline((R, p), order=4, dt=0.1, t0=0.5),
    ]
    t = torch.linspace(0.5, forms[0].t_max, 23, dtype=F64)
    reference = forms[0].evaluate(t, derivatives=2)
    for i, spline in enumerate(forms):
        assert type(spline) is cls and (spline.order, spline.dt, spline.t0, spline.num_knots) == (4, 0.1, 0.5, 7), i
        assert torch.allclose(spline.knots, T, atol=1e-15, rtol=0), i
        out = spline.evaluate(t, derivatives=2)
        assert torch.allclose(out.value, reference.value, atol=1e-13, rtol=0), i
        assert torch.allclose(out.acceleration, reference.acceleration, atol=1e-10, rtol=0), i
    # Trainable by default (a tangent parameter), as before; not with trainable=False.
    assert len(list(forms[-1].parameters())) > 0 and len(list(forms[0].parameters())) == 0


def test_the_kinds_coincide_at_the_knot_times_for_order_2():
    """Order 2 interpolates: at t0 + n·dt both are the knot [[R_n, p_n], [0, 1]] itself."""
    R, p, T = _knots()
    se3 = ts.SE3Spline(R, p, order=2, dt=0.2, t0=1.0)
    split = ts.SO3xR3Spline(T, order=2, dt=0.2, t0=1.0)
    t = 1.0 + 0.2 * torch.arange(7, dtype=F64)
    for spline in (se3, split):
        assert torch.allclose(spline.evaluate(t, derivatives=0).value, T, atol=1e-12, rtol=0)


@pytest.mark.parametrize("order", [3, 4, 5])
def test_the_kinds_coincide_everywhere_for_a_constant_rotation(order):
    """With one rotation R for every knot, SE(3)'s coupled translation R Σ λ_j Rᵀ Δp is the R³
    spline of the positions: the same trajectory from the same knots, between the knots too."""
    _, p, _ = _knots()
    R = ts.so3.exp(torch.tensor([0.3, -0.2, 0.9], dtype=F64)).expand(7, 3, 3)
    se3 = ts.SE3Spline(R, p, order=order, dt=0.2)
    split = ts.SO3xR3Spline((R, p), order=order, dt=0.2)
    t = torch.linspace(0.0, se3.t_max, 41, dtype=F64)
    a, b = se3.evaluate(t, derivatives=0).value, split.evaluate(t, derivatives=0).value
    assert torch.allclose(a, b, atol=1e-12, rtol=0)
    # The independent oracle for the position: the Rd spline of the position knots.
    rd = ts.RdSpline(p, order=order, dt=0.2).evaluate(t, derivatives=0).value
    assert torch.allclose(a[:, :3, 3], rd, atol=1e-12, rtol=0)


@pytest.mark.parametrize("cls", [ts.SE3Spline, ts.SO3xR3Spline])
def test_bad_knots_say_which_forms_there_are(cls):
    R, p, T = _knots()
    name = cls.__name__
    with pytest.raises(ValueError, match=rf"\(\*B, N, 4, 4\), got \(7, 3, 3\) \({name} takes poses"):
        cls(R, order=4)  # rotations without positions
    with pytest.raises(ValueError, match=r"positions must have shape \(\*B, N, 3\), got \(7, 2\)"):
        cls(R, p[:, :2])
    with pytest.raises(ValueError, match=r"rotations must have shape \(\*B, N, 3, 3\), got \(7, 4, 4\)"):
        cls(T, p)  # poses with positions as well
    with pytest.raises(ValueError, match="same batch shape and number of knots"):
        cls(R, p[:5])
    with pytest.raises(ValueError, match="a sequence of 3"):
        cls((R, p, p))
    with pytest.raises(TypeError, match="a pair and positions as well"):
        cls((R, p), p)
    with pytest.raises(TypeError, match=rf"{name}\(.*unexpected keyword argument 'knot'"):
        cls(T, knot=T)
    with pytest.raises(TypeError, match="multiple values for argument 'order'"):
        cls(T, 4, order=4)
    bad = T.clone()
    bad[2, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="knots"):
        cls(bad)
