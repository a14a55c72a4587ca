"""Atomic 64-bit loads and stores on numpy arrays from compiled code (numba intrinsics).

A compiled loop that spins on a word another process writes (the seqlock ``seq`` of
:mod:`plant_sim.sil.shm`) must read memory every pass: a plain ``a[i]`` in a numba loop is an
ordinary LLVM ``load`` that the optimiser may hoist out of the loop (nothing in the loop writes
it), turning the spin into an endless loop or none. :func:`load_acquire` is an LLVM
``load atomic ... acquire`` and :func:`store_release` a ``store atomic ... release``: never hoisted,
merged or dropped, and ordered as a seqlock needs — no later load or store moves before an
acquire load, no earlier one after a release store (the C11 memory model; Boehm, "Can seqlocks
get along with programming language memory models?", MSPC 2012). On x86-64 both are plain
``mov`` instructions (total store order gives them for free); on ARM they become ``ldar``/``stlr``,
so a seqlock written with them is also correct on weakly ordered CPUs.

The arrays are 1-D, C-contiguous ``int64``/``uint64``/``float64`` views of a segment (the index is
not bounds-checked: the caller's word indices are constants of the layout). :func:`now` is
``time.perf_counter()`` (CLOCK_MONOTONIC) from compiled code.
"""

from __future__ import annotations

import numpy as np
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from plant_sim.jit import njit

__all__ = ["load_acquire", "store_release", "now", "relax", "spin_until_changed", "CLOCK_MONOTONIC",
           "YIELD_AFTER", "YIELD_EVERY"]

CLOCK_MONOTONIC = 1  # what time.perf_counter reads on Linux
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))
_sched_yield = types.ExternalFunction("sched_yield", types.int32())
_WORD = (types.int64, types.uint64, types.float64)
YIELD_AFTER = 2048  # spin passes (≈ 1-2 µs) before a spin starts to offer its core ...
YIELD_EVERY = 64  # ... every this many passes (a sched_yield costs ≈ 0.3-1 µs when nobody takes it)


def _pointer(context, builder, aty, ary_val, idx_val, idx_ty):
    ary = context.make_array(aty)(context, builder, ary_val)
    idx = context.cast(builder, idx_val, idx_ty, types.intp)
    return cgutils.get_item_pointer(context, builder, aty, ary, [idx], wraparound=False)


@intrinsic
def load_acquire(typingctx, arr, idx):
    """``arr[idx]`` as an atomic load with acquire ordering (LLVM ``load atomic acquire``)."""
    if not (isinstance(arr, types.Array) and arr.ndim == 1 and arr.dtype in _WORD
            and isinstance(idx, types.Integer)):
        return None
    sig = arr.dtype(arr, idx)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1], sig.args[1])
        return builder.load_atomic(ptr, ordering="acquire", align=8)

    return sig, codegen


@intrinsic
def store_release(typingctx, arr, idx, val):
    """``arr[idx] = val`` as an atomic store with release ordering (LLVM ``store atomic release``)."""
    if not (isinstance(arr, types.Array) and arr.ndim == 1 and arr.dtype in _WORD
            and isinstance(idx, types.Integer) and isinstance(val, (types.Integer, types.Float))):
        return None
    sig = types.void(arr, idx, val)

    def codegen(context, builder, sig, args):
        aty = sig.args[0]
        ptr = _pointer(context, builder, aty, args[0], args[1], sig.args[1])
        v = context.cast(builder, args[2], sig.args[2], aty.dtype)
        builder.store_atomic(v, ptr, ordering="release", align=8)
        return context.get_dummy_value()

    return sig, codegen


@njit
def now(ts: np.ndarray) -> float:
    """``time.perf_counter()`` from compiled code: CLOCK_MONOTONIC, s (``ts``: an int64 scratch of 2+)."""
    _clock_gettime(CLOCK_MONOTONIC, ts.ctypes)
    return ts[0] + ts[1] * 1e-9


@njit
def relax(k: int) -> None:
    """Pass ``k`` of a spin: past :data:`YIELD_AFTER` passes, every :data:`YIELD_EVERY`-th one
    yields the core (``sched_yield``), so that a peer process waiting to run on this core — two ends
    of a link on one loaded core — runs now rather than at the end of this one's time slice; on
    a core of its own it costs a system call that returns at once."""
    if k > YIELD_AFTER and k % YIELD_EVERY == 0:
        _sched_yield()


@njit
def spin_until_changed(a: np.ndarray, i: int, old: int, max_passes: int) -> int:
    """Spin until ``a[i] != old`` (another thread or process writes it); returns the passes it took,
    ``max_passes`` if it never changed. Nothing else in the loop touches memory or calls out, so a
    hoisted load would show as ``0`` or ``max_passes`` (the test of this module)."""
    k = 0
    while k < max_passes:
        if load_acquire(a, i) != old:
            return k
        k += 1
    return k
