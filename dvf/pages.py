"""Copies of big arrays that leave their all-zero stretches unwritten, so unvisited table rows take no memory.

A table from np.zeros is mapped page by page only when a page is first written: the rows of states
no run has reached cost nothing. A plain copy (np.array(a, copy=True), a[...] = b) writes every page
of its destination and so maps the whole table. These copies write a block only where the source (or
the destination) holds a nonzero bit: the same bytes, without the pages that are zero on both sides.
"""

from __future__ import annotations

import numpy as np

BLOCK_BYTES = 16384  # four 4 KiB pages: the unit a copy writes or skips


def assign(dst: np.ndarray, src: np.ndarray) -> None:
    """dst[...] = src (same shape and dtype, dst C-contiguous), writing only the blocks nonzero on either side."""
    if dst.shape != src.shape or dst.dtype != src.dtype or not dst.flags.c_contiguous:
        raise ValueError(f"assign needs a C-contiguous {src.dtype}{src.shape} destination, got {dst.dtype}{dst.shape}")
    _assign(dst, src, dst_is_zero=False)


def copy(src: np.ndarray) -> np.ndarray:
    """A C-contiguous copy of src whose all-zero blocks stay unmapped."""
    out = np.zeros(src.shape, dtype=src.dtype)
    _assign(out, src, dst_is_zero=True)  # a fresh map is not read: its first read would fault every page in
    return out


def nonzero_blocks(run: np.ndarray) -> np.ndarray:
    """(blocks,) bool: whether each block of a uint8 run (a whole number of blocks) holds a nonzero bit."""
    # Bits, not values: -0.0 and NaN payloads count as written.
    return _blocks(run).any(axis=1)


def _assign(dst: np.ndarray, src: np.ndarray, dst_is_zero: bool) -> None:
    d, s = _bytes(dst), _bytes(np.ascontiguousarray(src))
    head = d.size - d.size % BLOCK_BYTES
    if head:
        write = nonzero_blocks(s[:head])
        if not dst_is_zero:
            write |= nonzero_blocks(d[:head])
        _blocks(d[:head])[write] = _blocks(s[:head])[write]
    d[head:] = s[head:]  # the last, partial block: always copied


def _bytes(a: np.ndarray) -> np.ndarray:
    return a.reshape(-1).view(np.uint8)


def _blocks(b: np.ndarray) -> np.ndarray:
    """(blocks, words) uint64 view of a byte run whose length is a multiple of BLOCK_BYTES."""
    return b.view(np.uint64).reshape(-1, BLOCK_BYTES // 8)
