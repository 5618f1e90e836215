"""The ``imgmesh`` command line: subprocess runs for exit codes and messages, in-process runs of
``imgmesh mesh`` with a stand-in mesher (so that these tests do not depend on, or wait for, the
real one)."""
from __future__ import annotations

import inspect
import itertools
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

import imgmesh
import imgmesh.api
from imgmesh import cli
from imgmesh.errors import CriteriaError, MeshingError
from imgmesh.io import write_mesh
from imgmesh.optimize import DEFAULT as DEFAULT_OPTIMIZE, OPTIMIZERS
from imgmesh.options import PLANNED_OPTIMIZERS
from imgmesh.result import Mesh, read_mesh

#: The real mesher's signature, taken before any test replaces imgmesh.api.
MESH_SIGNATURE = inspect.signature(imgmesh.api.mesh)

REPO = Path(__file__).resolve().parents[1]
HEAD_2MM = REPO / "sample_volumes" / "mni_head_labels_2mm.nii.gz"


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "imgmesh.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=600, cwd=cwd)


@pytest.fixture
def here(capsys):
    """:func:`run` in this process (``cli.main``, the code ``python -m imgmesh.cli`` runs), for
    the many usage-error cases: the same exit code, stdout and stderr without starting an
    interpreter each time (a few seconds per case); :func:`test_usage_errors_of_a_real_process`
    checks the same errors end to end."""
    def call(*args):
        capsys.readouterr()
        code = cli.main([str(a) for a in args])
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(["imgmesh", *map(str, args)], code, out, err)

    return call


def assert_usage_error(result, *fragments):
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("imgmesh: error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    assert "Traceback" not in result.stderr
    assert result.stdout == ""


@pytest.fixture(scope="module")
def image_path(tmp_path_factory):
    """A rotated, anisotropic 12x10x8 label image: label 2 a block inside label 1, label 3 two
    separate single voxels, background 0 around."""
    array = np.zeros((12, 10, 8), np.int16)
    array[1:11, 1:9, 1:7] = 1
    array[4:8, 3:7, 2:6] = 2
    array[1, 1, 1] = 3
    array[10, 8, 6] = 3
    c, s = np.cos(0.3), np.sin(0.3)
    affine = np.eye(4)
    affine[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.5, 2.0, 2.5])
    affine[:3, 3] = [-10.0, 5.0, 20.0]
    path = tmp_path_factory.mktemp("images") / "labels.nii.gz"
    nib.save(nib.Nifti1Image(array, affine), path)
    return path


# --------------------------------------------------------------------------------------------
# info


def test_info_json_matches_nibabel(image_path):
    result = run("info", image_path, "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    img = nib.load(image_path)
    array = np.asarray(img.dataobj)
    assert info["shape"] == list(array.shape)
    np.testing.assert_allclose(info["affine"], img.affine, atol=1e-6)
    np.testing.assert_allclose(info["spacing"], [1.5, 2.0, 2.5], rtol=1e-6)
    voxel = abs(np.linalg.det(img.affine[:3, :3]))
    rows = {row["label"]: row for row in info["labels"]}
    assert sorted(rows) == [1, 2, 3]
    for lab, row in rows.items():
        assert row["voxels"] == int(np.sum(array == lab))
        assert row["volume_mm3"] == pytest.approx(row["voxels"] * voxel, rel=1e-6)
    assert rows[3]["components"] == 2 and rows[3]["single_voxel_components"] == 2
    assert rows[1]["components"] == 1 and rows[2]["components"] == 1
    # the default labeling is volume-calibrated, with its figures per label
    assert info["interpolation"] == "linear" and info["volume_calibrated"] is True
    for row in rows.values():
        assert abs(row["labeling_offset"]) <= 0.1
        assert abs(row["labeling_volume_error"]) <= abs(row["labeling_volume_error_uncalibrated"]) + 1e-12


def test_info_text(image_path):
    result = run("info", image_path)
    assert result.returncode == 0, result.stderr
    assert "shape    12 x 10 x 8 voxels" in result.stdout
    assert "spacing  1.5 x 2 x 2.5 mm" in result.stdout
    assert "labeling linear, volume-calibrated" in result.stdout


@pytest.mark.skipif(not HEAD_2MM.is_file(), reason="sample head volume not present")
def test_info_on_the_sample_head():
    result = run("info", HEAD_2MM, "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    array = np.asarray(nib.load(HEAD_2MM).dataobj)
    assert info["shape"] == list(array.shape)
    assert {row["label"]: row["voxels"] for row in info["labels"]} == {
        int(v): int(c) for v, c in zip(*np.unique(array, return_counts=True)) if v != 0}


def test_info_errors(tmp_path, here):
    assert_usage_error(here("info", tmp_path / "missing.nii.gz"), "missing.nii.gz", "no such file")
    bad = tmp_path / "labels.txt"
    bad.write_text("1 2 3")
    assert_usage_error(here("info", bad), "labels.txt")
    truncated = tmp_path / "cut.nii.gz"
    truncated.write_bytes(b"\x1f\x8b\x08\x00garbage")
    assert_usage_error(here("info", truncated), "cut.nii.gz")
    assert_usage_error(here("info"), "INPUT")
    assert_usage_error(here("frobnicate"), "frobnicate")


def test_help_and_version():
    assert run("--help").returncode == 0
    result = run("--version")
    assert result.returncode == 0 and imgmesh.__version__ in result.stdout


# --------------------------------------------------------------------------------------------
# mesh: every bad input is refused before any work, with nothing left behind

#: A planned optimizer that is not available yet, if any.
UNAVAILABLE = [name for name in PLANNED_OPTIMIZERS if name not in OPTIMIZERS][:1]

BAD_MESH_OPTIONS = [
    (["--facet-angle", "x"], ["--facet-angle", "number"]),
    (["--facet-size", "0"], ["--facet-size", "positive"]),
    (["--facet-distance", "-1"], ["--facet-distance", "positive"]),
    (["--cell-size", "abc"], ["--cell-size", "number"]),
    (["--cell-size", "nan"], ["--cell-size", "finite"]),
    (["--sizes", "1:2"], ["--sizes", "LABEL=SIZE"]),
    (["--sizes", "1=0"], ["--sizes 1", "positive"]),
    (["--labels", "1,x"], ["--labels", "integer"]),
    (["--exclude", "-1"], ["--exclude", "positive"]),
    *[(["--optimize", f"{name},exude"], ["--optimize", f"{name} not available yet"]) for name in UNAVAILABLE],
    (["--optimize", "polish"], ["--optimize", "polish"]),
    (["--smooth", "0"], ["--smooth", "positive"]),
    (["--time-limit", "0"], ["--time-limit", "positive"]),
    (["--seed", "1"], ["--seed"]),  # the mesher has no seed: nothing it does is random
    (["--msh-version", "3"], ["--msh-version"]),
    (["--frobnicate"], ["--frobnicate"]),
]

# Refused by the library (imgmesh.mesh and Criteria.build), before any meshing.
BAD_MESH_LABELS = [
    (["--facet-angle", "31"], ["facet_angle", "above 30"]),
    (["--facet-angle", "0"], ["facet_angle", "positive"]),
    (["--radius-edge", "1.9"], ["cell_radius_edge_ratio", "below 2"]),
    (["--labels", "1,9"], ["labels", "9", "not among the oracle's labels"]),
    (["--exclude", "7"], ["exclude", "7", "not among the oracle's labels"]),
    (["--sizes", "2=1,8=2"], ["cell_size", "8", "not among the oracle's labels"]),
    (["--labels", "1", "--exclude", "1"], ["leave no label"]),
    (["--exclude", "1,2,3"], ["leave no label"]),
]


@pytest.mark.parametrize("options, fragments", BAD_MESH_OPTIONS + BAD_MESH_LABELS,
                         ids=[" ".join(o) for o, _ in BAD_MESH_OPTIONS + BAD_MESH_LABELS])
def test_mesh_bad_options(image_path, tmp_path, options, fragments, here):
    existing = tmp_path / "existing.vtu"
    existing.write_bytes(b"previous")
    assert_usage_error(here("mesh", image_path, existing, *options), *fragments)
    assert existing.read_bytes() == b"previous"
    assert os.listdir(tmp_path) == ["existing.vtu"]


def test_mesh_bad_paths(image_path, tmp_path, here):
    assert_usage_error(here("mesh", tmp_path / "nope.nii.gz", tmp_path / "out.vtu"), "INPUT", "nope.nii.gz")
    assert_usage_error(here("mesh", image_path, tmp_path / "out.stl"), "OUTPUT", "out.stl", "unknown mesh format")
    assert_usage_error(here("mesh", image_path, tmp_path / "no" / "out.vtu"), "OUTPUT", "does not exist")
    assert_usage_error(here("mesh", image_path, tmp_path), "is a directory")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_usage_error(here("mesh", image_path, tmp_path / "out.vtu", "--surfaces", blocker),
                       "--surfaces", "not a directory")
    assert_usage_error(here("mesh", image_path), "OUTPUT")
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"not an image")
    assert_usage_error(here("mesh", bad, tmp_path / "out.vtu"), "INPUT", "bad.nii.gz")
    assert sorted(os.listdir(tmp_path)) == ["bad.nii.gz", "file"]


def test_usage_errors_of_a_real_process(image_path, tmp_path):
    """Usage errors end to end, in a new interpreter: refused by the parser, by the library
    before any meshing, and a bad input path; exit code 2, one line on stderr, nothing written."""
    for options, fragments in (BAD_MESH_OPTIONS[1], BAD_MESH_LABELS[3]):
        assert_usage_error(run("mesh", image_path, tmp_path / "out.vtu", *options), *fragments)
    assert_usage_error(run("info", tmp_path / "missing.nii.gz"), "missing.nii.gz", "no such file")
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------
# mesh with a stand-in mesher


def _box_mesh(oracle, n=6, keep=None):
    """Kuhn triangulation of the oracle's box, tets labelled by the oracle at their centroids
    (only the labels in ``keep``, if given)."""
    lo, hi = (np.asarray(b, float) for b in oracle.bbox)
    g = [np.linspace(lo[d], hi[d], n + 1) for d in range(3)]
    points = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    vid = lambda p: (p[0] * (n + 1) + p[1]) * (n + 1) + p[2]  # noqa: E731
    tets = []
    for cube in itertools.product(range(n), repeat=3):
        for perm in itertools.permutations(range(3)):
            p = list(cube)
            path = [vid(p)]
            for axis in perm:
                p[axis] += 1
                path.append(vid(p))
            tets.append(path)
    tets = np.array(tets)
    labels = oracle.labels(points[tets].mean(axis=1))
    inside = labels > 0 if keep is None else np.isin(labels, sorted(keep))
    return Mesh.from_tets(points, tets[inside], labels[inside], info={"complete": True})


@pytest.fixture
def fake_api(monkeypatch):
    """A stand-in for imgmesh.api whose ``mesh`` takes exactly the real one's arguments."""
    calls = []
    api = types.ModuleType("imgmesh.api")

    def mesh(oracle, **kwargs):
        bound = MESH_SIGNATURE.bind(oracle, **kwargs)  # TypeError for a keyword the real mesh has not
        calls.append((oracle, kwargs))
        if kwargs.get("progress"):
            kwargs["progress"]({"stage": "facets", "vertices": 10, "bad_facets": 3, "bad_cells": 0})
        behaviour = api.behaviour
        if behaviour is not None:
            raise behaviour
        args = bound.arguments
        keep = set(args.get("labels") or (int(v) for v in oracle.label_values)) - set(args.get("exclude") or ())
        return _box_mesh(oracle, keep=keep)

    api.mesh = mesh
    api.default_sizes = lambda oracle: {"facet_size": 4.0, "facet_distance": 1.0, "cell_size": 4.0}
    api.behaviour = None
    api.calls = calls
    monkeypatch.setitem(sys.modules, "imgmesh.api", api)
    monkeypatch.setattr(imgmesh, "api", api, raising=False)
    return api


def test_fake_mesher_refuses_a_misspelt_keyword(image_path, tmp_path, fake_api, monkeypatch, capsys):
    """The stand-in takes exactly imgmesh.api.mesh's arguments, so a CLI passing a misspelt (or
    removed) option fails here as it would with the real mesher."""
    from oracles.image import LabeledImage

    oracle = LabeledImage.from_file(image_path)
    for bad in ({"facet_sise": 3.0}, {"seed": 0}, {"cell_radius_edge": 3.0}):
        with pytest.raises(TypeError):
            fake_api.mesh(oracle, **bad)
    with pytest.raises(TypeError):
        fake_api.mesh(oracle, 25.0)  # options are keyword-only
    assert fake_api.calls == []
    # A CLI that misspelt one: the run fails (internal error) instead of passing silently.
    real = fake_api.mesh
    monkeypatch.setattr(fake_api, "mesh", lambda oracle, **kwargs: real(oracle, facet_sise=1.0, **kwargs))
    assert cli.main(["mesh", str(image_path), str(tmp_path / "o.vtu"), "--quiet"]) == 1
    assert "TypeError" in capsys.readouterr().err and fake_api.calls == []
    assert os.listdir(tmp_path) == []


def test_mesh_writes_output_summary_and_surfaces(image_path, tmp_path, fake_api, capsys):
    out = tmp_path / "head.msh"
    code = cli.main(["mesh", str(image_path), str(out), "--json", "--quiet", "--facet-size", "3",
                     "--facet-distance", "0.5", "--cell-size", "4", "--radius-edge", "2.5", "--facet-angle", "30",
                     "--sizes", "2=1.5", "--exclude", "3", "--time-limit", "60",
                     "--surfaces", str(tmp_path / "surfaces"), "--msh-version", "2.2"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    oracle, kwargs = fake_api.calls[0]
    assert kwargs["facet_size"] == 3 and kwargs["facet_distance"] == 0.5 and kwargs["facet_angle"] == 30
    # the mesher gets what is left of --time-limit after reading, less the share kept for writing
    assert kwargs["cell_radius_edge_ratio"] == 2.5 and 0 < kwargs["time_limit"] <= 60 * (1 - cli.WRITE_SHARE)
    assert kwargs["cell_size"] == {2: 1.5, "default": 4.0}
    # the label selection is the library's: the whole image goes in, with exclude=
    assert sorted(int(v) for v in oracle.label_values) == [1, 2, 3]
    assert kwargs["labels"] is None and kwargs["exclude"] == [3] and kwargs["optimize"] == tuple(DEFAULT_OPTIMIZE)
    mesh = read_mesh(out)
    assert summary["tets"] == mesh.n_tets and summary["vertices"] == mesh.n_points
    assert [row["label"] for row in summary["labels"]] == [1, 2]
    assert out.read_bytes().startswith(b"$MeshFormat\n2.2")
    import trimesh

    from imgmesh.metrics import quality

    patches = {f"interface_{a}_{b}.stl": row["watertight"] for row in quality(mesh)["patches"]
               for a, b in [row["patch"]]}
    assert sorted(os.listdir(tmp_path / "surfaces")) == sorted(patches)
    assert any(patches.values())  # at least one closed surface is among those compared
    for name, watertight in patches.items():
        assert trimesh.load(tmp_path / "surfaces" / name).is_watertight == watertight


def test_mesh_text_summary_and_default_cell_size(image_path, tmp_path, fake_api, capsys):
    out = tmp_path / "head.vtu"
    assert cli.main(["mesh", str(image_path), str(out), "--sizes", "1=2"]) == 0
    captured = capsys.readouterr()
    assert f"wrote {out}" in captured.out and "dihedral angles" in captured.out
    assert "facets" in captured.err  # the progress bar
    assert fake_api.calls[0][1]["cell_size"] == {1: 2.0, "default": 4.0}
    assert read_mesh(out).n_tets > 0


def test_mesh_interrupted_leaves_existing_output(image_path, tmp_path, fake_api, capsys):
    out = tmp_path / "head.vtu"
    out.write_bytes(b"previous")
    fake_api.behaviour = KeyboardInterrupt()
    assert cli.main(["mesh", str(image_path), str(out), "--quiet"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert out.read_bytes() == b"previous" and os.listdir(tmp_path) == ["head.vtu"]


def test_mesh_interrupted_while_writing(image_path, tmp_path, fake_api, monkeypatch, capsys):
    out = tmp_path / "head.npz"
    import imgmesh.io as mio

    def interrupt(mesh, tmp, **options):
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setitem(mio.REGISTRY, ".npz", (mio.REGISTRY[".npz"][0], interrupt))
    assert cli.main(["mesh", str(image_path), str(out), "--quiet"]) == 130
    assert os.listdir(tmp_path) == []


def test_mesh_internal_failure_and_debug(image_path, tmp_path, fake_api, capsys):
    out = tmp_path / "head.vtu"
    fake_api.behaviour = RuntimeError("triangulation exploded")
    assert cli.main(["mesh", str(image_path), str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "imgmesh: internal error: RuntimeError: triangulation exploded" in err and "Traceback" not in err
    assert cli.main(["mesh", str(image_path), str(out), "--quiet", "--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("error", [CriteriaError("facet_size: too small for this image"),
                                   MeshingError("labels: label(s) [9] are not among the oracle's labels")])
def test_mesh_library_errors_are_usage_errors(image_path, tmp_path, fake_api, capsys, error):
    fake_api.behaviour = error
    assert cli.main(["mesh", str(image_path), str(tmp_path / "o.vtu"), "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == f"imgmesh: error: {error}"
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------
# report, phantom


def test_report_writes_json_and_figures(image_path, tmp_path):
    from oracles.image import LabeledImage

    mesh = _box_mesh(LabeledImage.from_file(image_path), n=8)
    mesh_path = tmp_path / "m.mesh"
    write_mesh(mesh, mesh_path)
    result = run("report", mesh_path, "--image", image_path, "--out", tmp_path / "rep")
    assert result.returncode == 0, result.stderr
    assert sorted(os.listdir(tmp_path / "rep")) == ["dihedral_angles.png", "quality.json", "radius_ratio.png",
                                                   "slice.png"]
    figures = json.loads((tmp_path / "rep" / "quality.json").read_text())
    assert figures["tets"] == mesh.n_tets and "missing_components" in figures
    for name in ("dihedral_angles.png", "radius_ratio.png", "slice.png"):
        assert (tmp_path / "rep" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Default output directory beside the mesh.
    assert run("report", mesh_path, "--quiet").returncode == 0
    assert (tmp_path / "m_report" / "quality.json").is_file()


def test_report_errors(tmp_path, image_path, here):
    assert_usage_error(here("report", tmp_path / "none.vtu"), "MESH", "none.vtu")
    bad = tmp_path / "m.stl"
    bad.write_text("solid")
    assert_usage_error(here("report", bad), "MESH", "unknown mesh format")
    garbage = tmp_path / "g.vtu"
    garbage.write_text("garbage")
    assert_usage_error(here("report", garbage, "--out", tmp_path / "r"), "MESH", "g.vtu")
    assert not (tmp_path / "r").exists()


def test_convert(tmp_path, capsys):
    mesh = _box_mesh(types.SimpleNamespace(bbox=(np.zeros(3), np.ones(3) * 3),
                                           labels=lambda p: 1 + (p[:, 0] > 1.5).astype(np.int32)), n=4)
    src = tmp_path / "m.npz"
    write_mesh(mesh, src)
    assert cli.main(["convert", str(src), str(tmp_path / "m.msh"), "--msh-version", "2.2"]) == 0
    assert read_mesh(tmp_path / "m.msh").n_tets == mesh.n_tets
    assert cli.main(["convert", str(src), str(tmp_path / "m.obj")]) == 2
    assert cli.main(["convert", str(tmp_path / "none.vtu"), str(tmp_path / "m.vtu")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("imgmesh: error: OUTPUT") and "unknown mesh format" in err[0]
    assert err[1].startswith("imgmesh: error: MESH") and "none.vtu" in err[1]
    assert sorted(os.listdir(tmp_path)) == ["m.msh", "m.npz"]


@pytest.mark.parametrize("name", cli.PHANTOMS)
def test_phantom_writes_a_label_map(tmp_path, name):
    out = tmp_path / f"{name}.nii.gz"
    result = run("phantom", name, out, "--spacing", "6")
    assert result.returncode == 0, result.stderr
    img = nib.load(out)
    labels = np.unique(np.asarray(img.dataobj))
    assert labels[0] == 0 and len(labels) >= 2
    np.testing.assert_allclose(img.header.get_zooms()[:3], 6.0)


def test_phantom_errors(tmp_path, here):
    assert_usage_error(here("phantom", "teapot", tmp_path / "t.nii.gz"), "teapot", "nested_spheres")
    assert_usage_error(here("phantom", "torus", tmp_path / "t.nii.gz", "--spacing", "0"), "--spacing")
    assert_usage_error(here("phantom", "torus", tmp_path / "t.vtu"), "NIfTI")
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------
# End to end with the real mesher


def _mesher_available() -> bool:
    try:
        import imgmesh.api  # noqa: F401
        import imgmesh.refine  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.slow
@pytest.mark.skipif(not _mesher_available(), reason="imgmesh.api is not available")
def test_phantom_to_every_format(tmp_path):
    import meshio
    import trimesh

    from imgmesh.metrics import quality

    image = tmp_path / "spheres.nii.gz"
    assert run("phantom", "nested_spheres", image, "--spacing", "5").returncode == 0
    npz = tmp_path / "spheres.npz"
    result = run("mesh", image, npz, "--facet-size", "20", "--facet-distance", "6", "--cell-size", "20",
                 "--json", "--quiet", "--surfaces", tmp_path / "surfaces")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    mesh = read_mesh(npz)
    assert (summary["vertices"], summary["tets"]) == (mesh.n_points, mesh.n_tets)
    assert [row["label"] for row in summary["labels"]] == [1, 2, 3]
    reference = sorted(zip(map(tuple, np.sort(mesh.tets, axis=1).tolist()), mesh.tet_labels.tolist()))
    for ext in (".vtu", ".vtk", ".mesh", ".msh", ".inp") + ((".xdmf",) if _has("h5py") else ()):
        out = tmp_path / f"spheres{ext}"
        assert cli.main(["convert", str(npz), str(out), "--quiet"]) == 0
        m = meshio.read(out)
        blocks = [i for i, b in enumerate(m.cells) if b.type == "tetra"]
        assert len(m.points) == mesh.n_points
        assert sum(len(m.cells[i].data) for i in blocks) == mesh.n_tets
        back = read_mesh(out)
        # Same tets (by coordinates: .msh renumbers the vertices) with the same labels.
        ids = {tuple(p): k for k, p in enumerate(np.round(mesh.points, 9).tolist())}
        remap = np.array([ids[tuple(p)] for p in np.round(back.points, 9).tolist()])
        got = sorted(zip(map(tuple, np.sort(remap[back.tets], axis=1).tolist()), back.tet_labels.tolist()))
        assert got == reference, ext
    patches = {f"interface_{a}_{b}.stl": row["watertight"] for row in quality(mesh)["patches"]
               for a, b in [row["patch"]]}
    assert sorted(os.listdir(tmp_path / "surfaces")) == sorted(patches)
    for name, watertight in patches.items():
        assert trimesh.load(tmp_path / "surfaces" / name).is_watertight == watertight


@pytest.mark.slow
@pytest.mark.skipif(not _mesher_available(), reason="imgmesh.api is not available")
@pytest.mark.parametrize("selection", [{"labels": [1, 2]}, {"exclude": [2]}, {"labels": [1, 3], "exclude": [3]}],
                         ids=["labels", "exclude", "both"])
def test_cli_label_selection_is_the_library_call(image_path, tmp_path, selection):
    """``--labels/--exclude`` give exactly the arrays of ``imgmesh.mesh(image, labels=, exclude=)``."""
    from oracles.image import LabeledImage

    options = []
    for key, labels in selection.items():
        options += [f"--{key}", ",".join(map(str, labels))]
    out = tmp_path / "cli.npz"
    assert cli.main(["mesh", str(image_path), str(out), "--quiet", *options]) == 0
    got = read_mesh(out)
    expected = imgmesh.mesh(LabeledImage.from_file(image_path), **selection)
    assert got.n_tets > 0
    for name in ("points", "tets", "tet_labels", "faces", "face_patches", "vertex_dim"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)
    kept = set(selection.get("labels", [1, 2, 3])) - set(selection.get("exclude", []))
    assert set(np.unique(got.tet_labels).tolist()) <= kept


def _has(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def test_tet_slice_cross_sections():
    from imgmesh.report import tet_slice

    corner = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    polygons, ids = tet_slice(corner, np.array([[0, 1, 2, 3]]), axis=2, position=0.5)
    assert ids.tolist() == [0] and len(polygons[0]) == 3
    x, y = polygons[0].T
    assert 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))) == pytest.approx(0.125)
    # A Kuhn-triangulated unit cube cut anywhere inside: the sections tile the unit square.
    cube = _box_mesh(types.SimpleNamespace(bbox=(np.zeros(3), np.ones(3)), labels=lambda p: np.ones(len(p), np.int32)),
                     n=1)
    for axis, position in [(0, 0.3), (1, 0.71), (2, 0.5)]:
        polygons, _ = tet_slice(cube.points, cube.tets, axis=axis, position=position)
        area = sum(0.5 * abs(np.dot(p[:, 0], np.roll(p[:, 1], 1)) - np.dot(p[:, 1], np.roll(p[:, 0], 1)))
                   for p in polygons)
        assert area == pytest.approx(1.0)
    assert tet_slice(corner, np.array([[0, 1, 2, 3]]), axis=0, position=2.0)[0] == []


# --------------------------------------------------------------------------------------------
# End to end on the 2 mm sample head, coarse criteria (a few seconds of meshing)

# Coarse sizes for the tests of the command's outputs; at these sizes several tissues of the head
# lose volume, which the thin-structure sampling (tested in test_thin.py) would refine away. No
# optimizer: these tests are about the outputs (the optimizers have their own tests).
COARSE = ("--facet-size", "12", "--cell-size", "12", "--facet-distance", "4", "--no-thin-structures",
          "--optimize", "none")
needs_head = pytest.mark.skipif(not HEAD_2MM.is_file() or not _mesher_available(),
                                reason="sample head volume or imgmesh.api not available")


@pytest.fixture(scope="module")
def head_run(tmp_path_factory):
    """``imgmesh mesh`` on the head into .msh with --surfaces, then ``convert`` to .vtu and .mesh."""
    tmp = tmp_path_factory.mktemp("head")
    msh = tmp / "head.msh"
    result = run("mesh", HEAD_2MM, msh, *COARSE, "--json", "--quiet", "--surfaces", tmp / "surfaces")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    files = {".msh": msh}
    for ext in (".vtu", ".mesh"):
        files[ext] = tmp / f"head{ext}"
        converted = run("convert", msh, files[ext], "--quiet")
        assert converted.returncode == 0, converted.stderr
    return types.SimpleNamespace(summary=summary, files=files, surfaces=tmp / "surfaces")


def _meshio_tets_and_labels(path):
    import meshio

    m = meshio.read(path)
    key = {".vtu": "label", ".mesh": "medit:ref", ".msh": "gmsh:physical"}[path.suffix]
    blocks = [i for i, b in enumerate(m.cells) if b.type == "tetra"]
    tets = np.concatenate([m.cells[i].data for i in blocks])
    labels = np.concatenate([np.asarray(m.cell_data[key][i]).ravel() for i in blocks])
    return m, tets, labels


@pytest.mark.slow
@needs_head
def test_head_every_format_read_back_by_meshio(head_run):
    from imgmesh.metrics import signed_volumes

    summary = head_run.summary
    image_labels = sorted(int(v) for v in np.unique(np.asarray(nib.load(HEAD_2MM).dataobj)) if v != 0)
    assert [row["label"] for row in summary["labels"]] == image_labels
    volumes = {row["label"]: row["volume"] for row in summary["labels"]}
    per_label_tets = None
    for ext, path in head_run.files.items():
        m, tets, labels = _meshio_tets_and_labels(path)
        assert len(m.points) == summary["vertices"], ext
        assert len(tets) == summary["tets"], ext
        assert sorted(np.unique(labels).tolist()) == image_labels, ext
        counts = {int(v): int(c) for v, c in zip(*np.unique(labels, return_counts=True))}
        per_label_tets = per_label_tets or counts
        assert counts == per_label_tets, ext
        vol = np.abs(signed_volumes(m.points, tets))
        for lab in image_labels:
            assert vol[labels == lab].sum() == pytest.approx(volumes[lab], rel=1e-6), (ext, lab)
    # Gmsh: a named physical volume per label and a physical surface per interface patch.
    import meshio

    names = meshio.read(head_run.files[".msh"]).field_data
    assert {f"label_{lab}" for lab in image_labels} <= set(names)
    patches = {name for name in names if name.startswith("interface_")}
    stls = {p.stem for p in head_run.surfaces.iterdir()}
    assert patches == stls and len(stls) >= len(image_labels)


def _edge_counts(faces: np.ndarray) -> np.ndarray:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(edges, axis=0, return_counts=True)[1]


@pytest.mark.slow
@needs_head
def test_head_surfaces_match_the_mesh_and_close_up(head_run):
    import trimesh

    from imgmesh.metrics import quality

    mesh = imgmesh.read(head_run.files[".msh"])
    figures = quality(mesh)
    rows = {tuple(row["patch"]): row for row in figures["patches"]}
    surfaces = {}
    for (a, b), row in rows.items():
        stl = trimesh.load(head_run.surfaces / f"interface_{a}_{b}.stl")
        assert len(stl.faces) == row["triangles"], (a, b)
        assert stl.is_watertight == row["watertight"], (a, b)
        surfaces[a, b] = stl
    # Around every label, its patches together close up: every edge in an even number of the
    # triangles (the boundary of a region), and exactly two wherever the mesh says so.
    for lab, boundary in figures["label_boundaries"].items():
        union = trimesh.util.concatenate([s for pair, s in surfaces.items() if lab in pair])
        union.merge_vertices()
        counts = _edge_counts(np.asarray(union.faces))
        assert np.all(counts % 2 == 0), lab
        assert union.is_watertight == boundary["watertight"] == bool(np.all(counts == 2)), lab


@pytest.mark.slow
@needs_head
def test_head_single_tissue_surface_is_watertight(tmp_path):
    """Only the skull (label 2): its one interface is a closed surface, watertight in the STL."""
    import trimesh

    result = run("mesh", HEAD_2MM, tmp_path / "skull.vtu", *COARSE, "--labels", "2", "--quiet",
                 "--surfaces", tmp_path / "s")
    assert result.returncode == 0, result.stderr
    assert os.listdir(tmp_path / "s") == ["interface_0_2.stl"]
    stl = trimesh.load(tmp_path / "s" / "interface_0_2.stl")
    assert stl.is_watertight and stl.is_winding_consistent
    mesh = read_mesh(tmp_path / "skull.vtu")
    assert len(stl.faces) == len(mesh.faces)
    b0, b1, b2 = imgmesh.metrics.surface_betti(mesh.faces)
    assert stl.euler_number == b0 - b1 + b2
    # The skull is a closed shell around the brain: the enclosed volume matches its tets'.
    assert abs(stl.volume) == pytest.approx(imgmesh.metrics.volume_by_label(mesh)[2], rel=1e-6)


def test_mesh_labeling_and_calibration_options(image_path, tmp_path, fake_api, capsys):
    out = tmp_path / "a.vtu"
    assert cli.main(["mesh", str(image_path), str(out), "--quiet"]) == 0
    oracle, kwargs = fake_api.calls[-1]
    assert kwargs["labeling"] == "volume" and oracle.preserve_volumes
    assert cli.main(["mesh", str(image_path), str(out), "--quiet", "--labeling", "circumcenter",
                     "--no-volume-calibration"]) == 0
    oracle, kwargs = fake_api.calls[-1]
    assert kwargs["labeling"] == "circumcenter" and not oracle.preserve_volumes
    assert cli.main(["mesh", str(image_path), str(out), "--labeling", "centroid"]) == 2


def test_sizes_override_per_label_default_cell_sizes(image_path, tmp_path, fake_api):
    fake_api.default_sizes = lambda oracle: {"facet_size": {2: 3.0, "default": 5.0}, "facet_distance": 1.0,
                                             "cell_size": {2: 3.0, "default": 5.0}}
    assert cli.main(["mesh", str(image_path), str(tmp_path / "a.vtu"), "--quiet", "--sizes", "1=1.5,2=2"]) == 0
    _, kwargs = fake_api.calls[-1]
    assert kwargs["cell_size"] == {1: 1.5, 2: 2.0, "default": 5.0}
