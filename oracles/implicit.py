"""Implicit-function oracles: labels from callables ``f(points) -> values`` (negative inside).

Building blocks (``Sphere``, ``Ellipsoid``, ``Torus``, ``HalfSpace``) are callables, and
``union``/``intersection``/``difference`` combine callables into callables (min, max, and
``max(f, -g)``), so CSG trees are plain nested calls.
"""
from __future__ import annotations

import logging
import math
from typing import Callable, Sequence

import numpy as np

from .base import Oracle, OracleError, as_points, check_positive, check_vec3

logger = logging.getLogger(__name__)

__all__ = [
    "Implicit",
    "Sphere",
    "Ellipsoid",
    "Torus",
    "HalfSpace",
    "union",
    "intersection",
    "difference",
]

#: seed_points refuses sampling grids with more nodes than this (pass a coarser spacing).
MAX_SEED_GRID_NODES = 64_000_000


# ----------------------------------------------------------------------------------------
# primitives (callables with a negative inside)


class Sphere:
    """``|p - center| - radius``: the exact signed distance to a sphere."""

    def __init__(self, center=(0.0, 0.0, 0.0), radius: float = 1.0):
        self.center = check_vec3(center, "center")
        self.radius = check_positive(radius, "radius")

    def __call__(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        return np.sqrt(np.sum((p - self.center) ** 2, axis=1)) - self.radius

    def __repr__(self) -> str:
        return f"Sphere(center={self.center.tolist()}, radius={self.radius})"


class Ellipsoid:
    """``|R^T (p - c) / axes| - 1``: negative inside an ellipsoid.

    Parameters
    ----------
    center : (3,)
    axes : (3,) semi-axis lengths
    rotation : (3, 3), optional
        Orthonormal; its columns are the directions of the three semi-axes in world space.
    """

    def __init__(self, center=(0.0, 0.0, 0.0), axes=(1.0, 1.0, 1.0), rotation=None):
        self.center = check_vec3(center, "center")
        self.axes = check_vec3(axes, "axes")
        if np.any(self.axes <= 0):
            raise OracleError(f"axes: semi-axes must be positive, got {self.axes.tolist()}")
        rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        if rot.shape != (3, 3) or np.abs(rot.T @ rot - np.eye(3)).max() > 1e-9:
            raise OracleError("rotation: expected an orthonormal 3x3 matrix")
        self.rotation = rot

    def local(self, points) -> np.ndarray:
        """Coordinates ``(N, 3)`` in the ellipsoid's frame (axes along x, y, z)."""
        # einsum: numpy's matmul of a tall (N, 3) by a (3, 3) is several times slower
        return np.einsum("ni,ij->nj", np.asarray(points, dtype=np.float64) - self.center, self.rotation, optimize=False)

    def __call__(self, points) -> np.ndarray:
        q = self.local(points) / self.axes
        return np.sqrt(np.sum(q * q, axis=1)) - 1.0

    @property
    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * float(np.prod(self.axes))

    def __repr__(self) -> str:
        return f"Ellipsoid(center={self.center.tolist()}, axes={self.axes.tolist()})"


class Torus:
    """``sqrt((rho - R)^2 + z^2) - r`` about the z axis through ``center``: exact signed distance."""

    def __init__(self, center=(0.0, 0.0, 0.0), R: float = 2.0, r: float = 1.0):
        self.center = check_vec3(center, "center")
        self.R = check_positive(R, "R")
        self.r = check_positive(r, "r")
        if self.r >= self.R:
            raise OracleError(f"r: the tube radius must be smaller than R (r={self.r}, R={self.R})")

    def __call__(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64) - self.center
        rho = np.hypot(p[:, 0], p[:, 1])
        return np.hypot(rho - self.R, p[:, 2]) - self.r


class HalfSpace:
    """``n . p - offset`` with unit normal ``n``: negative on the side opposite to ``n``."""

    def __init__(self, normal=(0.0, 0.0, 1.0), offset: float = 0.0):
        n = check_vec3(normal, "normal")
        length = float(np.linalg.norm(n))
        if length == 0:
            raise OracleError("normal: must be non-zero")
        self.normal = n / length
        self.offset = float(offset)

    def __call__(self, points) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.normal - self.offset


class _Combined:
    def __init__(self, op: str, functions: Sequence[Callable]):
        if len(functions) < 1:
            raise OracleError(f"{op}: needs at least one function")
        for k, f in enumerate(functions):
            if not callable(f):
                raise OracleError(f"{op}: argument {k} is not callable ({f!r})")
        self.op = op
        self.functions = tuple(functions)

    def __call__(self, points) -> np.ndarray:
        values = [np.asarray(f(points), dtype=np.float64) for f in self.functions]
        if self.op == "union":
            return np.minimum.reduce(values)
        if self.op == "intersection":
            return np.maximum.reduce(values)
        return np.maximum(values[0], -values[1])

    def __repr__(self) -> str:
        return f"{self.op}({', '.join(map(repr, self.functions))})"


def union(*functions: Callable) -> Callable:
    """Pointwise minimum: inside any of the functions."""
    return _Combined("union", functions)


def intersection(*functions: Callable) -> Callable:
    """Pointwise maximum: inside all of the functions."""
    return _Combined("intersection", functions)


def difference(f: Callable, g: Callable) -> Callable:
    """``max(f, -g)``: inside ``f`` and outside ``g``."""
    return _Combined("difference", (f, g))


# ----------------------------------------------------------------------------------------
# the oracle


class Implicit(Oracle):
    """Oracle of regions given by implicit functions.

    Parameters
    ----------
    functions : sequence of callables
        ``f(points (N, 3) float64) -> (N,)`` values, negative inside region ``k``.
    labels : sequence of int
        The label of each region (``>= 0``; several regions may share a label, and a region
        of label 0 carves a hole).
    bbox : ((3,), (3,))
        World box ``(lo, hi)`` outside which the label is 0.
    resolution : float
        The smallest feature size the oracle must resolve: bisection stops at
        ``relative_error * resolution`` and ``seed_points`` samples a grid of this spacing.
    priorities : sequence of numbers, optional
        Where regions overlap, the one with the highest priority wins; equal priorities go
        to the later function. Default: the order given (later functions win).
    """

    def __init__(self, functions, *, labels, bbox, resolution, priorities=None):
        funcs = list(functions)
        if not funcs:
            raise OracleError("functions: needs at least one function")
        for k, f in enumerate(funcs):
            if not callable(f):
                raise OracleError(f"functions: entry {k} is not callable ({f!r})")
        labs = np.asarray(labels)
        if labs.shape != (len(funcs),) or labs.dtype.kind not in "iu":
            raise OracleError(f"labels: expected {len(funcs)} integer labels, got {labels!r}")
        if np.any(labs < 0) or np.any(labs > np.iinfo(np.int32).max):
            raise OracleError(f"labels: labels must be int32 integers >= 0, got {labs.tolist()}")
        if not np.any(labs > 0):
            raise OracleError("labels: at least one region must have a non-zero label")
        try:
            lo, hi = bbox
        except (TypeError, ValueError):
            raise OracleError(f"bbox: expected (lo, hi), got {bbox!r}") from None
        lo = check_vec3(lo, "bbox lo")
        hi = check_vec3(hi, "bbox hi")
        if np.any(hi <= lo):
            raise OracleError(f"bbox: expected lo < hi on every axis, got {lo.tolist()}, {hi.tolist()}")
        if priorities is None:
            prio = np.arange(len(funcs), dtype=np.float64)
        else:
            prio = np.asarray(priorities, dtype=np.float64)
            if prio.shape != (len(funcs),) or not np.all(np.isfinite(prio)):
                raise OracleError(f"priorities: expected {len(funcs)} finite numbers, got {priorities!r}")
        self._functions = funcs
        self._labels = labs.astype(np.int32)
        self._order = np.argsort(prio, kind="stable")
        self._priorities = prio
        self._lo = lo
        self._hi = hi
        self._resolution = check_positive(resolution, "resolution")
        self._label_values = np.unique(self._labels[self._labels > 0]).astype(np.int32)

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self._lo.copy(), self._hi.copy()

    @property
    def resolution(self) -> float:
        return self._resolution

    @property
    def label_values(self) -> np.ndarray:
        return self._label_values.copy()

    @property
    def functions(self) -> list:
        return list(self._functions)

    def labels(self, points) -> np.ndarray:
        """Labels ``(N,) int32`` of world points ``(N, 3)``: the highest-priority region
        whose function is negative, 0 where none is or outside the bbox."""
        pts = as_points(points)
        out = np.zeros(pts.shape[0], dtype=np.int32)
        inside = np.all((pts >= self._lo) & (pts <= self._hi), axis=1)
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            return out
        sub = pts[idx]
        lab = np.zeros(idx.size, dtype=np.int32)
        for k in self._order:
            values = np.asarray(self._functions[k](sub), dtype=np.float64).reshape(-1)
            if values.shape != (idx.size,):
                raise OracleError(
                    f"functions: entry {k} returned shape {np.shape(values)} for {idx.size} points; "
                    "expected one value per point"
                )
            lab[values < 0] = self._labels[k]
        out[idx] = lab
        return out

    def sample_grid(self, spacing: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Labels on a grid of nodes covering the bbox with one node layer outside it.

        Returns
        -------
        grid : (I, J, K) int32
        affine : (4, 4) float64
            Node ``(i, j, k)`` to world.
        """
        h = self._resolution if spacing is None else check_positive(spacing, "spacing")
        n = np.ceil((self._hi - self._lo) / h).astype(np.int64) + 3
        if int(np.prod(n)) > MAX_SEED_GRID_NODES:
            raise OracleError(
                f"spacing: a sampling grid of {n.tolist()} nodes at spacing {h} is too large; "
                "pass a coarser spacing"
            )
        origin = self._lo - h
        axes = [origin[d] + h * np.arange(n[d]) for d in range(3)]
        grid = np.empty(tuple(n), dtype=np.int32)
        yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 2)
        pts = np.empty((yz.shape[0], 3))
        pts[:, 1:] = yz
        for i, x in enumerate(axes[0]):
            pts[:, 0] = x
            grid[i] = self.labels(pts).reshape(n[1], n[2])
        affine = np.diag([h, h, h, 1.0])
        affine[:3, 3] = origin
        return grid, affine

    def seed_points(self, *, spacing: float | None = None, max_per_component: int = 8):
        """Seeds on every interface component that a grid of ``spacing`` (default
        ``resolution``) resolves.

        The labels are sampled on a grid covering the bbox (one node layer beyond it, so the
        outside counts); sign changes along grid edges are bisected, and grouped per label
        pair into connected components (as for images: see
        :meth:`oracles.base.Oracle._seeds_from_grid`). Components smaller than the grid
        spacing can be missed: ``resolution`` is the promise of the smallest feature.

        Returns
        -------
        points : (S, 3) float64
        pairs : (S, 2) int32 with ``pairs[:, 0] < pairs[:, 1]``
        """
        grid, affine = self.sample_grid(spacing)
        return self._seeds_from_grid(grid, affine, max_per_component=max_per_component)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({len(self._functions)} functions, labels={self._label_values.tolist()}, "
            f"resolution={self._resolution})"
        )
