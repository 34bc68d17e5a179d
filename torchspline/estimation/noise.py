"""Noise levels from the data: variance-component estimation over the residual blocks.

Each residual block b is weighted by its information W_b = σ_b⁻² W̄_b, and a wrong σ_b mis-weights
the blocks against each other. Variance-component estimation (Helmert; Förstner, "Ein Verfahren
zur Schätzung von Varianz- und Kovarianzkomponenten", AVN 1979) re-estimates each block's variance
factor from its own residuals at the solution,

    f_b = r_bᵀ W_b r_b / ρ_b,   ρ_b = n_b − tr(H⁻¹ J_bᵀ W_b J_b)   (the block's redundancy),

rescales W_b ← W_b / f_b and refits, until every f_b is 1 (σ̂_b = σ_b √(Π f_b)). The redundancy
subtracts what the fit absorbed: a block that determines many variables keeps fewer than its n_b
degrees of freedom (in the simulated test of train.fit_imu the IMU blocks keep 61–64% of theirs),
and dividing by n_b would underestimate its σ by that much (there by about 20%).

The estimate assumes white noise. Where the residuals are correlated in time and the spline can
follow part of that (real motion capture at 285 Hz with 25 ms knots), the rounds need not
converge: the block that the spline follows most closely looks ever less noisy.

The trace is estimated by Hutchinson's estimator, tr(H⁻¹ H_b) ≈ mean_s z_sᵀ H⁻¹ H_b z_s over
Rademacher probes z_s: H⁻¹ H_b has eigenvalues in [0, 1], so its trace t_b is estimated with a
standard error of at most √(2 t_b / s) — a few per cent of ρ_b for the sizes here — at the cost of s
banded solves, never forming H⁻¹.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from .solver import Problem, SolverResult, indexed_block_linearizations, solve


@dataclass
class NoiseEstimate:
    """Outcome of :func:`estimate_noise`.

    scale: block name → σ̂_b / σ_b (the factor on the σ the block was built with).
    redundancy: block name → ρ_b at the last round. observations: block name → n_b.
    history: the scale after each round. result: the solver result of the last fit.
    """

    scale: dict[str, float]
    redundancy: dict[str, float]
    observations: dict[str, int]
    history: list[dict[str, float]] = field(default_factory=list)
    result: SolverResult | None = None
    converged: bool = False


def block_redundancies(
    problem: Problem, probes: int = 32, seed: int = 0, chunk: int | None = None
) -> tuple[dict[int, float], dict[int, float]]:
    """Per residual block (by index): ρ_b = n_b − tr(H⁻¹ H_b) and r_bᵀ W_b r_b at the current estimate.

    Two passes over the residuals in chunks of at most ``chunk`` measurements (None: the
    problem's ``LINEARIZE_CHUNK``; a chunk longer than every block: whole blocks): one assembles H, the second re-linearizes chunk by chunk for the traces and the
    weighted squares, which are sums over rows. Memory is the band, the probes' (variables,
    probes) Z and H⁻¹ Z and one chunk's Jacobians, whatever the length of the recording.

    Knot tangent directions the measurements do not determine are held fixed (they absorb
    nothing: :meth:`~.normal_equations.BandedNormalEquations.inverse_times`). Raises
    :class:`~.normal_equations.NotPositiveDefinite` if the extra parameters' block is singular.
    """
    chunk = problem.LINEARIZE_CHUNK if chunk is None else chunk
    _, normal = problem.assemble(problem.block_linearizations(chunk=chunk))
    g = torch.Generator().manual_seed(seed)
    Z = torch.randint(0, 2, (problem.num_variables, probes), generator=g).to(torch.float64) * 2 - 1
    U = normal.inverse_times(Z)
    trace = [0.0] * len(problem.residuals)
    weighted = [0.0] * len(problem.residuals)
    for i, _, lin, extra, weight in indexed_block_linearizations(problem, chunk=chunk):
        JZ = problem.jacobian_times(lin, extra, Z)  # (M, m, s)
        JU = problem.jacobian_times(lin, extra, U)
        trace[i] += float(torch.einsum("mas,mab,mbs->", JU, weight.to(JZ.dtype).expand(len(JZ), -1, -1), JZ)) / probes
        weighted[i] += float((weight.to(lin.residual.dtype) @ lin.residual.unsqueeze(-1)).squeeze(-1).mul(lin.residual).sum())
    redundancy = {i: len(res) * res.dim - trace[i] for i, res in enumerate(problem.residuals)}
    return redundancy, dict(enumerate(weighted))


def estimate_noise(
    problem: Problem,
    *,
    rounds: int = 6,
    tolerance: float = 0.01,
    probes: int = 32,
    seed: int = 0,
    callback: Callable[[int, dict[str, float]], None] | None = None,
    **solve_kwargs,
) -> NoiseEstimate:
    """Fit, re-estimate every block's variance factor and reweight, until the factors are within
    ``tolerance`` of 1 or after ``rounds`` fits (see the module docstring). The problem's residual
    blocks keep the estimated information; ``solve_kwargs`` go to :func:`~.solver.solve`.

    Blocks with the same name share nothing: each is estimated on its own and reported by its name
    (a later block of the same name overwrites an earlier one in the result).
    """
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    total = [1.0] * len(problem.residuals)  # σ̂² / σ² per block
    history: list[dict[str, float]] = []
    result, converged = None, False
    redundancy: dict[int, float] = {}
    for round_ in range(1, rounds + 1):
        result = solve(problem, **solve_kwargs)
        redundancy, weighted = block_redundancies(problem, probes, seed)
        factors = {}
        for i, res in enumerate(problem.residuals):
            if res.fixed_weight or redundancy[i] <= 0.5:  # a prior, or no degrees of freedom left: keep its weight
                factors[i] = 1.0
                continue
            factors[i] = weighted[i] / redundancy[i]
            total[i] *= factors[i]
            res.information = res.information / factors[i]
        history.append({res.name: math.sqrt(total[i]) for i, res in enumerate(problem.residuals)})
        if callback:
            callback(round_, history[-1])
        if all(abs(f - 1) <= tolerance for f in factors.values()):
            converged = True
            break
    if not converged:  # the last reweighting has not been fitted yet
        result = solve(problem, **solve_kwargs)
    return NoiseEstimate(
        scale=dict(history[-1]),
        redundancy={res.name: redundancy[i] for i, res in enumerate(problem.residuals)},
        observations={res.name: len(res) * res.dim for res in problem.residuals},
        history=history,
        result=result,
        converged=converged,
    )
