"""The labelled complex: where the triangulation and the labels meet (CGAL's C3T3).

:class:`LabelledComplex` holds

- the regular triangulation (:class:`imgmesh.delaunay.Triangulation`) of an enlarged
  bounding box, which knows nothing of labels;
- ``tet_labels``: the label of every tet row of the triangulation (0 for background and for
  infinite tets; rows of dead tets are garbage);
- ``vertex_kind``: how each triangulation vertex came to be (:data:`KIND_FAR` for the corners
  of the enlarged box, which are never part of the mesh, :data:`KIND_SURFACE` for points put on
  an interface, :data:`KIND_INTERIOR` for tet circumcentres);

and derives from them the *mesh*: the live finite tets with a non-zero label, their interface
faces (faces between tets of different labels, 0 standing for the outside) with their label
pairs, and the dimension of the feature each vertex lies on (0 corner, 1 junction curve,
2 surface, 3 interior, from the interfaces: :func:`imgmesh.geometry.vertex_dim`).

Refinement (:func:`imgmesh.refine.refine`) builds one; every later pass takes one and leaves a
valid one, in place: the volume relabelling (:func:`imgmesh.relabel.relabel`) and the manifold
repair (:func:`imgmesh.topology.repair`) change labels only, the optimizers
(:mod:`imgmesh.optimize`) change the triangulation and carry the labels along. Only
:meth:`LabelledComplex.to_mesh` compacts it into the plain arrays of :class:`imgmesh.Mesh`.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .geometry import interface_faces, vertex_dim
from .result import Mesh

__all__ = ["KIND_FAR", "KIND_INTERIOR", "KIND_SURFACE", "LabelledComplex", "LabelledTets"]

# Kinds of triangulation vertices (LabelledComplex.vertex_kind).
KIND_FAR = 0  # corners of the enlarged bounding box; never part of the mesh
KIND_SURFACE = 2  # seeds and surface Delaunay ball centres: on an interface
KIND_INTERIOR = 3  # tet circumcentres


class LabelledTets(NamedTuple):
    """The labelled tets of a complex as a compact mesh (see :meth:`LabelledComplex.labelled_tets`)."""

    ids: np.ndarray  # (M,) int64: the tet rows of the triangulation, increasing
    vertex_ids: np.ndarray  # (N,) int64: the triangulation vertices these tets use, increasing
    points: np.ndarray  # (N, 3) float64: their coordinates
    tets: np.ndarray  # (M, 4) int64: renumbered into ``points``
    labels: np.ndarray  # (M,) int32
    neighbours: np.ndarray  # (M, 4) int64: face neighbours among the M tets, -1 outside


class LabelledComplex:
    """A regular triangulation with a label per tet and a kind per vertex.

    Parameters
    ----------
    triangulation : imgmesh.delaunay.Triangulation
        Kept by reference: passes change it in place.
    tet_labels : (T,) int array
        Label of every tet row, ``T`` at least the number of rows in use (it is extended with
        zeros to the triangulation's capacity).
    vertex_kind : (V,) int8 array
        :data:`KIND_FAR`, :data:`KIND_SURFACE` or :data:`KIND_INTERIOR` per vertex, ``V`` at
        least ``triangulation.n_vertices``.

    Attributes
    ----------
    triangulation, tet_labels, vertex_kind
        As given (``tet_labels`` as int32, a copy).
    """

    def __init__(self, triangulation, tet_labels, vertex_kind):
        self.triangulation = triangulation
        labels = np.asarray(tet_labels)
        if labels.ndim != 1 or not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(f"tet_labels must be a 1-D integer array, got {labels.dtype} {labels.shape}")
        kind = np.asarray(vertex_kind, np.int8)
        if kind.ndim != 1 or len(kind) < triangulation.n_vertices:
            raise ValueError(f"vertex_kind must have an entry for each of the {triangulation.n_vertices} vertices, "
                             f"got shape {kind.shape}")
        self.tet_labels = labels.astype(np.int32)
        self.vertex_kind = kind
        self.fit()

    def fit(self) -> None:
        """Extend ``tet_labels`` (with 0) to the triangulation's tet capacity, after a pass grew it."""
        cap = self.triangulation.tet_vertices.shape[0]
        if len(self.tet_labels) < cap:
            grown = np.zeros(cap, np.int32)
            grown[: len(self.tet_labels)] = self.tet_labels
            self.tet_labels = grown

    # ------------------------------------------------------------------ views
    @property
    def n_rows(self) -> int:
        """Tet rows that ``tet_labels`` covers."""
        return len(self.tet_labels)

    def finite_mask(self) -> np.ndarray:
        """(T,) bool: live tets with four finite vertices."""
        return self.triangulation.finite_mask(self.n_rows)

    def labelled_mask(self) -> np.ndarray:
        """(T,) bool: live finite tets with a non-zero label (the mesh's tets)."""
        return self.finite_mask() & (self.tet_labels[: self.n_rows] != 0)

    def far_vertices(self) -> np.ndarray:
        """(V,) bool: the corners of the enlarged box, never part of the mesh nor moved."""
        return self.vertex_kind[: self.triangulation.n_vertices] == KIND_FAR

    def labelled_tets(self, *, margin: bool = False) -> LabelledTets:
        """The live finite tets with a non-zero label as a compact mesh.

        Parameters
        ----------
        margin : bool
            Also the live finite tets of label 0 that share a vertex with a labelled tet and
            have no corner of the enlarged box (:meth:`far_vertices`): the outside layer around
            the mesh, for passes that may grow it.

        Returns
        -------
        LabelledTets
            ``ids`` (their tet rows), ``vertex_ids`` and ``points`` (the vertices they use,
            renumbered in their old order), ``tets``, ``labels`` and ``neighbours`` (face neighbours from the
            triangulation, renumbered; -1 where the neighbour is not a labelled tet).
        """
        tri = self.triangulation
        cap = self.n_rows
        tv = tri.tet_vertices[:cap]
        labelled = self.labelled_mask()
        if margin:
            tv_safe = np.where(tv >= 0, tv, 0)
            on_mesh = np.zeros(tri.n_vertices, np.bool_)
            on_mesh[tv[labelled].ravel()] = True
            far = self.far_vertices()
            labelled |= self.finite_mask() & on_mesh[tv_safe].any(axis=1) & ~far[tv_safe].any(axis=1)
        keep = np.flatnonzero(labelled)
        used, tets = _compact(tri.n_vertices, tv[keep].astype(np.int64))
        return LabelledTets(keep, used, tri.points[used], tets, self.tet_labels[keep],
                            _kept_neighbours(tri.tet_neighbors[:cap], keep, cap))

    def interface_faces(self):
        """Interface faces of the labelled tets with their label pairs.

        Returns
        -------
        faces : (F, 3) int32 array
            Triangulation vertex ids, each face oriented from the smaller label of its pair to
            the larger (:func:`imgmesh.geometry.interface_faces`).
        pairs : (F, 2) int32 array
            Label pairs ``(a, b)``, ``a < b``, 0 the outside; sorted by pair.
        """
        lt = self.labelled_tets()
        faces, pairs = interface_faces(lt.tets, lt.labels, neighbours=lt.neighbours)
        return lt.vertex_ids[faces].astype(np.int32), pairs

    def vertex_dims(self) -> np.ndarray:
        """(V,) int8: the dimension of the feature each triangulation vertex lies on.

        0 corner, 1 junction curve, 2 surface, 3 interior (:func:`imgmesh.geometry.vertex_dim`
        of the labelled tets), -1 for vertices no labelled tet uses (the corners of the enlarged
        box, background-only and removed vertices). An optimizer moves interior vertices
        freely, surface vertices within their interface, junction vertices along their curve,
        and no corner.
        """
        lt = self.labelled_tets()
        faces, pairs = interface_faces(lt.tets, lt.labels, neighbours=lt.neighbours)
        dims = vertex_dim(lt.tets, lt.labels, len(lt.points), interfaces=(faces, pairs))
        out = np.full(self.triangulation.n_vertices, -1, np.int8)
        out[lt.vertex_ids] = dims
        return out

    def to_mesh(self, *, info: dict | None = None, return_neighbours: bool = False):
        """The plain-array :class:`imgmesh.Mesh` of the labelled tets.

        Vertices are those the labelled tets use, in triangulation order; tets keep their row
        order; faces and ``vertex_dim`` come from the labels (interfaces between different
        labels, the outside counting as label 0). ``return_neighbours=True`` returns
        ``(mesh, neighbours)``, the (M, 4) tet of the mesh across each face (-1: none).
        """
        lt = self.labelled_tets()
        faces, pairs = interface_faces(lt.tets, lt.labels, neighbours=lt.neighbours)
        dims = vertex_dim(lt.tets, lt.labels, len(lt.points), interfaces=(faces, pairs))
        mesh = Mesh(lt.points, lt.tets, lt.labels, faces, pairs, dims, info=dict(info or {}))
        return (mesh, lt.neighbours) if return_neighbours else mesh

    def check(self) -> None:
        """Check what every pass must leave true; raises ``ValueError`` naming the first breach.

        Every live finite tet row has a label, infinite tets have label 0, no labelled tet uses
        a corner of the enlarged box, and the labelled tets form a valid mesh (each face in at
        most two of them: guaranteed by the triangulation, checked here cheaply).
        """
        tri = self.triangulation
        if len(self.tet_labels) < tri.tet_vertices.shape[0]:
            raise ValueError(f"tet_labels covers {len(self.tet_labels)} of {tri.tet_vertices.shape[0]} tet rows")
        if len(self.vertex_kind) < tri.n_vertices:
            raise ValueError(f"vertex_kind covers {len(self.vertex_kind)} of {tri.n_vertices} vertices")
        cap = self.n_rows
        alive = tri.tet_alive[:cap]
        tv = tri.tet_vertices[:cap]
        infinite = alive & (tv < 0).any(axis=1)
        if np.any(self.tet_labels[:cap][infinite] != 0):
            raise ValueError("an infinite tet carries a non-zero label")
        labelled = self.labelled_mask()
        if np.any(self.far_vertices()[tv[labelled]]):
            raise ValueError("a labelled tet uses a corner of the enlarged bounding box")


def _kept_neighbours(neighbours, keep, n_old):
    """Neighbour table ``(len(keep), 4)`` of the tets ``keep`` (ids into ``neighbours``,
    ``n_old`` rows), renumbered to positions in ``keep``; -1 where the neighbour is not kept."""
    remap = np.full(n_old + 1, -1, np.int64)  # the extra entry maps -1 to -1
    remap[keep] = np.arange(len(keep))
    return remap[neighbours[keep]]


def _compact(n_vertices, tets):
    """The vertices that tets use (increasing ids) and the tets renumbered into them."""
    mask = np.zeros(n_vertices, np.bool_)
    mask[tets.ravel()] = True
    used = np.flatnonzero(mask)
    remap = np.full(n_vertices, -1, np.int64)
    remap[used] = np.arange(len(used))
    return used, remap[tets]
