"""Insertion order for batch triangulation: BRIO rounds, each sorted along a Hilbert curve.

Amenta, Choi & Rote (*Incremental constructions con BRIO*, 2003): inserting in random rounds of
geometrically growing size keeps the expected work of randomized insertion, while sorting each
round along a space-filling curve keeps consecutive points close, so point location from the
previous point is a short walk and memory accesses stay local.  The Hilbert index is computed
with Skilling's transpose algorithm (*Programming the Hilbert curve*, AIP Conf. Proc. 707, 2004).
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["hilbert_keys", "brio_order"]

_BITS = 21  # 3 * 21 = 63 bits fit an int64


@njit(cache=True)
def hilbert_keys(points, lo, hi):
    """Hilbert index of each point on a ``2**21`` grid over the box ``[lo, hi]``.

    Parameters
    ----------
    points : (N, 3) float64 array
    lo, hi : (3,) float64 arrays
        Box corners; points outside are clamped.

    Returns
    -------
    (N,) int64 array
    """
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    side = (1 << _BITS) - 1
    scale = np.empty(3, np.float64)
    for d in range(3):
        ext = hi[d] - lo[d]
        scale[d] = side / ext if ext > 0.0 else 0.0
    x = np.empty(3, dtype=np.int64)
    for i in range(n):
        for d in range(3):
            q = (points[i, d] - lo[d]) * scale[d]
            if q < 0.0:
                q = 0.0
            if q > side:
                q = side
            x[d] = np.int64(q)
        # Skilling: axes -> transposed Hilbert index.
        m = np.int64(1) << (_BITS - 1)
        q2 = m
        while q2 > 1:
            p = q2 - 1
            for d in range(3):
                if x[d] & q2:
                    x[0] ^= p
                else:
                    t = (x[0] ^ x[d]) & p
                    x[0] ^= t
                    x[d] ^= t
            q2 >>= 1
        for d in range(1, 3):
            x[d] ^= x[d - 1]
        t = np.int64(0)
        q2 = m
        while q2 > 1:
            if x[2] & q2:
                t ^= q2 - 1
            q2 >>= 1
        for d in range(3):
            x[d] ^= t
        # Interleave the transposed bits, most significant first.
        key = np.int64(0)
        for b in range(_BITS - 1, -1, -1):
            for d in range(3):
                key = (key << 1) | ((x[d] >> b) & 1)
        keys[i] = key
    return keys


def brio_order(points: np.ndarray, *, seed: int = 0, ratio: float = 0.125,
               min_round: int = 2000) -> np.ndarray:
    """Insertion order: BRIO rounds (last round holds ``1 - ratio`` of the points), each round
    sorted by Hilbert index.

    Parameters
    ----------
    points : (N, 3) float64 array
    seed : int
        Seed of the random round assignment (the order is deterministic for a given seed).

    Returns
    -------
    (N,) int64 array
        A permutation of ``range(N)``.
    """
    n = points.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    lo = points.min(axis=0)
    hi = points.max(axis=0)
    keys = hilbert_keys(points, lo, hi)
    perm = np.random.default_rng(seed).permutation(n)
    bounds = [n]
    m = n
    while m > min_round:
        m = int(m * ratio)
        bounds.append(m)
    bounds.append(0)
    bounds.reverse()
    out = np.empty(n, dtype=np.int64)
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            chunk = perm[a:b]
            out[a:b] = chunk[np.argsort(keys[chunk], kind="stable")]
    return out
