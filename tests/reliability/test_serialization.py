"""Serialization round trips of every module (part 4 of the Reliability issue).

Modules: the six spline kinds, trainable and not, batch shapes () and (2, 3), in the states
"fresh" (δ = 0 or not trainable), "pending" (a nonzero tangent step δ, not folded in), "retracted"
(after ``retract_()``) and "popped" (after ``extend_to`` + ``pop_front``: new size, t0 advanced);
and ``ts.SplineLayer``. (``kinematics.JointSpaceTrajectory`` is covered in
``test_kinematics_reliability.py``, the one module that imports pytorch-kinematics.)

Paths, each required to reproduce every output bit for bit (``torch.equal``): value, velocity,
acceleration and jerk, with grad mode off and on, the Jacobian blocks, and the knots:

- ``torch.save(module)`` / ``torch.load(weights_only=False)``;
- ``torch.save(module)`` / ``torch.load(weights_only=True)`` inside
  ``torch.serialization.safe_globals`` with the torchspline classes allowlisted (without the
  allowlist torch refuses custom classes: checked to raise ``pickle.UnpicklingError``);
- ``state_dict`` → ``torch.save`` → ``torch.load(weights_only=True)`` → ``load_state_dict`` into a
  freshly constructed module (other knot values, same shapes; t0 passed explicitly, it is not part
  of the state_dict — documented in ``pop_front``);
- ``pickle.dumps`` / ``pickle.loads``; ``copy.deepcopy``.

After each reload the same in-place step is applied to the original and the copy (as an optimizer
would) and they must still agree bit for bit, and again after ``retract_()`` on both: the knot
caches of the reloaded module must not serve stale values.
"""

from __future__ import annotations

import copy
import io
import pickle

import pytest
import torch

import torchspline as ts

from ..conftest import KINDS, random_walk_knots
from ..conftest import SPLINE_CLASSES as CLASSES

F64 = torch.float64
SAFE_GLOBALS = ts.safe_globals()
ORDER, DT, T0 = 4, 0.4, -0.3


def _knots(kind, batch, seed):
    return random_walk_knots(kind, 9, batch, F64, torch.Generator().manual_seed(seed), step=0.7)


def _make(kind, trainable, batch, state, dtype=F64):
    spline = CLASSES[kind](*(k.to(dtype) for k in _knots(kind, batch, 0)), order=ORDER, dt=DT, t0=T0, trainable=trainable)
    if trainable and state != "fresh":
        with torch.no_grad():
            g = torch.Generator().manual_seed(1)
            for p in spline.parameters():
                p.copy_(0.05 * torch.randn(p.shape, generator=g, dtype=F64))
    if state == "retracted":
        spline.retract_()
    if state == "popped":
        spline.extend_to(spline.t_max + 0.9, fill="extrapolate")
        spline.pop_front(2)
        if trainable:  # a new pending step on the resized parameter
            with torch.no_grad():
                for p in spline.parameters():
                    p.add_(0.01)
    with torch.no_grad():
        spline.evaluate(_times(spline), 2)  # populate the knot and table caches before saving
    return spline


def _times(spline):
    f = torch.tensor([0.0, 0.07, 0.31, 0.5, 0.64, 0.93, 1.0], dtype=F64)
    return (spline.t0 + f * (spline.t_max - spline.t0)).clamp(spline.t0, spline.t_max).to(spline.dtype)


def _outputs(spline) -> list[tuple[str, torch.Tensor]]:
    t = _times(spline)
    out = []
    with torch.no_grad():
        e = spline.evaluate(t, 3)
        J = spline.jacobians(t, 2)
    e_grad = spline.evaluate(t, 3)  # grad mode: the analytic Function path for trainable splines
    for name in ("value", "velocity", "acceleration", "jerk"):
        out.append((f"no_grad {name}", getattr(e, name)))
        out.append((f"grad {name}", getattr(e_grad, name).detach()))
    for name in ("start_index", "value", "velocity", "acceleration"):
        out.append((f"jacobians.{name}", getattr(J, name)))
    with torch.no_grad():
        out.append(("knots", spline.knots.clone()))
    return out


def _assert_identical(a, b, what):
    assert type(a) is type(b)
    assert (a.t0, a.dt, a.order, a.num_knots, a.batch_shape, a.dtype, a.t_max) == (
        b.t0,
        b.dt,
        b.order,
        b.num_knots,
        b.batch_shape,
        b.dtype,
        b.t_max,
    ), f"{what}: spline metadata differs"
    pa, pb = dict(a.named_parameters()), dict(b.named_parameters())
    assert pa.keys() == pb.keys(), f"{what}: parameters {list(pa)} vs {list(pb)}"
    for name in pa:
        assert pa[name].requires_grad == pb[name].requires_grad
        assert torch.equal(pa[name], pb[name]), f"{what}: parameter {name} differs"
    for (name, x), (_, y) in zip(_outputs(a), _outputs(b)):
        assert x.shape == y.shape and x.dtype == y.dtype, f"{what}: {name} {tuple(x.shape)} vs {tuple(y.shape)}"
        assert torch.equal(x, y), f"{what}: {name} not bit-identical (max diff {float((x - y).abs().max()):.3g})"


def _step(spline):
    """The same in-place update an optimizer would make (δ ← δ + step), or none if not trainable."""
    with torch.no_grad():
        for p in spline.parameters():
            p.add_(0.003 * torch.arange(p.numel(), dtype=p.dtype).reshape(p.shape).cos())


def _torch_save_load(module, weights_only):
    buf = io.BytesIO()
    torch.save(module, buf)
    buf.seek(0)
    if weights_only:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            return torch.load(buf, weights_only=True)
    return torch.load(buf, weights_only=False)


def _state_dict_round_trip(spline, kind, trainable, batch):
    buf = io.BytesIO()
    torch.save(spline.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    # A fresh module of the same shapes with other knot values, and the saved t0 (not in the state_dict).
    knots = random_walk_knots(kind, spline.num_knots, batch, F64, torch.Generator().manual_seed(5), step=0.7)
    fresh = CLASSES[kind](*(k.to(spline.dtype) for k in knots), order=ORDER, dt=DT, t0=spline.t0, trainable=trainable)
    with torch.no_grad():  # caches filled from the old knots must not survive load_state_dict
        fresh.evaluate(_times(fresh), 2)
        fresh.jacobians(_times(fresh), 2)
    fresh.load_state_dict(state)
    return fresh


ROUND_TRIPS = {
    "torch.save/load(weights_only=False)": lambda s, *a: _torch_save_load(s, False),
    "torch.save/load(weights_only=True, safe_globals)": lambda s, *a: _torch_save_load(s, True),
    "state_dict -> torch.load(weights_only=True) -> load_state_dict": lambda s, kind, tr, b: _state_dict_round_trip(
        s, kind, tr, b
    ),
    "pickle": lambda s, *a: pickle.loads(pickle.dumps(s)),
    "copy.deepcopy": lambda s, *a: copy.deepcopy(s),
}
STATES = ("fresh", "pending", "retracted", "popped")
BATCHES = ((), (2, 3))
# Every kind in every state (trainable: all four; fixed: fresh and popped), each in one batch shape,
# alternating so that every kind sees both shapes and every (trainable, state, shape) occurs for
# half of the kinds; "pending" (a step not folded in) in both shapes for every kind.
PARAMS = [
    (k, tr, b, st)
    for i, k in enumerate(KINDS)
    for tr in (False, True)
    for j, st in enumerate(STATES)
    if tr or st in ("fresh", "popped")
    for b in (BATCHES if tr and st == "pending" else (BATCHES[(i + j + tr) % 2],))
]


@pytest.mark.parametrize("path", list(ROUND_TRIPS))
@pytest.mark.parametrize(
    "kind, trainable, batch, state", PARAMS, ids=[f"{k}-{'trainable' if t else 'fixed'}-{b}-{s}" for k, t, b, s in PARAMS]
)
def test_round_trip_is_bit_identical(kind, trainable, batch, state, path):
    spline = _make(kind, trainable, batch, state)
    loaded = ROUND_TRIPS[path](spline, kind, trainable, batch)
    assert loaded is not spline
    _assert_identical(spline, loaded, f"{path}, {state}")
    # The copy is independent: a step on it does not reach the original, and the same step on
    # both gives the same curve again (no stale cache on either side).
    if trainable:
        before = _outputs(spline)
        _step(loaded)
        for (name, x), (_, y) in zip(before, _outputs(spline)):
            assert torch.equal(x, y), f"{path}: a step on the copy changed the original's {name}"
        _step(spline)
        _assert_identical(spline, loaded, f"{path}, {state}, after one step on both")
    spline.retract_()
    loaded.retract_()
    _assert_identical(spline, loaded, f"{path}, {state}, after retract_() on both")


@pytest.mark.parametrize("kind", KINDS)
def test_float32_round_trip(kind):
    spline = _make(kind, True, (2,), "pending", dtype=torch.float32)
    for path, fn in ROUND_TRIPS.items():
        _assert_identical(spline, fn(spline, kind, True, (2,)), f"float32, {path}")


@pytest.mark.parametrize("kind", KINDS)
def test_weights_only_load_of_a_whole_module_needs_the_allowlist(kind):
    """torch ≥ 2.6 refuses unknown classes with weights_only=True (the default of torch.load):
    a whole spline module loads only inside ``torch.serialization.safe_globals`` listing the spline
    classes and the helpers listed by ``ts.safe_globals()``; a state_dict needs nothing (its time
    grid is a dict of plain numbers)."""
    spline = _make(kind, True, (), "pending")
    buf = io.BytesIO()
    torch.save(spline, buf)
    buf.seek(0)
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        torch.load(buf, weights_only=True)
    buf = io.BytesIO()
    torch.save(spline.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    assert all(
        isinstance(v, torch.Tensor) or k.endswith("_extra_state") and isinstance(v["grid"]["dt"], float) for k, v in state.items()
    )


def test_checkpoint_file_on_disk(tmp_path):
    """A training-style checkpoint (state_dict + optimizer state) on disk, loaded with the default
    weights_only=True, resumes bit-identically: same curve and the same next Adam step."""
    spline = _make("so3xr3", True, (2,), "pending")
    opt = torch.optim.Adam(spline.parameters(), lr=1e-2)
    t = _times(spline)

    def step(s, o):
        o.zero_grad()
        out = s.evaluate(t, 2)
        (out.velocity.square().sum() + out.value[..., :3, 3].sum()).backward()
        o.step()

    step(spline, opt)
    path = tmp_path / "checkpoint.pt"
    torch.save({"spline": spline.state_dict(), "optimizer": opt.state_dict(), "t0": spline.t0}, path)
    ckpt = torch.load(path)  # weights_only=True is the default
    resumed = _state_dict_round_trip(spline, "so3xr3", True, (2,))
    resumed.load_state_dict(ckpt["spline"])
    opt2 = torch.optim.Adam(resumed.parameters(), lr=1e-2)
    opt2.load_state_dict(ckpt["optimizer"])
    _assert_identical(spline, resumed, "checkpoint")
    step(spline, opt)
    step(resumed, opt2)
    _assert_identical(spline, resumed, "checkpoint, after one more Adam step on both")


@pytest.mark.parametrize("group", KINDS)
def test_spline_layer_round_trips(group):
    layer = ts.SplineLayer(group, num_knots=7, order=4, dt=0.3, t0=0.1, dim=2 if group == "rd" else None)
    g = torch.Generator().manual_seed(0)
    tangents = 0.4 * torch.randn(2, 7, layer.tangent_dim, generator=g, dtype=F64)
    t = torch.linspace(layer.t0, layer.t_max, 9, dtype=F64)
    ref = layer(tangents, t, 3)
    assert layer.state_dict() == {}  # no parameters or buffers: its configuration is the constructor's
    for name, fn in ROUND_TRIPS.items():
        if name.startswith("state_dict"):
            copy_ = ts.SplineLayer(group, num_knots=7, order=4, dt=0.3, t0=0.1, dim=2 if group == "rd" else None)
            copy_.load_state_dict(torch.load(io.BytesIO(_saved(layer.state_dict())), weights_only=True))
        else:
            copy_ = fn(layer)
        assert (copy_.group, copy_.num_knots, copy_.order, copy_.dt, copy_.t0, copy_.tangent_dim) == (
            layer.group,
            layer.num_knots,
            layer.order,
            layer.dt,
            layer.t0,
            layer.tangent_dim,
        )
        out = copy_(tangents, t, 3)
        for field in ("value", "velocity", "acceleration", "jerk"):
            assert torch.equal(getattr(out, field), getattr(ref, field)), f"{name}: {field} differs"


def _saved(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def test_pickled_size_includes_the_knot_caches():
    """Documents a quirk (not a failure): a whole-module pickle carries the derived caches (the
    retracted knots and the per-segment tables) when the spline was evaluated before saving, so it
    is larger than the state it needs. The state_dict holds only base_knots and delta."""
    spline = CLASSES["so3"](*_knots("so3", (8,), 0), order=4, dt=DT, t0=T0, trainable=True)
    with torch.no_grad():
        spline.delta.add_(0.01)
    cold = len(pickle.dumps(spline))
    with torch.no_grad():
        spline.evaluate(_times(spline), 2)
    warm = len(pickle.dumps(spline))
    state = len(_saved(spline.state_dict()))
    print(f"\nSO3Spline (8, 9 knots): pickle {cold} B before evaluation, {warm} B after; state_dict {state} B")
    assert warm >= cold


# ---- load_state_dict runs the constructor's checks ------------------------------------------------
def _snapshot(spline):
    """Everything a load could change: the state and the curve."""
    with torch.no_grad():
        value = spline.evaluate(_times(spline), 1).value.clone()
    return {k: (v.clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v)) for k, v in spline.state_dict().items()}, value


def _assert_unchanged(spline, snapshot):
    state, value = snapshot
    now = spline.state_dict()
    assert now.keys() == state.keys()
    for k, v in state.items():
        assert torch.equal(now[k], v) if isinstance(v, torch.Tensor) else now[k] == v, f"{k} changed by a refused load"
    with torch.no_grad():
        assert torch.equal(spline.evaluate(_times(spline), 1).value, value)


def _bad_states(kind):
    """(what, state, message) for a trainable spline of ``kind`` (9 knots, batch ())."""
    spline = _make(kind, True, (), "fresh")
    good = spline.state_dict()
    knots = "rotation.base_knots" if kind == "so3xr3" else "base_knots"
    delta = "rotation.delta" if kind == "so3xr3" else "delta"
    out = []
    nan = good[knots].clone()
    nan[2].view(-1)[0] = float("nan")
    out.append(("a NaN knot", {**good, knots: nan}, rf"state_dict\['{knots}'\] contains non-finite values"))
    d = good[delta].clone()
    d[1, 0] = float("nan")
    out.append(("NaN in delta", {**good, delta: d}, rf"state_dict\['{delta}'\] contains non-finite values"))
    if kind in ("so3", "se3", "so3xr3"):  # a 1e300 rad step: Exp gives NaN knots (a 1e300 m one, R^d or
        d = good[delta].clone()  # an SO(2) angle give valid finite knots, which a constructor takes too)
        d[1, 3 if kind == "se3" else 0] = 1e300
        out.append(("1e300 in delta", {**good, delta: d}, r"the evaluated knots retract\(.*\) contains non-finite values"))
    d = torch.cat((good[delta], good[delta]), -1)
    width = d.shape[-1]
    out.append(
        ("delta of another shape", {**good, delta: d}, rf"state_dict\['{delta}'\] has shape \(9, {width}\), expected \(9, ")
    )
    short = good[knots][:7]
    out.append(("8 knots, a grid of 9", {**good, knots: short}, rf"state_dict\['{knots}'\] has shape \(7, .*expected \(9, "))
    grid = copy.deepcopy(good["_extra_state"])
    grid["grid"]["order"] = 1000
    out.append(("order 1000", {**good, "_extra_state": grid}, "order must be at most 32"))
    if kind != "rd":
        off = good[knots].clone()
        off[..., :2, :2] *= 1.5  # the rotation block scaled: not a rotation
        out.append(
            (
                "knots off the manifold",
                {**good, knots: off},
                rf"state_dict\['{knots}'\]( rotation blocks)? are not rotation matrices",
            )
        )
    if kind == "so3xr3":  # 10 rotation and 12 position knots
        other = _make(kind, True, (), "fresh")
        other.extend_to(other.t_max + 2.5 * DT)
        assert other.num_knots == 12
        mixed = {**good, "position.base_knots": other.position.base_knots, "position.delta": other.position.delta.detach()}
        out.append(
            (
                "9 rotation and 12 position knots",
                mixed,
                r"state_dict\['position.base_knots'\] has shape \(12, 3\), expected \(9, 3\)",
            )
        )
        out.append(
            (
                "parts with different grids",
                {**mixed, "position._extra_state": other.state_dict()["position._extra_state"]},
                r"state_dict\['position._extra_state'\] holds the time grid .*num_knots=12.*the parts share one grid",
            )
        )
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_load_state_dict_refuses_what_the_constructor_refuses(kind):
    """A checkpoint with a NaN knot, knots off the manifold, a NaN or overflowing step δ, parts or
    a grid that do not fit together loads nothing: ValueError, and the spline is as it was."""
    for what, state, message in _bad_states(kind):
        target = _make(kind, True, (), "pending")
        before = _snapshot(target)
        with pytest.raises(ValueError, match=rf"{type(target).__name__}.load_state_dict: .*{message}"):
            target.load_state_dict(state)
        _assert_unchanged(target, before)
        assert what  # (named for the failure report)


def test_a_byte_patched_checkpoint_is_refused(tmp_path):
    """One float of a saved SO(3) knot overwritten in the file (|RᵀR − I| = 1e20): the load raises."""
    import struct

    spline = _make("so3", True, (), "fresh")
    path = tmp_path / "ckpt.pt"
    torch.save(spline.state_dict(), path)
    raw = path.read_bytes()
    entry = struct.pack("<d", float(spline.base_knots[3, 1, 1]))
    assert raw.count(entry) == 1
    path.write_bytes(raw.replace(entry, struct.pack("<d", 1e10)))
    state = torch.load(path)
    target = _make("so3", True, (), "pending")
    before = _snapshot(target)
    with pytest.raises(ValueError, match=r"state_dict\['base_knots'\] are not rotation matrices: max \|RᵀR - I\| = 1e\+20"):
        target.load_state_dict(state)
    _assert_unchanged(target, before)


def test_load_state_dict_value_checks_follow_unchecked():
    """ts.unchecked() skips the value checks of a load (as of the constructor), not the shapes."""
    good = _make("so3", True, (), "fresh").state_dict()
    nan = good["base_knots"].clone()
    nan[0, 0, 0] = float("nan")
    target = _make("so3", True, (), "fresh")
    with ts.unchecked():
        target.load_state_dict({**good, "base_knots": nan})
        assert bool(target.base_knots.isnan().any())
        with pytest.raises(ValueError, match="has shape"):
            target.load_state_dict({**good, "base_knots": good["base_knots"][:7]})
