"""Optional fusion of a step's many small tensor operations with ``torch.compile``.

A batched step of the shaper or the ball game issues a few hundred elementwise operations on
tensors of a few thousand entries; in eager mode each costs a few microseconds of dispatch, so
together they cost more than the reservoir's matrix product. ``torch.compile`` (inductor, C++
on the CPU) fuses them into a handful of loops. It needs a C++ compiler and compiles once per
process and shape (tens of seconds, cached on disk across processes), so it is opt-in: the
components take a ``compile`` flag and run eagerly by default.

Compiled and eager results agree to rounding, not bit for bit (vectorised ``exp``/``log``
differ in the last ulp); so do batches of different sizes, whose matrix products BLAS may
round differently.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import torch

F = TypeVar("F", bound=Callable[..., Any])


def fused(fn: F, enabled: bool, options: dict[str, Any] | None = None) -> F:
    """``fn`` itself, or ``fn`` compiled with ``torch.compile`` when ``enabled``.

    ``options`` are inductor settings for this function alone (``torch.compile``'s
    ``options``), for a function whose loops the defaults arrange badly. Settings this torch
    does not accept (renamed in a later version, say) are dropped with a warning: they only
    arrange loops, so ``fn`` compiles without them, with the same results.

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
    compiled = _compile(fn, options)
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


def _compile(fn: Callable[..., Any], options: dict[str, Any] | None = None) -> Callable[..., Any]:
    """``torch.compile`` of ``fn``; a ``functools.partial`` through a frame of its own.

    Dynamo keeps compiled graphs, and counts recompilations against
    ``torch._dynamo.config.recompile_limit`` (8), per code object, and it traces every partial
    through one shared wrapper function: all partials of a process shared one budget, and a
    process with a few shapers of different shapes ran out of it, after which every fused
    function compiled later fell back to eager. A wrapper with a code object of its own gives
    each partial a budget of its own. (Compiling the partial's function with its bound
    arguments passed as keywords at each call avoids the shared wrapper too, but its calls were
    slower: Dynamo then checks the keyword values, a config among them, as inputs every call.)
    """
    if isinstance(fn, functools.partial):
        fn = _own_frame(fn)
    if options:
        try:
            return torch.compile(fn, dynamic=False, fullgraph=True, options=options)
        except RuntimeError as err:  # torch checks the settings' names and types here
            warnings.warn(
                f"inductor options {options} not accepted ({str(err)[:200]}); "
                "compiling without them",
                RuntimeWarning,
                stacklevel=3,
            )
    return torch.compile(fn, dynamic=False, fullgraph=True)


def _own_frame(fn: functools.partial[Any]) -> Callable[..., Any]:
    """A function calling ``fn`` whose code object is its own (named after ``fn``'s function)."""

    def call(*args: Any, **kwargs: Any) -> Any:
        return fn(*args, **kwargs)

    name = getattr(fn.func, "__name__", "partial")
    call.__code__ = call.__code__.replace(co_name=f"fused_{name}")
    return call
