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
import numpy as np

__all__ = ["njit", "csr", "csr_matvec"]


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(cache=True, fastmath=False, nogil=True)``."""
    return numba.njit(cache=True, fastmath=False, nogil=True)(fn)


def csr(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(indptr, indices, data)`` of the nonzero entries of ``M`` row by row, in column order: the
    operands of :func:`csr_matvec`. A modal plant's or a controller's update is block-diagonal, so
    a row has a handful of entries where the dense product visits all."""
    M = np.asarray(M, float)
    nz = M != 0.0
    indptr = np.concatenate([[0], np.cumsum(nz.sum(axis=1))]).astype(np.int64)
    rows, cols = np.nonzero(nz)
    return indptr, cols.astype(np.int64), np.ascontiguousarray(M[rows, cols])


@njit
def csr_matvec(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, x: np.ndarray,
               y: np.ndarray) -> None:
    """``y = M x`` over the nonzero entries of ``M`` (:func:`csr`), each row summed left to right."""
    for i in range(indptr.size - 1):
        acc = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            acc += data[k] * x[indices[k]]
        y[i] = acc
