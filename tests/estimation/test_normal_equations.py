"""BandedNormalEquations against a dense Jᵀ W J assembled by hand from the same blocks."""

import numpy as np
import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

F64 = torch.float64


def random_blocks(N, D, k, E, M, m, seed, skip_last_knot=False):
    g = torch.Generator().manual_seed(seed)
    high = N - k + 1 - (1 if skip_last_knot else 0)  # skip_last_knot: no residual touches knot N-1
    start = torch.randint(0, high, (M,), generator=g)
    start[:2] = torch.tensor([0, high - 1])  # both ends of the band
    J = torch.randn(M, k, m, D, generator=g, dtype=F64)
    r = torch.randn(M, m, generator=g, dtype=F64)
    A = torch.randn(M, m, m, generator=g, dtype=F64)
    W = A @ A.transpose(-1, -2) + 0.1 * torch.eye(m, dtype=F64)  # SPD per residual
    extra = torch.randn(M, m, E, generator=g, dtype=F64) if E else None
    return start, J, r, W, extra


def dense_system(N, D, E, start, J, r, W, extra):
    """Dense Jacobian (M·m, N·D + E) and block-diagonal W, explicitly; returns (H, g)."""
    M, k, m, _ = J.shape
    Jd = torch.zeros(M * m, N * D + E, dtype=F64)
    for i in range(M):
        for j in range(k):
            n = int(start[i]) + j
            Jd[i * m : (i + 1) * m, n * D : (n + 1) * D] = J[i, j]
        if E:
            Jd[i * m : (i + 1) * m, N * D :] = extra[i]
    Wd = torch.block_diag(*W.expand(M, m, m))
    return Jd.T @ Wd @ Jd, Jd.T @ Wd @ r.reshape(-1)


CONFIGS = [(7, 3, 4, 0), (7, 3, 4, 4), (6, 6, 4, 2), (9, 2, 5, 1), (5, 6, 2, 3)]


@pytest.mark.parametrize("N,D,k,E", CONFIGS)
def test_dense_and_gradient_equal_hand_assembled(N, D, k, E):
    M, m = 23, 3
    start, J, r, W, extra = random_blocks(N, D, k, E, M, m, seed=N * 10 + E)
    normal = est.BandedNormalEquations(N, D, k, E)
    # Two add() calls must accumulate.
    normal.add(start[:10], J[:10], r[:10], W[:10], None if extra is None else extra[:10])
    normal.add(start[10:], J[10:], r[10:], W[10:], None if extra is None else extra[10:])
    H, g = dense_system(N, D, E, start, J, r, W, extra)
    assert torch.allclose(normal.dense(), H, atol=1e-11, rtol=0)
    assert torch.allclose(normal.gradient, g, atol=1e-11, rtol=0)
    assert torch.allclose(normal.diagonal(), H.diagonal(), atol=1e-11, rtol=0)
    # The documented storage: LAPACK lower band, band[i − j, j] = A[i, j], bandwidth kD.
    n = N * D
    assert normal.band.shape == (k * D, n)
    for offset in range(k * D):
        idx = torch.arange(n - offset)
        assert torch.allclose(normal.band[offset, : n - offset], H[idx + offset, idx], atol=1e-11, rtol=0)
    # Entries beyond the band are zero in the hand-assembled matrix (so nothing was lost).
    i, j = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    assert torch.all(H[:n, :n][(i - j).abs() >= k * D] == 0)


def test_shared_information_broadcasts():
    N, D, k, E, M, m = 6, 3, 3, 2, 15, 2
    start, J, r, W, extra = random_blocks(N, D, k, E, M, m, seed=5)
    shared = W[:1]
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(start, J, r, shared, extra)
    H, g = dense_system(N, D, E, start, J, r, shared.expand(M, m, m), extra)
    assert torch.allclose(normal.dense(), H, atol=1e-11, rtol=0)
    assert torch.allclose(normal.gradient, g, atol=1e-11, rtol=0)


def _expected_step(H, g, damping, lo=1e-6, hi=1e32):
    scale = H.diagonal().clamp(lo, hi)
    return -torch.linalg.solve(H + damping * torch.diag(scale), g), scale


@pytest.mark.parametrize("damping", [0.0, 1e-3, 2.5])
@pytest.mark.parametrize("N,D,k,E", CONFIGS)
def test_solve_equals_dense_solve(N, D, k, E, damping):
    start, J, r, W, extra = random_blocks(N, D, k, E, 40, 3, seed=N + D + E)
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(start, J, r, W, extra)
    H, g = dense_system(N, D, E, start, J, r, W, extra)
    h, scale = normal.solve(damping)
    expected, expected_scale = _expected_step(H, g, damping)
    assert h.shape == (N * D + E,)
    assert torch.allclose(scale, expected_scale, atol=1e-12, rtol=0)
    assert torch.allclose(h, expected, atol=1e-9, rtol=1e-9), float((h - expected).abs().max())


@pytest.mark.parametrize("E", [0, 2])
def test_damping_uses_the_clamped_diagonal(E):
    """A knot no residual touches has a zero diagonal: damping with min_diagonal makes it solvable
    (its step is 0), with exactly the dense (H + λ·clamp(diag H)) solution; undamped it is singular."""
    N, D, k = 7, 3, 4
    start, J, r, W, extra = random_blocks(N, D, k, E, 30, 3, seed=4, skip_last_knot=True)
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(start, J, r, W, extra)
    H, g = dense_system(N, D, E, start, J, r, W, extra)
    assert torch.all(H.diagonal()[(N - 1) * D : N * D] == 0)
    for lo in (1e-6, 0.5):
        h, scale = normal.solve(0.7, min_diagonal=lo)
        expected, _ = _expected_step(H, g, 0.7, lo=lo)
        assert torch.allclose(h, expected, atol=1e-9, rtol=1e-9)
        assert torch.all(scale[(N - 1) * D : N * D] == lo)
        assert torch.all(h[(N - 1) * D : N * D] == 0)
    # max_diagonal clamps from above.
    h, scale = normal.solve(0.7, max_diagonal=1.0)
    assert float(scale.max()) == 1.0
    assert torch.allclose(h, _expected_step(H, g, 0.7, hi=1.0)[0], atol=1e-9, rtol=1e-9)
    with pytest.raises(est.NotPositiveDefinite):
        normal.solve(0.0)


def test_singular_extra_block_raises():
    """The knot block is fine but one extra parameter has no Jacobian: the Schur complement is singular."""
    N, D, k, E = 6, 3, 4, 2
    start, J, r, W, extra = random_blocks(N, D, k, E, 30, 3, seed=8)
    extra[..., 1] = 0
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(start, J, r, W, extra)
    with pytest.raises(est.NotPositiveDefinite):
        normal.solve(0.0)
    h, _ = normal.solve(1e-3)  # damped: solvable, and the dead parameter does not move
    assert float(h[-1]) == 0.0


def test_empty_system_is_singular():
    normal = est.BandedNormalEquations(5, 3, 4, 0)
    assert torch.count_nonzero(normal.dense()) == 0 and torch.count_nonzero(normal.gradient) == 0
    with pytest.raises(est.NotPositiveDefinite):
        normal.solve(0.0)


@pytest.mark.parametrize("E", [0, 2])
def test_adding_an_empty_block_is_a_no_op(E):
    """A residual block can have 0 rows (every row dropped as non-finite): add() must accept it.

    Fails at the time of writing: normal_equations.py line 59 ``.reshape(M, -1)`` cannot infer -1
    for M = 0 (RuntimeError: cannot reshape tensor of 0 elements into shape [0, -1])."""
    N, D, k, m = 6, 3, 4, 3
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(
        torch.zeros(0, dtype=torch.long),
        torch.zeros(0, k, m, D, dtype=F64),
        torch.zeros(0, m, dtype=F64),
        torch.eye(m, dtype=F64)[None],
        torch.zeros(0, m, E, dtype=F64) if E else None,
    )
    assert torch.count_nonzero(normal.dense()) == 0 and torch.count_nonzero(normal.gradient) == 0


needs_native = pytest.mark.skipif(not ts.native_available(), reason="the native kernels are not built")


@pytest.mark.one_backend  # native against torch inside the test
@needs_native
@pytest.mark.parametrize("E", [0, 3])
@pytest.mark.parametrize("layout", ["sorted", "unsorted"])
@pytest.mark.parametrize("threads", [1, 2])
def test_native_accumulation_equals_the_torch_path(E, layout, threads):
    """The C++ normal_add (per-segment sums, structural zeros skipped, per-thread windows) against
    the torch path, with shared and per-residual weights, several residuals per segment, and a
    block whose translation columns are all zero (like a gyroscope on an SO(3)×R³ spline)."""
    N, D, k, m, M = 40, 6, 4, 3, 3000
    start, J, r, W, extra = random_blocks(N, D, k, E, M, m, seed=3)
    if layout == "sorted":
        order = torch.argsort(start, stable=True)
        start, J, r, W = start[order], J[order], r[order], W[order]
        extra = extra[order] if E else None
    J[:, :, :, :3] = 0.0  # structural zeros: only the rotation tangents are touched
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        results = {}
        for backend in ("native", "torch"):
            ts.set_kernels(backend)
            normal = est.BandedNormalEquations(N, D, k, E)
            normal.add(start, J, r, W, extra)
            normal.add(start[:100], J[:100], r[:100], W[:1], extra[:100] if E else None)  # shared W
            results[backend] = normal
    finally:
        torch.set_num_threads(previous)
        ts.set_kernels("native")
    a, b = results["native"], results["torch"]
    for name in ("band", "B", "C", "g_knots", "g_extra"):
        x, y = getattr(a, name), getattr(b, name)
        scale = float(y.abs().max().clamp_min(1)) if y.numel() else 1.0
        assert x.shape == y.shape and torch.allclose(x, y, rtol=1e-12, atol=1e-12 * scale), name


@pytest.mark.parametrize("used", [(), (1, 4, 5, 9), tuple(range(7))])
def test_sparse_extra_columns_equal_hand_assembled(used):
    """Extra Jacobians that use few of the E columns (a bias spline's knots: a chunk of rows
    touches a few) are accumulated in those columns alone (add() compresses when at most half are
    used): the same H and g as the dense oracle, zeros elsewhere; also with all columns unused (a
    pose block among IMU blocks) and with more than half used (no compression)."""
    N, D, k, E, M, m = 9, 3, 4, 12, 31, 3
    start, J, r, W, extra = random_blocks(N, D, k, E, M, m, seed=17)
    mask = torch.zeros(E, dtype=torch.bool)
    mask[list(used)] = True
    extra = extra * mask
    extra[::3, :, 1] = 0.0  # a used column may be zero in some rows
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(start, J, r, W, extra)
    H, g = dense_system(N, D, E, start, J, r, W, extra)
    assert torch.allclose(normal.dense(), H, atol=1e-11, rtol=0)
    assert torch.allclose(normal.gradient, g, atol=1e-11, rtol=0)
    unused = torch.nonzero(~mask).flatten()
    assert not normal.B[:, unused].any() and not normal.C[unused].any() and not normal.g_extra[unused].any()


@pytest.mark.one_backend
@needs_native
def test_native_accumulation_rejects_bad_input():
    N, D, k, m = 8, 3, 4, 2
    start, J, r, W, _ = random_blocks(N, D, k, 0, 10, m, seed=1)
    ts.set_kernels("native")
    normal = est.BandedNormalEquations(N, D, k, 0)
    bad = start.clone()
    bad[0] = N - k + 1  # its last knot would be N
    with pytest.raises(RuntimeError, match="outside"):
        normal.add(bad, J, r, W)
    with pytest.raises(RuntimeError, match="W must be"):
        normal.add(start, J, r, W[:, :1, :1].contiguous())


def _without(H, drop):
    """H with the rows and columns ``drop`` removed, and the kept indices."""
    keep = torch.tensor([i for i in range(H.shape[0]) if i not in set(drop)])
    return H[keep][:, keep], keep


def test_a_knot_no_residual_touches_is_held_fixed_by_the_undamped_solver():
    """The last knot has no measurement: its directions are reported, and the covariance and H⁻¹ X
    are those of the dense system without its rows and columns (0 in its rows of H⁻¹ X)."""
    N, D, k, E = 7, 3, 4, 2
    start, J, r, W, extra = random_blocks(N, D, k, E, 40, 3, seed=4, skip_last_knot=True)
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(start, J, r, W, extra)
    expected = torch.zeros(N, D, dtype=torch.bool)
    expected[-1] = True
    assert torch.equal(normal.undetermined(), expected)
    H, _ = dense_system(N, D, E, start, J, r, W, extra)
    drop = list(range((N - 1) * D, N * D))
    reduced, keep = _without(H, drop)
    inverse = torch.linalg.inv(reduced)
    cov, observable = normal.extra_covariance()
    assert bool(observable.all())
    assert torch.allclose(cov, inverse[-E:, -E:], rtol=1e-10, atol=0)
    X = torch.randn(N * D + E, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    Y = normal.inverse_times(X)
    assert torch.allclose(Y[keep], inverse @ X[keep], rtol=1e-10, atol=1e-12)
    assert torch.all(Y[drop] == 0)
    with pytest.raises(est.NotPositiveDefinite):  # the damped solves stay strict: λ = 0 is singular
        normal.solve(0.0)


def test_a_dependent_knot_direction_is_found_by_its_pivot():
    """Two tangent coordinates of the last knot enter every residual alike: the diagonal is not
    zero, but the second has no information of its own; its pivot exposes it, and only it is
    held fixed. Both factorizations (native, LAPACK) find the same direction."""
    N, D, k, E = 6, 3, 3, 2
    start, J, r, W, extra = random_blocks(N, D, k, E, 40, 3, seed=9)
    last = start == N - k  # the residuals whose window ends at knot N − 1
    J[last, k - 1, :, 2] = 2.0 * J[last, k - 1, :, 1]
    normal = est.BandedNormalEquations(N, D, k, E)
    normal.add(start, J, r, W, extra)
    H, _ = dense_system(N, D, E, start, J, r, W, extra)
    assert float(H[(N - 1) * D + 2, (N - 1) * D + 2]) > 0
    undetermined = normal.undetermined()
    assert undetermined.nonzero().tolist() == [[N - 1, 2]]
    reduced, _ = _without(H, [(N - 1) * D + 2])
    cov, _ = normal.extra_covariance()
    assert torch.allclose(cov, torch.linalg.inv(reduced)[-E:, -E:], rtol=1e-8, atol=0)


def test_held_fixed_band_is_the_identity_in_those_rows_and_columns():
    N, D, k = 5, 2, 3
    start, J, r, W, _ = random_blocks(N, D, k, 0, 30, 2, seed=2)
    normal = est.BandedNormalEquations(N, D, k, 0)
    normal.add(start, J, r, W)
    excluded = np.zeros(N * D, dtype=bool)
    excluded[[0, 5, 9]] = True
    work = est.BandedNormalEquations(N, D, k, 0)
    work.band.copy_(torch.from_numpy(normal._held_fixed(normal.band.numpy(), excluded)))
    H, held = normal.dense(), work.dense()
    for j in (0, 5, 9):
        H[j, :], H[:, j] = 0, 0
        H[j, j] = 1
    assert torch.equal(held, H)
