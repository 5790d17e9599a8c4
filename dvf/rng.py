"""Counter-based random numbers (docs/model.md section 8): a uniform is a pure function of its coordinates."""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from dvf.kernel import kernel

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TO_UNIT = 1.0 / float(1 << 53)


class Stream(IntEnum):
    """The independent random streams of a run."""

    EXPLORE = 0  # exploration coin of a node
    ACTION = 1  # uniform random action of an exploring node
    TIE = 2  # tie break among equal greedy actions
    RESET = 3  # resistor levels at an episode start (node 0 = the plant, k = line index)
    ORACLE = 4  # tools only (random settings and restarts of `dvf oracle`), never in a run
    GENERATE = 5  # tools only (`dvf gen`: topology, cities, margins), never in a run
    AGENT = 6  # a user's agent's own draws (node_agent.protocol.Draws.uniform)


def mix(z: np.ndarray) -> np.ndarray:
    """Splitmix64 step over a uint64 array (wrapping arithmetic)."""
    # 0-d inputs become numpy scalars, whose wrap-around warns; the wrap is the point.
    with np.errstate(over="ignore"):
        z = np.asarray(z, dtype=np.uint64) + _GOLDEN
        z = (z ^ (z >> _S30)) * _M1
        z = (z ^ (z >> _S27)) * _M2
        return z ^ (z >> _S31)


def _u64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.int64).astype(np.uint64)


def key(seed, trial, stream, node) -> np.ndarray:
    """Hash of the tick-independent coordinates; broadcast over array arguments."""
    h = mix(_u64(seed))
    h = mix(h ^ _u64(trial))
    h = mix(h ^ _u64(stream))
    return mix(h ^ _u64(node))


def uniform_from_key(k: np.ndarray, tick, idx=0) -> np.ndarray:
    """Uniform in [0, 1) for a precomputed key at (tick, idx)."""
    h = mix(mix(k ^ _u64(tick)) ^ _u64(idx))
    return (h >> _S11).astype(np.float64) * _TO_UNIT


def uniform(seed, trial, stream, node, tick, idx=0) -> np.ndarray:
    """Uniform in [0, 1) at coordinates (seed, trial, stream, node, tick, idx)."""
    return uniform_from_key(key(seed, trial, stream, node), tick, idx)


@kernel
def _mix1(z):
    """mix() of one uint64."""
    z = z + _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@kernel
def _uniform_ticks(keys, tick0, n_ticks):
    out = np.empty((n_ticks, keys.size))
    for t in range(n_ticks):
        tk = np.uint64(tick0 + t)
        for k in range(keys.size):
            h = _mix1(_mix1(keys[k] ^ tk) ^ np.uint64(0))
            out[t, k] = float(h >> _S11) * _TO_UNIT
    return out


def uniform_ticks(keys: np.ndarray, tick0: int, n_ticks: int, compiled: bool) -> np.ndarray:
    """(n_ticks, *keys.shape) uniforms of precomputed keys at ticks tick0 .. tick0 + n_ticks - 1 (idx 0).

    The same numbers as uniform_from_key(keys, tick); compiled for a batch, numpy's vector form otherwise
    (the same integer arithmetic, so the same bits: tests/test_kernels.py).
    """
    if not compiled:
        return uniform_from_key(keys[None], np.arange(tick0, tick0 + n_ticks).reshape((-1,) + (1,) * keys.ndim))
    flat = np.ascontiguousarray(keys, dtype=np.uint64).reshape(-1)
    return _uniform_ticks(flat, int(tick0), int(n_ticks), compiled=True).reshape((n_ticks, *keys.shape))
