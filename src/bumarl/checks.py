"""Validity checks: of tensors, for the input checks that run on every step, and of the
sizes and dtypes the batched components are built with."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeGuard

import numpy as np
import torch
from torch import Tensor


def all_finite(x: Tensor) -> bool:
    """Whether every entry of ``x`` is finite (no NaN, no inf).

    A sum is finite only if every term is: NaN and inf propagate through it, and ``inf - inf`` is
    NaN. So one reduction and one read-back prove a tensor finite. Only when the sum is not finite
    (a NaN or inf, or finite entries whose sum overflows) does the elementwise test decide.
    ``bool(torch.isfinite(x).all())`` runs four elementwise kernels and a reduction on every call:
    at the sizes of the shaper's per-step inputs (``[100, 4, 8]``) it took 12.7 us against
    1.7 us for this (warm caches, 2 threads).
    """
    if x.is_complex():
        return bool(torch.isfinite(x).all())
    if not x.is_floating_point() or x.numel() == 0:
        return True  # integers and bools are always finite, and an empty tensor has no entry
    x = x.detach()  # a check, not part of any graph
    if x.element_size() == 1:
        x = x.float()  # float8 types have neither sum nor isfinite; float32 holds them exactly
    return math.isfinite(float(x.sum())) or bool(torch.isfinite(x).all())


def check_input(
    name: str,
    x: object,
    shape: Sequence[int],
    *,
    boolean: bool = False,
    finite: bool = True,
    device: tuple[torch.device, str] | None = None,
) -> Tensor:
    """Validate a per-step input: a tensor of ``shape``, bool if ``boolean``, else finite
    (unless not ``finite``: the caller names a non-finite entry itself), on ``device``'s device
    where given (the device and its owner's name, :func:`check_device`).

    Raises ``ValueError`` naming the argument, so that a wrong call fails at its source rather
    than as a broadcasting error (or a silent broadcast) deep inside an update.
    """
    x = _tensor(name, x)
    if boolean:
        if tuple(x.shape) != tuple(shape) or x.dtype != torch.bool:
            raise ValueError(
                f"{name} must be a bool tensor of shape {list(shape)}, got {x.dtype} of shape "
                f"{list(x.shape)}"
            )
    elif tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(x.shape)}")
    if device is not None:
        check_device(name, x, *device)
    if finite and not all_finite(x):  # a bool tensor is finite (all_finite)
        raise ValueError(f"{name} must be finite; got NaN or inf")
    return x


def check_device(name: str, x: Tensor, device: torch.device, owner: str) -> None:
    """Raise ValueError unless ``x`` is on ``device``, that of its ``owner`` (e.g. "the
    exchange's"), which computes on it."""
    if x.device != device:
        raise ValueError(f"{name} must be on {owner} device {device}, got {x.device}")


def _tensor(name: str, x: object) -> Tensor:
    """``x``, if it is a torch.Tensor; else ValueError naming ``name``."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def check_tensors(**tensors: object) -> None:
    """Raise ValueError naming the first argument that is not a torch.Tensor, or not on the
    first one's device (None entries, optional arguments not given, are skipped)."""
    first: tuple[str, torch.device] | None = None
    for name, t in tensors.items():
        if t is None:
            continue
        x = _tensor(name, t)
        if first is None:
            first = (name, x.device)
        else:
            check_device(name, x, first[1], f"{first[0]}'s")


def check_number(
    name: str, value: object, low: float, high: float = math.inf, *, high_open: bool = False
) -> float:
    """``value`` as a float, if it is a real number (a bool or a tensor is not one) in
    ``[low, high]`` (``[low, high)`` if ``high_open``; an infinite ``high`` is open: the number
    must be finite); ValueError naming ``name`` and the range otherwise (NaN fails it)."""
    high_open = high_open or math.isinf(high)
    allowed = (
        f"finite and >= {low:g}"
        if math.isinf(high)
        else f"in [{low:g}, {high:g}{')' if high_open else ']'}"
    )
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number {allowed}, got {value!r}")
    v = float(value)
    if not (low <= v and (v < high if high_open else v <= high)):
        raise ValueError(f"{name} must be {allowed}, got {value}")
    return v


def check_finite(**tensors: Tensor) -> None:
    """Raise ValueError naming the first argument that contains a NaN or an infinity
    (:func:`all_finite` each: one reduction unless something is wrong)."""
    for name, t in tensors.items():
        if not all_finite(t):
            raise ValueError(f"{name} contains NaN or inf")


def check_floating(**tensors: Tensor) -> None:
    """Raise ValueError naming the first argument that is not a floating-point tensor (an
    integer one would have its results cast back to integers, silently truncated)."""
    for name, t in tensors.items():
        if not t.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {t.dtype}")


def is_int(value: object) -> TypeGuard[int | np.integer]:
    """Whether ``value`` is an integer, a NumPy one included; a bool is not."""
    return not isinstance(value, bool) and isinstance(value, int | np.integer)


def check_positive_ints(**values: object) -> None:
    """Raise ValueError naming the first argument that is not an int >= 1 (a NumPy integer is
    one; a bool is not)."""
    for name, value in values.items():
        if not is_int(value) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")


def check_self_index(
    self_index: Sequence[object], n_agents: int, who: str = "receiver", size: str = "n_agents"
) -> None:
    """Raise ValueError unless ``self_index`` names at least one ``who`` (receiver, observer)
    and each one's own reward index is an int in ``[0, n_agents)`` (a bool or 1.0 is not);
    ``size`` is the caller's name for ``n_agents``."""
    if len(self_index) == 0:
        raise ValueError(f"self_index must name at least one {who}, got an empty list")
    bad = [i for i in self_index if not is_int(i) or not 0 <= i < n_agents]
    if bad:
        raise ValueError(
            f"self_index holds each {who}'s own reward index, in [0, {n_agents}) for "
            f"{size}={n_agents}; got {bad[0]!r}"
        )


def check_seed(name: str, value: object) -> int:
    """``value`` as a seed: an integer in ``[0, 2^64)`` (what ``torch.Generator.manual_seed``
    and NumPy's ``SeedSequence`` take), NumPy integers included; ValueError naming ``name``
    otherwise (a bool, a float such as 1.5, which ``int()`` would truncate, a negative or too
    large number)."""
    if not is_int(value):
        raise ValueError(f"{name} must be an int in [0, 2**64), got {value!r}")
    if not 0 <= int(value) < 2**64:
        raise ValueError(f"{name} must be an int in [0, 2**64), got {value}")
    return int(value)


def check_float_dtype(dtype: object, why_not_narrower: str | None = None) -> None:
    """Raise ValueError unless ``dtype`` is a floating-point torch dtype: with an integer one,
    states and parameters would be truncated silently. ``why_not_narrower``: also refuse the
    types narrower than float32 (float16, bfloat16, float8), saying why."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
    if why_not_narrower is not None and torch.finfo(dtype).bits < 32:
        raise ValueError(
            f"dtype must be torch.float32 or torch.float64 ({why_not_narrower}), got {dtype}"
        )
