"""Functional Lie-group operations: :mod:`so3` (rotation matrices) and :mod:`se3` (4×4 transforms)."""

from . import se3, so3

__all__ = ["so3", "se3"]
