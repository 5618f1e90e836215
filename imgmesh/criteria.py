"""Meshing criteria: CGAL's names, per-label values and sizing fields.

A *sizing* (``facet_size``, ``facet_distance``, ``cell_size``) is one of

- a positive number, the same everywhere;
- a mapping ``{label: value}`` with an optional ``"default"`` key for labels not listed
  (a label without an entry and without a default is not constrained);
- a callable ``f(points) -> values`` with ``points`` an ``(N, 3)`` float64 array in world
  units and ``values`` an ``(N,)`` array of positive sizes;
- a :class:`SizingImage`: a grid of sizes with a voxel-to-world affine, interpolated trilinearly.

Everything is normalised into a :class:`Sizing` object with one method,
``Sizing.evaluate(points, labels) -> (N,) float64`` (``inf`` where unconstrained), so that the
refinement engine never needs to know which form the user gave.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from .errors import CriteriaError

# Largest label value for which a per-label sizing is looked up in a table.
MAX_LABEL_TABLE = 1 << 20

__all__ = [
    "Sizing",
    "SizingImage",
    "Criteria",
    "make_sizing",
]



def _positive_number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise CriteriaError(f"{name} must be a positive number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise CriteriaError(f"{name} must be a positive finite number, got {value!r}")
    return value


class SizingImage:
    """A sizing field sampled on a grid.

    Parameters
    ----------
    array : (I, J, K) array of float
        Positive sizes at voxel centres.
    affine : (4, 4) array
        Maps voxel centre ``(i, j, k)`` to world ``(x, y, z)``.

    Outside the grid the nearest grid value is used (the field is clamped).
    """

    def __init__(self, array, affine):
        arr = np.asarray(array, dtype=np.float64)
        if arr.ndim != 3:
            raise CriteriaError(f"SizingImage array must be 3-D, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise CriteriaError("SizingImage array must hold positive finite sizes")
        aff = np.asarray(affine, dtype=np.float64)
        if aff.shape != (4, 4) or abs(np.linalg.det(aff[:3, :3])) < 1e-300:
            raise CriteriaError(f"SizingImage affine must be an invertible (4, 4) matrix, got {aff.shape}")
        self.array = np.ascontiguousarray(arr)
        self.affine = aff
        self._inverse = np.linalg.inv(aff)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ijk = pts @ self._inverse[:3, :3].T + self._inverse[:3, 3]
        shape = np.array(self.array.shape)
        ijk = np.clip(ijk, 0.0, shape - 1.0)
        i0 = np.minimum(np.floor(ijk).astype(np.int64), shape - 2).clip(0)
        f = ijk - i0
        out = np.zeros(len(pts))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (
                        (f[:, 0] if dx else 1 - f[:, 0])
                        * (f[:, 1] if dy else 1 - f[:, 1])
                        * (f[:, 2] if dz else 1 - f[:, 2])
                    )
                    ii = np.minimum(i0 + np.array([dx, dy, dz]), shape - 1)
                    out += w * self.array[ii[:, 0], ii[:, 1], ii[:, 2]]
        return out


@dataclass(frozen=True)
class Sizing:
    """A normalised sizing: a constant, per-label values, or a field.

    Attributes
    ----------
    name : str
        The criterion's name, for messages.
    constant : float or None
        The value everywhere, when the sizing is uniform.
    per_label : dict or None
        ``{label: value}``; ``default`` applies to labels not listed (``inf`` = unconstrained).
    default : float
        Value for labels missing from ``per_label``.
    field : callable or None
        ``f(points) -> values``.
    limit : callable or None
        ``g(points, labels) -> values``, an upper bound that applies on top of the sizing
        (the thin-structure sizing of :func:`imgmesh.api.thin_sizing`): the size is the smaller
        of the two.
    """

    name: str
    constant: float | None = None
    per_label: dict | None = None
    default: float = math.inf
    field: Callable | None = None
    limit: Callable | None = None

    @property
    def is_unconstrained(self) -> bool:
        return (
            self.constant is None
            and self.field is None
            and self.limit is None
            and (not self.per_label or all(math.isinf(v) for v in self.per_label.values()))
            and math.isinf(self.default)
        )

    @functools.cached_property
    def _label_table(self):
        """``per_label`` as an array indexed by label, the default last; None for labels too
        large for a table."""
        top = max(self.per_label, default=0) + 1
        if top > MAX_LABEL_TABLE:
            return None
        table = np.full(top + 1, self.default)
        for lab, val in self.per_label.items():
            table[lab] = val
        return table

    def minimum(self) -> float:
        """The smallest value the sizing takes where it is known without sampling (``inf`` if none)."""
        if self.constant is not None:
            return self.constant
        if self.per_label is not None:
            return min([self.default, *self.per_label.values()])
        return math.inf

    def evaluate(self, points: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Sizes at ``points`` inside regions ``labels``.

        Parameters
        ----------
        points : (N, 3) float64 array
        labels : (N,) int array
            The region each point is judged for (a face is judged for both of its sides).

        Returns
        -------
        (N,) float64 array, ``inf`` where unconstrained.
        """
        base = self._evaluate_base(points, labels)
        if self.limit is None or len(base) == 0:
            return base
        return np.minimum(base, np.asarray(self.limit(points, labels), np.float64).reshape(-1))

    def _evaluate_base(self, points, labels) -> np.ndarray:
        n = len(labels)
        if self.constant is not None:
            return np.full(n, self.constant)
        if self.per_label is not None:
            table = self._label_table
            labels = np.asarray(labels)
            if table is None:
                out = np.full(n, self.default)
                for lab, val in self.per_label.items():
                    out[labels == lab] = val
                return out
            # one lookup whatever the number of labels; the last entry is the default
            inside = (labels >= 0) & (labels < len(table) - 1)
            return table[np.where(inside, labels, len(table) - 1)]
        if self.field is not None:
            if n == 0:
                return np.zeros(0)
            vals = np.asarray(self.field(np.asarray(points, dtype=np.float64)), dtype=np.float64).reshape(-1)
            if vals.shape != (n,):
                raise CriteriaError(f"{self.name} field returned shape {vals.shape} for {n} points")
            if not np.all(vals > 0):
                raise CriteriaError(f"{self.name} field returned non-positive or NaN sizes")
            return vals
        return np.full(n, math.inf)

    def bounded(self, limit: Callable | None) -> "Sizing":
        """This sizing with ``limit`` (``g(points, labels) -> values``) as an upper bound."""
        return dataclasses.replace(self, limit=limit)

    def evaluate_sides(self, points: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """:meth:`evaluate` for one side of a face: ``inf`` where that side is the outside or
        background (label 0), which constrains no face."""
        return np.where(labels == 0, np.inf, self.evaluate(points, labels))


def make_sizing(name: str, value, *, label_values=None) -> Sizing:
    """Normalise a user's sizing value (number, mapping, callable, SizingImage or None).

    Parameters
    ----------
    name : str
        The criterion's name, used in error messages.
    value : float, mapping, callable, SizingImage or None
    label_values : sequence of int, optional
        The oracle's labels; mapping keys that are not among them raise an error.
    """
    if value is None:
        return Sizing(name)
    if isinstance(value, SizingImage) or (callable(value) and not isinstance(value, Mapping)):
        return Sizing(name, field=value)
    if isinstance(value, Mapping):
        per_label: dict[int, float] = {}
        default = math.inf
        for key, val in value.items():
            if key == "default":
                default = _positive_number(f"{name}['default']", val)
                continue
            if isinstance(key, bool) or not isinstance(key, numbers.Integral):
                raise CriteriaError(f"{name} keys must be integer labels or 'default', got {key!r}")
            if label_values is not None and int(key) not in set(int(v) for v in label_values):
                raise CriteriaError(
                    f"{name} names label {key}, which is not among the oracle's labels "
                    f"{sorted(int(v) for v in label_values)}"
                )
            per_label[int(key)] = _positive_number(f"{name}[{key}]", val)
        return Sizing(name, per_label=per_label, default=default)
    return Sizing(name, constant=_positive_number(name, value))


@dataclass(frozen=True)
class Criteria:
    """All refinement criteria, validated.

    Attributes
    ----------
    facet_angle : float
        Lower bound on the smallest angle of interface triangles, degrees (at most 30 for
        guaranteed termination).
    facet_size : Sizing
        Upper bound on the radius of a face's surface Delaunay ball.
    facet_distance : Sizing
        Upper bound on the distance between a face's circumcentre and its surface Delaunay ball centre.
    cell_radius_edge_ratio : float
        Upper bound on circumradius / shortest edge of tets (at least 2 for termination).
    cell_size : Sizing
        Upper bound on the circumradius of tets.
    min_size : float
        Elements whose (surface) Delaunay ball radius is below this are not refined further.
    """

    facet_angle: float
    facet_size: Sizing
    facet_distance: Sizing
    cell_radius_edge_ratio: float
    cell_size: Sizing
    min_size: float

    @classmethod
    def build(
        cls,
        *,
        facet_angle,
        facet_size,
        facet_distance,
        cell_radius_edge_ratio,
        cell_size,
        min_size,
        label_values=None,
    ) -> "Criteria":
        angle = _positive_number("facet_angle", facet_angle) if facet_angle is not None else 0.0
        if angle > 30.0:
            raise CriteriaError(
                f"facet_angle={angle} is above 30 degrees: refinement is not guaranteed to terminate"
            )
        if cell_radius_edge_ratio is None:
            ratio = math.inf
        else:
            ratio = _positive_number("cell_radius_edge_ratio", cell_radius_edge_ratio)
            if ratio < 2.0:
                raise CriteriaError(
                    f"cell_radius_edge_ratio={ratio} is below 2: refinement is not guaranteed to terminate"
                )
        return cls(
            facet_angle=angle,
            facet_size=make_sizing("facet_size", facet_size, label_values=label_values),
            facet_distance=make_sizing("facet_distance", facet_distance, label_values=label_values),
            cell_radius_edge_ratio=ratio,
            cell_size=make_sizing("cell_size", cell_size, label_values=label_values),
            min_size=_positive_number("min_size", min_size),
        )

    @property
    def sin_bound(self) -> float:
        """``sin(facet_angle)``: an interface triangle is bad when its smallest angle's sine is below."""
        return math.sin(math.radians(self.facet_angle))

    def cell_badness(self, centres, r2, min_edge2, labels):
        """How far tets are from the cell criteria of the labels they are judged for.

        Parameters
        ----------
        centres : (K, 3) float64 array
            Circumcentres (where ``cell_size`` is evaluated).
        r2, min_edge2 : (K,) float64 arrays
            Squared circumradius and squared shortest edge.
        labels : (K,) int array

        Returns
        -------
        r : (K,) float64 array
            Circumradius.
        badness : (K,) float64 array
            ``max(r / cell_size, (r / shortest edge) / cell_radius_edge_ratio)``: bad above 1.
        """
        r = np.sqrt(r2)
        ratio = r / np.sqrt(min_edge2)
        size = self.cell_size.evaluate(centres, labels)
        return r, np.maximum(r / size, ratio / self.cell_radius_edge_ratio)
