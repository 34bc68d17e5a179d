"""Functional Lie-group operations: :mod:`so3` (rotation matrices), :mod:`se3` (4×4 transforms),
:mod:`so2` (planar rotations) and :mod:`se2` (3×3 planar transforms)."""

from . import se2, se3, so2, so3

__all__ = ["so3", "se3", "so2", "se2"]
