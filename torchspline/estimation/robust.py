"""Robust losses ρ(s) of the squared Mahalanobis norm s = rᵀ W r of one residual.

The cost of a residual is ½ ρ(s). Solvers use iteratively reweighted least squares: each residual's
information matrix is scaled by ρ'(s) at the linearization point (the first-order model of
Triggs et al., "Bundle Adjustment — A Modern Synthesis", §4.3, without the second-order
correction term, as most solvers do by default).
"""

from __future__ import annotations

from torch import Tensor

from .. import _validation as V


class RobustLoss:
    """Base class: ``rho(s)`` and ``weight(s)`` = ρ'(s) for s ≥ 0, elementwise."""

    def rho(self, s: Tensor) -> Tensor:
        raise NotImplementedError

    def weight(self, s: Tensor) -> Tensor:
        raise NotImplementedError


class TrivialLoss(RobustLoss):
    """ρ(s) = s: plain least squares."""

    def rho(self, s: Tensor) -> Tensor:
        return s

    def weight(self, s: Tensor) -> Tensor:
        return s.new_ones(()).expand_as(s)

    def __repr__(self) -> str:
        return "TrivialLoss()"


class HuberLoss(RobustLoss):
    """ρ(s) = s for s ≤ δ², 2δ√s − δ² beyond: quadratic inside, linear in ‖r‖ outside.

    Args:
        delta: δ > 0 (finite), the whitened residual norm where the loss turns linear.
    """

    def __init__(self, delta: float = 1.0) -> None:
        self.delta = V.check_positive_real(delta, "HuberLoss delta")

    def rho(self, s: Tensor) -> Tensor:
        d = self.delta
        return s.where(s <= d * d, 2 * d * s.clamp_min(d * d).sqrt() - d * d)

    def weight(self, s: Tensor) -> Tensor:
        d = self.delta
        return (d / s.clamp_min(d * d).sqrt()).clamp_max(1.0)

    def __repr__(self) -> str:
        return f"HuberLoss(delta={self.delta:g})"


class CauchyLoss(RobustLoss):
    """ρ(s) = c² log(1 + s / c²): redescending influence, for gross outliers.

    Args:
        scale: c > 0 (finite), the whitened residual norm where the loss starts to flatten.
    """

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = V.check_positive_real(scale, "CauchyLoss scale")

    def rho(self, s: Tensor) -> Tensor:
        c2 = self.scale**2
        return c2 * (s / c2).log1p()

    def weight(self, s: Tensor) -> Tensor:
        return 1.0 / (1.0 + s / self.scale**2)

    def __repr__(self) -> str:
        return f"CauchyLoss(scale={self.scale:g})"
