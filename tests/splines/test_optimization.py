"""Training splines with stock torch optimizers: fitting noisy data with Adam and LBFGS, knots that
stay on the manifold over 10⁴ steps, ``retract_()``, state_dict / pickle round trips, and where
the gradient goes.

Every spline here is trainable (tangent parameter ``delta``, knots = Exp(δ)·X̄) unless a test says
otherwise. Measured numbers quoted in docstrings are from float64 runs on the development machine;
``pytest -s tests/splines/test_optimization.py`` prints them.
"""

import copy
import pickle
import time

import pytest
import torch

import torchspline as ts

from ..conftest import KINDS, LIE_KINDS, SPLINE_CLASSES, interior_times, make_spline, random_walk_knots, tangent_difference

F64 = torch.float64
NAMES = ("value", "velocity", "acceleration", "jerk")
NOISE = 0.01  # rad (and m): RMS size of the measurement noise
# E|residual|² at the truth: NOISE² per rotation block and per translation block
NOISE_FLOOR = {"so3": NOISE**2, "se3": 2 * NOISE**2, "so3xr3": 2 * NOISE**2, "se2": 2 * NOISE**2, "so2": NOISE**2}


# ---- helpers ------------------------------------------------------------------------------------


def _unit_tangents(g, n, size, dim=3):
    e = torch.randn(n, dim, generator=g, dtype=F64)
    return size * e / e.norm(dim=-1, keepdim=True)


def _perturbed(kind, knots, g, size):
    """Every knot moved by exactly ``size`` (rad for the rotation, m for the translation) on the left."""
    n = knots[0].shape[-3]
    if kind == "so2":
        return (ts.so2.exp(_unit_tangents(g, n, size, 1)) @ knots[0],)
    if kind == "se2":
        xi = torch.cat((_unit_tangents(g, n, size, 2), _unit_tangents(g, n, size, 1)), dim=-1)
        return (ts.se2.exp(xi) @ knots[0],)
    if kind == "so3":
        return (ts.so3.exp(_unit_tangents(g, n, size)) @ knots[0],)
    if kind == "se3":
        xi = torch.cat((_unit_tangents(g, n, size), _unit_tangents(g, n, size)), dim=-1)
        return (ts.se3.exp(xi) @ knots[0],)
    R, p = knots
    return (ts.so3.exp(_unit_tangents(g, n, size)) @ R, p + _unit_tangents(g, n, size))


def _noisy(kind, value, g):
    """Measurements: the true value times Exp(noise) (SO3xR3: rotation times Exp, position plus noise),
    each rotation and translation block of the noise (3-D, or planar 1-D and 2-D) with RMS norm NOISE."""
    m = value.shape[-3]

    def noise(dim=3):
        return torch.randn(m, dim, generator=g, dtype=F64) * (NOISE / dim**0.5)

    if kind == "so2":
        return value @ ts.so2.exp(noise(1))
    if kind == "se2":
        return value @ ts.se2.exp(torch.cat((noise(2), noise(1)), dim=-1))
    if kind == "so3":
        return value @ ts.so3.exp(noise())
    if kind == "se3":
        return value @ ts.se3.exp(torch.cat((noise(), noise()), dim=-1))
    R, p = value[..., :3, :3], value[..., :3, 3]
    return ts.se3.from_rotation_translation(R @ ts.so3.exp(noise()), p + noise())


def _fit_loss(kind, spline, t, measured):
    """mean |tangent_difference(X_fit(t), X_meas)|² (SO3: |Log(R_fitᵀ R_meas)|²)."""
    residual = tangent_difference(kind, spline.evaluate(t, derivatives=0).value, measured)
    return (residual * residual).sum(-1).mean()


def _fitting_problem(kind, seed=0, num_knots=8, num_samples=150):
    """Ground truth, noisy samples, held-out times (midpoints between samples) with their true values,
    and knots perturbed by 0.3 (rad / m) from the truth as the starting point."""
    g = torch.Generator().manual_seed(seed)
    knots = random_walk_knots(kind, num_knots, generator=g)
    truth = make_spline(kind, *knots, order=4, dt=1.0, t0=0.0, trainable=False)
    t = torch.linspace(truth.t0, truth.t_max, num_samples, dtype=F64)
    measured = _noisy(kind, truth.evaluate(t, derivatives=0).value, g)
    t_held = (t[:-1] + t[1:]) / 2
    true_held = truth.evaluate(t_held, derivatives=0).value
    start = _perturbed(kind, knots, g, 0.3)
    return t, measured, t_held, true_held, start


def _orthonormality_error(R):
    eye = torch.eye(3, dtype=R.dtype)
    return float((R.transpose(-1, -2) @ R - eye).abs().max())


def _rotation_block(K):
    return K[..., :3, :3]


def _trainable(kind, seed, num_knots=7, order=4, dt=0.8, t0=-0.4):
    knots = random_walk_knots(kind, num_knots, generator=torch.Generator().manual_seed(seed))
    return make_spline(kind, *knots, order=order, dt=dt, t0=t0, trainable=True)


def _evaluation_loss(spline, t, weights):
    """A loss that touches every output of evaluate(t, 3): Σ_r <W_r, output_r>."""
    out = spline.evaluate(t, derivatives=3)
    return sum((getattr(out, n) * w).sum() for n, w in zip(NAMES, weights))


def _random_weights(spline, t, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        out = spline.evaluate(t, derivatives=3)
    return [torch.randn(getattr(out, n).shape, generator=g, dtype=F64) for n in NAMES]


def _train_a_few_steps(spline, seed):
    """Five Adam steps with a retract_() after the third, so both base_knots and delta have moved."""
    t = interior_times(spline, 12, torch.Generator().manual_seed(seed))
    weights = _random_weights(spline, t, seed)
    opt = torch.optim.Adam(spline.parameters(), lr=0.05)
    for step in range(5):
        opt.zero_grad()
        _evaluation_loss(spline, t, weights).backward()
        opt.step()
        if step == 2:
            spline.retract_()
    return spline


def _assert_evaluations_equal(a, b, t):
    out_a, out_b = a.evaluate(t, derivatives=3), b.evaluate(t, derivatives=3)
    for n in NAMES:
        assert torch.equal(getattr(out_a, n), getattr(out_b, n)), n


# ---- 1. Adam recovers the trajectory --------------------------------------------------------------


@pytest.mark.parametrize("retract", [False, True], ids=["no_retract", "retract_every_step"])
def test_adam_fit_recovers_so3_trajectory(retract):
    """Adam on the tangent parameter fits an SO3Spline (8 knots, order 4) to 150 samples of a ground
    truth with 0.01 rad noise, starting from every knot rotated by 0.3 rad.

    Loss mean |Log(R_fit(t)ᵀ R_meas)|²; 200 steps, lr 0.1 with cosine decay. The max held-out error
    |Log(R_fit(t) R_true(t)ᵀ)| at the 149 midpoints starts at 0.27 rad and ends at 0.0042 rad
    (0.0041 with retract_ after every step; seeds 0–3 give at most 0.0085, the least-squares optimum
    found by LBFGS 0.0045–0.0085): asserted < 0.02. The loss ends at the noise floor (≈1.0e-4)."""
    t, measured, t_held, true_held, start = _fitting_problem("so3")
    spline = ts.SO3Spline(*start, order=4, dt=1.0, t0=0.0)

    def held_out_error():
        with torch.no_grad():
            R = spline.evaluate(t_held, derivatives=0).value
        return float(ts.so3.log(R @ true_held.transpose(-1, -2)).norm(dim=-1).max())

    initial_error = held_out_error()
    assert initial_error > 0.2
    steps = 200
    opt = torch.optim.Adam(spline.parameters(), lr=0.1)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        opt.zero_grad()
        loss = _fit_loss("so3", spline, t, measured)
        loss.backward()
        opt.step()
        schedule.step()
        if retract:
            spline.retract_()
            assert not spline.delta.any()
    final_error = held_out_error()
    print(
        f"Adam SO3 fit (retract={retract}): held-out max angle error {initial_error:.3g} -> {final_error:.3g} rad, "
        f"loss {float(loss.detach()):.3g}"
    )
    assert final_error < 0.02
    assert float(loss.detach()) < 1.3 * NOISE_FLOOR["so3"]
    if not retract:  # the whole step lives in delta
        assert float(spline.delta.detach().norm(dim=-1).max()) > 0.2


# ---- 2. LBFGS converges ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", LIE_KINDS)
def test_lbfgs_fit_converges(kind):
    """torch.optim.LBFGS with strong-Wolfe line search on the same problem (SO3Spline, SE3Spline,
    SO3xR3Spline, SE2Spline and SO2Spline; SE(3)/SO3xR3/SE(2) with 0.01 noise and a 0.3 perturbation
    in both rotation and translation): one .step() call, max_iter 100, and a second .step() after
    retract_().

    The loss falls from 0.049 (SO3) / 0.66 (SE3) / 0.071 (SO3xR3) / 0.20 (SE2) / 0.035 (SO2) to the
    noise floor (measured 1.06e-4, 1.82e-4, 1.80e-4, 2.2e-4, 9.4e-5; E|noise|² = 1e-4 / 2e-4 / 2e-4 /
    2e-4 / 1e-4) in ≈250 evaluations (SO2, whose spline is linear in the knot angles: 33): asserted
    < 1.3 × floor. The held-out max |tangent_difference(fit, truth)| (SO3, SO2 in rad; SE3, SO3xR3
    the 6-vector, SE2 the 3-vector) is 0.0045 / 0.0090 / 0.0096 / 0.0049 / 0.0036: asserted < 0.02."""
    t, measured, t_held, true_held, start = _fitting_problem(kind)
    spline = make_spline(kind, *start, order=4, dt=1.0, t0=0.0, trainable=True)
    floor = NOISE_FLOOR[kind]
    with torch.no_grad():
        initial = float(_fit_loss(kind, spline, t, measured))
    assert initial > 100 * floor
    opt = torch.optim.LBFGS(
        spline.parameters(),
        lr=1.0,
        max_iter=100,
        history_size=20,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-15,
    )
    evaluations = 0

    def closure():
        nonlocal evaluations
        evaluations += 1
        opt.zero_grad()
        loss = _fit_loss(kind, spline, t, measured)
        loss.backward()
        return loss

    opt.step(closure)
    spline.retract_()
    opt.step(closure)
    with torch.no_grad():
        final = float(_fit_loss(kind, spline, t, measured))
        error = float(tangent_difference(kind, spline.evaluate(t_held, derivatives=0).value, true_held).norm(dim=-1).max())
    print(
        f"LBFGS {kind}: loss {initial:.3g} -> {final:.3g} (floor {floor:.1e}) in {evaluations} evaluations, "
        f"held-out error {error:.3g}"
    )
    assert final < 1.3 * floor
    assert error < 0.02


# ---- 3. knots stay on the manifold -----------------------------------------------------------------

# A tiny problem so that long runs stay cheap: N = 6 knots, M = 8 queries, order 4, float64. The
# targets cycle through 7 sets of random rotations, so the optimum keeps moving and the tangent step
# never settles to zero (the harshest case for drift). Loss: chordal Σ |R(t) - R_target|²_F.
DRIFT_KNOTS, DRIFT_QUERIES, DRIFT_TARGET_SETS = 6, 8, 7


def _drift_problem(kind):
    g = torch.Generator().manual_seed(42)
    knots = random_walk_knots(kind, DRIFT_KNOTS, generator=g)
    spline = make_spline(kind, *knots, order=4, dt=1.0, t0=0.0, trainable=True)
    t = torch.linspace(spline.t0, spline.t_max, DRIFT_QUERIES, dtype=F64)
    shape = (DRIFT_TARGET_SETS, DRIFT_QUERIES)
    targets = ts.so3.exp(torch.randn(*shape, 3, generator=g, dtype=F64))
    if kind == "se3":
        targets = ts.se3.from_rotation_translation(targets, 3 * torch.randn(*shape, 3, generator=g, dtype=F64))
    return spline, t, targets


def _run_drift(spline, t, targets, optimizer, steps, retract):
    """``steps`` optimizer steps (LBFGS: outer steps with max_iter=1). Returns (seconds per step,
    number of loss evaluations)."""
    params = list(spline.parameters())
    make = {
        "sgd": lambda: torch.optim.SGD(params, lr=0.02),
        "adam": lambda: torch.optim.Adam(params, lr=0.01),
        "lbfgs": lambda: torch.optim.LBFGS(params, lr=1.0, max_iter=1, history_size=10, line_search_fn="strong_wolfe"),
    }
    opt = make[optimizer]()
    evaluations = 0
    target = targets[0]

    def closure():
        nonlocal evaluations
        evaluations += 1
        opt.zero_grad()
        diff = spline.evaluate(t, derivatives=0).value - target
        loss = (diff * diff).sum()
        loss.backward()
        return loss

    begin = time.perf_counter()
    for step in range(steps):
        target = targets[step % len(targets)]
        if optimizer == "lbfgs":
            opt.step(closure)
        else:
            closure()
            opt.step()
        if retract:
            spline.retract_()
    return (time.perf_counter() - begin) / steps, evaluations


def _check_on_manifold(spline, initial, label, bound=1e-12):
    K = spline.knots.detach()
    assert torch.isfinite(K).all()
    R = _rotation_block(K)
    error = _orthonormality_error(R)
    det = torch.linalg.det(R)
    moved = float(ts.so3.log(R @ _rotation_block(initial).transpose(-1, -2)).norm(dim=-1).max())
    print(
        f"{label}: max|RᵀR - I| = {error:.2g}, det in [{float(det.min()):.17g}, {float(det.max()):.17g}], "
        f"knots moved up to {moved:.3g} rad"
    )
    assert error <= bound
    assert (det > 0).all()
    assert moved > 0.1  # the run really changed the knots
    return error


@pytest.mark.one_backend  # 2000 steps: the subject is retract_'s drift, the same code on both backends
def test_adam_retract_every_step_2000_steps_stays_on_so3():
    """The harshest drift case: 2000 Adam steps on the tiny SO(3) problem with retract_() after every
    step, so each step composes Exp(δ) into base_knots.

    Asserted: max|RᵀR - I| ≤ 1e-12 and det > 0 (the requirement), and the tighter ≤ 5e-15: measured
    4.4e-16 (2 ulps), while the same run with the projection in retract_ disabled (identity
    ``LieGroupKind.project``) drifts to 1.1e-14 (1.3e-14 after 4000 steps, 2.7e-14 after 10⁴) —
    still far below 1e-12, so only the tight bound catches a retract_ that forgets to project.
    ≈3.5–4.5 ms per step on the development machine (≈8 s, the bulk of this file; the other
    optimizers run fewer steps below)."""
    spline, t, targets = _drift_problem("so3")
    initial = spline.knots.detach().clone()
    seconds, _ = _run_drift(spline, t, targets, "adam", 2000, retract=True)
    print(f"adam retract 2000 steps: {seconds * 1e3:.2f} ms/step")
    assert not spline.delta.any()
    assert torch.equal(spline.knots, spline.base_knots)
    _check_on_manifold(spline, initial, "adam retract 2000", bound=5e-15)


@pytest.mark.parametrize(
    "optimizer, retract",
    # adam + retract_ is the 2000-step test above
    [("sgd", False), ("sgd", True), ("adam", False), ("lbfgs", False), ("lbfgs", True)],
    ids=["sgd-no_retract", "sgd-retract_every_step", "adam-no_retract", "lbfgs-no_retract", "lbfgs-retract_every_step"],
)
def test_optimizers_keep_so3_knots_on_manifold(optimizer, retract):
    """SGD, Adam and LBFGS (max_iter=1 and strong-Wolfe line search, so each outer step is ≥ 2 loss
    evaluations) on the tiny SO(3) problem for 300 steps each, with and without retract_() after every
    step: max|RᵀR - I| ≤ 1e-12 and det > 0 (measured ≤ 6.7e-16; LBFGS without retract_ reaches |δ| ≈ 95).

    Fewer steps because one step costs ≈2.7–3.3 ms (SGD, Adam) and ≈5.5–6 ms (LBFGS outer
    step, 2 evaluations) here; the long run is the Adam + retract_ case above. Without retract_ base_knots never change, so the
    knots are Exp(δ)·X̄ for the current δ and nothing can accumulate over steps; what this checks is
    that large accumulated δ (several rad) still give rotations."""
    spline, t, targets = _drift_problem("so3")
    initial = spline.knots.detach().clone()
    steps = 300
    seconds, evaluations = _run_drift(spline, t, targets, optimizer, steps, retract)
    label = f"{optimizer} retract={retract} {steps} steps"
    print(
        f"{label}: {seconds * 1e3:.2f} ms/step, {evaluations} loss evaluations, "
        f"max|δ| = {float(spline.delta.detach().norm(dim=-1).max()):.3g}"
    )
    assert evaluations >= (2 * steps if optimizer == "lbfgs" else steps)
    if retract:
        assert not spline.delta.any()
    else:
        assert torch.equal(spline.base_knots, initial)  # the whole trajectory of the run is in delta
    _check_on_manifold(spline, initial, label)


def test_se3_retract_every_step_keeps_last_row_exact():
    """SE3Spline, Adam with retract_() after every step, 300 steps on the tiny problem (targets with
    random translations): the last row of every knot (knots and base_knots) is exactly [0, 0, 0, 1],
    the rotation block is orthonormal to ≤ 1e-12 (measured 6.7e-16) with det > 0."""
    spline, t, targets = _drift_problem("se3")
    initial = spline.knots.detach().clone()
    seconds, _ = _run_drift(spline, t, targets, "adam", 300, retract=True)
    print(f"se3 adam retract 300 steps: {seconds * 1e3:.2f} ms/step")
    last_row = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64)
    for K in (spline.knots.detach(), spline.base_knots):
        assert torch.equal(K[..., 3, :], last_row.expand_as(K[..., 3, :]))
    assert float((spline.base_knots[..., :3, 3] - initial[..., :3, 3]).abs().max()) > 0.1
    _check_on_manifold(spline, initial, "se3 adam retract 300")


# ---- 4. retract_ ----------------------------------------------------------------------------------


def _set_random_step(spline, seed, size=0.4):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in spline.parameters():
            p.copy_(size * torch.randn(p.shape, generator=g, dtype=p.dtype))


def _base_tensors(spline):
    return {name: b.clone() for name, b in spline.named_buffers()}


@pytest.mark.parametrize("kind", KINDS)
def test_retract_folds_the_step(kind):
    """After a pending step δ ~ 0.4: retract_() keeps the knots (≤ 1e-14; measured ≤ 5e-16) and
    every evaluation (value … jerk ≤ 1e-13 · (1 + |x|); measured ≤ 7.2e-15, R^d exactly), zeroes delta in
    place (the same Parameter objects, so optimizers keep working), changes base_knots, returns the
    spline; a second retract_() (δ = 0) changes base_knots by ≤ 1e-15."""
    spline = _trainable(kind, seed=3)
    _set_random_step(spline, seed=4)
    t = torch.linspace(spline.t0, spline.t_max, 37, dtype=F64)
    params = list(spline.parameters())
    base_before = _base_tensors(spline)
    with torch.no_grad():
        knots_before = spline.knots.clone()
        out_before = spline.evaluate(t, derivatives=3)
    assert spline.retract_() is spline
    with torch.no_grad():
        knots_after = spline.knots.clone()
        out_after = spline.evaluate(t, derivatives=3)
    knot_change = float((knots_after - knots_before).abs().max())
    assert knot_change <= 1e-14
    errors = {}
    for n in NAMES:
        a, b = getattr(out_before, n), getattr(out_after, n)
        errors[n] = float(((a - b).abs() / (1 + a.abs())).max())
        assert errors[n] <= 1e-13, n
    print(f"retract_ {kind}: knots change {knot_change:.2g}, evaluation change {errors}")
    after = list(spline.parameters())
    assert len(after) == len(params) and all(p is q for p, q in zip(after, params))
    for p in params:
        assert torch.equal(p, torch.zeros_like(p))
    for name, b in spline.named_buffers():
        assert float((b - base_before[name]).abs().max()) > 0.1, name
    folded = _base_tensors(spline)
    spline.retract_()  # δ = 0: only the re-orthonormalization acts, a rounding-level change
    for name, b in spline.named_buffers():
        assert float((b - folded[name]).abs().max()) <= 1e-15, name


@pytest.mark.parametrize("kind", KINDS)
def test_retract_is_a_noop_without_parameters(kind):
    """A non-trainable spline has no parameters, and retract_() leaves base_knots bit-identical."""
    knots = random_walk_knots(kind, 7, generator=torch.Generator().manual_seed(5))
    spline = make_spline(kind, *knots, trainable=False)
    before = _base_tensors(spline)
    assert spline.retract_() is spline
    assert list(spline.parameters()) == []
    after = _base_tensors(spline)
    assert before.keys() == after.keys() and len(after) >= 1
    for name in before:
        assert torch.equal(before[name], after[name])


def _graph_knots(kind, seed, phi=None):
    """Knots that are outputs of differentiable ops on the leaf ``phi`` (so they carry a graph)."""
    knots = random_walk_knots(kind, 7, generator=torch.Generator().manual_seed(seed))
    phi = torch.full((7, 3), 0.01, dtype=F64, requires_grad=True) if phi is None else phi
    if kind == "rd":
        return (knots[0] + phi,)
    if kind == "so3":
        return (ts.so3.exp(phi) @ knots[0],)
    if kind == "se3":
        return (ts.se3.exp(torch.cat((phi, phi), dim=-1)) @ knots[0],)
    if kind == "se2":
        return (ts.se2.exp(phi) @ knots[0],)
    if kind == "so2":
        return (ts.so2.exp(phi[..., :1]) @ knots[0],)
    return (ts.so3.exp(phi) @ knots[0], knots[1] + phi)


@pytest.mark.parametrize("kind", KINDS)
def test_knots_with_a_graph_are_not_trainable(kind):
    """Knots that carry an autograd graph (a network's output): trainable=True is refused with a
    clear error; the default makes the spline non-trainable, retract_() is a no-op and the
    gradient flows to the knots' producer."""
    with pytest.raises(ValueError, match="trainable=False"):
        make_spline(kind, *_graph_knots(kind, 6), trainable=True)
    phi = torch.full((7, 3), 0.01, dtype=F64, requires_grad=True)
    spline = SPLINE_CLASSES[kind](*_graph_knots(kind, 6, phi), order=4, dt=1.0, t0=0.0)  # trainable=None
    assert list(spline.parameters()) == []
    before = _base_tensors(spline)
    spline.retract_()
    for name, b in spline.named_buffers():
        assert torch.equal(b, before[name]), name
    t = torch.linspace(spline.t0, spline.t_max, 5, dtype=F64)
    spline.evaluate(t, derivatives=1).velocity.square().sum().backward()
    assert phi.grad is not None and phi.grad.abs().max() > 0


# ---- 5. state_dict, pickle, deepcopy --------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_state_dict_round_trip_is_bit_exact(kind, tmp_path):
    """Train a few steps, save state_dict (in memory and through torch.save/torch.load), load into a
    fresh spline of the same shape built from different knots: every tensor and every output of
    evaluate(t, 3) is bit-identical."""
    trained = _train_a_few_steps(_trainable(kind, seed=8), seed=9)
    t = interior_times(trained, 25, torch.Generator().manual_seed(10))
    state = trained.state_dict()
    expected_keys = (
        {"base_knots", "delta", "_extra_state"}
        if kind != "so3xr3"
        else {
            "rotation.base_knots",
            "rotation.delta",
            "position.base_knots",
            "position.delta",
            "_extra_state",
            "rotation._extra_state",
            "position._extra_state",
        }
    )  # the time grid, with each module
    assert set(state) == expected_keys
    path = tmp_path / f"{kind}.pt"
    torch.save(state, path)
    for source in (state, torch.load(path)):
        fresh = _trainable(kind, seed=11)
        with torch.no_grad():
            assert not torch.equal(fresh.evaluate(t, 0).value, trained.evaluate(t, 0).value)
        fresh.load_state_dict(source)
        loaded = fresh.state_dict()
        assert set(loaded) == set(state)
        for name, tensor in state.items():
            if name.endswith("_extra_state"):
                assert loaded[name] == tensor, name
                continue
            assert loaded[name].dtype == tensor.dtype and torch.equal(loaded[name], tensor), name
        with torch.no_grad():
            _assert_evaluations_equal(fresh, trained, t)
            assert torch.equal(fresh.knots, trained.knots)


@pytest.mark.parametrize("kind", KINDS)
def test_pickle_and_deepcopy_evaluate_bit_identically(kind):
    """pickle and copy.deepcopy of a trained (non-graph) trainable spline: bit-identical evaluate(t, 3),
    still trainable with the same parameter names, and independent of the original."""
    trained = _train_a_few_steps(_trainable(kind, seed=12), seed=13)
    t = interior_times(trained, 25, torch.Generator().manual_seed(14))
    names = [n for n, _ in trained.named_parameters()]
    for clone in (pickle.loads(pickle.dumps(trained)), copy.deepcopy(trained)):
        assert type(clone) is type(trained)
        assert (clone.order, clone.dt, clone.t0, clone.num_knots) == (trained.order, trained.dt, trained.t0, trained.num_knots)
        assert [n for n, _ in clone.named_parameters()] == names
        with torch.no_grad():
            _assert_evaluations_equal(clone, trained, t)
            reference = trained.knots.clone()
            for p in clone.parameters():
                p.add_(0.1)
            assert torch.equal(trained.knots, reference)
            assert not torch.equal(clone.knots, reference)


# ---- 6. gradient flow -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_gradient_reaches_delta(kind):
    """A loss over value, velocity, acceleration and jerk gives every knot's delta a finite nonzero
    gradient (both parts of SO3xR3), equal to a central difference along a random direction
    (relative 1e-6). The parameters are exactly the deltas."""
    spline = _trainable(kind, seed=15)
    _set_random_step(spline, seed=16, size=0.2)
    expected = {"delta": (7, spline.tangent_dim)} if kind != "so3xr3" else {"rotation.delta": (7, 3), "position.delta": (7, 3)}
    assert {n: tuple(p.shape) for n, p in spline.named_parameters()} == expected
    t = interior_times(spline, 30, torch.Generator().manual_seed(17))
    weights = _random_weights(spline, t, seed=18)
    _evaluation_loss(spline, t, weights).backward()
    params = list(spline.parameters())
    for p in params:
        assert p.grad is not None and torch.isfinite(p.grad).all()
        assert (p.grad.norm(dim=-1) > 1e-8).all()  # every knot is reached
    g = torch.Generator().manual_seed(19)
    directions = [torch.randn(p.shape, generator=g, dtype=F64) for p in params]
    predicted = sum(float((p.grad * v).sum()) for p, v in zip(params, directions))
    h = 1e-6

    def loss_at(scale):
        with torch.no_grad():
            for p, v in zip(params, directions):
                p.add_(scale * h * v)
            value = float(_evaluation_loss(spline, t, weights))
            for p, v in zip(params, directions):
                p.sub_(scale * h * v)
        return value

    numeric = (loss_at(1.0) - loss_at(-1.0)) / (2 * h)
    assert abs(numeric - predicted) <= 1e-6 * max(1.0, abs(predicted))


@pytest.mark.parametrize("kind", KINDS)
def test_non_trainable_spline_has_no_parameters(kind):
    """trainable=False: parameters() is empty, and evaluations carry no graph."""
    knots = random_walk_knots(kind, 7, generator=torch.Generator().manual_seed(20))
    spline = make_spline(kind, *knots, trainable=False)
    assert list(spline.parameters()) == []
    t = torch.linspace(spline.t0, spline.t_max, 5, dtype=F64)
    assert not spline.evaluate(t, derivatives=2).value.requires_grad


@pytest.mark.parametrize("kind", KINDS)
def test_retract_never_writes_into_the_callers_knots(kind):
    """base_knots is a private copy: retract_() leaves the tensor the spline was built from alone,
    also when it was an expanded view (which could not be written in place at all)."""
    knots = random_walk_knots(kind, 6)
    originals = [k.clone() for k in knots]
    shared = [k.expand(2, *k.shape) for k in knots]
    for given in (knots, shared):
        spline = make_spline(kind, *given, trainable=True)
        _set_random_step(spline, seed=3)
        spline.retract_()
    for k, o in zip(knots, originals):
        assert torch.equal(k, o)


def test_retract_refuses_a_diverged_step():
    spline = make_spline("so3", *random_walk_knots("so3", 6), trainable=True)
    before = spline.base_knots.clone()
    with torch.no_grad():
        spline.delta[2, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        spline.retract_()
    assert torch.equal(spline.base_knots, before)
