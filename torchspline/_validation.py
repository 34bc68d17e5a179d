"""Input checks shared by the spline modules: every bad input raises a ValueError or TypeError
that names the offending argument, its shape or value — never a silent clamp or NaN."""

from __future__ import annotations

import contextlib
import contextvars
import math
import numbers
import operator
from collections.abc import Iterator
from typing import SupportsIndex, cast

import torch
from torch import Tensor

from ._tracing import functorch_wrapped

SUPPORTED_DTYPES = (torch.float32, torch.float64)


DT_RANGE = (1e-30, 1e30)  # s

# Value checks (finite values, knots on the manifold, query times in range) read the data and so
# cost a host synchronization each; shape, dtype and device checks are free and always run.
_VALUE_CHECKS = contextvars.ContextVar("torchspline_value_checks", default=True)


def checks_enabled() -> bool:
    """Whether the value checks (finite, on the manifold, times in range) run; see :func:`unchecked`.

    Never while torch.compile traces: a check is data-dependent control flow (and dynamo cannot
    trace the context variable), so compiled code runs without them, as under :func:`unchecked`."""
    return not torch.compiler.is_compiling() and _VALUE_CHECKS.get()


def set_checks(enabled: bool) -> None:
    """Turn the value checks on (the default) or off for the current thread / context."""
    _VALUE_CHECKS.set(bool(enabled))


@contextlib.contextmanager
def unchecked() -> Iterator[None]:
    """Skip the value checks inside the block, for hot loops whose inputs are known to be valid.

    Shape, dtype and device checks still run. What is skipped: non-finite values in knots, times
    and tangents, knots off the manifold, and query times outside [t0, t_max] (those are clamped to
    the nearest segment instead of raising, so a wrong time gives a wrong value, not an error).

        with ts.unchecked():
            for step in range(10_000):
                out = spline.evaluate(t)
    """
    token = _VALUE_CHECKS.set(False)
    try:
        yield
    finally:
        _VALUE_CHECKS.reset(token)


def manifold_tolerance(dtype: torch.dtype) -> float:
    """Max |RᵀR - I| (and |bottom row - [0,0,0,1]|) accepted for a knot: 1e-6 in float64, 1e-4 in float32.

    Loose enough for rotations read from files with ~7 significant digits or composed in float32,
    tight enough that a non-rotation is never accepted; ``torchspline.so3.project`` cleans data
    that is further off.
    """
    return 1e-6 if dtype == torch.float64 else 1e-4


# The largest spline order k accepted. The blending matrices (torchspline.basis) are computed exactly
# in rational arithmetic, at a cost that grows like k⁴ or faster: up to k = 32 a spline's first
# evaluation stays well under a second; beyond it the cost keeps growing (seconds from about
# k = 150, hours at k = 1000). The native kernels take k ≤ 16 (torchspline.splines._native.MAX_ORDER);
# orders 17..32 run on the torch kernels.
MAX_SPLINE_ORDER = 32


def check_order(order: object) -> int:
    """k as a Python int (numpy integers accepted) in 2..:data:`MAX_SPLINE_ORDER`; bools, floats,
    k < 2 and k > 32 are rejected (see :data:`MAX_SPLINE_ORDER` for why there is an upper limit)."""
    try:
        k = operator.index(cast(SupportsIndex, order)) if not isinstance(order, bool) else None  # TypeError if not
    except TypeError:
        k = None
    if k is None or k < 2:
        raise ValueError(f"order must be an integer >= 2 (k = degree + 1), got {order!r}")
    if k > MAX_SPLINE_ORDER:
        raise ValueError(
            f"order must be at most {MAX_SPLINE_ORDER} (k = degree + 1), got {k}: the blending matrices are "
            "computed exactly in rational arithmetic at a cost that grows like k⁴ (hours at k = 1000); "
            f"k ≤ {MAX_SPLINE_ORDER} keeps it well under a second"
        )
    return k


def check_derivatives(derivatives: object, highest: int) -> int:
    """The number of time derivatives requested: an int in 0..highest."""
    if isinstance(derivatives, bool) or not isinstance(derivatives, int) or not 0 <= derivatives <= highest:
        raise ValueError(f"derivatives must be an integer in 0..{highest}, got {derivatives!r}")
    return derivatives


def _as_real(value: object, name: str) -> float:
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(f"{name} must be a scalar, got a tensor of shape {tuple(value.shape)}")
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def check_real(value: object, name: str) -> float:
    """A finite real number (or one-element tensor) as a Python float."""
    return _as_real(value, name)


def check_time_parameters(dt: object, t0: object) -> tuple[float, float]:
    """dt finite and > 0, t0 finite; both returned as Python floats (double precision)."""
    dt, t0 = _as_real(dt, "dt"), _as_real(t0, "t0")
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    if not DT_RANGE[0] <= dt <= DT_RANGE[1]:  # derivatives divide by dt³, which must stay a normal double
        raise ValueError(f"dt must lie in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s, got {dt:g}")
    return dt, t0


def check_tensor(x: object, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {x.dtype}")
    reject_meta(x, name)  # no data: the value checks (finite, on the manifold, times) cannot run
    return x


def checks_apply(x: Tensor) -> bool:
    """Whether the value checks run on ``x``: they are on, and ``x`` holds values rather than being
    traced. Under torch.compile or a torch.func transform (vmap, grad, jacrev, …) a check would be
    data-dependent control flow, which those cannot trace; the values are checked where they are
    real (e.g. outside the transform), as the query-time checks are."""
    return checks_enabled() and not functorch_wrapped(x)


def check_finite(x: Tensor, name: str) -> None:
    if not checks_apply(x):
        return
    if not bool(torch.isfinite(x).all()):
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise ValueError(f"{name} contains non-finite values (first at index {bad})")


def check_knot_shape(knots: Tensor, name: str, trailing: tuple[int, ...], order: int) -> None:
    """knots must be (*B, N, *trailing) with N >= order."""
    expected = "(*B, N, " + ", ".join(map(str, trailing)) + ")"
    if knots.ndim < 1 + len(trailing) or tuple(knots.shape[knots.ndim - len(trailing) :]) != trailing:
        raise ValueError(f"{name} must have shape {expected}, got {tuple(knots.shape)}")
    n = knots.shape[-1 - len(trailing)]
    if n < order:
        raise ValueError(f"{name}: a spline of order {order} needs at least {order} knots, got N = {n}")


def _determinants(R: Tensor) -> Tensor:
    """det R (...,) of (..., n, n): the closed forms for n = 2 and 3 (elementwise, far cheaper than
    the LU factorization of torch.linalg.det on many small matrices), linalg.det otherwise."""
    n = R.shape[-1]
    if n == 3:
        return (torch.linalg.cross(R[..., 0, :], R[..., 1, :], dim=-1) * R[..., 2, :]).sum(-1)
    if n == 2:
        return R[..., 0, 0] * R[..., 1, 1] - R[..., 0, 1] * R[..., 1, 0]
    return torch.linalg.det(R)


def rotation_errors(R: Tensor) -> tuple[Tensor, Tensor]:
    """Per matrix of R (..., n, n): max |RᵀR − I| and det R, both (...,). An orthonormal R has det
    ±1, so a negative determinant of a matrix that passes the first test is a reflection; NaN
    entries give a NaN error."""
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    return (R.transpose(-1, -2) @ R - eye).abs().amax((-2, -1)), _determinants(R)


def check_rotations(R: Tensor, name: str) -> None:
    """R (..., n, n) must be orthonormal with det +1 within :func:`manifold_tolerance`."""
    if not checks_apply(R) or not R.numel():
        return
    tol = manifold_tolerance(R.dtype)
    ortho, det = rotation_errors(R)
    # One host sync for both tests (amax propagates NaN, which fails the first).
    ortho_error, smallest_det = torch.stack((ortho.amax(), det.amin())).tolist()
    if not ortho_error <= tol:
        raise ValueError(
            f"{name} are not rotation matrices: max |RᵀR - I| = {ortho_error:.3g} > {tol:g} "
            f"(use torchspline.so{R.shape[-1]}.project to clean noisy rotations)"
        )
    if smallest_det < 0:
        raise ValueError(f"{name} contain reflections (det = -1), not rotations")


def check_transforms(T: Tensor, name: str) -> None:
    """T (..., n+1, n+1) must be [[R, p], [0, 1]] with R a rotation (SE(3): n = 3, SE(2): n = 2)."""
    if not checks_apply(T):
        return
    tol = manifold_tolerance(T.dtype)
    n = T.shape[-1] - 1
    bottom = torch.zeros(n + 1, dtype=T.dtype, device=T.device)
    bottom[n] = 1.0
    err = (T[..., n, :] - bottom).abs().amax() if T.numel() else torch.tensor(0.0)
    if not float(err) <= tol:  # also catches NaN
        row = "[" + ", ".join(["0"] * n + ["1"]) + "]"
        group = f"SE({n})"
        raise ValueError(f"{name} are not {group} matrices: last row differs from {row} by {float(err):.3g}")
    check_rotations(T[..., :n, :n], f"{name} rotation blocks")


def check_placement(x: Tensor, name: str, dtype: torch.dtype, device: torch.device, other: str) -> None:
    """x must have the given dtype and device (those of ``other``)."""
    if x.dtype != dtype:
        raise TypeError(f"{name} ({x.dtype}) must have the same dtype as {other} ({dtype})")
    if x.device != device:
        raise ValueError(f"{name} (on {x.device}) must be on the same device as {other} ({device})")


def broadcast_batch(batch: tuple[int, ...], other: tuple[int, ...], what: str) -> tuple[int, ...]:
    try:
        return tuple(torch.broadcast_shapes(batch, other))
    except RuntimeError:
        raise ValueError(f"batch shapes do not broadcast: knots {batch} vs {what} {other}") from None


def _trailing_text(trailing: tuple[int, ...]) -> str:
    return "(..., " + ", ".join(map(str, trailing)) + ")"


def check_lie_tensor(x: object, name: str, trailing: tuple[int, ...]) -> Tensor:
    """x must be a float32/float64 tensor of shape (..., *trailing). Reads no tensor data (no host
    sync), so it is free under torch.compile / functorch; raises TypeError or ValueError."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {_trailing_text(trailing)}, got {type(x).__name__}")
    if x.dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {x.dtype}")
    n = len(trailing)
    if x.ndim < n or tuple(x.shape[x.ndim - n :]) != trailing:
        raise ValueError(f"{name} must have shape {_trailing_text(trailing)}, got {tuple(x.shape)}")
    return x


def check_lie_pair(
    a: object, a_name: str, a_trailing: tuple[int, ...], b: object, b_name: str, b_trailing: tuple[int, ...]
) -> tuple[int, ...]:
    """Both arguments checked by :func:`check_lie_tensor`, with the same dtype and device and
    broadcastable batch shapes; returns the broadcast batch shape. Reads no tensor data."""
    a = check_lie_tensor(a, a_name, a_trailing)
    b = check_lie_tensor(b, b_name, b_trailing)
    if a.dtype != b.dtype:
        raise TypeError(f"{a_name} ({a.dtype}) and {b_name} ({b.dtype}) must have the same dtype")
    if a.device != b.device:
        raise ValueError(f"{a_name} (on {a.device}) and {b_name} (on {b.device}) must be on the same device")
    a_batch = tuple(a.shape[: a.ndim - len(a_trailing)])
    b_batch = tuple(b.shape[: b.ndim - len(b_trailing)])
    if a_batch == b_batch:
        return a_batch
    # Broadcast by hand: torch.broadcast_shapes costs tens of microseconds per call.
    n = max(len(a_batch), len(b_batch))
    a_full = (1,) * (n - len(a_batch)) + a_batch
    b_full = (1,) * (n - len(b_batch)) + b_batch
    out = []
    for x, y in zip(a_full, b_full):
        if x != y and x != 1 and y != 1:
            raise ValueError(f"batch shapes do not broadcast: {a_name} {tuple(a.shape)} vs {b_name} {tuple(b.shape)}")
        out.append(y if x == 1 else x)
    return tuple(out)


# ---- helpers for priors, fitting and estimation (appended) -------------------------------------------
def reject_meta(x: object, name: str) -> None:
    """Raise a ValueError if x is a tensor on the meta device (no data: value checks cannot run)."""
    if isinstance(x, Tensor) and x.device.type == "meta":
        raise ValueError(f"{name} is on the meta device; torchspline needs tensors with data (cpu, cuda, …)")


def check_positive_real(value: object, name: str, *, allow_zero: bool = False) -> float:
    """A finite real number > 0 (≥ 0 with ``allow_zero``), or a one-element tensor, as a float;
    bools are rejected."""
    reject_meta(value, name)
    value = _as_real(value, name)
    if value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'≥' if allow_zero else '>'} 0, got {value}")
    return value


def check_int(value: object, name: str, low: int | None = None) -> int:
    """An integer (numpy integers accepted, bools rejected), optionally ≥ low, as a Python int."""
    try:
        n = operator.index(cast(SupportsIndex, value)) if not isinstance(value, bool) else None  # TypeError if not
    except TypeError:
        n = None
    if n is None:
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if low is not None and n < low:
        raise ValueError(f"{name} must be an integer ≥ {low}, got {n}")
    return n
