"""Helpers for the gradient and Jacobian tests: knot configurations and on-manifold parameterizations."""

import math

import torch

import torchspline as ts

from ..conftest import SPLINE_CLASSES, random_walk_knots

F64 = torch.float64
TANGENT = {"rd": 3, "so3": 3, "se3": 6, "so3xr3": 6, "se2": 3, "so2": 1}


def knot_configuration(kind, num_knots, config, seed=0, dtype=F64):
    """Base knots: "random" (steps ~1 rad), "identity" (all identity / zero), "near_pi" (consecutive
    relative rotations of π - 0.01 about random axes; planar: of ±(π - 0.01), random signs)."""
    g = torch.Generator().manual_seed(seed)
    if config == "random":
        return tuple(k.to(dtype) for k in random_walk_knots(kind, num_knots, (), F64, g, step=1.0))
    if kind == "rd":
        return (torch.zeros(num_knots, 3, dtype=dtype),) if config == "identity" else random_walk_knots(kind, num_knots)
    if kind in ("se2", "so2"):
        if config == "identity":
            R = torch.eye(2, dtype=F64).expand(num_knots, 2, 2).clone()
        else:
            signs = torch.randint(0, 2, (num_knots - 1, 1), generator=g).to(F64) * 2 - 1
            steps = ts.so2.exp((math.pi - 0.01) * signs)
            R = [ts.so2.exp(torch.randn(1, generator=g, dtype=F64))]
            for n in range(num_knots - 1):
                R.append(R[-1] @ steps[n])
            R = torch.stack(R)
        if kind == "so2":
            return (R.to(dtype),)
        p = torch.randn(num_knots, 2, generator=g, dtype=F64) if config == "near_pi" else torch.zeros(num_knots, 2, dtype=F64)
        return (ts.se2.from_rotation_translation(R, p).to(dtype),)
    if config == "identity":
        R = torch.eye(3, dtype=F64).expand(num_knots, 3, 3).clone()
    else:
        axes = torch.nn.functional.normalize(torch.randn(num_knots - 1, 3, generator=g, dtype=F64), dim=-1)
        steps = ts.so3.exp((math.pi - 0.01) * axes)
        R = [ts.so3.exp(torch.randn(3, generator=g, dtype=F64))]
        for n in range(num_knots - 1):
            R.append(R[-1] @ steps[n])
        R = torch.stack(R)
    p = torch.randn(num_knots, 3, generator=g, dtype=F64) if config == "near_pi" else torch.zeros(num_knots, 3, dtype=F64)
    if kind == "so3":
        return (R.to(dtype),)
    if kind == "se3":
        return (ts.se3.from_rotation_translation(R, p).to(dtype),)
    return (R.to(dtype), p.to(dtype))


def perturbed_knots(kind, base, delta):
    """Knots Exp(δ)·X̄ (Lie) or X̄ + δ (R^d); SO3xR3 uses δ = [translation, rotation]."""
    if kind == "rd":
        return (base[0] + delta,)
    if kind == "so3":
        return (ts.so3.exp(delta) @ base[0],)
    if kind == "se3":
        return (ts.se3.exp(delta) @ base[0],)
    if kind == "se2":
        return (ts.se2.exp(delta) @ base[0],)
    if kind == "so2":
        return (ts.so2.exp(delta) @ base[0],)
    return (ts.so3.exp(delta[..., 3:]) @ base[0], base[1] + delta[..., :3])


def spline_from(kind, knots, order, dt=0.7, t0=0.3):
    return SPLINE_CLASSES[kind](*knots, order=order, dt=dt, t0=t0, trainable=False)


def left_error(kind, value, reference):
    """The value error used by the Jacobian blocks: Log(X X_ref⁻¹), [p - p_ref, Log(R R_refᵀ)], p - p_ref."""
    if kind == "rd":
        return value - reference
    if kind == "so3":
        return ts.so3.log(value @ reference.transpose(-1, -2))
    if kind == "se3":
        return ts.se3.log(value @ ts.se3.inverse(reference))
    if kind == "se2":
        return ts.se2.log(value @ ts.se2.inverse(reference))
    if kind == "so2":
        return ts.so2.log(value @ reference.transpose(-1, -2))
    rot = ts.so3.log(value[..., :3, :3] @ reference[..., :3, :3].transpose(-1, -2))
    return torch.cat((value[..., :3, 3] - reference[..., :3, 3], rot), dim=-1)


def tangent_cotangent(kind, X, G):
    """Left-tangent cotangent of a matrix gradient G at X (what any on-manifold chain rule sees).

    ``kind`` picks the group (SO3 and SE2 knots are both 3×3); the R³ positions of SO3xR3 (n, 3)
    and R^d knots are returned as they are."""
    if kind == "se2":
        return ts.se2.left_tangent_gradient(X, G)
    if kind == "so2":
        return ts.so2.left_tangent_gradient(X, G)
    if X.shape[-1] == 3 and X.shape[-2] == 3:
        return ts.so3.left_tangent_gradient(X, G)
    if X.shape[-1] == 4:
        return ts.se3.left_tangent_gradient(X, G)
    return G
