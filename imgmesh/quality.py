"""Quality and topology figures of a labelled tetrahedral mesh.

Everything here is plain vectorised numpy (and scipy's sparse graph components): one pass over
the arrays, no Python loop over elements.

Conventions
-----------
- A tet ``(p0, p1, p2, p3)`` is *positively oriented* when
  ``det[p1 - p0, p2 - p0, p3 - p0] > 0`` (the VTK, Gmsh and meshio convention: ``p3`` lies on the
  side the right-handed normal of ``(p0, p1, p2)`` points to). :func:`signed_volumes` is that
  determinant over 6.
- The six edges of a tet are taken in the order ``(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)``
  and :func:`dihedral_angles` returns the interior dihedral angle at each, in degrees (the regular
  tet has ``arccos(1/3) = 70.53°`` everywhere).
- Interface faces (:func:`interface_faces`) are the faces between tets of different labels, with
  label 0 standing for the outside of the mesh. Each face carries the ordered label pair
  ``(a, b)``, ``a < b``, and is oriented so that its right-handed normal points **from** ``a``
  **to** ``b``: out of the region of the smaller label into the larger one. Every patch is thus
  consistently oriented; on the mesh's outer boundary, patch ``(0, L)``, normals point into the
  tissue ``L`` (the mesher, ``imgmesh.refine``, uses the same rule).
"""
from __future__ import annotations

import logging
import sys
import types

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "signed_volumes",
    "dihedral_angles",
    "circumradius",
    "inradius",
    "radius_ratio",
    "radius_edge_ratio",
    "volume_by_label",
    "interface_faces",
    "circumcenter_offsets",
    "faces_in_more_than_two_tets",
    "non_manifold_patch_edges",
    "surface_betti",
    "NonManifoldSurfaceError",
    "is_watertight",
    "vertex_dim",
    "quality",
]

# Edges of a tet, and for each edge the two other vertices (the faces (a, b, c) and (a, b, d)
# meet at edge (a, b)).
_EDGES = np.array([(0, 1, 2, 3), (0, 2, 1, 3), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 0, 2), (2, 3, 0, 1)])
# Faces of a positively oriented tet, each listed so that its normal points out of the tet,
# face k being the one opposite local vertex k.
_OUTWARD_FACES = np.array([(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)])


def _as_points_tets(points, tets) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"tets must have shape (M, 4), got {tets.shape}")
    if not np.issubdtype(tets.dtype, np.integer):
        raise TypeError(f"tets must be an integer array, got dtype {tets.dtype}")
    if len(tets) and (tets.min() < 0 or tets.max() >= len(points)):
        raise ValueError(f"tets refer to vertex ids outside 0..{len(points) - 1}")
    return points, tets.astype(np.int64, copy=False)


def _corner_vectors(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = points[tets]
    return p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]


def signed_volumes(points, tets) -> np.ndarray:
    """Signed volume of each tet, positive for positively oriented tets.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
        ``det[p1 - p0, p2 - p0, p3 - p0] / 6``.
    """
    points, tets = _as_points_tets(points, tets)
    u, v, w = _corner_vectors(points, tets)
    return np.einsum("ij,ij->i", u, np.cross(v, w)) / 6.0


def dihedral_angles(points, tets) -> np.ndarray:
    """Interior dihedral angles of each tet, in degrees.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M, 6) float64 array
        The angle at edges ``(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)``; the angle between
        the two faces that meet at the edge, measured inside the tet (0 to 180). Degenerate faces
        give NaN.
    """
    points, tets = _as_points_tets(points, tets)
    p = points[tets]
    out = np.empty((len(tets), 6))
    for k, (a, b, c, d) in enumerate(_EDGES):
        edge = p[:, b] - p[:, a]
        # e x (c - a) is the component of (c - a) normal to the edge, turned by 90 degrees about
        # it; the same turn for (d - a), so the angle between the two is the dihedral angle.
        n1 = np.cross(edge, p[:, c] - p[:, a])
        n2 = np.cross(edge, p[:, d] - p[:, a])
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.einsum("ij,ij->i", n1, n2) / (np.linalg.norm(n1, axis=1) * np.linalg.norm(n2, axis=1))
        out[:, k] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return out


def circumcenter_offsets(points, tets, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Circumcentres (power centres with ``weights``) relative to each tet's first vertex.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array
    weights : (N,) float array, optional
        Vertex weights of a regular triangulation: the offsets are then to the power centre.

    Returns
    -------
    offsets : (M, 3) float64 array (non-finite for flat tets)
    det : (M,) float64 array, 12 times the signed volume (0 for flat tets)
    """
    points, tets = _as_points_tets(points, tets)
    u, v, w = _corner_vectors(points, tets)
    ru = np.einsum("ij,ij->i", u, u)
    rv = np.einsum("ij,ij->i", v, v)
    rw = np.einsum("ij,ij->i", w, w)
    if weights is not None:
        wt = np.asarray(weights, np.float64)[tets]
        ru = ru - (wt[:, 1] - wt[:, 0])
        rv = rv - (wt[:, 2] - wt[:, 0])
        rw = rw - (wt[:, 3] - wt[:, 0])
    vw = np.cross(v, w)
    num = ru[:, None] * vw + rv[:, None] * np.cross(w, u) + rw[:, None] * np.cross(u, v)
    det = 2.0 * np.einsum("ij,ij->i", u, vw)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / det[:, None], det


def circumradius(points, tets) -> np.ndarray:
    """Radius of the circumscribed sphere of each tet (``inf`` for flat tets).

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
    """
    offsets, det = circumcenter_offsets(points, tets)
    return np.where(det == 0.0, np.inf, np.linalg.norm(offsets, axis=1))


def inradius(points, tets) -> np.ndarray:
    """Radius of the inscribed sphere of each tet: ``3 |V| / (total face area)``.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
    """
    points, tets = _as_points_tets(points, tets)
    p = points[tets]
    area = np.zeros(len(tets))
    for a, b, c in _OUTWARD_FACES:
        area += 0.5 * np.linalg.norm(np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a]), axis=1)
    volume = np.abs(signed_volumes(points, tets))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(area > 0, 3.0 * volume / area, 0.0)


def radius_ratio(points, tets) -> np.ndarray:
    """Normalised radius ratio ``3 * inradius / circumradius``: 1 for the regular tet, 0 flat.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array in [0, 1]
    """
    r_in = inradius(points, tets)
    r_out = circumradius(points, tets)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.isfinite(r_out) & (r_out > 0), 3.0 * r_in / r_out, 0.0)


def _edge_lengths(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = points[tets]
    return np.stack([np.linalg.norm(p[:, b] - p[:, a], axis=1) for a, b, _, _ in _EDGES], axis=1)


def radius_edge_ratio(points, tets) -> np.ndarray:
    """Circumradius over shortest edge: ``sqrt(6)/4 = 0.612`` for the regular tet, large for
    needles and caps (slivers can still have a small value).

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array

    Returns
    -------
    (M,) float64 array
    """
    points, tets = _as_points_tets(points, tets)
    shortest = _edge_lengths(points, tets).min(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(shortest > 0, circumradius(points, tets) / shortest, np.inf)


def volume_by_label(mesh) -> dict[int, float]:
    """Total (unsigned) tet volume of each label of a :class:`imgmesh.Mesh`.

    Returns
    -------
    dict
        ``{label: volume}`` in world units cubed, labels in increasing order.
    """
    volume = np.abs(signed_volumes(mesh.points, mesh.tets))
    labels, inverse = np.unique(mesh.tet_labels, return_inverse=True)
    sums = np.bincount(inverse.ravel(), weights=volume, minlength=len(labels))
    return {int(lab): float(s) for lab, s in zip(labels, sums)}


def _group_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group equal rows of an (K, c) int array.

    Returns ``order, starts, counts``: ``rows[order]`` is sorted, group ``g`` occupies
    ``order[starts[g]:starts[g] + counts[g]]``.
    """
    if len(rows) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    cols = rows.shape[1]
    top = int(rows.max()) + 1 if rows.size else 1
    bits = max(1, top - 1).bit_length()
    if rows.min() >= 0 and bits * cols <= 63:
        # pack the row into one int64 key: one argsort instead of a lexsort over columns
        key = np.zeros(len(rows), np.int64)
        for c in range(cols):
            key = (key << bits) | rows[:, c].astype(np.int64)
        order = np.argsort(key, kind="stable")
        srt_key = key[order]
        new = np.ones(len(rows), bool)
        new[1:] = srt_key[1:] != srt_key[:-1]
        starts = np.flatnonzero(new)
        counts = np.diff(np.append(starts, len(rows)))
        return order, starts, counts
    order = np.lexsort(rows.T[::-1])
    srt = rows[order]
    new = np.ones(len(rows), bool)
    new[1:] = np.any(srt[1:] != srt[:-1], axis=1)
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, len(rows)))
    return order, starts, counts


def _tet_faces(tets: np.ndarray, tet_labels: np.ndarray):
    tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
    tet_labels = np.asarray(tet_labels).reshape(-1)
    if len(tet_labels) != len(tets):
        raise ValueError(f"tet_labels has {len(tet_labels)} entries for {len(tets)} tets")
    # Row k * M + t is face k (opposite local vertex k) of tet t, outward oriented.
    faces = np.concatenate([tets[:, f] for f in _OUTWARD_FACES])
    owner = np.tile(tet_labels.astype(np.int64), 4)
    order, starts, counts = _group_rows(np.sort(faces, axis=1))
    return faces, owner, order, starts, counts


def faces_in_more_than_two_tets(tets) -> int:
    """Number of distinct triangles shared by more than two tets (0 for a valid mesh).

    Parameters
    ----------
    tets : (M, 4) int array
    """
    tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
    _, _, counts = _group_rows(np.sort(np.concatenate([tets[:, f] for f in _OUTWARD_FACES]), axis=1))
    return int((counts > 2).sum())


def interface_faces(tets, tet_labels, *, neighbours=None) -> tuple[np.ndarray, np.ndarray]:
    """Faces between tets of different labels, label 0 standing for the outside.

    Parameters
    ----------
    tets : (M, 4) int array
        Positively oriented tets (see the module notes).
    tet_labels : (M,) int array
    neighbours : (M, 4) int array, optional
        The tet across the face opposite each local vertex, -1 on the boundary, for a valid
        mesh whose caller has it (a triangulation does): the faces are then found without
        sorting all of them. The result is the same.

    Returns
    -------
    faces : (F, 3) int32 array
        Each interface triangle once, oriented with its normal pointing from the smaller label
        of its pair to the larger (into the tet for a boundary face).
    patches : (F, 2) int32 array
        The label pair ``(a, b)``, ``a < b``, on the two sides; ``a = 0`` on the mesh boundary.
        Rows are sorted by pair, so each patch is a contiguous block.

    Notes
    -----
    A face shared by more than two tets (an invalid mesh) is reported as a boundary face of the
    first of its tets in sorted order, as ``../shared/tools/meshcheck.py`` does;
    :func:`faces_in_more_than_two_tets` counts them.
    """
    if neighbours is not None:
        return _interface_faces_from_neighbours(tets, tet_labels, neighbours)
    faces, owner, order, starts, counts = _tet_faces(tets, tet_labels)
    if len(starts) == 0:
        return np.zeros((0, 3), np.int32), np.zeros((0, 2), np.int32)
    first = order[starts]
    second = order[np.minimum(starts + 1, len(order) - 1)]
    two = counts == 2
    label_first = owner[first]
    label_second = np.where(two, owner[second], 0)
    keep = label_first != label_second
    first, second, two = first[keep], second[keep], two[keep]
    label_first, label_second = label_first[keep], label_second[keep]
    # The face is taken from the tet of the smaller label, whose outward orientation points from
    # that label to the other; on the boundary the tet's outward face points from the tet to the
    # outside (label 0), so it is flipped when the tet label exceeds 0.
    from_second = two & (label_second < label_first)
    src = np.where(from_second, second, first)
    tri = faces[src].copy()
    flip = ~two & (label_first > 0)
    tri[flip] = tri[flip][:, ::-1]
    pairs = np.sort(np.stack([label_first, label_second], axis=1), axis=1)
    return _sorted_by_patch(tri, pairs)


def _sorted_by_patch(tri, pairs):
    """Sort by patch, then by the face's sorted vertex ids, for a deterministic layout."""
    key = np.sort(tri, axis=1)
    sort = np.lexsort((key[:, 2], key[:, 1], key[:, 0], pairs[:, 1], pairs[:, 0]))
    return tri[sort].astype(np.int32), pairs[sort].astype(np.int32)


def _interface_faces_from_neighbours(tets, tet_labels, neighbours):
    """:func:`interface_faces` of a valid mesh with known face neighbours."""
    tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
    labels = np.asarray(tet_labels).reshape(-1).astype(np.int64)
    neigh = np.asarray(neighbours, dtype=np.int64)
    if neigh.shape != tets.shape or len(labels) != len(tets):
        raise ValueError(f"neighbours must have shape {tets.shape} and tet_labels {len(tets)} entries")
    other = np.where(neigh >= 0, labels[np.maximum(neigh, 0)], 0)  # (M, 4)
    # each face from the tet of its smaller label, outward; a boundary face (other label 0)
    # from its tet, flipped when that tet's label exceeds 0
    take = labels[:, None] < other
    boundary = (neigh < 0) & (labels[:, None] > 0)
    rows = take | boundary
    t, k = np.nonzero(rows)
    tri = tets[t[:, None], _OUTWARD_FACES[k]]
    flip = boundary[t, k]
    tri[flip] = tri[flip][:, ::-1]
    pairs = np.sort(np.stack([labels[t], other[t, k]], axis=1), axis=1)
    return _sorted_by_patch(tri, pairs)


def _face_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) directed edges ``(f0, f1), (f1, f2), (f2, f0)``; row ``k * F + f`` belongs to face f."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _check_faces(faces) -> np.ndarray:
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise TypeError(f"faces must be an integer array, got dtype {faces.dtype}")
    return faces.astype(np.int64, copy=False)


def non_manifold_patch_edges(faces, patches) -> np.ndarray:
    """Edges of an interface patch used by more than two triangles of that same patch.

    Parameters
    ----------
    faces : (F, 3) int array
    patches : (F, 2) int array
        Label pair of each face.

    Returns
    -------
    (K, 4) int64 array
        Rows ``(u, v, a, b)``: the edge ``u < v`` and the patch ``(a, b)``. ``len()`` is the
        figure ``non_manifold_patch_edges`` of :func:`quality` (0 for a good mesh).
    """
    faces = _check_faces(faces)
    patches = np.asarray(patches, dtype=np.int64).reshape(-1, 2)
    if len(patches) != len(faces):
        raise ValueError(f"patches has {len(patches)} rows for {len(faces)} faces")
    edges = np.sort(_face_edges(faces), axis=1)
    rows = np.concatenate([edges, np.tile(patches, (3, 1))], axis=1)
    order, starts, counts = _group_rows(rows)
    return rows[order[starts[counts > 2]]]


def _components(n_nodes: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n_nodes, n_nodes))
    return connected_components(graph, directed=False)


class NonManifoldSurfaceError(ValueError):
    """A triangle surface with an edge in more than two triangles, where Betti numbers from the
    Euler characteristic are not determined."""


def surface_betti(faces) -> tuple[int, int, int]:
    """Betti numbers ``(b0, b1, b2)`` (rational coefficients) of a triangle surface.

    Parameters
    ----------
    faces : (F, 3) int array
        Triangles by vertex id; only vertices used by some face count. Every edge must lie in
        at most two triangles.

    Returns
    -------
    (b0, b1, b2) : tuple of int
        - ``b0``: connected components (vertices joined by triangle edges; two pieces touching
          at a single vertex are one component).
        - ``b2``: closed orientable pieces: classes of triangles joined across edges in which
          every edge lies in exactly two triangles and which admit a consistent orientation
          (the given orientation need not be consistent).
        - ``b1 = b0 + b2 - chi`` with the Euler characteristic ``chi = V - E + F``.

        A sphere gives (1, 0, 1), a torus (1, 2, 1), a disk (1, 0, 0), an annulus (1, 1, 0), a
        Klein bottle (1, 1, 0). Surfaces with boundary are handled exactly (b1 counts the
        independent loops, boundary loops included); the result is the homology of the complex.

    Raises
    ------
    NonManifoldSurfaceError
        When some edge lies in more than two triangles: then the 2-cycles are not the closed
        pieces above and this function does not guess.
    """
    faces = _check_faces(faces)
    if len(faces) == 0:
        return 0, 0, 0
    used, local = np.unique(faces, return_inverse=True)
    local = local.reshape(faces.shape)
    n_faces = len(local)
    directed = _face_edges(local)
    undirected = np.sort(directed, axis=1)
    order, starts, counts = _group_rows(undirected)
    if np.any(counts > 2):
        raise NonManifoldSurfaceError(
            f"faces: {int(np.sum(counts > 2))} edges lie in more than two triangles; "
            "Betti numbers are computed for surfaces whose edges lie in at most two")
    n_vertices, n_edges = len(used), len(starts)
    chi = n_vertices - n_edges + n_faces

    b0, _ = _components(n_vertices, undirected[:, 0], undirected[:, 1])

    # Faces joined across two-face edges, and whether the two run the edge the same way (then
    # exactly one of them must be flipped for a consistent orientation).
    pair = counts == 2
    first_row, second_row = order[starts[pair]], order[starts[pair] + 1]
    f_first, f_second = first_row % n_faces, second_row % n_faces
    same_direction = np.all(directed[first_row] == directed[second_row], axis=1)
    n_classes, face_class = _components(n_faces, f_first, f_second)
    # A class is open when one of its edges lies in a single face.
    open_class = np.zeros(n_classes, bool)
    open_class[face_class[order[starts[counts == 1]] % n_faces]] = True
    # Orientability on the doubled graph (face, flipped?): a class is orientable when (f, 0) and
    # (f, 1) fall in different components.
    shift = same_direction.astype(np.int64) * n_faces
    a = np.concatenate([f_first, f_first + n_faces])
    b = np.concatenate([f_second + shift, (f_second + n_faces + shift) % (2 * n_faces)])
    _, doubled = _components(2 * n_faces, a, b)
    non_orientable = np.zeros(n_classes, bool)
    non_orientable[face_class[doubled[:n_faces] == doubled[n_faces:]]] = True
    b2 = int(np.count_nonzero(~open_class & ~non_orientable))
    b1 = b0 + b2 - chi
    return int(b0), int(b1), b2


def is_watertight(faces) -> bool:
    """Whether every edge of a non-empty triangle surface lies in exactly two triangles.

    Parameters
    ----------
    faces : (F, 3) int array
    """
    faces = _check_faces(faces)
    if len(faces) == 0:
        return False
    _, _, counts = _group_rows(np.sort(_face_edges(faces), axis=1))
    return bool(np.all(counts == 2))


def vertex_dim(tets, tet_labels, n_points: int, *, interfaces=None) -> np.ndarray:
    """Dimension of the feature each vertex lies on, from the interfaces of a labelled mesh.

    Parameters
    ----------
    tets : (M, 4) int array
    tet_labels : (M,) int array
    n_points : int
        Number of vertices (ids ``0..n_points - 1``).
    interfaces : tuple of (F, 3) and (F, 2) arrays, optional
        ``interface_faces(tets, tet_labels)`` when the caller already has it.

    Returns
    -------
    (n_points,) int8 array
        With the interface faces of :func:`interface_faces` (outside = label 0), call an interface
        edge a *junction edge* when it does not lie in exactly two interface faces of one and the
        same patch (in a valid mesh: when three or more regions meet around it). Then

        - 3 (interior): the vertex is on no interface face (vertices in no tet count as interior);
        - 2 (surface): it is on no junction edge and all its interface faces belong to one patch;
        - 1 (junction curve): it is on exactly two junction edges, and these edges see every patch
          that the vertex sees (the vertex is inside one junction curve);
        - 0 (corner): anything else: where three or more junction edges meet, where a junction
          curve ends, where two curves with different patches touch, or where patches touch at an
          isolated point.
    """
    faces, patches = interface_faces(tets, tet_labels) if interfaces is None else interfaces
    n_points = int(n_points)
    dim = np.full(n_points, 3, np.int8)
    if len(faces) == 0:
        return dim
    if faces.max() >= n_points:
        raise ValueError(f"tets refer to vertex ids >= n_points={n_points}")
    faces = faces.astype(np.int64)
    pairs = patches.astype(np.int64)
    span = int(pairs.max()) + 1
    _, patch_id = np.unique(pairs[:, 0] * span + pairs[:, 1], return_inverse=True)
    patch_id = patch_id.ravel().astype(np.int64)
    n_patches = int(patch_id.max()) + 1
    on_surface = np.zeros(n_points, bool)
    on_surface[faces.ravel()] = True
    # Distinct patches around each vertex (one int64 key per (vertex, patch)).
    vp = np.unique(faces.ravel() * n_patches + np.repeat(patch_id, 3))
    patches_at_vertex = np.bincount(vp // n_patches, minlength=n_points)

    edges = np.sort(_face_edges(faces), axis=1)
    edge_patch = np.tile(patch_id, 3)
    order, starts, counts = _group_rows(edges)
    n_edges = len(starts)
    edge_of_row = np.empty(len(edges), np.int64)
    edge_of_row[order] = np.repeat(np.arange(n_edges), counts)
    ep = np.unique(edge_of_row * n_patches + edge_patch)
    patches_at_edge = np.bincount(ep // n_patches, minlength=n_edges)
    junction = (counts != 2) | (patches_at_edge != 1)
    unique_edges = edges[order[starts]]
    j_edges = unique_edges[junction]
    j_patches = patches_at_edge[junction]
    junctions_at_vertex = np.bincount(j_edges.ravel(), minlength=n_points)
    # Smallest and largest patch count among the junction edges at each vertex.
    lo = np.full(n_points, np.iinfo(np.int64).max)
    hi = np.zeros(n_points, np.int64)
    np.minimum.at(lo, j_edges.ravel(), np.repeat(j_patches, 2))
    np.maximum.at(hi, j_edges.ravel(), np.repeat(j_patches, 2))

    surface = on_surface & (junctions_at_vertex == 0) & (patches_at_vertex == 1)
    curve = (junctions_at_vertex == 2) & (lo == patches_at_vertex) & (hi == patches_at_vertex)
    dim[on_surface] = 0
    dim[surface] = 2
    dim[curve] = 1
    return dim


def _histogram(values: np.ndarray, bins: np.ndarray) -> dict:
    counts, edges = np.histogram(values[np.isfinite(values)], bins=bins)
    return {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts]}


def _finite_stat(values: np.ndarray, fn) -> float | None:
    values = values[np.isfinite(values)]
    return float(fn(values)) if len(values) else None


def _image_figures(oracle, mesh, *, min_component_voxels: int = 8, reach_voxels: float = 1.5) -> dict:
    """Voxel volumes and components of a label image that no tet of their label reaches.

    The same rule as ``../shared/tools/meshcheck.py``: 26-connected components of at least
    ``min_component_voxels`` voxels; a component is reached when some tet of its label has its
    centroid within ``reach_voxels`` voxel steps (the longest voxel axis, L1 length) of one of the
    component's voxel centres.
    """
    from scipy import ndimage as ndi
    from scipy.spatial import cKDTree

    array = np.asarray(oracle.array)
    affine = np.asarray(oracle.affine, dtype=np.float64)
    linear = affine[:3, :3]
    voxel_volume = abs(float(np.linalg.det(linear)))
    values, counts = np.unique(array, return_counts=True)
    voxel_volumes = {int(v): float(c) * voxel_volume for v, c in zip(values, counts) if v != 0}
    centroids = mesh.points[mesh.tets].mean(axis=1)
    step = float(np.abs(linear).sum(axis=0).max())
    missing, total = [], 0
    structure = np.ones((3, 3, 3), bool)
    for lab in voxel_volumes:
        comp, _ = ndi.label(array == lab, structure=structure)
        mine = centroids[mesh.tet_labels == lab]
        tree = cKDTree(mine) if len(mine) else None
        for k, sl in enumerate(ndi.find_objects(comp), start=1):
            if sl is None:
                continue
            ijk = np.argwhere(comp[sl] == k) + [s.start for s in sl]
            if len(ijk) < min_component_voxels:
                continue
            total += 1
            xyz = ijk @ linear.T + affine[:3, 3]
            dist = np.inf if tree is None else tree.query(xyz, distance_upper_bound=reach_voxels * step)[0]
            if not np.isfinite(dist).any():
                missing.append([int(lab), int(len(ijk))])
    return {
        "voxel_volume_by_label": voxel_volumes,
        f"components_of_{min_component_voxels}_voxels_or_more": total,
        "missing_components": missing,
    }


def _surface_figures(faces: np.ndarray, patches: np.ndarray) -> tuple[list, dict]:
    patch_rows = []
    pairs, inverse = (np.unique(patches, axis=0, return_inverse=True) if len(patches)
                      else (np.zeros((0, 2), np.int32), np.zeros(0, np.int64)))
    inverse = np.asarray(inverse).ravel()
    for k, (a, b) in enumerate(pairs):
        sel = faces[inverse == k]
        patch_rows.append({"patch": [int(a), int(b)], **_surface_entry(sel)})
    boundaries = {}
    for lab in np.unique(patches):
        if lab != 0:
            boundaries[int(lab)] = _surface_entry(faces[np.any(patches == lab, axis=1)])
    return patch_rows, boundaries


def _surface_entry(faces: np.ndarray) -> dict:
    _, _, counts = _group_rows(np.sort(_face_edges(faces.astype(np.int64)), axis=1))
    crowded = int(np.sum(counts > 2))
    return {
        "triangles": int(len(faces)),
        "betti": None if crowded else list(surface_betti(faces)),
        "edges_in_more_than_two_triangles": crowded,
        "watertight": bool(len(faces)) and bool(np.all(counts == 2)),
    }


def quality(mesh, oracle=None, *, dihedral_bins: int = 36, ratio_bins: int = 20) -> dict:
    """Quality, volume and topology figures of a mesh, as a JSON-serialisable dict.

    Parameters
    ----------
    mesh : imgmesh.Mesh
    oracle : label oracle, optional
        With ``label_volumes()`` (``{label: volume}``), the per-label volume error is reported;
        with ``array`` and ``affine`` (a :class:`oracles.LabeledImage`), also voxel volumes and the
        image components that no tet of their label reaches (``missing_components``).
    dihedral_bins, ratio_bins : int
        Histogram bins over [0, 180] degrees and [0, 1].

    Returns
    -------
    dict
        The figures of ``../shared/tools/meshcheck.py`` under the same names (``vertices``,
        ``tets``, ``inverted_or_flat_tets``, ``min_dihedral``, ``max_dihedral``,
        ``tets_under_5_degrees``, ``tets_under_10_degrees``, ``volume_by_label``,
        ``faces_in_more_than_two_tets``, ``interface_triangles``, ``interface_patches``,
        ``non_manifold_patch_edges``; with an image ``voxel_volume_by_label``,
        ``components_of_8_voxels_or_more``, ``missing_components``), plus ``points``,
        dihedral and radius-ratio summaries and histograms (overall and ``by_label``), the
        radius-edge ratio, per-patch triangle counts, Betti numbers and watertightness
        (``patches``; ``betti`` is None where an edge lies in more than two of the surface's
        triangles), the same for the closed boundary of each label (``label_boundaries``),
        and vertex counts by dimension (``vertex_dims``). Dict keys that are labels are ints.
    """
    points, tets = _as_points_tets(mesh.points, mesh.tets)
    labels = np.asarray(mesh.tet_labels)
    dih = dihedral_angles(points, tets)
    min_dih = np.nanmin(dih, axis=1) if len(dih) else np.zeros(0)
    vol = signed_volumes(points, tets)
    rr = radius_ratio(points, tets)
    rer = radius_edge_ratio(points, tets)
    faces, patches = interface_faces(tets, labels)
    dih_edges = np.linspace(0.0, 180.0, dihedral_bins + 1)
    rr_edges = np.linspace(0.0, 1.0, ratio_bins + 1)

    out: dict = {
        "points": int(len(points)),
        "vertices": int(len(np.unique(tets))),
        "tets": int(len(tets)),
        "inverted_or_flat_tets": int((vol <= 0).sum()),
        "min_dihedral": _finite_stat(dih.ravel(), np.min),
        "max_dihedral": _finite_stat(dih.ravel(), np.max),
        "tets_under_5_degrees": int((min_dih < 5).sum()),
        "tets_under_10_degrees": int((min_dih < 10).sum()),
        "volume_by_label": volume_by_label(mesh),
        "faces_in_more_than_two_tets": faces_in_more_than_two_tets(tets),
        "interface_triangles": int(len(faces)),
        "interface_patches": int(len(np.unique(patches, axis=0))) if len(patches) else 0,
        "non_manifold_patch_edges": int(len(non_manifold_patch_edges(faces, patches))),
        "radius_ratio": {
            "min": _finite_stat(rr, np.min),
            "mean": _finite_stat(rr, np.mean),
            "histogram": _histogram(rr, rr_edges),
        },
        "radius_edge_ratio": {"max": _finite_stat(rer, np.max), "mean": _finite_stat(rer, np.mean)},
        "dihedral": {"histogram": _histogram(dih.ravel(), dih_edges),
                     "min_per_tet_histogram": _histogram(min_dih, dih_edges)},
        "by_label": {},
    }
    for lab in np.unique(labels):
        sel = labels == lab
        out["by_label"][int(lab)] = {
            "tets": int(sel.sum()),
            "min_dihedral": _finite_stat(dih[sel].ravel(), np.min),
            "max_dihedral": _finite_stat(dih[sel].ravel(), np.max),
            "min_radius_ratio": _finite_stat(rr[sel], np.min),
            "dihedral_histogram": _histogram(dih[sel].ravel(), dih_edges),
            "radius_ratio_histogram": _histogram(rr[sel], rr_edges),
        }
    out["patches"], out["label_boundaries"] = _surface_figures(faces, patches)
    dims = vertex_dim(tets, labels, len(points))
    out["vertex_dims"] = {name: int((dims == d).sum())
                          for d, name in enumerate(("corner", "junction", "surface", "interior"))}

    if oracle is not None:
        label_volumes = getattr(oracle, "label_volumes", None)
        if callable(label_volumes):
            reference = {int(k): float(v) for k, v in label_volumes().items()}
            out["reference_volume_by_label"] = reference
            out["volume_relative_error_by_label"] = {
                lab: (out["volume_by_label"].get(lab, 0.0) - ref) / ref if ref else None
                for lab, ref in reference.items()
            }
        if getattr(oracle, "array", None) is not None and getattr(oracle, "affine", None) is not None:
            out.update(_image_figures(oracle, mesh))
    return out


class _CallableModule(types.ModuleType):
    """Lets ``imgmesh.quality(mesh, oracle=None)`` call :func:`quality` while
    ``imgmesh.quality.dihedral_angles`` and the other figures stay reachable as a module."""

    def __call__(self, mesh, oracle=None, **options) -> dict:
        return quality(mesh, oracle, **options)


sys.modules[__name__].__class__ = _CallableModule
