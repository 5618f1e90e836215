"""Thin-structure sampling: sizes bounded by the local thickness of each label that needs it.

Sizes given by the user (or :func:`imgmesh.api.default_sizes`) are upper bounds. Where a
label is locally thinner than that sampling (a vessel, a one-voxel sheet, a small blob), a
restricted Delaunay mesh at the given sizes has too few vertices across the structure: its tets
span it with circumcentres outside, its polyhedral surface cuts deep into a tube a few faces
round, chords cut across the steps of a one-voxel sheet, and the structure loses much of its
volume. So, once refinement at the given sizes completes, each label's volume (after the volume
relabelling) is compared with its voxel volume; a label off by more than ``THIN_TOLERANCE``
that has places thinner than ``THIN_BELOW`` times the largest size given is refined further
there, refinement continuing on the same triangulation. With ``t`` the local thickness of the
label at a point (:meth:`oracles.LabeledImage.local_thickness`, one pass over the voxels for
every label, computed only when some label is off), the sizes there become at most

- ``facet_size``: ``a * t``,
- ``facet_distance``: ``b * t`` (a chord's depth relative to the structure's own size),

with ``(a, b)`` the first level of ``THIN_LEVELS`` (gentlest first); a label still off after
that goes one level further, up to the last. The bounds never go below ``THIN_SIZE_FLOOR``
(resolution units) and ``THIN_DISTANCE_FLOOR`` (units of the coarsest voxel spacing: a facet
distance below a tenth of a voxel's step chases the staircase, not the shape). ``cell_size``
is not bounded: measured, bounding it too added 8% vertices on the abdomen phantom for no
volume gained. Labels that keep their volume get exactly the mesh they would get without it.
An oracle without ``local_thickness`` and ``label_volumes`` (implicit functions, phantoms) is
meshed at the given sizes.
"""
from __future__ import annotations

import dataclasses
import inspect
import logging
import math
import time

import numpy as np

from .arrays import unique
from .criteria import Criteria
from .geometry import signed_volumes

logger = logging.getLogger(__name__)

__all__ = ["THIN_LEVELS", "THIN_TOLERANCE", "ThinSizing", "thin_sizing", "label_volume_errors", "volume_errors",
           "thin_criteria", "thin_report"]

#: The bounds, gentlest first: ``(facet_size, facet_distance)`` at most these
#: times the local thickness. A label that loses volume at the sizes given is refined at the
#: first level where it is thin; one still off after that goes to the next level. The first,
#: gentlest level serves labels just past the tolerance: on a thick-slice head (1 x 1 x 3 mm,
#: CSF 2.3% short) it keeps the volume with 34,876 added vertices where (2.0, 0.2) added 72,731;
#: on the abdomen phantom and the whole-body case the meshes keep their vertex counts and volumes
#: within 0.1% (benchmarks/README.md).
THIN_LEVELS = ((3.0, 0.4), (2.0, 0.2), (1.0, 0.1), (1.0, 0.05), (0.7, 0.025))
#: A structure is thin where it is thinner than this times the largest facet_size / cell_size
#: given; the bounds apply there only.
THIN_BELOW = 3.0
#: A label is sampled more finely where it is thin when, meshed at the sizes given (after
#: the volume relabelling), its volume is off by more than this (relative).
THIN_TOLERANCE = 0.02
#: Floors of the thin sizes, in units of the oracle's resolution (facet_size) and of its
#: coarsest voxel spacing (facet_distance).
THIN_SIZE_FLOOR = 0.5
THIN_DISTANCE_FLOOR = 0.1


class ThinSizing:
    """The thin-structure bounds of one run (see the module notes).

    The local thickness is computed on first use (:meth:`prepare`): a run whose labels all
    keep their volume at the sizes given never pays for it.

    Parameters
    ----------
    oracle : LabelOracle
        With ``local_thickness(cap=...)``.
    cap : float
        Thickness from which a structure counts as sampled well enough by the sizes given.
    size_floor, distance_floor : float
        Floors of the bounds on facet_size and on facet_distance.
    """

    def __init__(self, oracle, cap: float, size_floor: float, distance_floor: float):
        self._oracle = oracle
        self.cap = float(cap)
        self.size_floor = float(size_floor)
        self.distance_floor = float(distance_floor)
        self.field = None  # oracles.thickness.ThicknessField, once prepared
        self.field_labels = None  # the labels it holds (None: all)
        self._thin_labels = None  # thin_labels(), once computed
        self.levels: dict[int, int] = {}  # label -> index into THIN_LEVELS (labels refined)
        self.seconds = 0.0

    def prepare(self, labels=None):
        """Compute the local thickness (once, for ``labels``: all when None); returns the field.

        With an oracle whose ``local_thickness`` takes ``labels`` (:class:`oracles.LabeledImage`)
        it is computed on the box around those labels only; asked for labels the field does
        not hold, it is computed again for all of them together.
        """
        held = None if self.field is None else self.field_labels
        wanted = None if labels is None else {int(v) for v in labels}
        if self.field is None or (held is not None and (wanted is None or not wanted <= held)):
            t0 = time.perf_counter()
            fn = self._oracle.local_thickness
            if wanted is not None and "labels" in inspect.signature(fn).parameters:
                union = wanted | (held or set())
                self.field = fn(cap=self.cap, labels=sorted(union))
                self.field_labels = union
            else:
                self.field = fn(cap=self.cap)
                self.field_labels = None
            self._thin_labels = None
            self.seconds += time.perf_counter() - t0
        return self.field

    def thin_labels(self, labels=None) -> set[int]:
        """Labels (among ``labels``, or all) with a place thinner than the cap (one scan of the
        field's voxels, then kept)."""
        field = self.prepare(labels)
        if self._thin_labels is None:
            values = np.asarray(field.grid[field.thickness < field.cap], np.int64)
            self._thin_labels = set(np.flatnonzero(np.bincount(values)).tolist()) if values.size else set()
            if self.field_labels is not None:
                self._thin_labels &= self.field_labels
        return self._thin_labels if labels is None else self._thin_labels & {int(v) for v in labels}

    @property
    def labels(self) -> list[int]:
        """The labels the bounds apply to (those that lost volume), ascending."""
        return sorted(self.levels)

    def _factors(self, points, labels):
        """Local thickness and this run's factors at each point: ``(t, size factor, distance
        factor)``, the factors ``inf`` where the label is not refined or the place not thin."""
        labels = np.asarray(labels, np.int64)
        size = np.full(len(labels), np.inf)
        dist = np.full(len(labels), np.inf)
        if not self.levels:
            return np.full(len(labels), self.cap), size, dist
        t = self.prepare(self.labels)(points, labels)
        # one lookup of each point's label among the refined ones, whatever their number
        keys = np.asarray(self.labels, np.int64)
        factors = np.asarray([THIN_LEVELS[self.levels[lab]] for lab in keys.tolist()])
        at = np.minimum(np.searchsorted(keys, labels), len(keys) - 1)
        sel = (keys[at] == labels) & (t < self.cap)
        size[sel] = factors[at[sel], 0]
        dist[sel] = factors[at[sel], 1]
        return t, size, dist

    def facet_size(self, points, labels) -> np.ndarray:
        """``(N,)`` bound on facet_size at ``points`` in regions ``labels``
        (``inf`` where the structure is not thin or its label not refined)."""
        t, size, _ = self._factors(points, labels)
        return np.maximum(size * t, self.size_floor)

    def facet_distance(self, points, labels) -> np.ndarray:
        """``(N,)`` bound on facet_distance (``inf`` where not thin or not refined)."""
        t, _, dist = self._factors(points, labels)
        return np.maximum(dist * t, self.distance_floor)

    def escalate(self, errors: dict[int, float]) -> list[int]:
        """Refine the labels whose volume is off by more than ``THIN_TOLERANCE`` and that have
        thin places one level further (the first level for those not refined yet).

        Returns
        -------
        list of int
            The labels whose level changed (none: nothing more to do).
        """
        off = sorted(lab for lab, err in errors.items() if abs(err) > THIN_TOLERANCE)
        if not off:
            return []
        thin = self.thin_labels(off)
        changed = []
        for lab in off:
            if lab not in thin:
                continue
            level = self.levels.get(lab, -1) + 1
            if level < len(THIN_LEVELS):
                self.levels[lab] = level
                changed.append(lab)
        return changed


def _largest_size(sizing, fallback: float) -> float:
    """The largest value a sizing takes where it is known without sampling."""
    if sizing.constant is not None:
        return sizing.constant
    if sizing.per_label:
        values = [v for v in [sizing.default, *sizing.per_label.values()] if math.isfinite(v)]
        return max(values) if values else fallback
    return fallback


def thin_sizing(oracle, criteria: Criteria, *, fallback_size: float) -> ThinSizing | None:
    """The thin-structure bounds for ``oracle`` at the sampling of ``criteria``.

    Parameters
    ----------
    oracle : LabelOracle
        Used when it has ``local_thickness(cap=...)`` and ``label_volumes()``
        (:class:`oracles.LabeledImage`).
    criteria : Criteria
        The criteria given.
    fallback_size : float
        The facet size assumed where ``criteria.facet_size`` is a field.

    Returns
    -------
    ThinSizing or None
        None when the oracle cannot tell its thickness or volumes.
    """
    if not callable(getattr(oracle, "local_thickness", None)) or not callable(getattr(oracle, "label_volumes", None)):
        return None
    h = float(oracle.resolution)
    # the staircase of a voxel surface is as deep as the coarsest spacing allows: a facet
    # distance below a tenth of it chases steps, not shape
    coarse = float(np.max(getattr(oracle, "spacing", h)))
    top = max(_largest_size(criteria.facet_size, fallback_size), _largest_size(criteria.cell_size, fallback_size))
    # structures at least this thick are sampled well enough by the sizes given
    return ThinSizing(oracle, THIN_BELOW * top, THIN_SIZE_FLOOR * h, THIN_DISTANCE_FLOOR * coarse)


def volume_errors(points, tets, tet_labels, oracle) -> dict[int, float]:
    """Relative volume error of each label of the tets ``tets`` (M, 4) labelled ``tet_labels``
    (M,) at ``points`` against ``oracle.label_volumes()``."""
    labels = np.asarray(tet_labels, np.int64)
    vol = np.abs(signed_volumes(points, tets))
    target = oracle.label_volumes()
    top = int(max(max(target, default=0), labels.max(initial=0))) + 1
    made = np.bincount(labels, weights=vol, minlength=top)
    return {int(lab): float(made[lab] / v - 1.0) for lab, v in target.items() if v > 0}


def label_volume_errors(complex_, oracle) -> dict[int, float]:
    """Relative volume error of each label of ``complex_`` against ``oracle.label_volumes()``."""
    tri = complex_.triangulation
    rows = np.flatnonzero(complex_.labelled_mask())
    return volume_errors(tri.points, tri.tet_vertices[rows], complex_.tet_labels[rows], oracle)


def thin_criteria(criteria: Criteria, sizing: ThinSizing) -> Criteria:
    """``criteria`` with the thin-structure bounds of ``sizing`` (at its current levels)."""
    return dataclasses.replace(
        criteria,
        facet_size=criteria.facet_size.bounded(sizing.facet_size),
        facet_distance=criteria.facet_distance.bounded(sizing.facet_distance),
    )


def thin_report(mesh, sizing: ThinSizing | None, given: Criteria, state: dict) -> dict:
    """``mesh.info["thin_structures"]``: what the thin-structure sampling did.

    Returns
    -------
    dict
        ``enabled`` (the oracle knows its local thickness and voxel volumes); ``labels`` (those refined further: their volume was off by more than
        ``THIN_TOLERANCE`` at the sizes given, and the volume fit could not mend them);
        ``volume_error_before`` per such label (relative, after the volume relabelling) and
        ``volume_error_after_fit`` (what a trial fit left of it at the first check); ``vertices_added`` (vertices the further
        refinement inserted); ``vertices`` (vertices of tets where the thin bounds are below the
        sizes given), ``by_label`` and ``bbox_by_label`` (where they are); ``seconds`` (the volume
        check, and the local thickness when it was needed), ``thickness_seconds``; ``trial_fits``
        (volume checks that ran a trial fit) and ``trial_fitted_labels`` (the labels they fitted,
        summed over the checks: a label an earlier check found mended and whose volume has not
        changed since is not fitted again).
    """
    if sizing is None:
        return {"enabled": False, "labels": [], "vertices_added": 0, "vertices": 0, "by_label": {},
                "bbox_by_label": {}, "trial_fits": 0, "trial_fitted_labels": 0}
    labels = sizing.labels
    out = {"enabled": True, "labels": labels, "levels": {lab: sizing.levels[lab] for lab in labels},
           "tolerance": THIN_TOLERANCE,
           "volume_error_before": {lab: state["errors_before"][lab] for lab in labels},
           # what the trial volume fit left of it at the first check (absent without the fit)
           "volume_error_after_fit": {lab: state["errors_after_fit"][lab] for lab in labels
                                      if lab in state.get("errors_after_fit", {})},
           "vertices_added": int(state.get("vertices_after", 0)) - int(state.get("vertices_before", 0)),
           "vertices": 0, "by_label": {}, "bbox_by_label": {},
           "seconds": state.get("seconds", 0.0), "thickness_seconds": sizing.seconds,
           "trial_fits": int(state.get("trial_fits", 0)), "trial_fitted_labels": int(state.get("trial_fitted_labels", 0))}
    if not labels:
        out["vertices_added"] = 0
        return out
    tets = mesh.tets
    tet_labels = np.asarray(mesh.tet_labels, np.int64)
    centroids = mesh.points[tets].mean(axis=1)
    binding = ((sizing.facet_size(centroids, tet_labels) < given.facet_size.evaluate(centroids, tet_labels))
               | (sizing.facet_distance(centroids, tet_labels) < given.facet_distance.evaluate(centroids, tet_labels)))
    marked = np.zeros(len(mesh.points), bool)
    for lab in labels:
        sel = binding & (tet_labels == lab)
        if not sel.any():
            continue
        verts = unique(tets[sel])
        marked[verts] = True
        out["by_label"][lab] = int(len(verts))
        pts = mesh.points[verts]
        out["bbox_by_label"][lab] = [pts.min(axis=0).round(3).tolist(), pts.max(axis=0).round(3).tolist()]
    out["vertices"] = int(marked.sum())
    return out
