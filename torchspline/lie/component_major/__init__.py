"""Group operations in component-major layout, for the per-query kernels of the splines.

The public ``torchspline.so3`` / ``se3`` / ``so2`` / ``se2`` functions keep the component
dimension last ((..., 3), (..., 3, 3)), which is what users hold. The spline kernels instead put
the component dimensions first: a tangent vector is (D, *b), an SO(3) element (3, 3, *b), an SE(3)
element its top rows (3, 4, *b) = [R | p], an SO(2) element (2, 2, *b), an SE(2) element its top
rows (2, 3, *b) = [R | p], with *b the batch (trajectories, steps, queries). Then every component
x[i] is a contiguous (*b) block, and a 3×3 product or a cross product is a handful of elementwise
ops on contiguous rows instead of a batched matmul over tiny matrices or strided
unbind/stack (measured 2–4× faster per op on CPU at 32k queries; see benchmarks/speed.py).

All four modules expose the same names, which is what :class:`torchspline.splines._lie_group.KernelOps`
collects; they are checked against the component-last functions in tests/lie/test_component_major.py.
"""

from . import se2, se3, so2, so3

__all__ = ["so3", "se3", "so2", "se2"]
