"""torchspline: cumulative B-spline trajectories on SO(3), SE(3), R^d and SO(3)×R³ for PyTorch.

    import torchspline as ts
    spline = ts.SO3Spline(knots, order=4, dt=0.1)      # knots (*B, N, 3, 3)
    out = spline.evaluate(t, derivatives=2)            # value, velocity, acceleration

Conventions (time, frames, tangent order, left perturbations) are documented in docs/conventions.md.
"""

# detection imports cv2 inside its functions only: importing torchspline does not need OpenCV.
from . import basis, calibration, cameras, detection, estimation, fitting, io, metrics, priors, splines, targets
from ._validation import checks_enabled, manifold_tolerance, set_checks, unchecked
from .layers import SplineLayer
from .lie import se2, se3, so2, so3
from .splines import (
    RdSpline,
    SE2Spline,
    SE3Spline,
    SO2Spline,
    SO3Spline,
    SO3xR3Spline,
    SplineEvaluation,
    SplineJacobians,
    SplineKind,
    TimeGrid,
    UniformSpline,
    get_kernels,
    kind_by_name,
    native_available,
    set_kernels,
)
from .splines import base as _spline_base
from .splines import kind as _spline_kind
from .splines._compiled import compile_kernels, kernels_compiled
from .times import seconds_since

__version__ = "0.1.0"


def safe_globals() -> list:
    """What ``torch.load(..., weights_only=True)`` must allow to load whole torchspline modules
    (saved with ``torch.save(module)``): use ``with torch.serialization.safe_globals(ts.safe_globals()):``.
    A ``state_dict`` needs nothing (its grid is plain numbers)."""
    classes = [getattr(splines, name) for name in splines.__all__ if name.endswith("Spline")]
    return [*classes, SplineLayer, TimeGrid, _spline_base.VersionedCache, _spline_kind._restore_kind]


def __getattr__(name: str):
    # torchspline.kinematics imports pytorch_kinematics (~3 s), so it loads on first use only.
    if name == "kinematics":
        import importlib

        return importlib.import_module(".kinematics", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "so3",
    "se3",
    "so2",
    "se2",
    "basis",
    "calibration",
    "cameras",
    "targets",
    "detection",
    "estimation",
    "priors",
    "fitting",
    "io",
    "metrics",
    "RdSpline",
    "SO3Spline",
    "SE3Spline",
    "SO3xR3Spline",
    "SE2Spline",
    "SO2Spline",
    "SplineEvaluation",
    "SplineJacobians",
    "UniformSpline",
    "SplineLayer",
    "seconds_since",
    "kinematics",
    "manifold_tolerance",
    "checks_enabled",
    "set_checks",
    "unchecked",
    "SplineKind",
    "TimeGrid",
    "kind_by_name",
    "set_kernels",
    "get_kernels",
    "native_available",
    "compile_kernels",
    "safe_globals",
    "kernels_compiled",
]
