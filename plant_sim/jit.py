"""The one way compiled code is made in this project: numba, nopython, IEEE order, cached on disk.

``fastmath`` stays off (no reassociation, no contraction into fused multiply-adds): the compiled
arithmetic is the same sequence of IEEE operations as the Python it replaces. ``cache=True`` writes
the machine code next to the module (``__pycache__``; numba falls back to the user's cache
directory when that is not writable, and ``NUMBA_CACHE_DIR`` overrides both), so only the first
run on a machine compiles.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba

__all__ = ["njit"]


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(cache=True, fastmath=False, nogil=True)``."""
    return numba.njit(cache=True, fastmath=False, nogil=True)(fn)
