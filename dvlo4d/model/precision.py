"""Float32 islands under mixed precision (``trainer.precision=bf16-mixed`` or ``16-mixed``).

Autocast runs matrix products in bfloat16/float16 (8 or 11 bits of mantissa). That is what the
feature layers want, and what the geometry must not have: a Gauss-Newton normal matrix, a
quaternion product or a warp of points 30 m away lose centimetres in bfloat16, and the pose
loss compares translations of a few centimetres per frame. :func:`float32_region` turns
autocast off inside a function and lifts its half-precision tensor arguments to float32, as
``torch.amp.custom_fwd(cast_inputs=torch.float32)`` does for one device type (PyTorch AMP docs,
"Autocast and Custom Autograd Functions"); float64 inputs stay float64.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable
from typing import Any, TypeVar

import torch

from dvlo4d.geometry import qt_compose

F = TypeVar("F", bound=Callable[..., Any])

HALF_TYPES = (torch.float16, torch.bfloat16)
AUTOCAST_DEVICES = ("cuda", "cpu")


def to_float32(value: Any) -> Any:
    """``value`` with every half-precision tensor in it (also inside lists/tuples) as float32."""
    if torch.is_tensor(value):
        return value.float() if value.dtype in HALF_TYPES else value
    if isinstance(value, (list, tuple)):
        return type(value)(to_float32(v) for v in value)
    return value


def autocast_active() -> list[str]:
    """The device types whose autocast is on here."""
    return [d for d in AUTOCAST_DEVICES if torch.is_autocast_enabled(d)]


def float32_region(fn: F) -> F:
    """Run ``fn`` with autocast off and its half-precision tensor arguments in float32."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        active = autocast_active()
        if not active and not any(torch.is_tensor(a) and a.dtype in HALF_TYPES for a in (*args, *kwargs.values())):
            return fn(*args, **kwargs)
        with contextlib.ExitStack() as stack:
            for device in active:
                stack.enter_context(torch.autocast(device_type=device, enabled=False))
            return fn(*to_float32(args), **{k: to_float32(v) for k, v in kwargs.items()})

    return wrapper  # type: ignore[return-value]


compose_pose = float32_region(qt_compose)  # Section III-C's (q^l, t^l) from a residual, in float32
