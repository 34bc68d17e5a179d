"""Spline modules, one per kind; :class:`base.UniformSpline` holds the shared time handling."""

from .base import SplineEvaluation, SplineJacobians, UniformSpline
from .rd import RdSpline
from .se3 import SE3Spline
from .so3 import SO3Spline
from .so3xr3 import SO3xR3Spline

__all__ = ["SplineEvaluation", "SplineJacobians", "UniformSpline", "RdSpline", "SO3Spline", "SE3Spline", "SO3xR3Spline"]
