"""Calling a compiled kernel without numba's per-call dispatch.

A numba dispatcher looks at the type of every argument on every call to find the machine
code for them. Measured on this project's kernels (``bench/bench_dispatch.py``, krang-drive-1's
frames, garbage collector on as in a plain script): ``frame_kernel.decode``'s 11 arguments
0.79 µs a call against 0.48 µs through the entry point; the daemon's per-frame estimator call
(``estimate_frame``: 17 arguments, one of them a tuple of 17 arrays) 7.81 against 6.54 µs a
frame, a sixth of it. (A first measurement in a script holding 100,000 live objects gave
4.4 µs for 11 arguments: the garbage collector's passes, not the lookup.)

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

