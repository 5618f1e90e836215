"""The volume-faithful relabelling pass (``labeling="volume"``, the default).

Refinement labels every tet by the oracle at its circumcentre (Del|P(E)). A tet spanning a
layer thinner than the sampling (the CSF of a head at 2 mm) has its circumcentre outside the
layer, so circumcentre labels lose such layers. This pass gives a tet the oracle's label at its
*centroid* where the two differ, largest tets first (:func:`imgmesh._relabel.relabel_by_centroid`),
when

- every interface face this makes or changes meets facet_size and facet_angle;
- each of the tet's four vertices already touches the new label (no new label contacts);
- a tet that joins a tissue meets that tissue's cell criteria (a background tet was never
  refined for them);
- neither the tet nor its neighbours is a sliver that the relabelling would give a new
  interface face (so that exudation can still remove it).

The layers get their volume back without new vertices, new label contacts or faces outside the
criteria. Corner tets of the enlarged box stay as they are. The pass changes labels only.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from .arrays import unique
from . import _relabel as K
from .complex import KIND_FAR, LabelledComplex
from .criteria import Criteria
from .geometry import centroids_of_rows, circumspheres_into, dihedral_angles

logger = logging.getLogger(__name__)

__all__ = ["RelabelCache", "relabel"]

# Largest (vertices x labels) table of vertex-label contacts kept dense; above it the contacts
# are sorted keys (searched).
TOUCH_TABLE_MAX = 1 << 26

# Tets with a dihedral angle below this (degrees) count as slivers.
SLIVER_ANGLE = 10.0


class RelabelCache:
    """What :func:`relabel` measured per tet row of one triangulation, for the next call on it.

    The thin-structure sampling relabels the complex after every continuation of refinement,
    which changes a few percent of the tets: the oracle's label at each tet's centroid and the
    tet's smallest dihedral angle (its sliver test) are kept per row and read again where the
    row holds the same four vertices, in the same order, as when :meth:`keep` was last called
    (after the relabelling, before the triangulation changes). Without a :meth:`keep` since the
    last call, nothing measured is read again (a run whose refinement ends at its first check
    never copies the rows). Valid only while no vertex moves (refinement inserts vertices, it
    never moves one); the results are the same as without the cache.
    """

    def __init__(self):
        self._forget(None)

    def _forget(self, tri) -> None:
        self.triangulation = tri
        self.vertices = np.zeros((0, 4), np.int64)  # the rows at the last keep()
        self.label = np.zeros(0, np.int32)  # centroid label per row, -1: not measured
        self.angle = np.zeros(0, np.float64)  # smallest dihedral angle per row, NaN: not measured

    def sync(self, tri, tv) -> None:
        """Forget what was measured on rows whose vertices changed since :meth:`keep` (every
        row when it was not called since the last sync, or for another triangulation)."""
        n = len(tv)
        if self.triangulation is not tri:  # another triangulation: nothing measured on it
            self._forget(tri)
        k = min(n, len(self.vertices))
        changed = ~_rows_equal(self.vertices[:k], tv[:k])
        self.label[:k][changed] = -1
        self.angle[:k][changed] = np.nan
        self.label[k:] = -1  # (rows the snapshot does not hold)
        self.angle[k:] = np.nan
        if n > len(self.label):
            self.label = np.concatenate([self.label, np.full(n - len(self.label), -1, np.int32)])
            self.angle = np.concatenate([self.angle, np.full(n - len(self.angle), np.nan)])
        self.vertices = self.vertices[:0]  # (read once: the next sync needs a new keep)

    def keep(self, complex_: LabelledComplex) -> None:
        """Remember the rows of ``complex_`` as they are (what was measured on them stays
        valid where they are the same at the next :func:`relabel`)."""
        self.vertices = complex_.triangulation.tet_vertices[: complex_.n_rows].copy()

    def centroid_labels(self, tri, tv, rows, oracle) -> np.ndarray:
        """The oracle's label at the centroid of tets ``rows`` (finite), measured where not known."""
        out = self.label[rows]
        todo = out < 0
        if todo.any():
            out[todo] = np.asarray(oracle.labels(centroids_of_rows(tv, tri.points, rows[todo])), np.int32)
            self.label[rows[todo]] = out[todo]
        return out

    def smallest_angles(self, tri, tv, rows) -> np.ndarray:
        """The smallest dihedral angle (degrees, NaN for a flat tet) of finite tets ``rows``."""
        out = self.angle[rows]
        todo = np.isnan(out)
        if todo.any():
            out[todo] = dihedral_angles(tri.points, tv[rows[todo]]).min(axis=1)
            self.angle[rows[todo]] = out[todo]
        return out


def _rows_equal(a, b) -> np.ndarray:
    """Whether rows ``a[i]`` and ``b[i]`` of two (K, 4) integer arrays are equal (as 8-byte
    words when the rows are 16 contiguous bytes: a quarter of the comparisons)."""
    if a.dtype == b.dtype == np.int32 and a.flags.c_contiguous and b.flags.c_contiguous:
        a, b = a.view(np.int64), b.view(np.int64)
    same = a[:, 0] == b[:, 0]
    for c in range(1, a.shape[1]):
        same &= a[:, c] == b[:, c]
    return same


def relabel(complex_: LabelledComplex, oracle, criteria: Criteria, *, cache: RelabelCache | None = None) -> dict:
    """Relabel the tets of ``complex_`` whose centroid lies in another label, in place.

    Parameters
    ----------
    complex_ : LabelledComplex
        As refinement left it (circumcentre labels).
    oracle : LabelOracle
        The oracle it was refined from.
    criteria : Criteria
        Its criteria (facet_size, facet_angle and the cell criteria bound the change).
    cache : RelabelCache, optional
        Kept between calls on complexes of the same triangulation (whose vertices have not
        moved): what an earlier call measured on tets still there is not measured again.

    Returns
    -------
    dict
        ``relabelled`` (tets whose label changed), ``candidates`` (tets whose centroid label
        differs and that meet the cell criteria of it), ``seconds``.
    """
    start = time.perf_counter()
    tri = complex_.triangulation
    label = complex_.tet_labels
    finite = complex_.finite_mask()
    tv = tri.tet_vertices[: complex_.n_rows]
    ids = np.flatnonzero(finite)
    ids = ids[~(complex_.vertex_kind[tv[ids]] == KIND_FAR).any(axis=1)]
    if cache is not None:
        cache.sync(tri, tv)
    n, n_cand = _relabel(tri, tv, ids, finite, label, oracle, criteria, cache)
    logger.info("volume labeling: %d of %d tets with a different centroid label relabelled", n, n_cand)
    return {"relabelled": int(n), "candidates": int(n_cand), "seconds": time.perf_counter() - start}


def _relabel(tri, tv, ids, finite, label, oracle, criteria, cache) -> tuple[int, int]:
    if len(ids) == 0:
        return 0, 0
    if cache is None:
        centroid_label = np.asarray(oracle.labels(centroids_of_rows(tv, tri.points, ids)), np.int32)
    else:
        centroid_label = cache.centroid_labels(tri, tv, ids, oracle)
    differ = centroid_label != label[ids]
    cand, new = ids[differ], centroid_label[differ]
    corners = tri.points[tv[cand]]
    # a tet that joins a tissue must meet that tissue's cell criteria
    tissue = new != 0
    if tissue.any():
        joining = cand[tissue]
        k = len(joining)
        cc, r2, me2 = np.full((k, 3), np.nan), np.full(k, np.inf), np.full(k, np.inf)
        circumspheres_into(np.ascontiguousarray(tv[joining]), tri.points, np.arange(k, dtype=np.int64), cc, r2, me2)
        fits = criteria.cell_badness(cc, r2, me2, new[tissue])[1] <= 1.0 + 1e-9
        keep = np.ones(len(cand), np.bool_)
        keep[np.flatnonzero(tissue)[~fits]] = False
        cand, new, corners = cand[keep], new[keep], corners[keep]
    if len(cand) == 0:
        return 0, 0
    e1, e2, e3 = (corners[:, k] - corners[:, 0] for k in (1, 2, 3))
    volume = np.abs(np.einsum("ij,ij->i", np.cross(e1, e2), e3))
    order = np.lexsort((cand, -volume))
    cand, new = cand[order], new[order]
    # facet_size bound of each face: the smallest over the labels it can separate (the tet's
    # new label, the neighbour's current and candidate labels)
    future = label.copy()
    future[cand] = new
    nb = tri.tet_neighbors[cand].astype(np.int64)
    face_pts = tri.points[tv[cand][:, K.FACE_VERTICES]].mean(axis=2)  # (C, 4, 3)
    flat = face_pts.reshape(-1, 3)
    sizes = [criteria.facet_size.evaluate_sides(flat, lab.reshape(-1))
             for lab in (np.repeat(new, 4), label[nb], future[nb])]
    max_r = np.minimum(np.minimum(sizes[0], sizes[1]), sizes[2]).reshape(-1, 4) * (1.0 + 1e-9)
    # (vertex, label) contacts of the circumcentre labels, infinite tets excluded
    n_labels = int(max(label.max(initial=0), new.max(initial=0))) + 1
    fin = np.flatnonzero(finite)
    if tri.n_vertices * n_labels <= TOUCH_TABLE_MAX:
        dense = np.zeros(tri.n_vertices * n_labels, np.bool_)  # (vertex, label) table
        K.mark_contacts(tv, fin.astype(np.int64), label, np.int64(n_labels), dense)
        sorted_keys = np.zeros(0, np.int64)
    else:
        keys = (tv[fin].astype(np.int64) * n_labels + label[fin, None]).ravel()
        dense, sorted_keys = np.zeros(0, np.bool_), unique(keys)
    # slivers among the candidates and their neighbours (see relabel_by_centroid)
    near = unique(np.concatenate([cand, nb.ravel()]))
    near = near[(tv[near] >= 0).all(axis=1)]
    sliver = np.zeros(tri.tet_vertices.shape[0], np.bool_)
    angles = dihedral_angles(tri.points, tv[near]).min(axis=1) if cache is None else cache.smallest_angles(tri, tv, near)
    sliver[near] = np.nan_to_num(angles, nan=0.0) < SLIVER_ANGLE
    work = label.astype(np.int32)
    n = K.relabel_by_centroid(cand.astype(np.int64), new.astype(np.int32), np.ascontiguousarray(max_r),
                              tri.tet_vertices, tri.tet_neighbors, tri.points, work, criteria.sin_bound,
                              dense, sorted_keys, n_labels, sliver)
    label[:] = work
    return int(n), len(cand)
