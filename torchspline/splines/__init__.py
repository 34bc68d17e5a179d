"""Spline modules: the shared time grid (:mod:`.grid`), kinds (:mod:`.kind`), the kernel interface
(:mod:`.kernels`), the base class (:mod:`.base`) and one module per kind."""

from .base import KnotTensorSpline, SplineEvaluation, SplineJacobians, UniformSpline, check_spline
from .grid import TimeGrid
from .kernels import SplineKernel, get_kernels, native_available, set_kernels
from .kind import SplineKind, kind_by_name, kind_names
from .rd import RdKind, RdSpline
from .se2 import SE2, SE2Kind, SE2Spline
from .se3 import SE3, SE3Kind, SE3Spline
from .so2 import SO2, SO2Kind, SO2Spline
from .so3 import SO3, SO3Kind, SO3Spline
from .so3xr3 import SO3XR3, SO3xR3Kind, SO3xR3Spline

__all__ = [
    "SplineEvaluation",
    "SplineJacobians",
    "UniformSpline",
    "KnotTensorSpline",
    "check_spline",
    "TimeGrid",
    "SplineKernel",
    "get_kernels",
    "native_available",
    "set_kernels",
    "SplineKind",
    "kind_by_name",
    "kind_names",
    "RdKind",
    "RdSpline",
    "SO3Kind",
    "SO3",
    "SO3Spline",
    "SE3Kind",
    "SE3",
    "SE3Spline",
    "SO3xR3Kind",
    "SO3XR3",
    "SO3xR3Spline",
    "SE2Kind",
    "SE2",
    "SE2Spline",
    "SO2Kind",
    "SO2",
    "SO2Spline",
]
