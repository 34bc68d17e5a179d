"""Online knot management: ``append_knots``, ``extend_to`` and ``pop_front`` on every spline kind.

The central property: the curve on the time range that the spline covers before and after the
change is unchanged — value, velocity, acceleration, jerk and the Jacobian blocks — for all kinds ×
orders 2..6 × batch shapes (two per order), with and without a pending tangent step. Then the
bookkeeping (t0 after many pops and extends against one long spline of all the knots), the fill
rules (a constant-velocity motion is continued exactly), the errors, optimizers after the parameter
is replaced, serialization and float32.
"""

from __future__ import annotations

import pytest
import torch

import torchspline as ts
from tests.conftest import KINDS, LIE_KINDS, as_knots, make_spline, random_spline, random_walk_knots, single_threaded

F64 = torch.float64
FIELDS = ("value", "velocity", "acceleration", "jerk")
JACOBIAN_FIELDS = ("value", "velocity", "acceleration")
BATCHES = [(), (3,), (2, 3)]
# Overlap agreement, relative to 1 + max |x| of each output. Observed worst cases: the kinds × orders ×
# batches grid 4.8e-15 (SE3 value Jacobian after folding a pending step in), the long-spline window
# 1.4e-14 (velocity Jacobian). The window uses dt = 0.1 s at |t| up to 4 s: a pop changes t0, and
# u = (t - t0)/dt - i then carries ~|t|/dt ≈ 40 ulps of rounding, which the 1/dt and 1/dt² of the
# derivative blocks scale up; ~2× headroom each.
TOL = 1e-14
WINDOW_TOL = 3e-14


@pytest.fixture(scope="module", autouse=True)
def _single_thread():
    with single_threaded():
        yield


def knot_tensors(spline) -> tuple[torch.Tensor, ...]:
    """The knots as the constructor (and append_knots) takes them."""
    return (spline.rotations, spline.positions) if isinstance(spline, ts.SO3xR3Spline) else (spline.knots,)


def trailing(kind: str) -> tuple[int, ...]:
    """Trailing dims per knot tensor of a kind, for slicing along the knot dimension."""
    return {"rd": (1,), "so3": (2,), "se3": (2,), "so3xr3": (2, 1), "se2": (2,), "so2": (2,)}[kind]


def knot_slice(kind, knots, start, stop):
    return tuple(x[(..., slice(start, stop)) + (slice(None),) * nd] for x, nd in zip(knots, trailing(kind)))


def overlap_times(spline, lo, hi, count=40, seed=0):
    """Random times in [lo, hi) (never exactly a knot time, where derivatives ≥ k - 1 jump), plus lo."""
    g = torch.Generator().manual_seed(seed)
    t = lo + torch.rand(count, generator=g, dtype=F64) * (hi - lo)
    return torch.cat((torch.tensor([lo], dtype=F64), t)).to(spline.dtype)


def assert_close(a, b, tol=TOL, what=""):
    a, b = a.detach(), b.detach()
    scale = 1.0 + float(a.abs().max())
    err = float((a - b).abs().max())
    assert err <= tol * scale, f"{what}: max difference {err:.3g} > {tol:g} · {scale:.3g}"


def evaluate_all(spline, t):
    with torch.no_grad():
        return spline.evaluate(t, 3), spline.jacobians(t, 2)


def compare(kind, ref, out, keep=None, tol=TOL, exact=False, shift=0):
    """ref/out: (evaluation, jacobians) pairs; keep: a boolean mask of ref's queries present in out."""
    (e_ref, j_ref), (e_out, j_out) = ref, out
    batch_nd = j_ref.start_index.ndim - 1
    for name in FIELDS:
        a, b = getattr(e_ref, name), getattr(e_out, name)
        if keep is not None:
            a = a[(slice(None),) * batch_nd + (keep,)]
        if exact:
            assert torch.equal(a, b), name
        else:
            assert_close(a, b, tol, name)
    start = j_ref.start_index if keep is None else j_ref.start_index[..., keep]
    assert torch.equal(j_out.start_index, start - shift)
    for name in JACOBIAN_FIELDS:
        a, b = getattr(j_ref, name), getattr(j_out, name)
        if keep is not None:
            a = a[(slice(None),) * batch_nd + (keep,)]
        if exact:
            assert torch.equal(a, b), f"jacobian {name}"
        else:
            assert_close(a, b, tol, f"jacobian {name}")


def fresh_copy(kind, spline):
    """A spline constructed from the current knots and time grid (the oracle for 'it is just a spline')."""
    with torch.no_grad():
        knots = tuple(x.clone() for x in knot_tensors(spline))
    return make_spline(kind, *knots, order=spline.order, dt=spline.dt, t0=spline.t0)


def with_pending_step(spline, seed):
    """A trainable spline after an optimizer-like step: δ ≠ 0, so the methods must fold it in."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in spline.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return spline


# ---- 1. the overlap is unchanged -------------------------------------------------------------------
# Orders 2..6 × two of the three batch shapes each (a different one left out per order): every kind
# sees every order and every batch shape, in 10 items per kind.
ORDER_BATCHES = [(order, batch) for order in range(2, 7) for i, batch in enumerate(BATCHES) if i != order % 3]


@pytest.mark.parametrize("order, batch", ORDER_BATCHES, ids=[f"{o}-{b}" for o, b in ORDER_BATCHES])
@pytest.mark.parametrize("kind", KINDS)
def test_extend_append_pop_leave_the_overlap_unchanged(kind, order, batch):
    """extend_to (extrapolate) → append_knots → pop_front(2), each compared with the spline before it
    on the times both cover; non-trainable and trainable with a pending step. After each change the
    spline equals one freshly constructed from its knots (bit-identical: same sizes, same arithmetic)."""
    for trainable in (False, True):
        s = random_spline(kind, order=order, num_knots=order + 3, batch=batch, trainable=trainable, seed=order)
        if trainable:
            with_pending_step(s, seed=order)
        t_old = overlap_times(s, s.t0, s.t_max, seed=order)
        ref = evaluate_all(s, t_old)
        N, t_max = s.num_knots, s.t_max

        assert s.extend_to(t_max + 2.5 * s.dt, fill="extrapolate") == 3
        assert s.num_knots == N + 3 and s.t_max == pytest.approx(t_max + 3 * s.dt, abs=1e-12)
        compare(kind, ref, evaluate_all(s, t_old), exact=(kind == "rd" and not trainable))

        extra = knot_slice(kind, random_walk_knots(kind, 2, batch, F64, torch.Generator().manual_seed(7)), 0, 2)
        assert s.append_knots(as_knots(extra)) == 2
        compare(kind, ref, evaluate_all(s, t_old), exact=(kind == "rd" and not trainable))
        t_new = overlap_times(s, s.t0, s.t_max, seed=order + 1)
        compare(kind, evaluate_all(fresh_copy(kind, s), t_new), evaluate_all(s, t_new), exact=True)

        assert s.pop_front(2) == 2
        keep = t_old >= s.t0
        compare(kind, ref, evaluate_all(s, t_old[keep]), keep=keep, shift=2)
        t_new = overlap_times(s, s.t0, s.t_max, seed=order + 2)
        compare(kind, evaluate_all(fresh_copy(kind, s), t_new), evaluate_all(s, t_new), exact=True)
        if trainable:  # the step was folded in and a zero step of the new size is in place
            for p in s.parameters():
                assert p.shape[-2] == s.num_knots and not p.any()


@pytest.mark.parametrize("kind", KINDS)
def test_window_matches_one_long_spline(kind):
    """A window that grows by append_knots and extend_to and shrinks by pop_front in steps of 1..3 is, at
    every stage, the long spline of all the knots restricted to [t0, t_max]; t0 is recomputed as
    t0_initial + dropped·dt (no accumulated rounding), and the grouping of the pops does not matter."""
    order, dt, t0 = 4, 0.1, -1.3
    g = torch.Generator().manual_seed(3)
    knots = random_walk_knots(kind, 40, (2,), F64, g, step=0.4)
    full = make_spline(kind, *knots, order=order, dt=dt, t0=t0)
    window = make_spline(kind, *knot_slice(kind, knots, 0, order + 1), order=order, dt=dt, t0=t0, trainable=True)
    end, dropped = order + 1, 0
    for pops in (1, 2, 3, 1, 2, 3, 2):
        window.append_knots(as_knots(knot_slice(kind, knots, end, end + 4)))
        end += 4
        window.pop_front(pops)
        dropped += pops
        assert window.t0 == t0 + dropped * dt
        assert window.num_knots == end - dropped
        assert window.t_max == pytest.approx(full.t0 + (end - order + 1) * dt, abs=1e-12)
        if kind == "so3xr3":
            for part in (window.rotation, window.position):
                assert (part.t0, part.t_max, part.num_knots) == (window.t0, window.t_max, window.num_knots)
        t = overlap_times(window, window.t0, window.t_max, seed=dropped)
        ref = evaluate_all(full, t)
        compare(kind, ref, evaluate_all(window, t), tol=WINDOW_TOL, shift=dropped)
    # extend_to with "last" beyond the known knots: the known part of the curve is still the long one.
    t = overlap_times(window, window.t0, window.t_max, seed=99)
    before = evaluate_all(window, t)
    added = window.extend_to(window.t_max + 0.35)
    assert added == 4 and window.t0 == t0 + dropped * dt
    compare(kind, before, evaluate_all(window, t))

    a = make_spline(kind, *knots, order=order, dt=dt, t0=t0)
    b = make_spline(kind, *knots, order=order, dt=dt, t0=t0)
    for count in (1, 2, 3, 4):
        a.pop_front(count)
    b.pop_front(10)
    assert a.t0 == b.t0 == t0 + 10 * dt


# ---- 2. the fill rules -----------------------------------------------------------------------------
def test_extrapolate_continues_a_straight_line_exactly():
    """Collinear, equally spaced control points: the spline moves at constant velocity, and extrapolating
    adds the next points of the same line, so the extended curve is that line to rounding."""
    a = torch.tensor([[0.3, -1.0, 2.0], [1.0, 0.5, -0.2]], dtype=F64)  # (B=2, d=3)
    b = torch.tensor([[0.2, 0.1, -0.05], [-0.3, 0.0, 0.4]], dtype=F64)
    n = torch.arange(7, dtype=F64)[:, None]
    s = ts.RdSpline(a[:, None] + n * b[:, None], order=5, dt=0.25, t0=1.0, trainable=False)
    assert s.extend_to(s.t_max + 1.0, fill="extrapolate") == 4
    n = torch.arange(11, dtype=F64)[:, None]
    assert_close(s.knots, a[:, None] + n * b[:, None], 1e-15)
    t = torch.linspace(s.t0, s.t_max, 101, dtype=F64)
    out = s.evaluate(t, 3)
    assert_close(out.velocity, (b / s.dt)[:, None].expand_as(out.velocity), 1e-14)
    assert float(out.acceleration.abs().max()) < 1e-12 and float(out.jerk.abs().max()) < 1e-10
    # the line itself: p(t) = a + b ((t - t0)/dt + (k - 2)/2) for uniform B-splines of order k
    line = a[:, None] + b[:, None] * ((t - s.t0) / s.dt + (s.order - 2) / 2)[:, None]
    assert_close(out.value, line, 1e-14)


@pytest.mark.parametrize("kind", LIE_KINDS)
def test_extrapolate_continues_a_constant_velocity_motion_exactly(kind):
    """Knots X_n = X_0 Exp(n ξ) (a constant-rate rotation, a screw motion; SO3xR3 also a straight line):
    the body velocity is ξ/dt everywhere, and stays so on the extrapolated knots, which are X_0 Exp(n ξ)."""
    dt, N = 0.2, 6
    n = torch.arange(N + 4, dtype=F64)
    step = torch.tensor([0.1, -0.3, 0.2], dtype=F64)  # SO3xR3: the position knots' step
    if kind == "se2":
        xi = torch.tensor([0.3, -0.2, 0.4], dtype=F64)
        X0 = ts.se2.exp(torch.tensor([1.0, 2.0, -2.0], dtype=F64))
        truth = [X0 @ ts.se2.exp(n[:, None] * xi)]
    elif kind == "so2":
        xi, X0 = torch.tensor([0.4], dtype=F64), ts.so2.exp(torch.tensor([-2.0], dtype=F64))
        truth = [X0 @ ts.so2.exp(n[:, None] * xi)]
    elif kind == "se3":
        xi = torch.tensor([0.3, -0.2, 0.1, 0.4, -0.5, 0.2], dtype=F64)
        X0 = ts.se3.exp(torch.tensor([1.0, 2.0, 3.0, 0.5, 0.4, -2.0], dtype=F64))
        truth = [X0 @ ts.se3.exp(n[:, None] * xi)]
    else:
        xi, X0 = torch.tensor([0.4, -0.5, 0.2], dtype=F64), ts.so3.exp(torch.tensor([0.5, 0.4, -2.0], dtype=F64))
        truth = [X0 @ ts.so3.exp(n[:, None] * xi)]
        if kind == "so3xr3":
            truth.append(torch.tensor([1.0, 2.0, 3.0], dtype=F64) + n[:, None] * step)
    s = make_spline(kind, *(x[:N] for x in truth), order=4, dt=dt, t0=0.0)
    assert s.extend_to(s.t_max + 4 * dt, fill="extrapolate") == 4
    for got, expected in zip(knot_tensors(s), truth):
        assert_close(got, expected, 1e-14)
    out = s.evaluate(torch.linspace(s.t0, s.t_max, 60, dtype=F64), 2)
    velocity = xi / dt
    if kind == "so3xr3":
        velocity = torch.cat((step / dt, velocity))
    assert_close(out.velocity, velocity.expand_as(out.velocity), 1e-13)
    assert float(out.acceleration.abs().max()) < 1e-12


@pytest.mark.parametrize("kind", KINDS)
def test_fill_last_repeats_the_last_knot(kind):
    """fill="last": the new knots are copies of X_{N-1}, and once k of them are in place the last
    segment is at rest there."""
    s = random_spline(kind, order=4, num_knots=6, batch=(2,))
    last = tuple(x[(..., slice(-1, None)) + (slice(None),) * nd] for x, nd in zip(knot_tensors(s), trailing(kind)))
    assert s.extend_to(s.t_max + 4 * s.dt) == 4
    for got, expected in zip(knot_slice(kind, knot_tensors(s), 6, 10), last):
        assert torch.equal(got, expected.expand_as(got))
    out = s.evaluate(torch.linspace(s.t_max - s.dt, s.t_max, 5, dtype=F64), 2)
    assert float(out.velocity.abs().max()) < 1e-12 and float(out.acceleration.abs().max()) < 1e-12


def test_extend_to_counts_whole_segments():
    """extend_to adds ceil((t - t_max)/dt) knots, treating rounding at t_max as inside (a time meant to
    be t_max + 3 dt adds 3, not 4), and t becomes a valid query time; earlier times are no-ops."""
    s = random_spline("so3", order=4, num_knots=6, dt=0.1, t0=-1.3)
    t_max = s.t_max
    assert s.extend_to(t_max) == 0 and s.extend_to(s.t0 - 5.0) == 0 and s.extend_to(torch.tensor(t_max, dtype=F64)) == 0
    assert s.extend_to(t_max + 3 * 0.1) == 3
    assert s.extend_to(s.t_max + 1e-9) == 1
    t = s.t_max + 0.25
    assert s.extend_to(t) == 3
    s.evaluate(torch.tensor([t], dtype=F64), 1)
    assert s.num_knots == 13


# ---- 3. parameters, optimizers, caches, serialization -------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_parameters_are_replaced_and_a_new_optimizer_trains(kind):
    """After extend_to the parameters are new zero tensors of the new size: the old optimizer no longer
    moves the spline, one built from spline.parameters() does (and fits the extended range)."""
    s = random_spline(kind, order=4, num_knots=7, trainable=True, seed=2)
    target = random_spline(kind, order=4, num_knots=10, seed=3)
    opt = torch.optim.Adam(s.parameters(), lr=0.05)

    def loss(t):
        e, f = s.evaluate(t, 0).value, target.evaluate(t, 0).value
        return (e - f).square().sum()

    loss(torch.linspace(s.t0, s.t_max, 30, dtype=F64)).backward()
    opt.step()
    old = list(s.parameters())
    assert s.extend_to(target.t_max, fill="extrapolate") == 3
    new = list(s.parameters())
    assert len(new) == len(old) and all(p is not q for p, q in zip(new, old))
    assert all(p.shape[-2] == 10 and not p.any() and p.requires_grad for p in new)
    with torch.no_grad():
        frozen = s.knots.clone()
    opt.step()  # the old optimizer still holds gradients and moments of the old parameters
    with torch.no_grad():
        assert torch.equal(s.knots, frozen)

    t = torch.linspace(s.t0, s.t_max, 60, dtype=F64)
    opt = torch.optim.Adam(s.parameters(), lr=0.05)
    first = float(loss(t).detach())
    for _ in range(30):
        opt.zero_grad()
        value = loss(t)
        value.backward()
        opt.step()
    assert float(loss(t).detach()) < 0.5 * first


def test_frozen_delta_stays_frozen_and_no_op_keeps_the_parameter():
    s = random_spline("rd", order=3, num_knots=6, trainable=True)
    s.delta.requires_grad_(False)
    before = s.delta
    assert s.extend_to(s.t_max) == 0 and s.pop_front(0) == 0
    assert s.append_knots(torch.zeros(0, 3, dtype=F64)) == 0
    assert s.delta is before  # nothing was replaced: an optimizer stays valid
    s.extend_to(s.t_max + 1.0)
    assert s.delta is not before and not s.delta.requires_grad


@pytest.mark.parametrize("kind", ("rd", "so3"))
def test_cached_knots_and_tables_follow_the_new_storage(kind):
    """Under no_grad the knots and (Lie) per-knot tables are cached; after append/pop they are those
    of the new knots, not stale (checked against a freshly constructed spline on the new range)."""
    s = random_spline(kind, order=4, num_knots=6, trainable=True)
    with torch.no_grad():
        s.knots, s.evaluate(torch.linspace(s.t0, s.t_max, 5, dtype=F64), 1)  # fill the caches
        s.extend_to(s.t_max + 0.5, fill="extrapolate")
        s.pop_front(1)
        assert s.knots.shape[-1 - len(s.kind.value_shape)] == s.num_knots == 6
        t = torch.linspace(s.t0, s.t_max, 20, dtype=F64)
        assert torch.equal(s.evaluate(t, 2).acceleration, fresh_copy(kind, s).evaluate(t, 2).acceleration)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("trainable", (False, True))
def test_state_dict_round_trips_the_time_grid_after_pop_and_extend(kind, trainable):
    """The grid (t0, N) is saved with the knots: loading after pop_front/extend_to gives the same
    trajectory, also into a spline built with another number of knots and another t0."""
    s = random_spline(kind, order=4, num_knots=8, trainable=trainable, seed=5, dt=0.1, t0=0.0)
    if trainable:
        s = with_pending_step(s, seed=6)
    s.extend_to(s.t_max + 0.07, fill="extrapolate")
    s.pop_front(3)
    state = s.state_dict()
    for num_knots, t0 in ((s.num_knots, s.t0), (8, 0.0), (11, -4.0)):  # same size; the original; other
        fresh = random_spline(kind, order=4, num_knots=num_knots, t0=t0, dt=0.1, trainable=trainable, seed=9)
        fresh.load_state_dict(state)
        assert (fresh.t0, fresh.t_max, fresh.num_knots) == (s.t0, s.t_max, s.num_knots)
        t = overlap_times(s, s.t0, s.t_max)
        compare(kind, evaluate_all(s, t), evaluate_all(fresh, t), exact=True)
        if trainable:  # the optimizer sees the saved step, in a parameter of the saved size
            for p, q in zip(s.parameters(), fresh.parameters()):
                assert torch.equal(p, q)


@pytest.mark.parametrize("kind", KINDS)
def test_state_dict_without_a_time_grid_still_loads(kind):
    """Checkpoints saved before the grid was part of the state keep the receiving spline's grid."""
    s = random_spline(kind, order=4, num_knots=8, trainable=True, seed=5)
    old = {k: v for k, v in s.state_dict().items() if not k.endswith("_extra_state")}
    fresh = random_spline(kind, order=4, num_knots=8, trainable=True, seed=9)
    fresh.load_state_dict(old)  # strict: no missing-key error for the grid
    t = overlap_times(s, s.t0, s.t_max)
    compare(kind, evaluate_all(s, t), evaluate_all(fresh, t), exact=True)
    with pytest.raises(ValueError, match="not a saved time grid"):
        fresh.load_state_dict({**s.state_dict(), "_extra_state": {"grid": {"dt": 0.1}}})


@pytest.mark.parametrize("kind", ("se3", "so3xr3", "rd"))
def test_float32_batched(kind):
    s = random_spline(kind, order=5, num_knots=8, batch=(2, 3), dtype=torch.float32, trainable=True, seed=4)
    t = overlap_times(s, s.t0, s.t_max)
    ref = evaluate_all(s, t)
    s.extend_to(s.t_max + 1.0, fill="extrapolate")
    s.pop_front(3)
    keep = t >= s.t0
    compare(kind, ref, evaluate_all(s, t[keep]), keep=keep, tol=2e-6, shift=3)
    assert all(p.dtype == torch.float32 and p.shape[:2] == (2, 3) for p in s.parameters())
    assert all(b.dtype == torch.float32 for b in s.buffers())


# ---- 4. errors -------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_pop_front_errors(kind):
    s = random_spline(kind, order=4, num_knots=6)
    with pytest.raises(ValueError, match="would leave 3 knots.*order 4 needs at least 4"):
        s.pop_front(3)
    for bad in (-1, 1.0, True, "1"):
        with pytest.raises(ValueError, match="count must be an integer"):
            s.pop_front(bad)
    assert s.num_knots == 6 and s.t0 == -1.3
    assert s.pop_front(2) == 2 and s.num_knots == 4


@pytest.mark.parametrize("kind", KINDS)
def test_extend_to_errors(kind):
    s = random_spline(kind, order=4, num_knots=6)
    with pytest.raises(ValueError, match="fill must be one of"):
        s.extend_to(s.t_max + 1, fill="zero")
    with pytest.raises(ValueError, match="t must be finite"):
        s.extend_to(float("inf"))
    with pytest.raises(TypeError, match="t must be a real number"):
        s.extend_to("2.0")
    assert s.num_knots == 6


@pytest.mark.parametrize("kind", ("rd", "so3", "se3", "se2", "so2"))  # SO3xR3: the test after this one
def test_append_knots_validates_like_the_constructor(kind):
    s = random_spline(kind, order=4, num_knots=6, batch=(2,))
    (good,) = knot_slice(kind, random_walk_knots(kind, 2, (2,), F64), 0, 2)
    cases = [
        (good[0], ValueError, "batch shape"),
        (good.unsqueeze(0), ValueError, "batch shape"),
        (good.float(), TypeError, "same dtype"),
        (good.long(), TypeError, "float32 or float64"),
        (good.tolist(), TypeError, "torch.Tensor"),
        (torch.full_like(good, float("nan")), ValueError, "non-finite"),
        (good.clone().requires_grad_(), ValueError, "must not require grad"),
    ]
    if kind == "rd":
        cases.append((good[..., :2], ValueError, "shape"))
    else:
        cases.append((2.0 * good, ValueError, "not rotation matrices|not SE\\([23]\\)"))
        cases.append((good[..., :-1, :-1] if kind in ("se3", "se2") else good[..., :-1, :], ValueError, "shape"))
    for bad, error, message in cases:
        with pytest.raises(error, match=message):
            s.append_knots(bad)
    assert s.num_knots == 6
    assert s.append_knots(good) == 2


def test_so3xr3_append_validates_both_parts_before_changing_either():
    s = random_spline("so3xr3", order=4, num_knots=6)
    R, p = random_walk_knots("so3xr3", 3, (), F64)
    with pytest.raises(ValueError, match="same number of knots"):
        s.append_knots((R, p[:2]))
    with pytest.raises(ValueError, match="positions contains non-finite"):
        s.append_knots((R, torch.full_like(p, float("nan"))))
    with pytest.raises(ValueError, match="rotations are not rotation matrices"):
        s.append_knots((2 * R, p))
    with pytest.raises(ValueError, match="a sequence of 3"):
        s.append_knots((R, p, p))
    assert s.rotation.num_knots == s.position.num_knots == 6
    assert s.append_knots((R, p)) == 3
    assert s.rotation.num_knots == s.position.num_knots == s.num_knots == 9
    # The same knots as 4×4 matrices [[R, p], [0, 1]] (the layout of s.knots) append alike.
    T = ts.se3.from_rotation_translation(R, p)
    assert s.append_knots(T) == 3
    torch.testing.assert_close(s.knots[-3:], T, rtol=0, atol=0)
    assert s.grid.num_knots == 12 and s.rotation.grid is s.grid is s.position.grid


@pytest.mark.parametrize("kind", KINDS)
def test_knots_with_a_graph_are_refused(kind):
    """Knots that require grad (a network's output) are used as given; resizing them in place would cut
    the graph, so every method refuses — even when it would have been a no-op."""
    knots = random_walk_knots(kind, 6, (), F64)
    leaf = torch.zeros(3, dtype=F64, requires_grad=True)
    if kind == "rd":
        knots = (knots[0] + leaf,)
    elif kind == "so3":
        knots = (ts.so3.exp(leaf) @ knots[0],)
    elif kind == "se3":
        knots = (ts.se3.exp(torch.cat((leaf, leaf))) @ knots[0],)
    elif kind == "se2":
        knots = (ts.se2.exp(leaf) @ knots[0],)
    elif kind == "so2":
        knots = (ts.so2.exp(leaf[:1]) @ knots[0],)
    else:
        knots = (ts.so3.exp(leaf) @ knots[0], knots[1] + leaf)
    s = make_spline(kind, *knots, order=4, trainable=None)
    for call in (
        lambda: s.extend_to(s.t_max),
        lambda: s.extend_to(s.t_max + 1),
        lambda: s.pop_front(1),
        lambda: s.append_knots(as_knots([x.detach() for x in knot_slice(kind, knots, 0, 1)])),
    ):
        with pytest.raises(ValueError, match="require grad.*cannot be resized in place"):
            call()
