"""Manifold repair (imgmesh.topology, kernels in imgmesh._topology): hand-built non-manifold
configurations on Kuhn-triangulated cube lattices, and plain-numpy references for the kernels."""
from __future__ import annotations


import numpy as np
import pytest

from imgmesh import _topology as K
from imgmesh.delaunay import Triangulation
from imgmesh.metrics import interface_faces, non_manifold_patch_edges
from imgmesh.topology import manifold_defects, repair_manifold

from _lattice import kuhn


# ----------------------------------------------------------------------------- meshes
def checkerboard_edge(i, j, k):
    """Background 1; two cubes of label 2 touching along one edge (the vertical edge at
    x = y = 2), each a component of its own."""
    if (i, j) in ((1, 1), (2, 2)) and k in (1, 2):
        return 2
    return 1


def hourglass_vertex(i, j, k):
    """Background 1; two cubes of label 2 touching at the single vertex (2, 2, 2)."""
    if (i, j, k) in ((1, 1, 1), (2, 2, 2)):
        return 2
    return 1


def three_labels_edge(i, j, k):
    """Label 2 and label 3 each in two diagonal cubes around the edge x = y = 2 (a
    checkerboard of two tissues), in background 1; the label-2 cubes are joined elsewhere."""
    if k in (1, 2):
        if (i, j) in ((1, 1), (2, 2)):
            return 2
        if (i, j) in ((1, 2), (2, 1)):
            return 3
    if k == 3 and (i, j) in ((1, 1), (1, 2), (2, 2)):
        return 2
    return 1


# ------------------------------------------------------------------- independent checks
def quality_counts(tets, labels, n_points):
    """(non-manifold patch edges, non-fan (vertex, patch) places) from imgmesh.metrics and the
    refinement's fan check, on the tets of non-zero label."""
    keep = labels != 0
    faces, patches = interface_faces(tets[keep], labels[keep])
    if len(faces) == 0:
        return 0, 0
    edges = len(non_manifold_patch_edges(faces, patches))
    faces = faces.astype(np.int64)
    key = patches[:, 0].astype(np.int64) * (int(patches.max()) + 1) + patches[:, 1]
    patch = np.unique(key, return_inverse=True)[1].reshape(-1).astype(np.int64)
    # count (vertex, patch) places directly, by union-find over the faces of each place
    places = 0
    for p in np.unique(patch):
        fp = faces[patch == p]
        for v in np.unique(fp):
            around = fp[(fp == v).any(axis=1)]
            links = [tuple(int(x) for x in f if x != v) for f in around]
            parent = {x: x for link in links for x in link}

            def find(x):
                while parent[x] != x:
                    x = parent[x]
                return x

            for a, b in links:
                parent[find(a)] = find(b)
            if len({find(x) for x in parent}) > 1:
                places += 1
    # the refinement's own fan check flags at least one face per such place
    fans = K.fan_problems(faces, patch, n_points)
    assert (places > 0) == bool((fans >= 0).any())
    return edges, places


def components(tets, labels):
    """Reference: face-connected components of equal non-zero label, by BFS over a dict of
    faces. Returns a list of sets of tet ids."""
    owner = {}
    for t, tet in enumerate(tets):
        for j in range(4):
            owner.setdefault(tuple(sorted(np.delete(tet, j).tolist())), []).append(t)
    adj = {t: [] for t in range(len(tets))}
    for ts in owner.values():
        if len(ts) == 2:
            adj[ts[0]].append(ts[1])
            adj[ts[1]].append(ts[0])
    seen, out = set(), []
    for t in range(len(tets)):
        if t in seen or labels[t] == 0:
            continue
        comp, stack = {t}, [t]
        seen.add(t)
        while stack:
            x = stack.pop()
            for y in adj[x]:
                if y not in seen and labels[y] == labels[t]:
                    seen.add(y)
                    comp.add(y)
                    stack.append(y)
        out.append(comp)
    return out


def assert_repaired(points, tets, labels, new, report, *, clean=True):
    assert new.shape == labels.shape and new.dtype == np.int32
    assert set(np.unique(new)) <= set(np.unique(labels)) | {0}
    moved = new != labels
    assert report["relabelled_tets"] == int(moved.sum())
    edges, places = quality_counts(tets, new, len(points))
    assert report["remaining_edges"] == edges
    assert report["remaining_vertices"] == places
    if clean:
        assert edges == 0 and places == 0
    # no component of the input loses all of its tets with its label
    for comp in components(tets, labels):
        ids = np.fromiter(comp, np.int64)
        assert (new[ids] == labels[ids]).any()


# --------------------------------------------------------------------------- repairs
@pytest.mark.parametrize("rule", [checkerboard_edge, hourglass_vertex, three_labels_edge])
def test_repair_hand_built(rule):
    points, tets, labels, _ = kuhn((4, 4, 4), rule)
    edges, places = quality_counts(tets, labels, len(points))
    assert edges + places > 0
    assert manifold_defects(points, tets, labels) == {"non_manifold_edges": edges,
                                                      "non_fan_vertices": places}
    new, report = repair_manifold(points, tets, labels)
    assert_repaired(points, tets, labels, new, report)
    assert 0 < report["relabelled_tets"] <= 12
    assert report["relabelled_volume"] == pytest.approx(report["relabelled_tets"] / 6)
    assert manifold_defects(points, tets, new) == {"non_manifold_edges": 0,
                                                   "non_fan_vertices": 0}


def test_lone_components_survive():
    # both label-2 cubes of the checkerboard are whole components: the repair may join them
    # (relabel background tets to 2) but must not delete either
    points, tets, labels, cube = kuhn((4, 4, 4), checkerboard_edge)
    new, report = repair_manifold(points, tets, labels)
    assert_repaired(points, tets, labels, new, report)
    for c in ((1, 1, 1), (2, 2, 1), (1, 1, 2), (2, 2, 2)):
        ids = np.flatnonzero((cube == c).all(axis=1))
        assert (new[ids] == 2).any()
    # a single-tet component touching its label elsewhere by an edge only stays too
    points, tets, labels, cube = kuhn((4, 4, 4), lambda i, j, k: 1)
    inner = np.flatnonzero((cube == (1, 1, 1)).all(axis=1))
    labels[inner] = 2  # cube (1, 1, 1) is label 2
    far = np.flatnonzero((cube == (2, 2, 1)).all(axis=1))  # shares the edge x = y = 2
    edge = np.array([(2 * 5 + 2) * 5 + 1, (2 * 5 + 2) * 5 + 2])
    lone = far[np.isin(tets[far], edge).sum(axis=1) == 2][0]
    labels[lone] = 2
    assert quality_counts(tets, labels, len(points))[0] > 0
    new, report = repair_manifold(points, tets, labels)
    assert_repaired(points, tets, labels, new, report)
    assert new[lone] == 2


def test_boundary_piece_goes_outside():
    # cubes A (0,0,0) and B (1,0,0) share a face; cube C (1,1,1) touches B along an edge only:
    # the boundary patch (0, 1) is non-manifold there. Only the outside borders the tets around
    # that edge, so the repair removes some (relabels them 0); C, a whole component, keeps
    # tets of its label.
    points, tets, labels, cube = kuhn((2, 2, 2), lambda i, j, k: 1 if (i, j, k) in
                                      ((0, 0, 0), (1, 0, 0), (1, 1, 1)) else None)
    assert quality_counts(tets, labels, len(points))[0] == 1
    new, report = repair_manifold(points, tets, labels)
    assert_repaired(points, tets, labels, new, report)
    assert (new == 0).any()
    c = (cube == (1, 1, 1)).all(axis=1)
    assert (new[c] == 1).any()
    # what was removed touches the shared edge
    edge = [(1 * 3 + 1) * 3 + 1, (2 * 3 + 1) * 3 + 1]
    assert np.isin(tets[new == 0], edge).any(axis=1).all()


def test_unfixable_is_reported():
    # two single tets sharing an edge and nothing else: each is a whole component and the mesh
    # cannot grow, so the place stays and is reported
    points = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0.5], [0, 1, 0.5], [-1, 0, 0.5],
                       [0, -1, 0.5]], float)
    tets = np.array([[0, 1, 2, 3], [0, 1, 4, 5]])
    P = points[tets]
    vol = np.einsum("ij,ij->i", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))
    tets[vol < 0] = tets[vol < 0][:, [1, 0, 2, 3]]
    labels = np.array([1, 1], np.int32)
    new, report = repair_manifold(points, tets, labels)
    assert_repaired(points, tets, labels, new, report, clean=False)
    assert report["remaining_edges"] == 1
    assert report["relabelled_tets"] == 0


def random_cubes(seed, outside):
    """A 5^3 Kuhn lattice of cubes of random labels 1 to 3, a fraction ``outside`` of them 0."""
    rng = np.random.default_rng(seed)
    cube_labels = rng.integers(1, 4, size=(5, 5, 5))
    cube_labels[rng.random((5, 5, 5)) < outside] = 0
    points, tets, labels, _ = kuhn((5, 5, 5), lambda i, j, k: int(cube_labels[i, j, k]))
    return rng, points, tets, labels


@pytest.mark.parametrize("seed", range(4))
def test_random_cube_labels(seed):
    rng, points, tets, labels = random_cubes(seed, 0.15)
    assert sum(quality_counts(tets, labels, len(points))) > 0
    new, report = repair_manifold(points, tets, labels)
    assert_repaired(points, tets, labels, new, report)
    assert (new[labels == 0] == 0).all()  # the outside is never relabelled


def test_no_problem_no_change():
    points, tets, labels, _ = kuhn((3, 3, 3), lambda i, j, k: 2 if (i, j, k) == (1, 1, 1) else 1)
    new, report = repair_manifold(points, tets, labels)
    assert (new == labels).all()
    assert report == {"relabelled_tets": 0, "relabelled_volume": 0.0, "grown_tets": 0,
                      "grown_volume": 0.0, "passes": 0,
                      "remaining_edges": 0, "remaining_vertices": 0}


def lone_tets_on_an_edge():
    """A 4^3 Kuhn lattice of outside tets (label 0) but two single tets of label 1 that share
    the edge x = y = 2 (z from 1 to 2) and nothing else: each is a whole component, so no
    relabelling of the tissue can make the boundary patch a manifold there."""
    points, tets, labels, cube = kuhn((4, 4, 4), lambda i, j, k: 0)
    edge = np.array([(2 * 5 + 2) * 5 + 1, (2 * 5 + 2) * 5 + 2])
    pick = []
    for c in ((1, 1, 1), (2, 2, 1)):
        ids = np.flatnonzero((cube == c).all(axis=1))
        pick.append(ids[np.isin(tets[ids], edge).sum(axis=1) == 2][0])
    labels[pick] = 1
    shared = np.intersect1d(tets[pick[0]], tets[pick[1]])
    assert sorted(shared) == sorted(edge)
    return points, tets, labels, pick, edge


def test_growth_fixes_what_shrinking_cannot():
    points, tets, labels, pick, edge = lone_tets_on_an_edge()
    assert quality_counts(tets, labels, len(points))[0] == 1
    new, report = repair_manifold(points, tets, labels)
    assert report["remaining_edges"] == 1 and report["grown_tets"] == 0
    assert (new == labels).all()
    # allowed to give outside tets the tissue's label, the repair bridges the two around their
    # edge; both lone tets keep their label, only allowed tets change
    growable = np.zeros(len(tets), np.bool_)
    growable[np.isin(tets, edge).any(axis=1)] = True
    new, report = repair_manifold(points, tets, labels, growable=growable)
    assert_repaired(points, tets, labels, new, report)
    moved = new != labels
    assert (new[pick] == 1).all()
    assert moved.any() and (growable[moved]).all() and (labels[moved] == 0).all()
    assert report["grown_tets"] == report["relabelled_tets"] == int(moved.sum())
    assert report["grown_volume"] == pytest.approx(moved.sum() / 6)
    with pytest.raises(ValueError, match="growable"):
        repair_manifold(points, tets, labels, growable=growable[:-1])


@pytest.mark.parametrize("seed", range(3))
def test_growth_only_where_allowed(seed):
    rng, points, tets, labels = random_cubes(seed, 0.3)
    growable = (labels == 0) & (rng.random(len(tets)) < 0.5)
    new, report = repair_manifold(points, tets, labels, growable=growable)
    assert_repaired(points, tets, labels, new, report)
    assert (new[(labels == 0) & ~growable] == 0).all()
    assert report["grown_tets"] == int(((new != 0) & (labels == 0)).sum())


def test_validation():
    points, tets, labels, _ = kuhn((1, 1, 1), lambda i, j, k: 1)
    with pytest.raises(ValueError, match="max_passes"):
        repair_manifold(points, tets, labels, max_passes=-1)
    with pytest.raises(ValueError, match="labels"):
        repair_manifold(points, tets, labels[:-1])
    with pytest.raises(ValueError, match="tets"):
        repair_manifold(points, tets + 100, labels)
    with pytest.raises(ValueError, match="points"):
        repair_manifold(points[:, :2], tets, labels)


# ------------------------------------------------------------- kernels vs plain numpy
def random_mesh(seed):
    rng = np.random.default_rng(seed)
    cube_labels = rng.integers(0, 4, size=(4, 3, 3))
    points, tets, _, _ = kuhn((4, 3, 3), lambda i, j, k: None if cube_labels[i, j, k] == 0
                              and (i + j + k) % 2 else 1)
    labels = rng.integers(0, 4, size=len(tets)).astype(np.int32)
    return points, tets, labels


@pytest.mark.parametrize("seed", range(3))
def test_star_table_reference(seed):
    points, tets, _ = random_mesh(seed)
    start, tet_of = K.star_table(tets, len(points))
    for v in range(len(points)):
        ref = np.flatnonzero((tets == v).any(axis=1))
        assert np.array_equal(tet_of[start[v]:start[v + 1]], ref)


@pytest.mark.parametrize("seed", range(3))
def test_face_neighbours_reference(seed):
    points, tets, _ = random_mesh(seed)
    neigh = K.face_neighbours(tets)
    owner = {}
    for t, tet in enumerate(tets):
        for j in range(4):
            owner.setdefault(tuple(sorted(np.delete(tet, j).tolist())), []).append((t, j))
    ref = np.full((len(tets), 4), -1)
    for ts in owner.values():
        assert len(ts) <= 2
        if len(ts) == 2:
            (a, i), (b, j) = ts
            ref[a, i], ref[b, j] = b, a
    assert np.array_equal(neigh, ref)


@pytest.mark.parametrize("seed", range(3))
def test_label_components_reference(seed):
    points, tets, labels = random_mesh(seed)
    neigh = K.face_neighbours(tets)
    comp, n_comp = K.label_components(neigh, labels)
    ref = components(tets, labels)
    assert n_comp == len(ref)
    assert (comp[labels == 0] == -1).all()
    for c in ref:
        ids = np.fromiter(c, np.int64)
        assert len(np.unique(comp[ids])) == 1
        assert (comp == comp[ids[0]]).sum() == len(ids)


def reference_defects(tets, labels, n_points):
    """Per vertex (extra fans, non-fan places, non-manifold edges at v, of those with the
    other end > v), from imgmesh.metrics's interface faces."""
    out = np.zeros((n_points, 4), np.int64)
    keep = labels != 0
    faces, patches = interface_faces(tets[keep], labels[keep])
    for pair in np.unique(patches, axis=0):
        fp = faces[(patches == pair).all(axis=1)].astype(np.int64)
        for v in np.unique(fp):
            links = [tuple(int(x) for x in f if x != v) for f in fp[(fp == v).any(axis=1)]]
            nodes = sorted({x for link in links for x in link})
            parent = {x: x for x in nodes}

            def find(x):
                while parent[x] != x:
                    x = parent[x]
                return x

            for a, b in links:
                parent[find(a)] = find(b)
            fans = len({find(x) for x in nodes})
            deg = {x: sum(x in link for link in links) for x in nodes}
            out[v, 0] += fans - 1
            out[v, 1] += fans > 1
            out[v, 2] += sum(d > 2 for d in deg.values())
            out[v, 3] += sum(d > 2 and x > v for x, d in deg.items())
    return out


@pytest.mark.parametrize("seed", range(3))
def test_vertex_defects_reference(seed):
    points, tets, labels = random_mesh(seed)
    start, tet_of = K.star_table(tets, len(points))
    neigh = K.face_neighbours(tets)
    got = K.vertex_defects(tets, neigh, labels, start, tet_of)
    assert np.array_equal(got, reference_defects(tets, labels, len(points)))
    assert got[:, 3].sum() == quality_counts(tets, labels, len(points))[0]


def test_repair_kernel_reference():
    """The kernel's descent against its definition: the total defect (reference) never rises,
    only non-zero labels change, every input component keeps a tet, the give-back sweep leaves
    no relabelled tet whose input label could be restored without raising the defect."""
    points, tets, labels = random_mesh(7)
    start, tet_of = K.star_table(tets, len(points))
    neigh = K.face_neighbours(tets)
    comp, n_comp = K.label_components(neigh, labels)
    P = points[tets]
    volumes = np.abs(np.einsum("ij,ij->i", P[:, 1] - P[:, 0],
                               np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]))) / 6.0
    new = labels.copy()
    figures = K.vertex_defects(tets, neigh, labels, start, tet_of)
    K.repair(tets, neigh, new, start, tet_of, volumes, labels, comp, n_comp,
             np.zeros(len(tets), np.bool_), 20, 1, 4, figures)
    total = reference_defects(tets, new, len(points))
    assert (new != labels).any()
    # the figures passed in are updated to those of the repaired labels, every vertex's
    np.testing.assert_array_equal(figures, total)
    assert total[:, 0].sum() + total[:, 2].sum() < (
        lambda d: d[:, 0].sum() + d[:, 2].sum())(reference_defects(tets, labels, len(points)))
    assert (new[labels == 0] == 0).all()
    for t in np.flatnonzero(new != labels):
        trial = new.copy()
        trial[t] = labels[t]
        d = reference_defects(tets, trial, len(points))
        assert d[:, 0].sum() + d[:, 2].sum() > total[:, 0].sum() + total[:, 2].sum()
    for c in components(tets, labels):
        ids = np.fromiter(c, np.int64)
        assert (new[ids] == labels[ids]).any()


def test_pool_order_is_numba_argsort_order():
    """``_topology._pool_order`` (written so that no float64 sort is compiled) orders the
    8-row move pool exactly as ``np.argsort`` of the same keys does in numba, ties and NaN
    included."""
    from numba import njit

    from imgmesh._topology import _pool_order

    @njit
    def reference(pool):
        return np.argsort(pool[:, 3] * 1e30 + pool[:, 0])

    rng = np.random.default_rng(0)
    for it in range(3000):
        pool = np.zeros((8, 4))
        pool[:, 0] = rng.choice([0.0, 1.0, 2.5, 1e-3, np.nan], 8) if it % 3 == 0 else rng.random(8)
        pool[:, 3] = rng.integers(0, 3, 8)
        if it % 5 == 0:
            pool[rng.integers(0, 8), 3] = np.nan
        assert np.array_equal(_pool_order(pool), reference(pool))


def _non_manifold_faces_reference(faces, pairs):
    """Plain Python: edges of a patch in more than two faces (groups by sorted edge key; a face
    carries its last bad edge's group, edges taken (0, 1) of every face, then (1, 2), then
    (2, 0)), then (vertex, patch) places whose faces are not one edge-connected fan (vertices
    ascending, patches ascending; faces not already in an edge group)."""
    faces = [tuple(int(x) for x in f) for f in faces]
    keys = sorted({(int(a), int(b)) for a, b in pairs})
    patch = [keys.index((int(a), int(b))) for a, b in pairs]
    group = [-1] * len(faces)
    count = {}
    order = []
    for c0, c1 in ((0, 1), (1, 2), (2, 0)):
        for k, f in enumerate(faces):
            e = (min(f[c0], f[c1]), max(f[c0], f[c1]), patch[k])
            count[e] = count.get(e, 0) + 1
            order.append((e, k))
    bad = sorted(e for e, n in count.items() if n > 2)
    for e, k in order:
        if e in bad:
            group[k] = bad.index(e)
    fan = [-1] * len(faces)
    n_groups = 0
    for v in sorted({u for f in faces for u in f}):
        for p in sorted({patch[k] for k, f in enumerate(faces) if v in f}):
            mine = [k for k, f in enumerate(faces) if v in f and patch[k] == p]
            root = {k: k for k in mine}

            def find(k):
                while root[k] != k:
                    k = root[k]
                return k
            for i, a in enumerate(mine):
                for b in mine[i + 1:]:
                    if set(faces[a]) & set(faces[b]) - {v}:
                        root[find(b)] = find(a)
            if len(mine) > 1 and len({find(k) for k in mine}) > 1:
                for k in mine:
                    fan[k] = n_groups
                n_groups += 1
    return np.array([g if g >= 0 else (fan[k] + len(bad) if fan[k] >= 0 else -1)
                     for k, g in enumerate(group)], np.int64)


@pytest.mark.parametrize("seed", range(6))
def test_non_manifold_faces_reference(seed):
    from imgmesh.topology import non_manifold_faces

    rng = np.random.default_rng(seed)
    problems = 0
    for _ in range(40):
        n_vertices, n_faces = int(rng.integers(4, 14)), int(rng.integers(1, 40))
        faces = np.array([rng.choice(n_vertices, 3, replace=False) for _ in range(n_faces)], np.int64)
        pairs = np.sort(rng.integers(0, 3, (n_faces, 2)), axis=1)
        got = non_manifold_faces(faces, pairs)
        np.testing.assert_array_equal(got, _non_manifold_faces_reference(faces, pairs))
        problems += int((got >= 0).any())
    assert 5 <= problems < 40  # both manifold and non-manifold face sets were checked


@pytest.mark.parametrize("top", [3, 200, 2**20])
def test_patch_ids_are_the_ranks_of_the_pairs(top):
    """Dense patch ids (by a table of the keys, or by a sort when the label values are huge)
    number the pairs present as np.unique does."""
    from imgmesh.topology import _patch_ids

    rng = np.random.default_rng(top % 97)
    pairs = np.sort(rng.integers(0, top, (500, 2)), axis=1)
    key = pairs[:, 0] * (int(pairs[:, 1].max()) + 1) + pairs[:, 1]
    np.testing.assert_array_equal(_patch_ids(pairs), np.unique(key, return_inverse=True)[1])
    assert len(_patch_ids(np.zeros((0, 2), np.int64))) == 0


@pytest.mark.parametrize("seed", range(4))
def test_non_manifold_places_at_changed_stars(seed):
    """Checking only some stars, with the faces at them, finds what a check of every star
    finds there, with the same ids, as long as every vertex with a place is checked (the
    refinement's incremental manifold check relies on this)."""
    from imgmesh.topology import non_manifold_faces, non_manifold_places

    rng = np.random.default_rng(100 + seed)
    places = 0
    for _ in range(40):
        n_vertices, n_faces = int(rng.integers(4, 14)), int(rng.integers(1, 40))
        faces = np.array([rng.choice(n_vertices, 3, replace=False) for _ in range(n_faces)], np.int64)
        pairs = np.sort(rng.integers(0, 3, (n_faces, 2)), axis=1)
        groups, at = non_manifold_places(faces, pairs, np.ones(n_vertices, np.bool_))
        np.testing.assert_array_equal(groups, non_manifold_faces(faces, pairs))
        # a place is at a vertex of each of its faces
        assert all(at[faces[k]].any() for k in np.flatnonzero(groups >= 0))
        check = at | (rng.random(n_vertices) < 0.3)
        keep = check[faces].any(axis=1)
        assert (groups[~keep] == -1).all()
        sub_groups, sub_at = non_manifold_places(faces[keep], pairs[keep], check)
        np.testing.assert_array_equal(sub_groups, groups[keep])
        np.testing.assert_array_equal(sub_at, at)
        places += int(at.sum())
    assert places > 20


def test_vertex_defects_parallel_is_the_serial_kernel():
    """Over several blocks of vertices the parallel form gives the serial figures."""
    rng = np.random.default_rng(11)
    tri = Triangulation.from_points(rng.random((3 * K.DEFECT_BLOCK, 3)))
    tets = tri.finite_tets().astype(np.int64)
    labels = rng.integers(0, 4, len(tets)).astype(np.int32)  # (the dtypes imgmesh.topology passes)
    start, tet_of = K.star_table(tets, tri.n_vertices)
    neigh = K.face_neighbours(tets)
    want = K.vertex_defects(tets, neigh, labels, start, tet_of)
    got = K.vertex_defects_parallel(tets, neigh, labels, start, tet_of)
    np.testing.assert_array_equal(got, want)
    assert want[:, 0].sum() > 0 and want[:, 3].sum() > 0
