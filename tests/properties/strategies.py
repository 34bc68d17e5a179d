"""Hypothesis strategies for the property suite and the error measure its tolerances refer to.

Knots: every consecutive relative motion X_nᵀ X_{n+1} is one of

- ``uniform``: a Haar-uniform random rotation (angles anywhere in [0, π]),
- ``tangent``: Exp(φ) of a Gaussian tangent φ (std ``scale`` per component),
- ``near_identity``: Exp(1e-7 · axis) (the Taylor branches of Exp/Log/J at tiny angles),
- ``identity``: exactly the identity (repeated knots),
- ``near_pi``: Exp((π − 1e-6) · axis) (the half-turn branch of Log and J_r⁻¹),

with translations (SE3, SO3xR3, SE2, Rd) of matching size (Gaussian, 1e-7 · Gaussian or zero). The
planar kinds (SE2, SO2) draw the same five step types in SO(2): a uniform angle in [-π, π), Exp of a
Gaussian angle, ±1e-7, 0 and ±(π − 1e-6). The knots are composed in float64, re-projected onto SO(3)
(SO(2)) with ``ts.so3.project`` (``ts.so2.project``) and only then cast to the tested dtype (so they
are on the manifold within ``ts.manifold_tolerance``).

Kind, order, batch shape and dtype are pytest parameters (:func:`over_the_grid`); hypothesis draws
the rest of the structure (number of knots, the step type of every step of every trajectory, the
Gaussian scale, dt, t0, the query-time mix) and one integer seed for the Gaussian draws, so every
case is rebuilt from the fields hypothesis prints in a falsifying example (``SplineCase(...)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from hypothesis import event
from hypothesis import strategies as st

import torchspline as ts

from ..conftest import KINDS, ORDERS, PLANAR_KINDS, SPLINE_CLASSES

F64 = torch.float64
DTYPES = (torch.float64, torch.float32)
BATCHES = ((), (1,), (3, 1, 2))
STEPS = ("uniform", "tangent", "near_identity", "identity", "near_pi")
NEAR_PI = math.pi - 1e-6
NEAR_IDENTITY = 1e-7


def dtype_id(dtype):
    return str(dtype).removeprefix("torch.")


def batch_id(batch):
    return "B" + "x".join(map(str, batch)) if batch else "B0d"


def over_the_grid(test):
    """Parametrize ``kind``, ``order``, ``batch`` and ``dtype`` over every spline kind × order
    2..7 × batch shape (), (1,), (3, 1, 2) × float64/float32 (216 items); hypothesis draws the rest."""
    return _parametrize(test, kind=KINDS, order=ORDERS, batch=BATCHES, dtype=DTYPES)


def over(**axes):
    """Parametrize over a part of the grid (e.g. ``over(kind=KINDS, dtype=DTYPES)``)."""
    return lambda test: _parametrize(test, **axes)


def _parametrize(test, **axes):
    ids = {"batch": batch_id, "dtype": dtype_id}
    for name, values in reversed(axes.items()):
        test = pytest.mark.parametrize(name, values, ids=ids.get(name))(test)
    return test


# ---- random group elements (float64, from a torch.Generator) ---------------------------------------


def uniform_rotations(g, shape):
    """Haar-uniform rotations (*shape, 3, 3): normalized Gaussian quaternions."""
    return ts.so3.from_quaternion(torch.randn(*shape, 4, generator=g, dtype=F64))


def unit_vectors(g, shape):
    return torch.nn.functional.normalize(torch.randn(*shape, 3, generator=g, dtype=F64), dim=-1)


def step_rotations(g, codes, scale):
    """One relative rotation per entry of the integer tensor ``codes`` (indices into STEPS).

    All candidates are drawn for every entry, so the random stream does not depend on the codes."""
    shape = tuple(codes.shape)
    candidates = torch.stack(
        (
            uniform_rotations(g, shape),
            ts.so3.exp(scale * torch.randn(*shape, 3, generator=g, dtype=F64)),
            ts.so3.exp(NEAR_IDENTITY * unit_vectors(g, shape)),
            torch.eye(3, dtype=F64).expand(*shape, 3, 3),
            ts.so3.exp(NEAR_PI * unit_vectors(g, shape)),
        ),
        dim=-3,
    )  # (*shape, 5, 3, 3)
    return torch.take_along_dim(candidates, codes[..., None, None, None], dim=-3).squeeze(-3)


def step_translations(g, codes, scale, dim=3):
    """Translation steps matching the rotation steps: Gaussian (std ``scale``), 1e-7·Gaussian or 0."""
    gauss = torch.randn(*codes.shape, dim, generator=g, dtype=F64)
    size = torch.tensor([scale, scale, NEAR_IDENTITY, 0.0, scale], dtype=F64)[codes]
    return size[..., None] * gauss


def uniform_planar_rotations(g, shape):
    """Haar-uniform planar rotations (*shape, 2, 2): angles uniform in [-π, π)."""
    return ts.so2.exp(math.pi * (2 * torch.rand(*shape, 1, generator=g, dtype=F64) - 1))


def planar_step_rotations(g, codes, scale):
    """:func:`step_rotations` in SO(2): uniform, Exp(scale · Gaussian), ±1e-7, identity, ±(π − 1e-6)
    (random signs), all candidates drawn for every entry."""
    shape = tuple(codes.shape)
    sign = torch.where(torch.rand(*shape, 1, generator=g, dtype=F64) < 0.5, -1.0, 1.0).to(F64)
    candidates = torch.stack(
        (
            uniform_planar_rotations(g, shape),
            ts.so2.exp(scale * torch.randn(*shape, 1, generator=g, dtype=F64)),
            ts.so2.exp(NEAR_IDENTITY * sign),
            torch.eye(2, dtype=F64).expand(*shape, 2, 2),
            ts.so2.exp(NEAR_PI * sign),
        ),
        dim=-3,
    )  # (*shape, 5, 2, 2)
    return torch.take_along_dim(candidates, codes[..., None, None, None], dim=-3).squeeze(-3)


def compose_walk(start, steps):
    """X_0 = start (*B, n, n), X_{j+1} = X_j · steps[..., j, :, :] (float64)."""
    walk = [start]
    for j in range(steps.shape[-3]):
        walk.append(walk[-1] @ steps[..., j, :, :])
    return torch.stack(walk, dim=-3)


def relative_angles(R):
    """Angles of X_nᵀ X_{n+1} (*B, N-1), evaluated in float64 on the (possibly float32) knots
    (3×3 rotations, or 2×2 planar ones)."""
    R = R.double()
    log = ts.so2.log if R.shape[-1] == 2 else ts.so3.log
    return log(R[..., :-1, :, :].transpose(-1, -2) @ R[..., 1:, :, :]).norm(dim=-1)


# ---- spline cases --------------------------------------------------------------------------------


@dataclass
class SplineCase:
    """One drawn spline: its fields (printed in a falsifying example) rebuild the knots exactly,
    e.g. ``SplineCase(kind="so3", order=4, dtype=torch.float32, batch=(), num_knots=5,
    steps=("near_pi",) * 4, scale=1.0, dt=0.7, t0=0.0, seed=0).spline()``."""

    kind: str
    order: int
    dtype: torch.dtype
    batch: tuple
    num_knots: int
    steps: tuple  # step names, flattened over (*batch, num_knots - 1)
    scale: float
    dt: float
    t0: float
    seed: int
    dim: int = 3
    knots: tuple = field(default=(), init=False, repr=False)
    _rate: float = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self.knots = build_knots(self)

    @property
    def t_max(self):
        return self.t0 + (self.num_knots - self.order + 1) * self.dt

    def spline(self, trainable=False, knots=None):
        knots = self.knots if knots is None else knots
        return SPLINE_CLASSES[self.kind](*knots, order=self.order, dt=self.dt, t0=self.t0, trainable=trainable)

    def rate(self):
        """max |d_j| / dt over all trajectories: the largest relative motion per second (float64;
        SE3 (SE2) |Log(T_n⁻¹ T_{n+1})|, SO3xR3 max(|p_{n+1} - p_n|, angle), Rd |p_{n+1} - p_n|)."""
        if self._rate is None:
            knots = [k.double() for k in self.knots]
            if self.kind == "rd":
                step = knots[0].diff(dim=-2).norm(dim=-1)
            elif self.kind in ("se3", "se2"):
                T, G = knots[0], getattr(ts, self.kind)
                step = G.log(G.inverse(T[..., :-1, :, :]) @ T[..., 1:, :, :]).norm(dim=-1)
            else:
                step = relative_angles(knots[0])
                if self.kind == "so3xr3":
                    step = torch.maximum(step, knots[1].diff(dim=-2).norm(dim=-1))
            self._rate = float(step.max()) / self.dt
        return self._rate

    def max_step_angle(self):
        if self.kind == "rd":
            return 0.0
        n = 2 if self.kind in PLANAR_KINDS else 3
        R = self.knots[0][..., :n, :n]
        return float(relative_angles(R).max())


def build_knots(case):
    g = torch.Generator().manual_seed(case.seed)
    B, N = case.batch, case.num_knots
    codes = torch.tensor([STEPS.index(s) for s in case.steps], dtype=torch.long).reshape(*B, N - 1)
    if case.kind == "rd":
        start = torch.randn(*B, 1, case.dim, generator=g, dtype=F64)
        steps = step_translations(g, codes, case.scale * 3, case.dim)
        return (torch.cat((start, start + steps.cumsum(-2)), dim=-2).to(case.dtype),)
    if case.kind in PLANAR_KINDS:
        R = ts.so2.project(compose_walk(uniform_planar_rotations(g, B), planar_step_rotations(g, codes, case.scale)))
        if case.kind == "so2":
            return (R.to(case.dtype),)
        S = ts.se2.from_rotation_translation(
            planar_step_rotations(g, codes, case.scale), step_translations(g, codes, case.scale, 2)
        )
        start = ts.se2.from_rotation_translation(uniform_planar_rotations(g, B), torch.randn(*B, 2, generator=g, dtype=F64))
        T = compose_walk(start, S)
        T = ts.se2.from_rotation_translation(ts.so2.project(T[..., :2, :2]), T[..., :2, 2])
        return (T.to(case.dtype),)
    R = compose_walk(uniform_rotations(g, B), step_rotations(g, codes, case.scale))
    R = ts.so3.project(R)  # remove the drift of N-1 float64 products
    if case.kind == "so3":
        return (R.to(case.dtype),)
    if case.kind == "se3":
        S = ts.se3.from_rotation_translation(step_rotations(g, codes, case.scale), step_translations(g, codes, case.scale))
        T = compose_walk(ts.se3.from_rotation_translation(uniform_rotations(g, B), torch.randn(*B, 3, generator=g, dtype=F64)), S)
        T = ts.se3.from_rotation_translation(ts.so3.project(T[..., :3, :3]), T[..., :3, 3])
        return (T.to(case.dtype),)
    start = torch.randn(*B, 1, 3, generator=g, dtype=F64)
    p = torch.cat((start, start + step_translations(g, codes, case.scale).cumsum(-2)), dim=-2)
    return (R.to(case.dtype), p.to(case.dtype))


@st.composite
def spline_cases(draw, kind, order, dtype, batches=BATCHES, steps=STEPS):
    batch = draw(st.sampled_from(batches))
    num_knots = order + draw(st.integers(0, 3))
    count = int(np.prod(batch, dtype=np.int64)) * (num_knots - 1)
    step_names = tuple(draw(st.lists(st.sampled_from(steps), min_size=count, max_size=count)))
    case = SplineCase(
        kind=kind,
        order=order,
        dtype=dtype,
        batch=batch,
        num_knots=num_knots,
        steps=step_names,
        scale=draw(st.sampled_from((1.0, 0.1, 2.0))),
        dt=draw(st.sampled_from((0.7, 0.05, 1.0, 2.5))),
        t0=draw(st.sampled_from((-1.3, 0.0, 4.2))),
        seed=draw(st.integers(0, 2**31 - 1)),
        dim=draw(st.sampled_from((3, 1, 2))) if kind == "rd" else 3,
    )
    event(f"batch={batch}")
    for name in set(step_names):
        event(f"has step {name}")
    return case


# ---- query times ---------------------------------------------------------------------------------

TIME_MIXES = ("mixed", "inside")


def query_times(case, count, mix, seed, shape=(), include_t_max=True):
    """Times (*shape, count) in the case's dtype. ``inside``: u uniform in [0.05, 0.95] of a random
    segment; ``mixed``: also t0, t_max (unless ``include_t_max`` is False), knot times (u = 0) and
    u = 1 - 1e-6."""
    g = torch.Generator().manual_seed(seed)
    segments = case.num_knots - case.order + 1
    i = torch.randint(0, segments, (*shape, count), generator=g).to(F64)
    u = 0.05 + 0.9 * torch.rand(*shape, count, generator=g, dtype=F64)
    if mix == "mixed":
        kind = torch.randint(0, 5, (*shape, count), generator=g)
        u = torch.where(kind == 1, 0.0, torch.where(kind == 2, 1 - 1e-6, u))
        t = case.t0 + (i + u) * case.dt
        t_end = case.t_max if include_t_max else case.t0
        t = torch.where(kind == 3, case.t0, torch.where(kind == 4, t_end, t))
    else:
        t = case.t0 + (i + u) * case.dt
    t = t.clamp(case.t0, case.t_max).to(case.dtype)
    if not include_t_max:
        # Also drop times that round onto t_max in the dtype (float32 u = 1 - 1e-6 of the last
        # segment does): where the library's u = (t - t0)/dt - start exceeds 1, use mid-segment.
        s = (t - case.t0) / case.dt
        start = torch.floor(s).clamp(0, case.num_knots - case.order)
        mid = torch.full_like(t, case.t0 + (segments - 0.5) * case.dt)
        t = torch.where((s - start > 1) | (t >= case.t_max), mid, t)
    return t


@st.composite
def times_for(draw, case, shape=(), max_count=6, include_t_max=True):
    count = draw(st.integers(1, max_count))
    mix = draw(st.sampled_from(TIME_MIXES))
    return query_times(case, count, mix, draw(st.integers(0, 2**31 - 1)), shape, include_t_max)


# ---- error measure -------------------------------------------------------------------------------


def relative_error(a, b, trailing=1, scale=0.0):
    """max over entries of |a - b| / (1 + max|b| + scale), max|b| taken per element (the last
    ``trailing`` dims: a vector, or a 3×3/4×4 matrix). float64 arithmetic; 0 for empty tensors.

    ``scale`` (a float, or a tensor of the per-element shape) is the size of the terms an output is
    computed from, where that can exceed the output itself (time derivatives: :func:`derivative_scale`)."""
    a, b = a.double(), b.double()
    if a.shape != b.shape:
        raise AssertionError(f"shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    if a.numel() == 0:
        return 0.0
    if trailing:
        diff = (a - b).abs().flatten(-trailing).amax(-1)
        size = b.abs().flatten(-trailing).amax(-1)
    else:
        diff, size = (a - b).abs(), b.abs()
    if isinstance(scale, torch.Tensor):
        scale = scale.double()
    return float((diff / (1 + size + scale)).max())


def derivative_scale(case, name, knot_sets=None):
    """The error scale of output ``name`` beyond its own size (0 for the value), for the r-th
    derivative: the size of the terms it is computed from,

        rate^r + (1 + P) / dt^r,

    with rate = max|d_j|/dt (see :meth:`SplineCase.rate`) and P the largest translation (or Rd
    coordinate) of the knots (``knot_sets``: knot tuples, default the case's). The first term:
    the r-th derivative of a Lie spline sums products of up to r relative motions per second,
    which cancel to a small result in, e.g., the order-2 jerk (exactly 0, but computed by the
    product rule from terms of size (|d|/dt)³). The second: R^d (and position) derivatives are
    differences of knots on the scale dt, Σ_j b_j^(r) p_j / dt^r with Σ_j b_j^(r) = 0, so rounding
    of size eps·(1 + P), in the blend or in the knots themselves (A·X_n vs X_n), moves them by
    ~eps·(1 + P)/dt^r. Measured in float32 with all steps 1e-7 and dt = 0.05 (rate ~ 0): Rd knots
    L p + c vs L·(spline of p) + c gave acceleration errors of 8e-4 of 1 + |p̈|, and recursive vs
    product rule SO3xR3 jerk 1.9e-3 of 1 + |jerk|; both ~1e-7 of this scale."""
    r = ("value", "velocity", "acceleration", "jerk").index(name)
    if r == 0:
        return 0.0
    knot_sets = (case.knots,) if knot_sets is None else knot_sets
    size = max(translation_size(case.kind, knots) for knots in knot_sets)
    return case.rate() ** r + (1 + size) / case.dt**r


def translation_size(kind, knots):
    """max |translation| of knots (SE3 / SE2 column, SO3xR3 positions, Rd coordinates; 0 for SO3, SO2)."""
    if kind in ("so3", "so2"):
        return 0.0
    if kind == "se3":
        x = knots[0][..., :3, 3]
    elif kind == "se2":
        x = knots[0][..., :2, 2]
    else:
        x = knots[-1]
    return float(x.double().abs().max())


def value_trailing(kind):
    return 1 if kind == "rd" else 2
