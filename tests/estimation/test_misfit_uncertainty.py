"""The misfit-aware (cluster-robust sandwich) covariance of the extra parameters: against a dense
oracle, independent of the chunk size, and over noise draws — on white noise with the right model
it agrees with the formal std; with a time-correlated error the model leaves out, the formal std
undercover the actual errors while the misfit std cover them."""

import math

import numpy as np
import pytest
import scipy.signal
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import F64, make_spline, random_knots

BIAS, TAU = (0.02, -0.01, 0.03), 0.004


def _gyro_problem(seed, *, duration=20.0, rate=200.0, white=0.01, colored=0.0, correlation=0.1, dt=0.5):
    """An SO(3) spline through orientations at 20 Hz and a gyroscope at ``rate`` with a bias and a
    time offset. The fit assumes white gyroscope noise of σ = ``white``; ``colored`` adds a
    first-order Gauss–Markov error of that stationary σ and ``correlation`` seconds (a vibration
    the spline with ``dt`` knots cannot follow), which the model does not have."""
    g = torch.Generator().manual_seed(seed)
    truth = make_spline("so3", random_knots("so3", int(duration / dt) + 3, seed=1, rot_step=0.3), order=4, dt=dt, t0=0.0)
    t = torch.arange(0.05, float(truth.t_max) - 0.05, 1 / rate, dtype=F64)
    gyro = truth.evaluate(t + TAU, derivatives=1).velocity + torch.tensor(BIAS, dtype=F64)
    gyro = gyro + white * torch.randn(len(t), 3, generator=g, dtype=F64)
    if colored:
        a = math.exp(-1 / (rate * correlation))
        w = torch.randn(len(t), 3, generator=g, dtype=F64).numpy()
        gyro = gyro + colored * torch.from_numpy(scipy.signal.lfilter([math.sqrt(1 - a * a)], [1, -a], w, axis=0))
    tp = t[::10]
    R = ts.so3.exp(0.002 * torch.randn(len(tp), 3, generator=g, dtype=F64)) @ truth.evaluate(tp, derivatives=0).value
    residuals = [
        est.GyroscopeResidual(t, gyro, bias="b", time_offset="tau", information=white**-2),
        est.OrientationResidual(tp, R, information=0.002**-2),
    ]
    spline = make_spline("so3", (truth.knots.clone(),), order=4, dt=dt, t0=0.0)
    problem = est.Problem(spline, residuals, {"b": torch.zeros(3, dtype=F64), "tau": torch.zeros(1, dtype=F64)})
    return problem, torch.tensor((*BIAS, TAU), dtype=F64)


def _errors(problem, truth):
    return torch.cat((problem.parameters["b"], problem.parameters["tau"])) - truth


def _dense_sandwich(problem, segment):
    """Oracle through the dense H⁻¹: the extras' rows of H⁻¹ are [−S⁻¹ Bᵀ A⁻¹, S⁻¹], so S⁻¹ s_b is
    the extras' part of H⁻¹ g_b, g_b = Σ_{i∈b} J_iᵀ W_i r_i the segment's full gradient (every
    variable, from dense Jacobian rows)."""
    _, normal = problem.linearize()
    H = normal.dense()
    I = torch.eye(H.shape[0], dtype=F64)
    t_first = min(float(res.times.min()) for res in problem.residuals)
    gradients = {}
    for res, lin, extra, weight in problem.block_linearizations():
        J = problem.jacobian_times(lin, extra, I)  # (M, m, variables)
        g = torch.einsum("mai,mab,mb->mi", J, weight.expand(len(J), -1, -1), lin.residual)
        which = ((res.times - t_first) / segment).floor().long()
        for b in which.unique().tolist():
            gradients[b] = gradients.get(b, 0) + g[which == b].sum(0)
    G = torch.stack(list(gradients.values()))
    n = len(G)
    X = torch.linalg.solve(H, G.T)[-problem.num_extra :]
    return X @ X.T * n / (n - 1), n


def test_plain_sandwich_equals_the_dense_oracle_for_any_chunk():
    problem, _ = _gyro_problem(0, duration=5.0)
    est.solve(problem, max_iterations=20, covariance=False)
    expected, n = _dense_sandwich(problem, 0.25)
    for chunk in (7, 100, None):
        m = est.misfit_uncertainty(problem, segment=0.25, chunk=chunk, probes=0)
        assert m.segments == n == 20 and m.unavailable == ""
        assert torch.allclose(m.covariance, expected, rtol=1e-9, atol=0), chunk
    # Calibrated, the same seed gives the same result (the probes are drawn per chunk: another
    # chunk size draws others, equal only to their sampling error).
    a, b = (est.misfit_uncertainty(problem, segment=0.25, chunk=7) for _ in range(2))
    assert torch.equal(a.covariance, b.covariance) and torch.equal(a.kept, b.kept)


def test_calibration_matches_the_exact_white_noise_expectation():
    """E[Σ_b s_b s_bᵀ] under white noise, exactly: r = (I − J H⁻¹ Jᵀ W) e with Cov e = W⁻¹, so the
    dense expectation is H⁻¹ Σ_b J_bᵀ W_b (W⁻¹ − J H⁻¹ Jᵀ)_bb W_b J_b H⁻¹. The probes' ``kept``
    estimates its diagonal over S⁻¹ (to their sampling error, √(2 / (64 · 20)) ≈ 4%)."""
    problem, _ = _gyro_problem(1, duration=5.0, rate=100.0)
    est.solve(problem, max_iterations=20, covariance=False)
    _, normal = problem.linearize()
    H = normal.dense()
    I = torch.eye(H.shape[0], dtype=F64)
    rows = [
        (problem.jacobian_times(lin, extra, I), weight.expand(len(lin.residual), -1, -1), res.times)
        for res, lin, extra, weight in problem.block_linearizations()
    ]
    J = torch.cat([r[0].reshape(-1, H.shape[0]) for r in rows])
    W = torch.block_diag(*[w for r in rows for w in r[1]])
    W_inverse = torch.block_diag(*[torch.linalg.inv(w) for r in rows for w in r[1]])
    t = torch.cat([r[2].repeat_interleave(r[0].shape[1]) for r in rows])
    which = ((t - float(t.min())) / 0.25).floor().long()
    Hinv = torch.linalg.inv(H)
    meat = torch.zeros_like(H)
    for b in which.unique():
        i = which == b
        Jb = W[i][:, i] @ J[i]
        residual_cov = W_inverse[i][:, i] - J[i] @ Hinv @ J[i].T  # its block of (W⁻¹ − J H⁻¹ Jᵀ)
        meat += Jb.T @ residual_cov @ Jb
    n = len(which.unique())
    E = problem.num_extra
    expected = (Hinv @ meat @ Hinv)[-E:, -E:].diagonal() * n / (n - 1) / Hinv[-E:, -E:].diagonal()
    m = est.misfit_uncertainty(problem, normal, 0.25, probes=64)
    assert float(expected.min()) < 0.8  # the fit absorbs a good part: the plain sandwich is low
    assert torch.allclose(m.kept, expected, rtol=0.12, atol=0), (m.kept, expected)


def test_white_noise_with_the_right_model_agrees_with_the_formal_std():
    """The misfit std (calibrated) and the formal std (variance factor included) of the bias and
    τ over 8 noise draws: each ratio within the sampling error of 40 segments (a relative std of
    about 1/√80 = 11%, so 0.6–1.45 holds the 3σ tails of 32 ratios), their mean square near 1."""
    ratios = []
    for seed in range(8):
        problem, truth = _gyro_problem(seed)
        result = est.solve(problem, max_iterations=20, covariance=False)
        u = est.parameter_uncertainty(problem, problem.linearize()[1], result.cost, segment=0.5)
        assert u.misfit.segments == 40
        ratios.append(torch.cat(list(u.misfit_std.values())) / torch.cat(list(u.std.values())))
    ratios = torch.stack(ratios)
    assert 0.6 < float(ratios.min()) and float(ratios.max()) < 1.45, ratios
    assert 0.9 < float(ratios.square().mean()) < 1.1, float(ratios.square().mean())


def test_time_correlated_misfit_undercovers_the_formal_std_and_not_the_misfit_std():
    """A Gauss–Markov gyroscope error (0.1 s, 5× the white σ) the model leaves out, over 8 draws:
    the errors in formal std reach far beyond 3 (white-noise std of correlated residuals), in
    misfit std (through ``solve``, default 1 s segments) they stay a few at most."""
    z_formal, z_misfit = [], []
    for seed in range(8):
        problem, truth = _gyro_problem(seed, colored=0.05)
        result = est.solve(problem, max_iterations=20)
        assert result.converged and result.uncertainty.misfit.segments == 20
        error = _errors(problem, truth)
        z_formal.append(error / torch.cat((result.std["b"], result.std["tau"])))
        z_misfit.append(error / torch.cat((result.misfit_std["b"], result.misfit_std["tau"])))
    z_formal, z_misfit = torch.cat(z_formal).abs(), torch.cat(z_misfit).abs()
    assert float(z_formal.max()) > 8 and float(z_formal.square().mean()) > 20, z_formal
    assert float(z_misfit.max()) < 4 and float(z_misfit.square().mean()) < 2.5, z_misfit


def test_misfit_correlation_and_what_the_result_carries():
    problem, _ = _gyro_problem(2, duration=5.0)
    result = est.solve(problem, max_iterations=20)
    u = result.uncertainty
    times = torch.cat([res.times for res in problem.residuals])
    span = float(times.max() - times.min())
    assert u.misfit.segments == 20 and u.misfit.segment_seconds == pytest.approx(span / 20, rel=1e-12)  # < 1 s
    C = u.misfit_correlation
    assert torch.allclose(C.diagonal(), torch.ones(4, dtype=F64)) and torch.allclose(C, C.T)
    assert float(C.abs().max()) <= 1 + 1e-12
    assert set(result.misfit_std) == {"b", "tau"} and result.misfit_std["b"].shape == (3,)
    assert bool((np.linalg.eigvalsh(u.misfit_covariance.numpy()) > -1e-18).all())


def test_too_few_segments_and_bad_segments():
    problem, _ = _gyro_problem(3, duration=5.0)
    result = est.solve(problem, max_iterations=20)
    m = est.misfit_uncertainty(problem, segment=1.0)
    assert m.covariance is None and m.segments == 5 and "only 5 segments" in m.unavailable
    u = est.parameter_uncertainty(problem, problem.linearize()[1], result.cost, segment=1.0)
    assert u.misfit_std == {} and u.misfit_covariance is None and u.misfit_correlation is None
    assert est.parameter_uncertainty(problem, problem.linearize()[1], result.cost, misfit=False).misfit is None
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="segment"):
            est.misfit_uncertainty(problem, segment=bad)
    with pytest.raises(ValueError, match="more than the"):
        est.misfit_uncertainty(problem, segment=1e-7)
    with pytest.raises(TypeError, match="Problem"):
        est.misfit_uncertainty("problem")
    with pytest.raises(ValueError, match="probes"):
        est.misfit_uncertainty(problem, probes=-1)


def test_an_undetermined_variable_stays_inf():
    """A free parameter no residual uses: inf in its row and column, as in the formal covariance."""
    problem, _ = _gyro_problem(4, duration=5.0)
    problem = est.Problem(problem.spline, problem.residuals, {**problem.parameters, "unused": torch.zeros(2, dtype=F64)})
    result = est.solve(problem, max_iterations=20)
    cov = result.uncertainty.misfit_covariance
    assert bool(torch.isinf(cov[-2:]).all()) and bool(torch.isinf(cov[:, -2:]).all())
    assert bool(torch.isfinite(cov[:-2, :-2]).all())
