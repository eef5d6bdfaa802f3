"""Optional fusion of a step's many small tensor operations with ``torch.compile``.

A batched step of the shaper or the ball game issues a few hundred elementwise operations on
tensors of a few thousand entries; in eager mode each costs a few microseconds of dispatch, so
together they cost more than the reservoir's matrix product. ``torch.compile`` (inductor, C++
on the CPU) fuses them into a handful of loops. It needs a C++ compiler and compiles once per
process and shape (tens of seconds, cached on disk across processes), so it is opt-in: the
components take a ``compile`` flag and run eagerly by default.

Compiled and eager results agree to rounding, not bit for bit (vectorised ``exp``/``log``
differ in the last ulp), and a compiled batch of B trials is not bit-identical to B single
trials; both are in eager mode.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import torch

F = TypeVar("F", bound=Callable[..., Any])


def fused(fn: F, enabled: bool) -> F:
    """``fn`` itself, or ``fn`` compiled with ``torch.compile`` when ``enabled``.

    ``fn`` must be a tensor function without data-dependent Python control flow and without
    side effects other than in-place updates of its tensor arguments (the predictor's
    ``readout_step`` and t-Adam's ``fused_step`` update theirs). If
    compiling fails (no C++ compiler, an unsupported operation), a warning names the error and
    ``fn`` runs eagerly from then on, with the same results up to rounding.
    """
    if not enabled:
        return fn
    # Inductor's own use of a deprecated torch helper warns on every compilation; it is not
    # the caller's to act on.
    warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch\._inductor")
    compiled = _compile(fn)
    current: list[Callable[..., Any]] = [compiled]

    def call(*args: Any, **kwargs: Any) -> Any:
        if current[0] is fn:
            return fn(*args, **kwargs)
        try:
            return current[0](*args, **kwargs)
        except Exception as err:  # inductor raises many kinds; eager re-raises real errors
            warnings.warn(
                f"torch.compile of {getattr(fn, '__name__', fn)!r} failed "
                f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}); "
                "running eagerly",
                RuntimeWarning,
                stacklevel=2,
            )
            current[0] = fn
            return fn(*args, **kwargs)

    return call  # type: ignore[return-value]


def _compile(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``torch.compile`` of ``fn``; of a ``functools.partial``'s function, with its bound
    arguments passed at each call.

    Dynamo traces every partial through one wrapper function of its own, so all partials in a
    process would share that wrapper's recompilation budget (``torch._dynamo.config.
    recompile_limit``, 8 graphs): a process with a few shapers of different shapes ran out of
    it, and every fused function compiled after that fell back to eager. Compiled as itself,
    each function has a budget of its own.
    """
    if not isinstance(fn, functools.partial):
        return torch.compile(fn, dynamic=False, fullgraph=True)
    inner = torch.compile(fn.func, dynamic=False, fullgraph=True)
    bound, keywords = fn.args, fn.keywords

    def call(*args: Any, **kwargs: Any) -> Any:
        return inner(*bound, *args, **{**keywords, **kwargs})

    return call
