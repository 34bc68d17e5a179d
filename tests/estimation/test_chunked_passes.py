"""Variance-component traces and marginalization priors linearize in chunks of bounded memory:
their results equal the unchunked ones (whole blocks at once) to rounding, for chunks much
smaller than the blocks (the default chunk is the problem's LINEARIZE_CHUNK). The unchunked marginalization is checked against the dense H of all
variables too."""

import numpy as np
import torch

import torchspline.estimation as est

from .test_misfit_uncertainty import _gyro_problem

WHOLE = 10**9  # a chunk longer than every block: each block in one part, as before chunking


def test_block_redundancies_equal_the_unchunked_ones():
    problem, _ = _gyro_problem(0, duration=4.0, rate=100.0)
    est.solve(problem, max_iterations=20, covariance=False)
    whole = est.block_redundancies(problem, probes=8, chunk=WHOLE)
    for chunk in (5, 64):
        parts = est.block_redundancies(problem, probes=8, chunk=chunk)
        for a, b in zip(whole, parts):
            assert a.keys() == b.keys() == {0, 1}
            for i in a:
                assert abs(a[i] - b[i]) <= 1e-10 * max(abs(a[i]), 1.0), (chunk, i, a[i], b[i])
    # The trace each block takes is below its observations and positive: a real redundancy.
    redundancy, weighted = whole
    for i, res in enumerate(problem.residuals):
        assert 0 < redundancy[i] < len(res) * res.dim and weighted[i] > 0


def test_estimate_noise_is_the_same_in_chunks():
    results = []
    for chunk in (WHOLE, 7):
        problem, _ = _gyro_problem(1, duration=4.0, rate=100.0)
        problem.LINEARIZE_CHUNK = chunk  # for the solver's linearizations too (this instance only)
        noise = est.estimate_noise(problem, rounds=2, probes=8, max_iterations=20, covariance=False)
        results.append(noise.scale)
    assert results[0].keys() == results[1].keys()
    for name in results[0]:
        assert abs(results[0][name] - results[1][name]) <= 1e-9 * results[0][name], name


def _early_window():
    """The gyroscope problem's measurements before 1 s: on knots 0 … 4 (dt 0.5 s, k = 4), the
    residuals to drop with knots 0 … 1; with the bias and time offset as extras."""
    problem, _ = _gyro_problem(2, duration=4.0, rate=100.0)
    early = [res.rows(slice(0, int((res.times < 1.0).sum()))) for res in problem.residuals]
    return est.Problem(problem.spline, early, problem.parameters)


def test_marginal_prior_equals_the_unchunked_one_and_the_dense_elimination():
    problem = _early_window()
    count = 2
    whole = est.marginalize(problem, count, chunk=WHOLE)
    for chunk in (3, 16):
        part = est.marginalize(problem, count, chunk=chunk)
        assert torch.allclose(
            part.jacobian.T @ part.jacobian,
            whole.jacobian.T @ whole.jacobian,
            rtol=0,
            atol=1e-10 * float((whole.jacobian.T @ whole.jacobian).abs().max()),
        )
        assert torch.allclose(
            part.jacobian.T @ part.r0,
            whole.jacobian.T @ whole.r0,
            rtol=0,
            atol=1e-10 * float((whole.jacobian.T @ whole.r0).abs().max()),
        )
    # Oracle: the Schur complement from the dense H of every variable (all N knots).
    _, normal = problem.linearize()
    H, g = normal.dense().numpy(), normal.gradient.numpy()
    D, k, E = problem.knot_dim, problem.spline.order, problem.num_extra
    n = problem.spline.num_knots * D
    m = np.arange(count * D)
    r = np.concatenate((np.arange(count * D, (count + k - 1) * D), n + np.arange(E)))
    H_mm_inv = np.linalg.inv(H[np.ix_(m, m)])
    H_star = H[np.ix_(r, r)] - H[np.ix_(r, m)] @ H_mm_inv @ H[np.ix_(m, r)]
    g_star = g[r] - H[np.ix_(r, m)] @ H_mm_inv @ g[m]
    J, r0 = whole.jacobian.numpy(), whole.r0.numpy()
    assert np.allclose(J.T @ J, H_star, rtol=1e-9, atol=1e-9 * np.abs(H_star).max())
    assert np.allclose(J.T @ r0, g_star, rtol=1e-9, atol=1e-9 * np.abs(g_star).max())
