"""The front door: ``imgmesh.mesh(oracle, **criteria) -> Mesh``."""
from __future__ import annotations

import logging
import math
import numbers
import time

import numpy as np

from .criteria import Criteria, CriteriaError
from .mesh import Mesh

logger = logging.getLogger(__name__)

__all__ = ["CriteriaError", "MeshingError", "mesh", "default_sizes"]

_OPTIMIZERS: tuple[str, ...] = ()  # none yet; perturbation/exudation/ODT/Lloyd come later
_TOPOLOGIES = ("manifold", "any")
_LABELINGS = ("volume", "circumcenter")
_ORACLE_MEMBERS = ("bbox", "resolution", "label_values", "labels", "intersect", "seed_points")


class MeshingError(ValueError):
    """The meshing request cannot be carried out (names the offending argument)."""


# Default facet size of a label, in units of its thickness (``oracle.label_thickness()``).
FACET_SIZE_PER_THICKNESS = 1.0


def default_sizes(oracle, *, per_label: bool = True) -> dict:
    """The sizes used when none are given, derived from the oracle.

    With ``d`` the diagonal of ``oracle.bbox`` and ``h`` its resolution:

    - ``facet_size = max(d / 40, 2 h)``
    - ``facet_distance = max(h, d / 500)``
    - ``cell_size = facet_size``
    - ``min_size = h / 4``: no facet whose surface ball, and no tet whose circumball, is smaller
      is refined further, which bounds refinement on staircase and noisy interfaces.

    An oracle that knows the thickness ``t`` of its labels (``oracle.label_thickness()``, as
    :class:`oracles.LabeledImage` does) gets per-label values for labels thinner than that:
    ``facet_size = clip(t, 2 h, max(d / 40, 2 h))``, ``facet_distance = max(h / 2,
    min(max(h, d / 500), facet_size / 4))`` and ``cell_size`` = that label's facet_size,
    returned as ``{label: value, "default": value}`` mappings. Thin layers (the CSF of a head,
    ``t`` about one voxel) need surface samples about as far apart as they are thick
    (``per_label=False`` skips this). Measured
    with the defaults on the 2 mm sample head: every label within 1.5% of its voxel volume at
    67,641 vertices (bounding-box sizes alone: CSF -14.6% at 40,969 vertices).
    """
    lo, hi = oracle.bbox
    d = float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)))
    h = float(oracle.resolution)
    facet_size = max(d / 40.0, 2.0 * h)
    facet_distance = max(h, d / 500.0)
    sizes = {"facet_size": facet_size, "facet_distance": facet_distance, "cell_size": facet_size,
             "min_size": h / 4.0}
    thickness = getattr(oracle, "label_thickness", None) if per_label else None
    if callable(thickness):
        per_size, per_distance = {}, {}
        for label, t in sorted(thickness().items()):
            fs = min(max(FACET_SIZE_PER_THICKNESS * float(t), 2.0 * h), facet_size)
            if fs < facet_size:
                per_size[int(label)] = fs
                per_distance[int(label)] = max(0.5 * h, min(facet_distance, fs / 4.0))
        if per_size:
            sizes["facet_size"] = {**per_size, "default": facet_size}
            sizes["facet_distance"] = {**per_distance, "default": facet_distance}
            sizes["cell_size"] = dict(sizes["facet_size"])
    return sizes


def _check_oracle(oracle) -> None:
    missing = [m for m in _ORACLE_MEMBERS if not hasattr(oracle, m)]
    if missing:
        raise TypeError(
            f"oracle: {type(oracle).__name__} is not a label oracle (missing {', '.join(missing)}); "
            "use oracles.LabeledImage, oracles.Implicit or a phantom"
        )
    lo, hi = oracle.bbox
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)) \
            or np.any(hi <= lo):
        raise MeshingError(f"oracle.bbox must be two finite (3,) corners with lo < hi, got {lo}, {hi}")
    res = float(oracle.resolution)
    if not math.isfinite(res) or res <= 0:
        raise MeshingError(f"oracle.resolution must be positive, got {res}")


def _label_list(name, value, label_values) -> list[int]:
    if isinstance(value, numbers.Integral):
        value = [value]
    try:
        items = [int(v) for v in value]
    except (TypeError, ValueError):
        raise MeshingError(f"{name}: expected a sequence of integer labels, got {value!r}") from None
    known = set(int(v) for v in label_values)
    unknown = sorted(set(items) - known)
    if unknown:
        raise MeshingError(f"{name}: label(s) {unknown} are not among the oracle's labels {sorted(known)}")
    return items


class _RemappedOracle:
    """An oracle whose labels pass through a mapping (label -> new label, 0 = background)."""

    def __init__(self, base, mapping: dict[int, int]):
        from oracles.base import Oracle

        self._base = base
        self._intersect = Oracle.intersect
        values = np.asarray(base.label_values, np.int64)
        top = int(values.max()) if len(values) else 0
        self._lut = np.arange(top + 1, dtype=np.int32)
        for old, new in mapping.items():
            self._lut[old] = new
        kept = np.unique(self._lut[values])
        self._values = kept[kept != 0].astype(np.int32)

    @property
    def bbox(self):
        return self._base.bbox

    @property
    def resolution(self):
        return self._base.resolution

    @property
    def label_values(self):
        return self._values

    def labels(self, points):
        lab = np.asarray(self._base.labels(points), np.int64)
        return self._lut[np.clip(lab, 0, len(self._lut) - 1)]

    def intersect(self, a, b, *, relative_error=1e-3):
        return self._intersect(self, a, b, relative_error=relative_error)

    def label_thickness(self):
        """The base oracle's label thicknesses, for the labels kept as they are."""
        base = getattr(self._base, "label_thickness", None)
        if not callable(base):
            return {}
        return {lab: t for lab, t in base().items() if 0 < lab < len(self._lut) and self._lut[lab] == lab}

    def seed_points(self):
        pts, pairs = self._base.seed_points()
        pairs = self._lut[np.asarray(pairs, np.int64)]
        keep = pairs[:, 0] != pairs[:, 1]
        return np.asarray(pts)[keep], np.sort(pairs[keep], axis=1).astype(np.int32)


def mesh(
    oracle,
    *,
    facet_angle: float = 25.0,
    facet_size=None,
    facet_distance=None,
    cell_radius_edge_ratio: float = 3.0,
    cell_size=None,
    facet_topology: str = "manifold",
    labeling: str = "volume",
    min_size: float | None = None,
    relative_error: float = 1e-3,
    labels=None,
    exclude=None,
    optimize=(),
    seed: int = 0,
    progress=None,
    time_limit: float | None = None,
    max_vertices: int | None = None,
) -> Mesh:
    """Mesh the partition described by ``oracle`` into labelled tetrahedra.

    Restricted Delaunay refinement (Rule 1 on interface faces, Rule 2 on tets), tets labelled
    by the oracle at their circumcentres (then, by default, the volume-faithful relabelling
    of ``labeling``), so that every interface and junction is watertight and consistent by
    construction. See :mod:`imgmesh.refine`.

    Parameters
    ----------
    oracle : LabelOracle
        ``oracles.LabeledImage``, ``oracles.Implicit``, a phantom, or any object with the
        protocol's members.
    facet_angle : float, default 25
        Lower bound on interface triangle angles, degrees (at most 30).
    facet_size : float, {label: float, "default": float}, callable or SizingImage, optional
        Upper bound on the radius of each interface face's surface Delaunay ball (world units).
        A face is judged by the criteria of both labels it separates.
    facet_distance : same forms as facet_size, optional
        Upper bound on the distance between a face's circumcentre and its surface ball centre.
    cell_radius_edge_ratio : float, default 3
        Upper bound on circumradius / shortest edge of tets (at least 2).
    cell_size : same forms as facet_size, optional
        Upper bound on the circumradius of tets.
    facet_topology : {"manifold", "any"}
        "manifold" makes every interface patch a 2-manifold (each patch edge in two of the
        patch's faces except on junction curves, vertex links single fans): refinement around
        non-manifold places down to one voxel, then :func:`imgmesh.topology.repair_manifold`
        for what the labeling itself makes non-manifold (reported in ``mesh.info``). "any"
        skips both.
    labeling : {"volume", "circumcenter"}
        How the refined tets get their labels. "circumcenter" is Del|P(E) as refined: each
        tet has the oracle's label at its circumcentre. "volume" (default) then gives a tet the
        label at its centroid where the two differ, largest tets first, whenever every
        interface face this makes (or changes) still meets facet_size and facet_angle: tets
        that span a layer thinner than the sampling have circumcentres outside it, and
        circumcentre labels lose such layers (-4.2% of the CSF of the 2 mm sample head,
        -1.5% with "volume"). The relabelled count is ``mesh.info["volume_relabelled"]``.
    min_size : float, optional
        Elements smaller than this (ball radius) are not refined further.
    relative_error : float, default 1e-3
        Bisection tolerance, relative to ``oracle.resolution``.
    labels, exclude : sequence of int, optional
        Mesh only these labels / all labels but these (the others become background).
    optimize : tuple of str
        Post-refinement optimizers, default none: ``("exude",)`` runs sliver exudation
        (:func:`imgmesh.optimize.exude`), which keeps every label's region exactly as it is;
        perturbation, ODT and Lloyd are planned.
    seed : int
        Seed of any random choice (refinement itself is deterministic).
    progress : callable, optional
        ``progress(info: dict)`` after each refinement round (keys ``stage``, ``round``,
        ``vertices``, ``bad_facets``, ``bad_cells``, ``inserted``).
    time_limit : float, optional
        Seconds; refinement stops there and returns the mesh so far with
        ``mesh.info["complete"] = False``.
    max_vertices : int, optional
        Stop once the triangulation has this many vertices.

    Defaults for sizes not given: see :func:`default_sizes`.

    Returns
    -------
    Mesh
        ``mesh.info`` holds the criteria used, counts and timings.

    Raises
    ------
    TypeError
        ``oracle`` is not an oracle.
    CriteriaError, MeshingError
        A criterion or option has a value that cannot be used.
    """
    t_start = time.perf_counter()
    _check_oracle(oracle)
    if facet_topology not in _TOPOLOGIES:
        raise MeshingError(f"facet_topology must be one of {_TOPOLOGIES}, got {facet_topology!r}")
    if labeling not in _LABELINGS:
        raise MeshingError(f"labeling must be one of {_LABELINGS}, got {labeling!r}")
    from .optimize import OPTIMIZERS

    opt = (optimize,) if isinstance(optimize, str) else tuple(optimize or ())
    unknown = [o for o in opt if o not in OPTIMIZERS]
    if unknown:
        raise MeshingError(
            f"optimize={optimize!r}: available optimizers are {OPTIMIZERS}; "
            "perturbation, ODT and Lloyd are planned"
        )
    if not isinstance(seed, numbers.Integral):
        raise MeshingError(f"seed must be an integer, got {seed!r}")
    if time_limit is not None and (not isinstance(time_limit, numbers.Real) or not time_limit > 0):
        raise MeshingError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    if max_vertices is not None and (not isinstance(max_vertices, numbers.Integral) or max_vertices < 8):
        raise MeshingError(f"max_vertices must be an integer >= 8, got {max_vertices!r}")
    if progress is not None and not callable(progress):
        raise MeshingError("progress must be callable")
    try:
        rel = float(relative_error)
    except (TypeError, ValueError):
        rel = float("nan")
    if not (0 < rel < 1):
        raise MeshingError(f"relative_error must be in (0, 1), got {relative_error!r}")

    values = np.asarray(oracle.label_values, np.int64)
    if labels is not None or exclude is not None:
        keep = set(int(v) for v in values)
        if labels is not None:
            keep = set(_label_list("labels", labels, values))
        if exclude is not None:
            keep -= set(_label_list("exclude", exclude, values))
        if not keep:
            raise MeshingError("labels/exclude leave no label to mesh")
        oracle = _RemappedOracle(oracle, {int(v): (int(v) if int(v) in keep else 0) for v in values})
        values = np.asarray(oracle.label_values, np.int64)

    # the per-label defaults cost a pass over the image: only when a size is left to them
    defaults = default_sizes(oracle, per_label=any(v is None for v in (facet_size, facet_distance, cell_size)))
    used = {
        "facet_size": facet_size if facet_size is not None else defaults["facet_size"],
        "facet_distance": facet_distance if facet_distance is not None else defaults["facet_distance"],
        "cell_size": cell_size if cell_size is not None else defaults["cell_size"],
        "min_size": min_size if min_size is not None else defaults["min_size"],
    }
    criteria = Criteria.build(
        facet_angle=facet_angle,
        facet_size=used["facet_size"],
        facet_distance=used["facet_distance"],
        cell_radius_edge_ratio=cell_radius_edge_ratio,
        cell_size=used["cell_size"],
        min_size=used["min_size"],
        label_values=values,
    )
    from .refine import refine

    logger.info("meshing %s with %s", type(oracle).__name__, used)
    remaining = None if time_limit is None else float(time_limit) - (time.perf_counter() - t_start)
    result = refine(oracle, criteria, relative_error=rel, facet_topology=facet_topology, labeling=labeling,
                    optimize=opt, progress=progress, time_limit=remaining, max_vertices=max_vertices)
    result.info["criteria"] = {
        "facet_angle": facet_angle,
        "cell_radius_edge_ratio": cell_radius_edge_ratio,
        "facet_topology": facet_topology,
        "labeling": labeling,
        "relative_error": rel,
        "seed": int(seed),
        **{k: (v if isinstance(v, (int, float, dict)) else repr(v)) for k, v in used.items()},
    }
    result.info["seconds_total"] = time.perf_counter() - t_start
    return result

