"""Quality and topology figures: hand-computed cases, a reference implementation, and agreement
with the shared measuring tool ../shared/tools/meshcheck.py."""
from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from imgmesh import metrics as q
from imgmesh.io import write_mesh
from imgmesh.result import Mesh

from _lattice import kuhn

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MESHCHECK = SHARED / "tools" / "meshcheck.py"

REGULAR = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1]], float)
CORNER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
ONE = np.array([[0, 1, 2, 3]])


def kuhn_mesh(shape, label_of_cube):
    """Kuhn triangulation of a grid of unit cubes (6 tets per cube, conforming across cubes);
    ``label_of_cube(i, j, k)`` labels each cube (0 leaves it out)."""
    points, tets, labels, _ = kuhn(shape, lambda i, j, k: label_of_cube(i, j, k) or None)
    return Mesh.from_tets(points, tets, labels)


def lattice_mesh(n=9, seed=0):
    """Delaunay of a jittered lattice of [-1, 1]^3 (boundary points jittered in their face),
    labelled by a nested-spheres rule at the tet centroid."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    g = np.linspace(-1, 1, n)
    points = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    jitter = rng.uniform(-0.3, 0.3, points.shape) * (g[1] - g[0])
    jitter[np.abs(points) == 1] = 0
    points = points + jitter
    tets = Delaunay(points).simplices
    r = np.linalg.norm(points[tets].mean(axis=1), axis=1)
    labels = np.where(r < 0.45, 3, np.where(r < 0.8, 2, 1))
    return Mesh.from_tets(points, tets, labels)


def torus_grid(n, m):
    idx = lambda i, j: (i % n) * m + (j % m)  # noqa: E731
    faces = []
    for i in range(n):
        for j in range(m):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            faces += [[a, b, c], [a, c, d]]
    return np.array(faces)


OCTAHEDRON = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


# --------------------------------------------------------------------------------------------
# Element measures


def test_regular_tet():
    assert q.signed_volumes(REGULAR, ONE)[0] == pytest.approx(8 / 3)
    np.testing.assert_allclose(q.dihedral_angles(REGULAR, ONE), math.degrees(math.acos(1 / 3)))
    assert q.radius_ratio(REGULAR, ONE)[0] == pytest.approx(1.0)
    assert q.circumradius(REGULAR, ONE)[0] == pytest.approx(math.sqrt(3))
    assert q.radius_edge_ratio(REGULAR, ONE)[0] == pytest.approx(math.sqrt(6) / 4)
    # Swapping two vertices flips the sign and nothing else.
    flipped = np.array([[0, 1, 3, 2]])
    assert q.signed_volumes(REGULAR, flipped)[0] == pytest.approx(-8 / 3)
    assert q.radius_ratio(REGULAR, flipped)[0] == pytest.approx(1.0)


def test_right_corner_tet():
    angles = q.dihedral_angles(CORNER, ONE)[0]
    opposite = math.degrees(math.acos(1 / math.sqrt(3)))
    # Edges (0,1), (0,2), (0,3) meet at the right corner; (1,2), (1,3), (2,3) face the slanted face.
    np.testing.assert_allclose(angles, [90, 90, 90, opposite, opposite, opposite])
    assert q.signed_volumes(CORNER, ONE)[0] == pytest.approx(1 / 6)
    assert q.circumradius(CORNER, ONE)[0] == pytest.approx(math.sqrt(3) / 2)
    inradius = 1 / (3 + math.sqrt(3))  # 3V / area = (1/2) / (3/2 + sqrt(3)/2)
    assert q.inradius(CORNER, ONE)[0] == pytest.approx(inradius)
    assert q.radius_ratio(CORNER, ONE)[0] == pytest.approx(3 * inradius / (math.sqrt(3) / 2))
    assert q.radius_edge_ratio(CORNER, ONE)[0] == pytest.approx(math.sqrt(3) / 2)


def test_signed_volumes_exact_on_integer_points():
    """The compiled volumes against exact rational determinants (integer coordinates up to
    2^10: the determinant is exact in float64 and the division by 6 rounds once, so the results
    equal the correctly rounded exact volumes)."""
    from fractions import Fraction

    rng = np.random.default_rng(7)
    points = rng.integers(-1024, 1024, size=(40, 3)).astype(np.float64)
    tets = np.array([rng.choice(40, 4, replace=False) for _ in range(300)])
    got = q.signed_volumes(points, tets.astype(np.int32))
    for m, t in enumerate(tets):
        p = [[Fraction(int(x)) for x in points[i]] for i in t]
        u, v, w = ([p[k][j] - p[0][j] for j in range(3)] for k in (1, 2, 3))
        det = (u[0] * (v[1] * w[2] - v[2] * w[1]) + u[1] * (v[2] * w[0] - v[0] * w[2])
               + u[2] * (v[0] * w[1] - v[1] * w[0]))
        assert got[m] == float(det / 6)  # the determinant is exact, the division rounds once


def test_centroids_of_rows_equal_numpy_mean():
    """The compiled centroids of tet rows are numpy's ``points[tets].mean(axis=1)``, bit for bit
    (the same additions in the same order), on random rows of a larger table."""
    from imgmesh.geometry import centroids_of_rows

    rng = np.random.default_rng(3)
    points = rng.normal(size=(50, 3)) * 10.0 ** rng.integers(-3, 4, size=(50, 1))
    table = rng.integers(0, 50, size=(200, 4)).astype(np.int32)
    ids = rng.choice(200, 120, replace=False)
    np.testing.assert_array_equal(centroids_of_rows(table, points, ids), points[table[ids]].mean(axis=1))
    assert centroids_of_rows(table, points, np.zeros(0, np.int64)).shape == (0, 3)


def test_relabel_contact_table_reference():
    """``_relabel.mark_contacts`` sets exactly the (vertex, label) keys of the rows given."""
    from imgmesh import _relabel

    rng = np.random.default_rng(4)
    table = rng.integers(0, 30, size=(100, 4)).astype(np.int32)
    labels = rng.integers(0, 5, size=100).astype(np.int32)
    ids = np.flatnonzero(rng.random(100) < 0.6).astype(np.int64)
    dense = np.zeros(30 * 5, np.bool_)
    _relabel.mark_contacts(table, ids, labels, np.int64(5), dense)
    want = np.zeros(30 * 5, np.bool_)
    want[(table[ids].astype(np.int64) * 5 + labels[ids, None]).ravel()] = True
    np.testing.assert_array_equal(dense, want)


def test_flat_tet():
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    assert q.signed_volumes(flat, ONE)[0] == 0
    assert q.radius_ratio(flat, ONE)[0] == 0
    assert np.isinf(q.circumradius(flat, ONE)[0])
    angles = q.dihedral_angles(flat, ONE)[0]
    assert np.nanmin(angles) == pytest.approx(0, abs=1e-9) and np.nanmax(angles) == pytest.approx(180)


def _dihedral_reference(p):
    """Plain loop: pi minus the angle between outward normals of the two faces at each edge."""
    out = []
    for a, b, c, d in [(0, 1, 2, 3), (0, 2, 1, 3), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 0, 2), (2, 3, 0, 1)]:
        def outward(i, j, k, opposite):
            n = np.cross(p[j] - p[i], p[k] - p[i])
            return -n if np.dot(n, p[opposite] - p[i]) > 0 else n
        n1, n2 = outward(a, b, c, d), outward(a, b, d, c)
        cos = np.dot(n1, n2) / np.linalg.norm(n1) / np.linalg.norm(n2)
        out.append(180 - math.degrees(math.acos(np.clip(cos, -1, 1))))
    return out


def test_dihedral_angles_match_reference_on_random_tets():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(200, 3))
    tets = np.array([rng.choice(200, 4, replace=False) for _ in range(50)])
    ours = q.dihedral_angles(points, tets)
    ref = np.array([_dihedral_reference(points[t]) for t in tets])
    np.testing.assert_allclose(ours, ref, atol=1e-7)
    assert np.all((ours > 0) & (ours < 180))


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="points"):
        q.dihedral_angles(np.zeros((4, 2)), ONE)
    with pytest.raises(ValueError, match="outside"):
        q.signed_volumes(CORNER, np.array([[0, 1, 2, 4]]))
    with pytest.raises(TypeError, match="integer"):
        q.radius_ratio(CORNER, ONE.astype(float))


# --------------------------------------------------------------------------------------------
# Interfaces


def test_interface_faces_two_tets():
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    mesh = Mesh.from_tets(points, [[0, 1, 2, 3], [1, 2, 3, 4]], [1, 2])
    pairs = [tuple(p) for p in mesh.face_patches]
    assert sorted(pairs) == [(0, 1)] * 3 + [(0, 2)] * 3 + [(1, 2)]
    shared = mesh.faces[mesh.face_patches[:, 1] == 2][mesh.face_patches[mesh.face_patches[:, 1] == 2, 0] == 1]
    assert sorted(shared[0].tolist()) == [1, 2, 3]
    normal = np.cross(points[shared[0, 1]] - points[shared[0, 0]], points[shared[0, 2]] - points[shared[0, 0]])
    # From label 1 (the tet holding vertex 0) to label 2 (the tet holding vertex 4).
    assert np.dot(normal, points[4] - points[0]) > 0
    assert q.faces_in_more_than_two_tets(mesh.tets) == 0


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 31), st.integers(1, 300), st.integers(3, 40), st.integers(1, 6))
def test_faces_sorted_by_patch_as_a_five_key_lexsort(seed, n, n_vertices, n_labels):
    """The interface's layout (by pair, then sorted vertex ids, ties by row) is the order of
    the five-column lexsort it replaced, repeated faces included."""
    from imgmesh.geometry import _sorted_by_patch

    rng = np.random.default_rng(seed)
    tri = rng.integers(0, n_vertices, (n, 3))
    tri[n // 2:] = tri[: n - n // 2]  # repeated rows: the ties
    pairs = np.sort(rng.integers(0, n_labels, (n, 2)), axis=1)
    key = np.sort(tri, axis=1)
    ref = np.lexsort((key[:, 2], key[:, 1], key[:, 0], pairs[:, 1], pairs[:, 0]))
    faces, patches = _sorted_by_patch(tri, pairs)
    assert np.array_equal(faces, tri[ref]) and np.array_equal(patches, pairs[ref])


def _assert_oriented_from_a_to_b(mesh):
    """Each interface face's normal points away from the tet of the smaller label of its pair
    (towards the tet, for a boundary face with a = 0)."""
    tets = mesh.tets
    by_face = {}
    for t, tet in enumerate(tets):
        for face in itertools.combinations(tet, 3):
            by_face.setdefault(tuple(sorted(face)), []).append(t)
    p = mesh.points
    for face, (a, b) in zip(mesh.faces, mesh.face_patches):
        owners = by_face[tuple(sorted(face))]
        normal = np.cross(p[face[1]] - p[face[0]], p[face[2]] - p[face[0]])
        owner = next(t for t in owners if mesh.tet_labels[t] == (a if a != 0 else b))
        away = p[face].mean(axis=0) - p[tets[owner]].mean(axis=0)
        assert np.dot(normal, away if a != 0 else -away) > 0


def test_interface_faces_orientation_and_layout():
    mesh = lattice_mesh(n=6)
    _assert_oriented_from_a_to_b(mesh)
    assert np.all(mesh.face_patches[:, 0] < mesh.face_patches[:, 1])
    # Sorted by patch: each patch a contiguous block.
    keys = mesh.face_patches[:, 0] * 10 + mesh.face_patches[:, 1]
    assert np.all(np.diff(keys) >= 0)
    # The outer boundary is the cube's surface: 6 * 5 * 5 * 2 triangles.
    assert len(mesh.patch(0, 1)) == 300


def test_interface_counts_on_hand_built_blocks():
    # Two labels, each a 2x4x4 block of cubes: the interface x = 2 has 4 * 4 * 2 triangles.
    mesh = kuhn_mesh((4, 4, 4), lambda i, j, k: 1 if i < 2 else 2)
    assert len(mesh.patch(1, 2)) == 32
    assert len(mesh.patch(0, 1)) == len(mesh.patch(0, 2)) == (2 * 4 * 4 + 16) * 2
    assert q.surface_betti(mesh.patch(1, 2)) == (1, 0, 0)  # a square
    for lab in (1, 2):
        boundary = mesh.faces[np.any(mesh.face_patches == lab, axis=1)]
        assert q.surface_betti(boundary) == (1, 0, 1)
        assert q.is_watertight(boundary)
    _assert_oriented_from_a_to_b(mesh)


def test_non_manifold_patch_edges_and_shared_faces():
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [0, 1, 5]])
    same = np.array([[1, 2]] * 4)
    rows = q.non_manifold_patch_edges(faces, same)
    assert rows.tolist() == [[0, 1, 1, 2]]
    mixed = np.array([[1, 2], [1, 2], [2, 3], [1, 3]])
    assert len(q.non_manifold_patch_edges(faces, mixed)) == 0
    three_tets = np.array([[0, 1, 2, 3], [0, 1, 2, 4], [0, 1, 2, 5]])
    assert q.faces_in_more_than_two_tets(three_tets) == 1


# --------------------------------------------------------------------------------------------
# Topology


def test_surface_betti_sphere_torus_and_open_surfaces():
    assert q.surface_betti(OCTAHEDRON) == (1, 0, 1)
    assert q.is_watertight(OCTAHEDRON)
    assert q.surface_betti(torus_grid(4, 3)) == (1, 2, 1)
    assert q.surface_betti(torus_grid(7, 5)) == (1, 2, 1)
    assert q.is_watertight(torus_grid(4, 3))
    disk = OCTAHEDRON[:4]
    assert q.surface_betti(disk) == (1, 0, 0) and not q.is_watertight(disk)
    annulus = torus_grid(4, 3)[: 2 * 3 * 2]  # two of the four rings of the torus
    assert q.surface_betti(annulus) == (1, 1, 0)
    assert q.surface_betti(np.concatenate([OCTAHEDRON, OCTAHEDRON + 6])) == (2, 0, 2)
    # Two spheres sharing one vertex (a wedge): one component, no loop, two cavities.
    wedge = np.concatenate([OCTAHEDRON, np.where(OCTAHEDRON == 0, 0, OCTAHEDRON + 6)])
    assert q.surface_betti(wedge) == (1, 0, 2)
    assert q.surface_betti(np.zeros((0, 3), int)) == (0, 0, 0)
    # Three sheets on one edge: the 2-cycles are not closed pieces any more; no guess.
    with pytest.raises(q.NonManifoldSurfaceError, match="1 edges"):
        q.surface_betti(np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]))


def test_surface_betti_ignores_orientation_but_sees_non_orientability():
    rng = np.random.default_rng(3)
    torus = torus_grid(6, 4)
    flip = rng.random(len(torus)) < 0.5
    torus[flip] = torus[flip][:, ::-1]
    assert q.surface_betti(torus) == (1, 2, 1)
    # A Klein bottle: the torus grid glued with a reflection; over the rationals b1 = 1, b2 = 0.
    n, m = 5, 4

    def idx(i, j):
        if i >= n:
            i, j = i - n, -j
        return i * m + j % m

    klein = np.array([f for i in range(n) for j in range(m)
                      for f in ([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)],
                                [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)])])
    assert q.is_watertight(klein)
    assert q.surface_betti(klein) == (1, 1, 0)


def test_boundaries_of_hand_built_ball_and_solid_torus():
    ball = kuhn_mesh((4, 4, 4), lambda i, j, k: 2 if 1 <= i <= 2 and 1 <= j <= 2 and 1 <= k <= 2 else 1)
    assert q.surface_betti(ball.patch(1, 2)) == (1, 0, 1)
    ring = kuhn_mesh((6, 6, 3), lambda i, j, k: 2 if k == 1 and 1 <= min(i, j) and max(i, j) <= 4
                     and not (2 <= i <= 3 and 2 <= j <= 3) else 1)
    assert q.surface_betti(ring.patch(1, 2)) == (1, 2, 1)
    assert q.is_watertight(ring.patch(1, 2))
    figures = q.quality(ring)
    assert figures["label_boundaries"][2]["betti"] == [1, 2, 1]
    assert figures["label_boundaries"][1]["betti"] == [2, 2, 2]  # outer box and the torus hole
    assert figures["non_manifold_patch_edges"] == 0


def test_vertex_dim_four_columns():
    # Four labels, the quadrant columns of a 4x4x4 box: they meet along the line x = y = 2.
    mesh = kuhn_mesh((4, 4, 4), lambda i, j, k: 1 + (i >= 2) + 2 * (j >= 2))
    p = mesh.points
    on_x, on_y = p[:, 0] == 2, p[:, 1] == 2
    on_box = np.any((p == 0) | (p == 4), axis=1)
    expected = np.full(len(p), 3)
    expected[on_x | on_y | on_box] = 2
    expected[(on_x & on_y) | ((on_x | on_y) & on_box)] = 1
    expected[on_x & on_y & ((p[:, 2] == 0) | (p[:, 2] == 4))] = 0
    np.testing.assert_array_equal(mesh.vertex_dim, expected)
    np.testing.assert_array_equal(q.vertex_dim(mesh.tets, mesh.tet_labels, mesh.n_points), expected)


def test_vertex_dim_single_label_and_unused_points():
    mesh = kuhn_mesh((2, 2, 2), lambda i, j, k: 5)
    dims = q.vertex_dim(mesh.tets, mesh.tet_labels, mesh.n_points + 2)
    assert dims[-2:].tolist() == [3, 3]
    centre = np.flatnonzero(np.all(mesh.points == 1, axis=1))
    assert dims[centre].tolist() == [3]
    assert np.all(dims[: mesh.n_points][np.any((mesh.points == 0) | (mesh.points == 2), axis=1)] == 2)


# --------------------------------------------------------------------------------------------
# The report dict


def test_quality_dict_is_json_and_consistent():
    mesh = lattice_mesh(n=7)
    figures = q.quality(mesh)
    back = json.loads(json.dumps(figures))
    assert back["tets"] == mesh.n_tets
    assert sum(figures["volume_by_label"].values()) == pytest.approx(8.0)
    assert figures["inverted_or_flat_tets"] == 0
    assert figures["interface_triangles"] == len(mesh.faces)
    assert sum(figures["dihedral"]["histogram"]["counts"]) == 6 * mesh.n_tets
    assert sum(figures["by_label"][2]["radius_ratio_histogram"]["counts"]) == np.sum(mesh.tet_labels == 2)
    assert sum(figures["vertex_dims"].values()) == mesh.n_points
    assert figures["min_dihedral"] == pytest.approx(q.dihedral_angles(mesh.points, mesh.tets).min())


class _Oracle(SimpleNamespace):
    def label_volumes(self):
        return self.volumes


def test_quality_with_image_oracle_finds_missing_components():
    # A label image 8x8x8 of 1 mm voxels centred on [0.5, 7.5]; label 1 everywhere but a 2x2x2
    # block of label 2 in one corner that the mesh below does not hold.
    array = np.ones((8, 8, 8), np.int32)
    array[6:, 6:, 6:] = 2
    oracle = _Oracle(array=array, affine=np.eye(4), volumes={1: 504.0, 2: 8.0})
    mesh = kuhn_mesh((8, 8, 8), lambda i, j, k: 1)
    figures = q.quality(mesh, oracle)
    assert figures["voxel_volume_by_label"] == {1: 504.0, 2: 8.0}
    assert figures["components_of_8_voxels_or_more"] == 2
    assert figures["missing_components"] == [[2, 8]]
    assert figures["volume_relative_error_by_label"][1] == pytest.approx((512 - 504) / 504)
    assert figures["volume_relative_error_by_label"][2] == pytest.approx(-1.0)
    meshed = kuhn_mesh((8, 8, 8), lambda i, j, k: 2 if min(i, j, k) >= 6 else 1)
    assert q.quality(meshed, oracle)["missing_components"] == []


@pytest.mark.skipif(not MESHCHECK.is_file(), reason="../shared/tools/meshcheck.py is not present")
def test_figures_agree_with_meshcheck(tmp_path):
    import nibabel as nib

    mesh = lattice_mesh(n=7, seed=5)
    path = tmp_path / "lattice.vtu"
    write_mesh(mesh, path)
    # A label image over the same cube: nested spheres at 0.25 mm voxels, plus a far blob of
    # label 3 that the mesh misses.
    g = np.linspace(-1, 1, 9)
    ijk = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1)
    r = np.linalg.norm(ijk, axis=-1)
    array = np.where(r < 0.45, 3, np.where(r < 0.8, 2, 1)).astype(np.int16)
    array[:2, :2, :2] = 3
    affine = np.diag([0.25, 0.25, 0.25, 1.0])
    affine[:3, 3] = -1
    image = tmp_path / "labels.nii.gz"
    nib.save(nib.Nifti1Image(array, affine), image)

    run = subprocess.run([sys.executable, str(MESHCHECK), str(path), "--image", str(image)],
                         cwd=SHARED, capture_output=True, text=True, check=True, timeout=120)
    theirs = json.loads(run.stdout)
    ours = json.loads(json.dumps(q.quality(mesh, SimpleNamespace(array=array, affine=affine))))
    for key in ("vertices", "tets", "inverted_or_flat_tets", "faces_in_more_than_two_tets",
                "interface_triangles", "interface_patches", "non_manifold_patch_edges",
                "components_of_8_voxels_or_more", "missing_components"):
        assert ours[key] == theirs[key], key
    for key in ("volume_by_label", "voxel_volume_by_label"):
        assert ours[key].keys() == theirs[key].keys()
        for lab in ours[key]:
            assert ours[key][lab] == pytest.approx(theirs[key][lab], rel=1e-12)
    # meshcheck.py measures the angle between the normals e x (c - a) and e x (d - a) of the two
    # faces at edge e = (a, b): the interior dihedral angle, as ours (70.53 for the regular tet).
    assert ours["min_dihedral"] == pytest.approx(theirs["min_dihedral"], abs=1e-9)
    assert ours["max_dihedral"] == pytest.approx(theirs["max_dihedral"], abs=1e-9)
    assert ours["missing_components"] == [[3, 8]]


def test_interface_faces_from_neighbours_equal_the_sorted_ones():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(21)
    points = rng.uniform(0, 1, (400, 3))
    d = Delaunay(points)
    tets = d.simplices.astype(np.int64)
    vol = q.signed_volumes(points, tets)
    tets[vol < 0] = tets[vol < 0][:, [1, 0, 2, 3]]
    neigh = d.neighbors.astype(np.int64)
    neigh[vol < 0] = neigh[vol < 0][:, [1, 0, 2, 3]]  # neighbour i stays opposite vertex i
    for labels in (rng.integers(0, 4, len(tets)), np.ones(len(tets), np.int64),
                   (points[tets].mean(axis=1)[:, 0] > 0.5).astype(np.int64) + 1):
        want = q.interface_faces(tets, labels)
        got = q.interface_faces(tets, labels, neighbours=neigh)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
