"""The knot arguments the two rigid-motion splines share (:class:`~torchspline.SE3Spline` and
:class:`~torchspline.SO3xR3Spline`): either class takes the same knots in any of three forms,

    Spline(poses, order=4, dt=0.1, t0=0.0, trainable=None)              # (*B, N, 4, 4) [[R, p], [0, 1]]
    Spline(rotations, positions, order=4, dt=0.1, t0=0.0, ...)          # (*B, N, 3, 3) and (*B, N, 3)
    Spline((rotations, positions), order=4, ...)                        # the pair as one argument

with order, dt, t0 and trainable positional or by keyword in every form (the second positional
argument is the positions when it is a tensor, else the order: so ``SE3Spline(poses, 4, 0.1)``
and ``SO3xR3Spline(rotations, positions, 4, 0.1)``, the calls each class took before, both stay).
"""

from __future__ import annotations

import inspect
import numbers

from torch import Tensor

from .. import _validation as V
from ..lie import se3

_P = inspect.Parameter
_OPTIONS = (
    _P("order", _P.POSITIONAL_OR_KEYWORD, default=4),
    _P("dt", _P.POSITIONAL_OR_KEYWORD, default=1.0),
    _P("t0", _P.POSITIONAL_OR_KEYWORD, default=0.0),
    _P("trainable", _P.POSITIONAL_OR_KEYWORD, default=None),
)


def signatures(first: str) -> tuple[inspect.Signature, inspect.Signature]:
    """(with positions, without): the two signatures of a constructor whose first argument is
    called ``first`` (the knots, or the rotations)."""
    head = _P(first, _P.POSITIONAL_OR_KEYWORD)
    positions = _P("positions", _P.POSITIONAL_OR_KEYWORD, default=None)
    return inspect.Signature((head, positions, *_OPTIONS)), inspect.Signature((head, *_OPTIONS))


def init_signature(first: str) -> inspect.Signature:
    """The signature ``help()`` shows for the constructor (self, ``first``, positions, order, dt, t0, trainable)."""
    with_positions, _ = signatures(first)
    return with_positions.replace(parameters=[_P("self", _P.POSITIONAL_ONLY), *with_positions.parameters.values()])


def parse(cls_name: str, first: str, args: tuple, kwargs: dict) -> tuple[object, object, int, float, float, bool | None]:
    """(knots or rotations, positions or None, order, dt, t0, trainable) from a constructor's
    arguments; TypeError (naming ``cls_name``) for arguments neither signature takes."""
    with_positions, without = signatures(first)
    # The second positional argument is the positions unless it is a number (then it is the order).
    legacy = len(args) >= 2 and isinstance(args[1], numbers.Real) and not isinstance(args[1], Tensor)
    signature = without if legacy else with_positions
    try:
        bound = signature.bind(*args, **kwargs)
    except TypeError as error:
        raise TypeError(f"{cls_name}{signature}: {error}") from None
    bound.apply_defaults()
    values = bound.arguments
    return values[first], values.get("positions"), values["order"], values["dt"], values["t0"], values["trainable"]


def _forms(cls_name: str) -> str:
    return (
        f"{cls_name} takes poses (*B, N, 4, 4), rotations (*B, N, 3, 3) with positions (*B, N, 3), "
        "or a (rotations, positions) pair"
    )


def _check_poses_shape(cls_name: str, knots: Tensor) -> None:
    try:
        V.check_knot_shape(knots, "knots", (4, 4), 0)
    except ValueError as error:
        raise ValueError(f"{error} ({_forms(cls_name)})") from None


def split(cls_name: str, first: object, positions: object) -> tuple[Tensor, Tensor]:
    """(rotations (*B, N, 3, 3), positions (*B, N, 3)) from any of the three knot forms (shapes
    checked, with errors that say which forms there are; the values of poses are checked here,
    those of rotations and positions by the caller)."""
    if isinstance(first, (tuple, list)):
        if positions is not None:
            raise TypeError(f"{_forms(cls_name)}: got a pair and positions as well")
        if len(first) != 2:
            raise ValueError(f"{_forms(cls_name)}: got a sequence of {len(first)}")
        first, positions = first
    if positions is None:
        first = V.check_tensor(first, "knots")
        _check_poses_shape(cls_name, first)
        V.check_finite(first.detach(), "knots")
        V.check_transforms(first.detach(), "knots")
        return first[..., :3, :3], first[..., :3, 3]
    first, positions = V.check_tensor(first, "rotations"), V.check_tensor(positions, "positions")
    V.check_knot_shape(positions, "positions", (3,), 0)
    V.check_knot_shape(first, "rotations", (3, 3), 0)
    if positions.shape[:-1] != first.shape[:-2]:
        raise ValueError(
            f"rotations {tuple(first.shape)} and positions {tuple(positions.shape)} must have the same batch shape "
            "and number of knots: (*B, N, 3, 3) and (*B, N, 3)"
        )
    return first, positions


def poses(cls_name: str, first: object, positions: object) -> Tensor:
    """(*B, N, 4, 4) homogeneous knots from any of the three forms (a given (*B, N, 4, 4) tensor
    itself, so that an autograd graph through it stays as it was; its values are checked by the
    spline)."""
    if positions is None and not isinstance(first, (tuple, list)):
        first = V.check_tensor(first, "knots")
        _check_poses_shape(cls_name, first)
        return first
    rotations, positions = split(cls_name, first, positions)
    V.check_placement(positions, "positions", rotations.dtype, rotations.device, "rotations")
    return se3.from_rotation_translation(rotations, positions)


__all__ = ["init_signature", "parse", "poses", "signatures", "split"]
