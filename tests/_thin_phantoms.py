"""Label maps of thin structures whose voxel volumes are the reference (tests/test_thin.py)."""
from __future__ import annotations

import numpy as np


def sheets(n: int = 48) -> np.ndarray:
    """Three sheets one voxel thick along k (height fields over i, j): flat (label 1), a tilted
    plane (2) and a wavy one (3), each over the same square, apart from one another."""
    arr = np.zeros((n, n, n), np.int32)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    box = (i >= 6) & (i < n - 6) & (j >= 6) & (j < n - 6)
    arr[box, 6] = 1
    k2 = np.rint(14 + 0.3 * i + 0.2 * j).astype(int)
    arr[i[box], j[box], k2[box]] = 2
    k3 = np.rint(n - 8 + 3 * np.sin(i / 6.0) * np.cos(j / 7.0)).astype(int)
    arr[i[box], j[box], k3[box]] = 3
    return arr


def _capsule(arr, p, q, r, value):
    """Paint the voxels whose centres are within ``r`` of the segment ``pq``."""
    lo = np.maximum(np.floor(np.minimum(p, q) - r - 1).astype(int), 0)
    hi = np.minimum(np.ceil(np.maximum(p, q) + r + 2).astype(int), arr.shape)
    g = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), axis=-1).astype(float)
    v = q - p
    t = np.clip(((g - p) @ v) / (v @ v), 0.0, 1.0)
    d = np.linalg.norm(g - (p + t[..., None] * v), axis=-1)
    block = arr[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    block[d <= r] = value


def vessel_tree(n: int = 64, *, r_max: float = 3.0, r_min: float = 1.0, seed: int = 3) -> np.ndarray:
    """A binary tree of tubes (label 1) from radius ``r_max`` down to ``r_min`` voxels,
    branching in random directions from a trunk along k."""
    rng = np.random.default_rng(seed)
    arr = np.zeros((n, n, n), np.int32)
    shape = np.array(arr.shape, float)

    def grow(p, d, r):
        length = 8.0 + 10.0 * np.sqrt(r / r_max)
        q = np.clip(p + d * length, r + 2, shape - r - 3)
        _capsule(arr, p, q, r, 1)
        if r <= r_min + 1e-9:
            return
        for s in (-1.0, 1.0):
            nd = d + s * 0.8 * np.cross(d, rng.normal(size=3))
            grow(q, nd / np.linalg.norm(nd), max(r_min, 0.7 * r))

    grow(np.array([n / 2, n / 2, 6.0]), np.array([0.0, 0.0, 1.0]), r_max)
    return arr
