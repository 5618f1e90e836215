"""Mesh writers and readers: the registry, round trips through meshio, physical groups and
element sets, atomic writes, interface surfaces."""
from __future__ import annotations

import itertools
import os

import meshio
import numpy as np
import pytest

import imgmesh
from imgmesh import io as mio
from imgmesh import metrics as q
from imgmesh.io import MeshFormatError, MeshReadError, write_mesh, write_surfaces
from imgmesh.result import Mesh, read_mesh

MESH_EXTENSIONS = [".vtu", ".vtk", ".mesh", ".msh", ".inp", ".xdmf", ".npz"]


def nested_mesh(n=7, seed=0):
    """Delaunay of a jittered lattice of [-1, 1]^3, nested-spheres labels 1 (outer) to 3."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    g = np.linspace(-1, 1, n)
    points = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    jitter = rng.uniform(-0.3, 0.3, points.shape) * (g[1] - g[0])
    jitter[np.abs(points) == 1] = 0
    points = points + jitter
    tets = Delaunay(points).simplices
    r = np.linalg.norm(points[tets].mean(axis=1), axis=1)
    return Mesh.from_tets(points, tets, np.where(r < 0.45, 3, np.where(r < 0.8, 2, 1)), info={"seed": seed})


def block_mesh():
    """Kuhn triangulation of 4x4x4 unit cubes; label 2 is the central 2x2x2 block (a ball),
    label 5 the rest: patches (0, 5) and (2, 5), both closed spheres."""
    n = 4
    vid = lambda p: (p[0] * (n + 1) + p[1]) * (n + 1) + p[2]  # noqa: E731
    points = np.stack(np.meshgrid(*[np.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    tets, labels = [], []
    for cube in itertools.product(range(n), repeat=3):
        inner = all(1 <= c <= 2 for c in cube)
        for perm in itertools.permutations(range(3)):
            p = list(cube)
            path = [vid(p)]
            for axis in perm:
                p[axis] += 1
                path.append(vid(p))
            tets.append(path)
            labels.append(2 if inner else 5)
    return Mesh.from_tets(points, tets, labels)


def tet_label_map(points, tets, labels):
    """{sorted vertex coordinates of a tet: label}, independent of vertex and tet order."""
    keys = [tuple(sorted(map(tuple, np.round(points[t], 12)))) for t in tets]
    return dict(zip(keys, np.asarray(labels).tolist()))


def meshio_tets_and_labels(path):
    """Read with meshio.read and take the labels each format stores."""
    m = meshio.read(path)
    blocks = [i for i, b in enumerate(m.cells) if b.type == "tetra"]
    tets = np.concatenate([m.cells[i].data for i in blocks])
    ext = os.path.splitext(path)[1]
    if ext in (".vtu", ".vtk", ".xdmf"):
        labels = np.concatenate([m.cell_data["label"][i] for i in blocks])
    elif ext == ".mesh":
        labels = np.concatenate([m.cell_data["medit:ref"][i] for i in blocks])
    elif ext == ".msh":
        names = {int(tag): name for name, (tag, dim) in m.field_data.items() if dim == 3}
        tags = np.concatenate([m.cell_data["gmsh:physical"][i] for i in blocks])
        labels = np.array([int(names[int(t)].split("_")[1]) for t in tags])
    elif ext == ".inp":
        labels = np.zeros(len(tets), int)
        for name, sets in m.cell_sets.items():
            labels[np.asarray(sets[blocks[0]], int)] = int(name.split("_")[1])
    return m, tets, labels


@pytest.fixture(scope="module")
def mesh():
    return nested_mesh()


@pytest.mark.parametrize("ext", [e for e in MESH_EXTENSIONS if e != ".npz"])
def test_meshio_reads_every_format_with_labels(mesh, tmp_path, ext):
    if ext == ".xdmf":
        pytest.importorskip("h5py")  # meshio's XDMF reader imports h5py even for inline data
    path = tmp_path / f"out{ext}"
    assert write_mesh(mesh, path) == path
    m, tets, labels = meshio_tets_and_labels(str(path))
    assert len(m.points) == mesh.n_points
    assert len(tets) == mesh.n_tets
    assert tet_label_map(m.points, tets, labels) == tet_label_map(mesh.points, mesh.tets, mesh.tet_labels)
    # Tets keep their positive orientation.
    assert np.all(q.signed_volumes(m.points, tets) > 0)
    assert sorted(os.listdir(tmp_path)) == [path.name]


@pytest.mark.parametrize("ext", MESH_EXTENSIONS)
def test_read_mesh_round_trip(mesh, tmp_path, ext):
    path = tmp_path / f"out{ext}"
    write_mesh(mesh, path)
    back = read_mesh(path)
    assert back.n_points == mesh.n_points and back.n_tets == mesh.n_tets
    if ext == ".msh":
        # Gmsh 4.1 groups the nodes by entity; meshio returns them in file order.
        order = np.lexsort(back.points.T[::-1]), np.lexsort(mesh.points.T[::-1])
        np.testing.assert_array_equal(back.points[order[0]], mesh.points[order[1]])
    else:
        np.testing.assert_allclose(back.points, mesh.points, rtol=0, atol=1e-15 if ext == ".inp" else 0)
    assert tet_label_map(back.points, back.tets, back.tet_labels) == tet_label_map(
        mesh.points, mesh.tets, mesh.tet_labels)
    assert len(back.faces) == len(mesh.faces)
    assert sorted(map(tuple, back.face_patches)) == sorted(map(tuple, mesh.face_patches))
    assert np.bincount(back.vertex_dim, minlength=4).tolist() == np.bincount(mesh.vertex_dim, minlength=4).tolist()
    if ext in (".npz", ".vtu", ".vtk", ".mesh", ".inp", ".xdmf"):
        # These keep the tet order, so everything derived is identical.
        np.testing.assert_array_equal(back.tets, mesh.tets)
        np.testing.assert_array_equal(back.faces, mesh.faces)
        np.testing.assert_array_equal(back.vertex_dim, mesh.vertex_dim)
    if ext == ".npz":
        np.testing.assert_array_equal(back.points, mesh.points)
        assert back.info == {"seed": 0}


def test_gmsh_physical_groups(mesh, tmp_path):
    for version in ("4.1", "2.2"):
        for binary in (True, False):
            path = tmp_path / f"v{version}{binary}.msh"
            write_mesh(mesh, path, msh_version=version, binary=binary)
            m = meshio.read(path)
            groups = {name: (int(tag), int(dim)) for name, (tag, dim) in m.field_data.items()}
            assert groups == {"label_1": (1, 3), "label_2": (2, 3), "label_3": (3, 3),
                              "interface_0_1": (1, 2), "interface_1_2": (2, 2), "interface_2_3": (3, 2)}
            counts = {}
            for block, tags in zip(m.cells, m.cell_data["gmsh:physical"]):
                for tag, n in zip(*np.unique(tags, return_counts=True)):
                    counts[(block.type, int(tag))] = counts.get((block.type, int(tag)), 0) + int(n)
            assert counts == {("tetra", lab): int(np.sum(mesh.tet_labels == lab)) for lab in (1, 2, 3)} | {
                ("triangle", k + 1): len(mesh.patch(a, b)) for k, (a, b) in enumerate([(0, 1), (1, 2), (2, 3)])}
            with open(path, "rb") as fh:
                assert fh.readline() == b"$MeshFormat\n"
                assert fh.readline().startswith(f"{version} {int(binary)} ".encode())


def test_medit_references(mesh, tmp_path):
    path = tmp_path / "out.mesh"
    write_mesh(mesh, path)
    m = meshio.read(path)
    refs = dict(zip([b.type for b in m.cells], m.cell_data["medit:ref"]))
    pairs, ids = mio.patch_table(mesh.face_patches)
    assert pairs.tolist() == [[0, 1], [1, 2], [2, 3]]
    np.testing.assert_array_equal(refs["triangle"], ids)
    np.testing.assert_array_equal(refs["tetra"], mesh.tet_labels)


def test_abaqus_element_sets(mesh, tmp_path):
    path = tmp_path / "out.inp"
    write_mesh(mesh, path)
    text = path.read_text()
    assert "*ELEMENT, TYPE=C3D4" in text
    assert [line for line in text.splitlines() if line.startswith("*ELSET")] == [
        "*ELSET, ELSET=label_1", "*ELSET, ELSET=label_2", "*ELSET, ELSET=label_3"]


def test_xdmf_is_one_inline_file(mesh, tmp_path):
    path = tmp_path / "out.xdmf"
    write_mesh(mesh, path)
    assert os.listdir(tmp_path) == ["out.xdmf"]
    text = path.read_text()
    assert 'Format="XML"' in text and "HDF" not in text and 'TopologyType="Tetrahedron"' in text


def test_gmsh_rejects_non_positive_labels(tmp_path):
    bad = Mesh.from_tets(np.eye(4, 3) * [1, 1, 1], [[3, 0, 1, 2]], [0])
    with pytest.raises(ValueError, match="positive"):
        write_mesh(bad, tmp_path / "bad.msh")
    assert os.listdir(tmp_path) == []


def test_registry_covers_every_extension(mesh, tmp_path):
    """Every extension mesh_format accepts has a reader and a writer, and nothing else does."""
    assert set(mio.REGISTRY) == set(mio.FORMATS)
    for ext in mio.FORMATS:
        assert mio.mesh_format(f"a{ext}") == mio.FORMATS[ext]
        assert mio.mesh_format(f"a{ext.upper()}") == mio.FORMATS[ext]
        reader, writer = mio.REGISTRY[ext]
        assert callable(reader) and callable(writer)
        path = tmp_path / f"out{ext}"
        write_mesh(mesh, path)
        arrays = mio.read_arrays(path)
        assert len(arrays["points"]) == mesh.n_points and len(arrays["tets"]) == mesh.n_tets
        assert np.bincount(arrays["tet_labels"]).tolist() == np.bincount(mesh.tet_labels).tolist()


def test_mesh_read_and_imgmesh_read(mesh, tmp_path):
    path = tmp_path / "out.vtu"
    mesh.write(path)
    for back in (Mesh.read(path), read_mesh(path), imgmesh.read(path)):
        assert isinstance(back, Mesh)
        np.testing.assert_array_equal(back.tets, mesh.tets)
        np.testing.assert_array_equal(back.face_patches, mesh.face_patches)
    assert imgmesh.write_mesh is write_mesh


def test_meshio_writers_take_to_meshio(mesh, tmp_path):
    """The MEDIT file is what meshio writes from Mesh.to_meshio: triangles carry patch ids."""
    path = tmp_path / "out.mesh"
    write_mesh(mesh, path)
    meshio.medit.write(str(tmp_path / "direct.mesh"), mesh.to_meshio(cell_data=("medit:ref",)))
    assert path.read_bytes() == (tmp_path / "direct.mesh").read_bytes()
    full = mesh.to_meshio()
    assert [b.type for b in full.cells] == ["tetra", "triangle"]
    assert sorted(full.cell_data) == ["label", "medit:ref", "patch"]
    np.testing.assert_array_equal(full.cell_data["label"][1], mesh.face_patches[:, 1])
    np.testing.assert_array_equal(full.cell_data["patch"][1] // 65536, mesh.face_patches[:, 0])
    np.testing.assert_array_equal(full.cell_data["medit:ref"][1], mio.patch_table(mesh.face_patches)[1])
    tets_only = mesh.to_meshio(faces=False, cell_data=("label",))
    assert [b.type for b in tets_only.cells] == ["tetra"] and list(tets_only.cell_data) == ["label"]
    with pytest.raises(ValueError, match="cell_data"):
        mesh.to_meshio(cell_data=("labels",))


def test_write_mesh_refuses_what_is_not_a_mesh(mesh, tmp_path):
    with pytest.raises(TypeError, match="imgmesh.Mesh"):
        write_mesh({"points": mesh.points}, tmp_path / "out.vtu")
    assert os.listdir(tmp_path) == []


def test_gmsh41_thin_layer_reads_back(tmp_path):
    """A label all of whose nodes lie on interfaces (one tet thick) keeps its entity in MSH 4.1,
    which meshio's own 4.1 writer would drop."""
    # Two cubes side by side and a layer of label 9 between them that is a single tet thick.
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [-1, -1, -1]], float)
    tets = [[0, 1, 2, 3], [1, 2, 3, 4], [0, 2, 1, 5]]
    thin = Mesh.from_tets(points, tets, [4, 9, 7])
    for binary in (True, False):
        path = tmp_path / f"thin{binary}.msh"
        write_mesh(thin, path, binary=binary)
        names = meshio.read(path).field_data
        assert {"label_4", "label_7", "label_9"} <= set(names)
        back = read_mesh(path)
        assert tet_label_map(back.points, back.tets, back.tet_labels) == tet_label_map(
            thin.points, thin.tets, thin.tet_labels)


# --------------------------------------------------------------------------------------------
# Errors and atomic writes


def test_unknown_extension_is_a_typed_error_before_work(mesh, tmp_path):
    path = tmp_path / "out.stl"
    with pytest.raises(MeshFormatError, match="out.stl"):
        write_mesh(mesh, path)
    with pytest.raises(ValueError):  # MeshFormatError is a ValueError
        write_mesh(mesh, tmp_path / "noext")
    with pytest.raises(MeshFormatError, match="unknown"):
        read_mesh(tmp_path / "nothing.obj")
    with pytest.raises(MeshFormatError, match="msh_version"):
        write_mesh(mesh, tmp_path / "out.msh", msh_version="3.0")
    with pytest.raises(MeshFormatError, match="surface_format"):
        write_mesh(mesh, tmp_path / "out.vtu", surfaces_dir=tmp_path / "s", surface_format="obj")
    assert os.listdir(tmp_path) == []


def test_missing_directory_and_missing_or_bad_file(mesh, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing"):
        write_mesh(mesh, tmp_path / "missing" / "out.vtu")
    with pytest.raises(FileNotFoundError, match="nope.vtu"):
        read_mesh(tmp_path / "nope.vtu")
    for name, content in [("bad.vtu", b"not xml"), ("bad.msh", b"$MeshFormat\n9 0 8\n"),
                          ("bad.npz", b"PK garbage"), ("bad.xdmf", b"<Xdmf")]:
        (tmp_path / name).write_bytes(content)
        with pytest.raises(MeshReadError, match=name):
            read_mesh(tmp_path / name)


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
@pytest.mark.parametrize("ext", [".vtu", ".msh", ".npz"])
def test_failed_write_leaves_nothing_and_keeps_existing_output(mesh, tmp_path, monkeypatch, error, ext):
    target = tmp_path / f"out{ext}"
    target.write_bytes(b"previous result")
    reader, real = mio.REGISTRY[ext]

    def half_then_fail(mesh_, tmp, **options):
        real(mesh_, tmp, **options)
        with open(tmp, "ab") as fh:
            fh.write(b"partial")
        raise error

    monkeypatch.setitem(mio.REGISTRY, ext, (reader, half_then_fail))
    with pytest.raises(type(error)):
        write_mesh(mesh, target)
    assert target.read_bytes() == b"previous result"
    assert os.listdir(tmp_path) == [target.name]
    monkeypatch.undo()
    write_mesh(mesh, target)
    assert read_mesh(target).n_tets == mesh.n_tets


def test_failed_surfaces_leave_mesh_untouched(mesh, tmp_path, monkeypatch):
    target = tmp_path / "out.vtu"
    target.write_bytes(b"previous result")
    import trimesh

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(trimesh.Trimesh, "export", boom)
    with pytest.raises(KeyboardInterrupt):
        write_mesh(mesh, target, surfaces_dir=tmp_path / "surf")
    assert target.read_bytes() == b"previous result"
    assert os.listdir(tmp_path / "surf") == []


def test_atomic_path_keeps_the_extension(tmp_path):
    with mio.atomic_path(tmp_path / "image.nii.gz") as tmp:
        assert tmp.name.endswith("image.nii.gz") and tmp.parent == tmp_path
        tmp.write_text("x")
    assert (tmp_path / "image.nii.gz").read_text() == "x"
    assert os.listdir(tmp_path) == ["image.nii.gz"]


def test_one_atomic_helper_for_both_packages():
    import oracles.files
    from imgmesh import report

    assert mio.atomic_path is oracles.files.atomic_path and mio.staged_files is oracles.files.staged_files
    assert report.atomic_path is oracles.files.atomic_path


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_failed_report_figure_leaves_nothing(mesh, tmp_path, monkeypatch, error):
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from imgmesh.report import plot_histograms

    target = tmp_path / "angles.png"
    target.write_bytes(b"previous figure")

    def half_then_fail(self, fname, **kwargs):
        with open(fname, "wb") as fh:
            fh.write(b"\x89PNG partial")
        raise error

    monkeypatch.setattr(Figure, "savefig", half_then_fail)
    with pytest.raises(type(error)):
        plot_histograms(mesh, target)
    assert target.read_bytes() == b"previous figure"
    assert os.listdir(tmp_path) == ["angles.png"]


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_failed_surface_leaves_no_surface(mesh, tmp_path, monkeypatch, error):
    """write_surfaces is all or nothing: the third patch fails, the first two are not kept."""
    import trimesh

    real, calls = trimesh.Trimesh.export, []

    def third_fails(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise error
        return real(self, *args, **kwargs)

    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "interface_0_1.stl").write_bytes(b"previous")
    monkeypatch.setattr(trimesh.Trimesh, "export", third_fails)
    with pytest.raises(type(error)):
        write_surfaces(mesh, tmp_path / "s")
    assert len(calls) == 3
    assert os.listdir(tmp_path / "s") == ["interface_0_1.stl"]
    assert (tmp_path / "s" / "interface_0_1.stl").read_bytes() == b"previous"


# --------------------------------------------------------------------------------------------
# Surfaces


@pytest.mark.parametrize("fmt", ["stl", "ply"])
def test_write_surfaces_closed_patches_are_watertight_and_outward(tmp_path, fmt):
    import trimesh

    blocks = block_mesh()
    written = write_surfaces(blocks, tmp_path / "surfaces", format=fmt)
    assert [p.name for p in written] == [f"interface_2_5.{fmt}", f"interface_0_5.{fmt}"][::-1]
    for path in written:
        surface = trimesh.load(path, process=True)
        assert surface.is_watertight
        # Normals from the smaller label to the larger: into the box for (0, 5) (a negative
        # enclosed volume), out of the ball into label 5 for (2, 5).
        expected = -64.0 if path.name.startswith("interface_0_5") else 8.0
        assert surface.volume == pytest.approx(expected)


def test_write_mesh_with_surfaces(mesh, tmp_path):
    write_mesh(mesh, tmp_path / "out.msh", surfaces_dir=tmp_path / "s")
    assert sorted(os.listdir(tmp_path / "s")) == ["interface_0_1.stl", "interface_1_2.stl", "interface_2_3.stl"]
    with pytest.raises(MeshFormatError):
        write_surfaces(mesh, tmp_path / "s", format="obj")
