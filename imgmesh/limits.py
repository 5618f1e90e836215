"""Limits of a meshing run: the size guard and the time budget.

Before any work, :func:`imgmesh.mesh` estimates how many vertices its criteria will make
(:func:`estimate_vertices`) and refuses criteria the oracle cannot resolve (sizes below the
refinement floor ``min_size``) or an estimate beyond ``max_vertices``
(:func:`default_max_vertices` by default, from the machine's memory), so that a mistyped size
fails in a second with the estimate in the message instead of filling the memory for minutes.

The estimate samples the oracle's labels on a grid over its bounding box (at most
``ESTIMATE_SAMPLES`` points, never finer than its resolution): ``A`` the area of the grid faces
between different labels, ``V`` the volume of the non-background cells, and

``N = FACET_VERTICES * sum(face area / s_f^2) + CELL_VERTICES * sum(cell volume / s_c^3)``

with ``s_c`` the cell size and ``s_f = min(facet_size, DISTANCE_FACTOR * sqrt(facet_distance *
resolution))`` there (both at least ``min_size``): on a voxel staircase the distance criterion
refines down to about that. The constants were fitted on the 2 mm sample head with
``optimize=()`` and facet_distance 1: (facet_size, cell_size) = (4, 4), (4, 40), (8, 8) made
75,012, 68,917 and 67,836 vertices, estimated 75,196, 69,046 and 69,809 (defaults: 67,641 made, 73,894 estimated). The estimate is meant to
be right within a factor of about two, which is what a guard needs.
"""
from __future__ import annotations

import math
import os

import numpy as np

from .errors import CriteriaError, MeshingError

__all__ = [
    "BYTES_PER_VERTEX",
    "CELL_VERTICES",
    "ESTIMATE_SAMPLES",
    "FACET_VERTICES",
    "check_sizes",
    "default_max_vertices",
    "estimate_vertices",
    "refinement_budget",
]

#: Vertices per (facet size)^2 of interface area, and per (cell size)^3 of volume, fitted with
#: ``optimize=()`` on the 2 mm sample head (see :func:`estimate_vertices`).
FACET_VERTICES = 0.64
CELL_VERTICES = 0.14
#: ``s_f <= DISTANCE_FACTOR * sqrt(facet_distance * resolution)`` in the estimate.
DISTANCE_FACTOR = 2.0
#: Grid points the estimate samples the oracle at (at most).
ESTIMATE_SAMPLES = 48 ** 3
#: Memory a vertex costs during refinement and the passes after it, bytes (measured: 1.2 M
#: vertices held about 5 GB).
BYTES_PER_VERTEX = 4200
#: Fraction of the physical memory :func:`default_max_vertices` lets one run use.
MEMORY_FRACTION = 0.5
#: Share of a time limit refinement gets; the passes after it (relabelling, repair, the
#: optimizers and the compaction into a Mesh) have the rest.
REFINEMENT_SHARE = 0.5


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def default_max_vertices() -> int:
    """The default ``max_vertices``: what half of this machine's physical memory holds.

    ``MEMORY_FRACTION * physical memory / BYTES_PER_VERTEX`` (4 M vertices where the memory
    is not known).
    """
    memory = _physical_memory()
    if not memory:
        return 4_000_000
    return max(10_000, int(MEMORY_FRACTION * memory / BYTES_PER_VERTEX))


def refinement_budget(seconds_left: float | None) -> float | None:
    """Seconds refinement may take out of ``seconds_left`` (None: no limit)."""
    return None if seconds_left is None else REFINEMENT_SHARE * seconds_left


def _grid(oracle, samples: int):
    lo, hi = (np.asarray(b, dtype=np.float64) for b in oracle.bbox)
    extent = hi - lo
    step = max((float(np.prod(extent)) / samples) ** (1.0 / 3.0), float(oracle.resolution))
    n = np.maximum(np.ceil(extent / step).astype(np.int64), 2)
    while int(np.prod(n)) > 2 * samples:  # thin boxes: keep the count bounded
        n = np.maximum(n // 2, 2)
    axes = [lo[d] + (np.arange(n[d]) + 0.5) * extent[d] / n[d] for d in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return points, tuple(int(v) for v in n), extent / n


def estimate_vertices(oracle, criteria, *, samples: int = ESTIMATE_SAMPLES) -> dict:
    """Estimate the number of vertices refinement makes under ``criteria``.

    Parameters
    ----------
    oracle : LabelOracle
    criteria : imgmesh.criteria.Criteria
    samples : int
        Grid points to sample the oracle at.

    Returns
    -------
    dict
        ``vertices`` (int, the estimate), ``surface`` and ``volume`` (its two terms),
        ``interface_area`` and ``volume_sampled`` (world units).
    """
    points, shape, cell = _grid(oracle, samples)
    labels = np.asarray(oracle.labels(points), dtype=np.int64).reshape(shape)
    grid_points = points.reshape(shape + (3,))
    lo, hi = (np.asarray(b, dtype=np.float64) for b in oracle.bbox)
    fallback = max(float(np.linalg.norm(hi - lo)) / 40.0, 2.0 * float(oracle.resolution))
    floor = float(criteria.min_size)
    surface = area = 0.0
    for axis in range(3):
        a = np.take(labels, np.arange(shape[axis] - 1), axis=axis)
        b = np.take(labels, np.arange(1, shape[axis]), axis=axis)
        differ = a != b
        if not differ.any():
            continue
        pa = np.take(grid_points, np.arange(shape[axis] - 1), axis=axis)[differ]
        pb = np.take(grid_points, np.arange(1, shape[axis]), axis=axis)[differ]
        mid = 0.5 * (pa + pb)
        size = np.full(len(mid), np.inf)
        for side in (a[differ], b[differ]):
            size = np.minimum(size, criteria.facet_size.evaluate_sides(mid, side))
            distance = criteria.facet_distance.evaluate_sides(mid, side)
            size = np.minimum(size, DISTANCE_FACTOR * np.sqrt(distance * float(oracle.resolution)))
        size = np.where(np.isfinite(size), size, fallback)
        face = float(np.prod(np.delete(cell, axis)))
        area += face * int(differ.sum())
        surface += face * float(np.sum(1.0 / np.maximum(size, floor) ** 2))
    inside = labels.reshape(-1) > 0
    volume = 0.0
    vol_sampled = float(np.prod(cell)) * int(inside.sum())
    if inside.any():
        size = criteria.cell_size.evaluate(points[inside], labels.reshape(-1)[inside])
        finite = np.isfinite(size)
        volume = float(np.prod(cell)) * float(np.sum(1.0 / np.maximum(size[finite], floor) ** 3))
    vertices = FACET_VERTICES * surface + CELL_VERTICES * volume
    return {"vertices": int(math.ceil(vertices)), "surface": FACET_VERTICES * surface,
            "volume": CELL_VERTICES * volume, "interface_area": area, "volume_sampled": vol_sampled}


def _smallest(sizing, oracle) -> float:
    """The smallest value a sizing takes: exact for numbers and mappings, sampled for fields."""
    if sizing.field is None:
        return sizing.minimum()
    points, _, _ = _grid(oracle, 16 ** 3)
    values = np.asarray(sizing.field(points), dtype=np.float64)
    return float(values.min()) if values.size else math.inf


def check_sizes(oracle, criteria, *, max_vertices: int) -> dict:
    """Refuse criteria the oracle cannot resolve or that would make too many vertices.

    Parameters
    ----------
    oracle : LabelOracle
    criteria : imgmesh.criteria.Criteria
    max_vertices : int

    Returns
    -------
    dict
        The estimate (:func:`estimate_vertices`).

    Raises
    ------
    CriteriaError
        ``facet_size`` or ``cell_size`` below ``min_size`` (refinement never goes below it, so
        such a size asks for what cannot be made), or ``min_size`` below a hundredth of the
        oracle's resolution.
    MeshingError
        The estimate exceeds ``max_vertices``.
    """
    resolution = float(oracle.resolution)
    floor = float(criteria.min_size)
    if floor < 0.01 * resolution:
        raise CriteriaError(f"min_size={floor:.3g} is far below the oracle's resolution {resolution:.3g} "
                            f"(at least {0.01 * resolution:.3g})")
    for sizing in (criteria.facet_size, criteria.cell_size):
        smallest = _smallest(sizing, oracle)
        if smallest < floor:
            raise CriteriaError(
                f"{sizing.name}={smallest:.3g} is below the refinement floor min_size={floor:.3g} "
                f"(the oracle's resolution is {resolution:.3g}): elements that small are never made; "
                f"use {sizing.name} >= {floor:.3g}")
    estimate = estimate_vertices(oracle, criteria)
    if estimate["vertices"] > max_vertices:
        raise MeshingError(
            f"these criteria would make about {estimate['vertices']:,} vertices (interface area "
            f"{estimate['interface_area']:.4g}, volume {estimate['volume_sampled']:.4g}), more than "
            f"max_vertices={max_vertices:,}; use larger facet_size, cell_size or facet_distance, or raise max_vertices")
    return estimate
