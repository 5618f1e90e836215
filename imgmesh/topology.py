"""Manifold repair of a labelled tet mesh: the last step of ``facet_topology="manifold"``.

Restricted Delaunay refinement makes every interface patch a 2-manifold wherever the label
partition itself is one at the sampling scale. Segmented images are not everywhere: two voxels
of one label touching along an edge with another label in the other two voxels (a checkerboard
configuration) form a non-manifold crossing of the *partition*, at every scale, and refining
around it only produces smaller and smaller faces until ``min_size`` stops it. Such places are
resolved here, after refinement, by relabelling a few tets. Only labels change: no vertex is
moved, so the mesh stays a valid triangulation; tets relabelled 0 fall outside the mesh.

The measure of what is wrong is the *defect* of each vertex ``v``, read off its star alone
(:mod:`imgmesh._topology`): for each patch (label pair), the number of fans its faces form
around ``v`` minus one, plus the number of the patch's non-manifold edges at ``v`` (edges in
more than two faces of the patch). The total defect is zero exactly when there is no
non-manifold patch edge and no non-fan (vertex, patch) place left.

The repair is a greedy descent on the total defect. For a vertex with a defect, the candidate
moves are: relabelling one face-connected piece of equal label of its star, or one run of equal
label around one of its non-manifold edges, to a label the piece borders; and relabelling the
tets on a shortest path through the star that joins two pieces of one label to that label (a
bridge, for pieces neither of which may be relabelled). Relabelling tets changes the defect of
their vertices only, so each move is evaluated exactly and locally; the move kept is the one of
least relabelled volume per unit of defect removed among those that *strictly* lower the total
defect. A move that fixes one place by creating a problem at a neighbouring one is therefore
never taken unless it is a net gain, which is what makes the repair terminate (the total defect
is a non-negative integer) instead of oscillating between neighbouring places.

When no move at a vertex helps, the moves at the other vertices of its star are tried, then
*compound* moves: one of the few best moves that raise the total defect by at most 2, followed
by up to four improving moves around the tets changed so far, kept only if the net change
lowers the total defect (undone otherwise). Finally, relabelled tets get their input label back
wherever that does not raise the total defect (pieces are relabelled whole where part of one
could have done). The outside (label 0) is a target only when no tissue label is an improving
one, and pieces of label 0 are relabelled only where the caller allows it (``growable``): by
default the mesh cannot grow. :func:`repair` (the pass over a labelled complex) allows it only
where the mesh's own tets cannot be relabelled into a manifold: its second attempt adds the
outside tets at the mesh's vertices (a tissue shell that is one tet thin at a crossing of the
partition must grow there, since shrinking it would cut it).

No connected component is lost: each face-connected component of one label of the input keeps
at least one of its tets with its label (a move that would relabel the last ones is not
considered), so a small tissue blob can be joined to a neighbour of its label by a bridge but
never deleted. After the first pass, only vertices whose star a move changed are examined
again; the final figures come from a full check of every vertex.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from . import _topology as K
from .complex import LabelledComplex
from .geometry import signed_volumes
from .parallel import worth_threads

logger = logging.getLogger(__name__)

__all__ = ["non_manifold_faces", "non_manifold_places", "repair", "repair_manifold", "manifold_defects"]

# Moves are ranked by relabelled volume per unit of defect removed (on the 2 mm head this
# relabels about 15 % less volume than ranking by volume alone).
_SCORE_MODE = 1
# Improving moves allowed after a non-improving first one in a compound move.
_COMPOUND_DEPTH = 4


def _prepare(points, tets, labels):
    points = np.asarray(points, np.float64)
    tets = np.ascontiguousarray(tets, dtype=np.int64)
    labels = np.asarray(labels)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"tets must have shape (M, 4), got {tets.shape}")
    if labels.shape != (len(tets),):
        raise ValueError(f"labels must have shape ({len(tets)},), got {labels.shape}")
    if len(tets) and (tets.min() < 0 or tets.max() >= len(points)):
        raise ValueError("tets refer to vertices outside points")
    if len(labels) and labels.min() < 0:
        raise ValueError("labels must be non-negative")
    return points, tets, np.ascontiguousarray(labels, dtype=np.int32)


def manifold_defects(points, tets, labels) -> dict:
    """Count the non-manifold places of the interface patches of a labelled tet mesh.

    Parameters
    ----------
    points : (N, 3) float64
    tets : (M, 4) int array
    labels : (M,) int array, non-negative; 0 is the outside

    Returns
    -------
    dict
        ``non_manifold_edges``: patch edges in more than two faces of their patch (as
        :func:`imgmesh.metrics.non_manifold_patch_edges` counts them); ``non_fan_vertices``:
        (vertex, patch) places whose faces do not form one edge-connected fan.
    """
    points, tets, labels = _prepare(points, tets, labels)
    start, tet_of = K.star_table(tets, len(points))
    neigh = K.face_neighbours(tets)
    d = _vertex_defects(tets, neigh, labels, start, tet_of)
    return {"non_manifold_edges": int(d[:, 3].sum()), "non_fan_vertices": int(d[:, 1].sum())}


def repair_manifold(points, tets, labels, *, max_passes: int = 20, neighbours=None, growable=None):
    """Relabel tets until every interface patch is a 2-manifold (see the module notes).

    Parameters
    ----------
    points : (N, 3) float64
    tets : (M, 4) int array, positively oriented
    labels : (M,) int array, non-negative; 0 is the outside
    max_passes : int
        Passes over the vertices with a defect; the first examines all of them, each later one
        those whose star the previous pass changed.
    neighbours : (M, 4) int array, optional
        The tet across the face opposite each local vertex (-1 on the boundary), when the
        caller has it (a triangulation does); computed otherwise.
    growable : (M,) bool array, optional
        Tets of label 0 that the repair may give a tissue label (the mesh then grows there);
        by default none: tets of label 0 never change.

    Returns
    -------
    labels : (M,) int32
        The repaired labels (a copy); tets relabelled 0 should be dropped by the caller.
    report : dict
        ``relabelled_tets``, ``relabelled_volume``, ``grown_tets`` and ``grown_volume`` (those
        of them that had label 0), ``passes``, ``remaining_edges`` (non-manifold patch edges
        left), ``remaining_vertices`` (non-fan (vertex, patch) places left).
    """
    new, report = _repair(points, tets, labels, max_passes, neighbours, growable)
    if report["remaining_edges"] or report["remaining_vertices"]:
        logger.warning("manifold repair left %d non-manifold edges and %d non-fan vertices",
                       report["remaining_edges"], report["remaining_vertices"])
    return new, report


def _repair(points, tets, labels, max_passes, neighbours, growable):
    """:func:`repair_manifold` without the warning about what is left."""
    if isinstance(max_passes, bool) or not isinstance(max_passes, (int, np.integer)) or max_passes < 0:
        raise ValueError(f"max_passes must be a non-negative integer, got {max_passes!r}")
    points, tets, orig = _prepare(points, tets, labels)
    new = orig.copy()
    if len(tets) == 0:
        return new, {"relabelled_tets": 0, "relabelled_volume": 0.0, "grown_tets": 0,
                     "grown_volume": 0.0, "passes": 0, "remaining_edges": 0, "remaining_vertices": 0}
    volumes = np.abs(signed_volumes(points, tets))
    start, tet_of = K.star_table(tets, len(points))
    if neighbours is None:
        neigh = K.face_neighbours(tets)
    else:
        neigh = np.ascontiguousarray(neighbours, dtype=np.int64)
        if neigh.shape != tets.shape:
            raise ValueError(f"neighbours must have shape {tets.shape}, got {neigh.shape}")
    if growable is None:
        grow = np.zeros(len(tets), np.bool_)
    else:
        grow = np.asarray(growable)
        if grow.shape != (len(tets),) or grow.dtype != np.bool_:
            raise ValueError(f"growable must be a boolean array of shape ({len(tets)},), got "
                             f"{grow.dtype} {grow.shape}")
        grow = grow & (orig == 0)
    comp, n_comp = K.label_components(neigh, orig)
    # every vertex's figures; the repair keeps them up to date as it relabels (those of the
    # vertices of every tet it changes are measured again), so they are the final figures after
    d = _vertex_defects(tets, neigh, new, start, tet_of)
    passes, moves, stuck, restored = K.repair(tets, neigh, new, start, tet_of, volumes, orig,
                                              comp, n_comp, grow, int(max_passes), _SCORE_MODE,
                                              _COMPOUND_DEPTH, d)
    moved = new != orig
    report = {
        "relabelled_tets": int(moved.sum()),
        "relabelled_volume": float(volumes[moved].sum()),
        "grown_tets": int((moved & (orig == 0)).sum()),
        "grown_volume": float(volumes[moved & (orig == 0)].sum()),
        "passes": int(passes),
        "remaining_edges": int(d[:, 3].sum()),
        "remaining_vertices": int(d[:, 1].sum()),
    }
    if moved.any():
        logger.info("manifold repair relabelled %d tets (%.3g volume units) in %d moves, %d "
                    "passes (%d tets given back)", report["relabelled_tets"],
                    report["relabelled_volume"], moves, passes, restored)
    return new, report


def repair(complex_: LabelledComplex, *, max_passes: int = 20) -> dict:
    """The manifold repair as a pass over a labelled complex, in place (see the module notes).

    :func:`repair_manifold` on the complex's labelled tets; the tets it relabels get their new
    label in ``complex_.tet_labels`` (those relabelled 0 leave the mesh). Where places are left
    that no relabelling of the mesh's own tets removes (a tissue that must grow, not shrink, to
    be a manifold there), a second repair runs on the labelled tets plus the outside tets at
    their vertices (:meth:`~imgmesh.complex.LabelledComplex.labelled_tets` with
    ``margin=True``), which may then take a tissue label: the mesh grows only there, by as
    little volume as the moves need.

    Returns
    -------
    dict
        The report of :func:`repair_manifold` (its ``grown_tets`` and ``grown_volume``: the
        outside tets that joined the mesh) plus ``seconds``.
    """
    start = time.perf_counter()
    lt = complex_.labelled_tets()
    new, report = _repair(lt.points, lt.tets, lt.labels, max_passes, lt.neighbours, None)
    if report["relabelled_tets"]:
        complex_.tet_labels[lt.ids] = new
    if report["remaining_edges"] or report["remaining_vertices"]:
        first = report
        before = complex_.tet_labels.copy()
        before[lt.ids] = lt.labels  # the labels before the first attempt
        lt = complex_.labelled_tets(margin=True)
        new, report = _repair(lt.points, lt.tets, lt.labels, max_passes, lt.neighbours, lt.labels == 0)
        if report["relabelled_tets"]:
            complex_.tet_labels[lt.ids] = new
        # the figures of both attempts together, against the labels before the first
        moved = new != before[lt.ids]
        volumes = np.abs(signed_volumes(lt.points, lt.tets[moved]))
        report["relabelled_tets"] = int(moved.sum())
        report["relabelled_volume"] = float(volumes.sum())
        report["passes"] += first["passes"]
        logger.info("manifold repair with the outside tets at the mesh's vertices: %d joined the "
                    "mesh (%.3g volume units), %d non-manifold edges and %d non-fan vertices left",
                    report["grown_tets"], report["grown_volume"], report["remaining_edges"],
                    report["remaining_vertices"])
    if report["remaining_edges"] or report["remaining_vertices"]:
        logger.warning("manifold repair left %d non-manifold edges and %d non-fan vertices",
                       report["remaining_edges"], report["remaining_vertices"])
    report["seconds"] = time.perf_counter() - start
    return report


#: Vertices from which the defect figures are read on numba's threads (when there are several).
PARALLEL_DEFECT_VERTICES = 32768


def _vertex_defects(tets, neigh, labels, start, tet_of) -> np.ndarray:
    """``K.vertex_defects``, on numba's threads for large meshes (the same figures)."""
    if worth_threads(len(start) - 1, PARALLEL_DEFECT_VERTICES):
        return K.vertex_defects_parallel(tets, neigh, labels, start, tet_of)
    return K.vertex_defects(tets, neigh, labels, start, tet_of)


def _patch_ids(pairs) -> np.ndarray:
    """Dense patch index of each face from its (F, 2) label pair: the rank of its pair among
    the pairs present, in key order (as ``np.unique(key, return_inverse=True)`` numbers them;
    by a table of the keys when they are few, as label values are, else by that sort)."""
    pairs = np.asarray(pairs, np.int64)
    key = pairs[:, 0] * (int(pairs[:, 1].max()) + 1 if len(pairs) else 1) + pairs[:, 1]
    top = int(key.max()) + 1 if len(key) else 0
    if len(key) == 0 or key.min() < 0 or top > 4 * len(key) + (1 << 16):
        return np.unique(key, return_inverse=True)[1].reshape(-1).astype(np.int64)
    present = np.zeros(top, np.bool_)
    present[key] = True
    return (np.cumsum(present) - 1)[key].astype(np.int64)


def non_manifold_faces(faces, pairs) -> np.ndarray:
    """Group id of a non-manifold place for each interface face touching one, else -1.

    Used by refinement to find the faces to refine around non-manifold places.

    A place is a patch edge used by more than two faces of its patch, or a (vertex, patch)
    whose faces around the vertex do not form a single edge-connected fan.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return np.full(0, -1, np.int64)
    nv = int(faces.max()) + 1
    return non_manifold_places(faces, pairs, np.ones(nv, np.bool_))[0]


def non_manifold_places(faces, pairs, check) -> tuple[np.ndarray, np.ndarray]:
    """:func:`non_manifold_faces` at the vertices ``check`` only, and where places were found.

    Parameters
    ----------
    faces : (F, 3) int
        Interface faces, with every face of each checked vertex among them (faces at other
        vertices only may be missing).
    pairs : (F, 2) int
        Their sorted label pairs.
    check : (N,) bool
        The vertices to check, ``N`` above every vertex id of ``faces``.

    Returns
    -------
    groups : (F,) int64
        As :func:`non_manifold_faces` numbers the places found (the same ids for the same
        places, whatever other faces are missing).
    at : (N,) bool
        The vertices where a place was found (a patch edge's at its smaller vertex).
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    check = np.ascontiguousarray(check, dtype=np.bool_)
    if len(faces) == 0:
        return np.full(0, -1, np.int64), np.zeros(len(check), np.bool_)
    # one compiled pass over the vertices' stars finds the fans and the patch edges in more
    # than two faces (ids in the order of the edges' keys, as a sort of every edge key gave)
    patch = _patch_ids(pairs)
    nv = len(check)
    fans, bad, at = K.star_problems(faces, patch, nv, True, check)
    return K.edge_groups(faces, patch, nv, np.sort(bad), fans), at
