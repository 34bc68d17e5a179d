"""Trajectory estimation: measurement residuals with analytic Jacobians, robust losses, and a
Levenberg–Marquardt / Gauss–Newton solver over the knots plus extra parameters, exploiting the
banded structure of spline problems.

    import torchspline.estimation as est
    problem = est.Problem(spline, [est.PoseResidual(t, poses), est.GyroscopeResidual(t, gyro, bias="b_g")],
                          parameters={"b_g": torch.zeros(3)})
    result = est.solve(problem)           # knots and problem.parameters are updated in place
"""

from .bias import BiasSpline, bias_spline_for
from .camera import ReprojectionResidual
from .marginalization import MarginalPrior, marginalize
from .noise import NoiseEstimate, block_redundancies, estimate_noise
from .normal_equations import BandedNormalEquations, NotPositiveDefinite
from .parameters import Euclidean, ParameterSpace, Rotation, Sphere
from .residuals import (
    IDENTITY_INTRINSICS,
    AccelerationResidual,
    AccelerometerResidual,
    GyroscopeResidual,
    Linearization,
    OrientationResidual,
    PoseResidual,
    PositionResidual,
    Residual,
    TimeOutOfRange,
    VelocityResidual,
    triangular,
)
from .robust import CauchyLoss, HuberLoss, RobustLoss, TrivialLoss
from .solver import (
    EmptyResidualWarning,
    IterationLog,
    MisfitCovariance,
    ParameterUncertainty,
    Problem,
    SolverResult,
    UndeterminedKnotsWarning,
    indexed_block_linearizations,
    misfit_uncertainty,
    parameter_uncertainty,
    solve,
)

__all__ = [
    "IDENTITY_INTRINSICS",
    "AccelerationResidual",
    "AccelerometerResidual",
    "BandedNormalEquations",
    "BiasSpline",
    "CauchyLoss",
    "EmptyResidualWarning",
    "GyroscopeResidual",
    "HuberLoss",
    "IterationLog",
    "Linearization",
    "NotPositiveDefinite",
    "OrientationResidual",
    "PoseResidual",
    "PositionResidual",
    "ReprojectionResidual",
    "Problem",
    "Residual",
    "RobustLoss",
    "SolverResult",
    "TimeOutOfRange",
    "TrivialLoss",
    "UndeterminedKnotsWarning",
    "VelocityResidual",
    "Euclidean",
    "ParameterSpace",
    "Rotation",
    "Sphere",
    "ParameterUncertainty",
    "parameter_uncertainty",
    "MisfitCovariance",
    "misfit_uncertainty",
    "indexed_block_linearizations",
    "NoiseEstimate",
    "MarginalPrior",
    "marginalize",
    "block_redundancies",
    "estimate_noise",
    "solve",
    "triangular",
    "bias_spline_for",
]
