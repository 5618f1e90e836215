"""Quality and topology figures of a labelled tetrahedral mesh: :func:`quality` and its parts.

Everything here is plain vectorised numpy (and scipy's sparse graph components): one pass over
the arrays, no Python loop over elements. The per-element geometry (volumes, dihedral angles,
radius ratios, interface faces, vertex dimensions) lives in :mod:`imgmesh.geometry` and is
re-exported here, so that ``imgmesh.metrics`` holds every figure a user measures a mesh by;
the conventions (orientation, edge order, patch orientation) are those of that module.
The function :func:`quality` is also ``imgmesh.quality``.
"""
from __future__ import annotations

import logging

import numpy as np

from .arrays import unique
from .errors import NonManifoldSurfaceError
from .geometry import (
    as_points_tets,
    check_faces,
    circumcenter_offsets,
    circumradius,
    dihedral_angles,
    face_edges,
    faces_in_more_than_two_tets,
    group_rows,
    inradius,
    interface_faces,
    radius_edge_ratio,
    radius_ratio,
    signed_volumes,
    vertex_dim,
)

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
    faces = check_faces(faces)
    patches = np.asarray(patches, dtype=np.int64).reshape(-1, 2)
    if len(patches) != len(faces):
        raise ValueError(f"patches has {len(patches)} rows for {len(faces)} faces")
    edges = np.sort(face_edges(faces), axis=1)
    rows = np.concatenate([edges, np.tile(patches, (3, 1))], axis=1)
    order, starts, counts = group_rows(rows)
    return rows[order[starts[counts > 2]]]


def _components(n_nodes: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n_nodes, n_nodes))
    return connected_components(graph, directed=False)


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
    faces = check_faces(faces)
    if len(faces) == 0:
        return 0, 0, 0
    used, local = np.unique(faces, return_inverse=True)
    local = local.reshape(faces.shape)
    n_faces = len(local)
    directed = face_edges(local)
    undirected = np.sort(directed, axis=1)
    order, starts, counts = group_rows(undirected)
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
    faces = check_faces(faces)
    if len(faces) == 0:
        return False
    _, _, counts = group_rows(np.sort(face_edges(faces), axis=1))
    return bool(np.all(counts == 2))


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
    from oracles.image import label_statistics, unreached_components

    array = np.asarray(oracle.array)
    affine = np.asarray(oracle.affine, dtype=np.float64)
    linear = affine[:3, :3]
    voxel_volume = abs(float(np.linalg.det(linear)))
    # one pass over the voxels for every label (a whole-body image has 100+ labels)
    values, counts, _ = label_statistics(array)
    voxel_volumes = {int(v): float(c) * voxel_volume for v, c in zip(values, counts)}
    centroids = mesh.points[mesh.tets].mean(axis=1)
    step = float(np.abs(linear).sum(axis=0).max())
    total, missing = unreached_components(array, affine, centroids, mesh.tet_labels, radius=reach_voxels * step,
                                          connectivity=3, min_voxels=min_component_voxels)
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
    for lab in unique(patches):
        if lab != 0:
            boundaries[int(lab)] = _surface_entry(faces[np.any(patches == lab, axis=1)])
    return patch_rows, boundaries


def _surface_entry(faces: np.ndarray) -> dict:
    _, _, counts = group_rows(np.sort(face_edges(faces.astype(np.int64)), axis=1))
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
    points, tets = as_points_tets(mesh.points, mesh.tets)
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
        "vertices": int(len(unique(tets))),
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
    for lab in unique(labels):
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
