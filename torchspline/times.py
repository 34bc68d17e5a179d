"""Timestamps: seconds relative to an origin, from integer nanoseconds, without losing precision.

A float64 holds an absolute epoch time (t ≈ 1.7e9 s) only to ulp/2 ≈ 1.2e-7 s, so a query time
formed as ``t0 + s`` is already off by up to that before any spline arithmetic (the spline's own
u = (t − t0)/dt − i adds ≤ 1 ulp of (t − t0)/dt, whatever |t0|: the subtraction of nearby floats is
exact). With dt = 10 ms that is an error of 1.2e-5 in u. Keeping time relative to an origin near
the data (t0 = 0 at the start of a recording) avoids it; for integer-nanosecond clocks (ROS, basalt)
:func:`seconds_since` does the subtraction exactly in int64 and rounds once.
"""

from __future__ import annotations

import torch
from torch import Tensor


def seconds_since(timestamps_ns, origin_ns: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """(t − origin) / 1e9: seconds since ``origin_ns`` of integer-nanosecond timestamps.

    Args:
        timestamps_ns: int64 tensor (any shape) or a sequence of ints, nanoseconds.
        origin_ns: the origin, an int in nanoseconds (e.g. the first timestamp of a recording).
        dtype: float64 (default) or float32 of the result.
    Returns:
        A tensor of the input's shape. The difference is exact (int64); the conversion rounds once,
        so the result is within ½ ulp of the true offset for spans up to 2⁵³ ns (104 days).
    Raises:
        TypeError for non-integer timestamps or origin; ValueError for differences beyond ±2⁵³ ns.
    """
    t = torch.as_tensor(timestamps_ns)
    if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise TypeError(f"timestamps_ns must be integer nanoseconds (int64), got {t.dtype}")
    if isinstance(origin_ns, bool) or not isinstance(origin_ns, int):
        raise TypeError(f"origin_ns must be an int (nanoseconds), got {type(origin_ns).__name__}")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    t = t.to(torch.int64)
    # The extremes as Python ints: an int64 difference of stamps far apart would wrap around.
    if t.numel() and max(abs(int(x) - origin_ns) for x in torch.aminmax(t)) > 2**53:
        raise ValueError("timestamps lie more than 2^53 ns (104 days) from the origin: choose a nearer origin_ns")
    offset = t - origin_ns
    # int64 → float64 is exact below 2^53; dividing by 1e9 rounds once.
    return (offset.to(torch.float64) / 1e9).to(dtype)
