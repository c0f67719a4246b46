"""Calling a compiled kernel without numba's per-call dispatch.

A numba dispatcher looks at the type of every argument on every call to find the machine
code for them: measured on this project's kernels, 4.4 µs for a call with 11 arguments
(arrays, ints, floats) whose work takes 0.7 µs, and more for a tuple of 17 arrays. At the
daemon's 7,000 frames a second that dispatch was most of what the "compiled" path cost.

``direct`` does the lookup once, for the types of example arguments, and returns numba's
entry point for exactly those types: called with arguments of the same types it runs the
same machine code (same results, bit for bit) without the lookup. The entry point does not
check types: a caller keeps its arguments' types fixed (arrays it allocated itself, of one
dtype and C layout) and asks again when an array may have been replaced.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba

__all__ = ["direct"]


def direct(dispatcher: Any, *example_args: Any) -> Callable[..., Any]:
    """``dispatcher``'s compiled function for the types of ``example_args`` (loaded from
    numba's cache, or compiled now); ``dispatcher`` itself when numba's JIT is disabled."""
    compile_ = getattr(dispatcher, "compile", None)
    if compile_ is None:  # NUMBA_DISABLE_JIT: a plain Python function
        return dispatcher  # type: ignore[no-any-return]
    sig = tuple(numba.typeof(a) for a in example_args)
    return compile_(sig)  # type: ignore[no-any-return]

