"""Batch padding: the one place a batch is rounded up to a compiled size.

A jitted program is compiled once per input shape, so every batched call pads
its batch to one of a few sizes (a quantum times a power of two) by repeating
its last row; callers slice the padded rows off the result. Programs are then
reused across inputs of nearby sizes instead of compiled for each.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["bucket_size", "pad_rows", "pad_array", "chunk_starts"]


def bucket_size(n: int, quantum: int = 16, cap: int | None = None) -> int:
    """The compiled batch size for ``n`` items: ``quantum * 2**k >= n``, at most ``cap``.

    Parameters
    ----------
    n : int
        Items in the batch (>= 1).
    quantum : int
        Smallest batch compiled.
    cap : int, optional
        Largest batch compiled: larger batches are cut into chunks of ``cap``
        (see :func:`chunk_starts`).
    """
    if n < 1:
        raise ValueError(f"a batch needs at least one item, not {n}")
    m = quantum
    while m < n and (cap is None or m < cap):
        m *= 2
    return m if cap is None else min(m, cap)


def pad_rows(items: Sequence, size: int) -> list:
    """``items`` as a list of length ``size``, the last item repeated."""
    items = list(items)
    if not items or size < len(items):
        raise ValueError(f"cannot pad {len(items)} items to {size}")
    return items + [items[-1]] * (size - len(items))


def pad_array(x: np.ndarray, size: int) -> np.ndarray:
    """``x`` (k, ...) padded along axis 0 to (size, ...) by repeating its last row."""
    x = np.asarray(x)
    k = x.shape[0]
    if k == 0 or size < k:
        raise ValueError(f"cannot pad {k} rows to {size}")
    return x if k == size else np.concatenate([x, np.repeat(x[-1:], size - k, axis=0)])


def chunk_starts(n: int, size: int) -> range:
    """Start indices of the chunks of ``size`` covering ``n`` items."""
    return range(0, n, size)
