"""Cohorts on dask.distributed (``imgmesh.batch``, ``imgmesh batch``): six small phantom label
maps and one corrupt file, on a LocalCluster of 2 workers and through a real ``dask scheduler``
with two ``dask worker`` processes on localhost; reruns skip what was completed; an interrupted
driver leaves complete outputs only and the next run finishes the rest; the manifest is checked
before any work."""
from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from imgmesh import batch  # noqa: E402
from imgmesh.errors import CriteriaError, ManifestError, MeshingError  # noqa: E402
from imgmesh.result import read_mesh  # noqa: E402
from oracles.files import TEMP_PREFIX  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: Coarse criteria: each phantom meshes in well under a second.
CRITERIA = dict(facet_size=5.0, facet_distance=1.5, cell_size=6.0)
OUTPUTS = ["s0.vtu", "s1.msh", "s2.mesh", "deep/s3.npz", "s4.vtu", "s5.inp"]


def _env() -> dict:
    """This tree first on the path of every process the tests start (dask workers included)."""
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": os.fspath(REPO) + (os.pathsep + path if path else "")}


@pytest.fixture(autouse=True)
def _workers_import_this_tree(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", _env()["PYTHONPATH"])


def _phantom(k: int) -> np.ndarray:
    """Label map k of six: a box of label 1 (sizes and spacing vary) holding a ball of label 2,
    and for odd k a slab of label 3."""
    n = 12 + k
    i, j, m = np.meshgrid(*(np.arange(n),) * 3, indexing="ij")
    a = np.zeros((n, n, n), np.uint8)
    a[1:n - 1, 1:n - 1, 2:n - 2] = 1
    c = (n - 1) / 2
    a[(i - c) ** 2 + (j - c) ** 2 + (m - c) ** 2 <= (2.5 + 0.3 * k) ** 2] = 2
    if k % 2:
        a[2:n - 2, 2:5, 3:n - 3] = 3
    return a


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    """``root/images`` with s0..s5.nii.gz and corrupt.nii.gz, ``root/manifest.csv`` listing the
    seven (row 2 with its own cell_size)."""
    root = tmp_path_factory.mktemp("cohort")
    images = root / "images"
    images.mkdir()
    for k in range(6):
        spacing = 2.0 if k % 3 else 1.5
        nib.save(nib.Nifti1Image(_phantom(k), np.diag([spacing, spacing, 2.0, 1.0])), images / f"s{k}.nii.gz")
    (images / "corrupt.nii.gz").write_bytes(b"\x1f\x8b this is not a gzip stream")
    rows = [f"images/s{k}.nii.gz,{out}," for k, out in enumerate(OUTPUTS)]
    rows[2] += "4.5"
    rows.insert(3, "images/corrupt.nii.gz,corrupt.vtu,")
    (root / "manifest.csv").write_text("input,output,cell_size\n" + "\n".join(rows) + "\n")
    return root


def _files(outdir: Path) -> list[str]:
    return sorted(p.relative_to(outdir).as_posix() for p in outdir.rglob("*") if p.is_file())


def _assert_complete_outputs(outdir: Path) -> list[str]:
    """Every mesh in OUTDIR reads back with tets, none is a temporary; returns the meshes."""
    files = _files(outdir)
    assert not [f for f in files if Path(f).name.startswith(TEMP_PREFIX)], files
    meshes = [f for f in files if f in OUTPUTS or f == "corrupt.vtu"]
    for name in meshes:
        mesh = read_mesh(outdir / name)
        assert mesh.n_tets > 50, name
    return meshes


def _check_first_run(summary, outdir: Path):
    rows = summary["rows"]
    assert [r["output"] for r in rows] == OUTPUTS[:3] + ["corrupt.vtu"] + OUTPUTS[3:]
    assert (summary["ok"], summary["skipped"], summary["failed"]) == (6, 0, 1)
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["output"] == "corrupt.vtu"
    assert failed[0]["stage"] == "read" and "corrupt.nii.gz" in failed[0]["error"]
    assert "ImageReadError" in failed[0]["error"]
    assert "Traceback" in (outdir / "logs" / "corrupt.vtu.log").read_text()
    for row in rows:
        if row["status"] != "ok":
            continue
        assert row["vertices"] > 20 and row["tets"] > 50 and 0 < row["min_dihedral"] < 70.6
        assert abs(row["worst_volume_error"]) < 1 and row["seconds"] > 0
        assert "done in" in (outdir / row["log"]).read_text()
        mesh = read_mesh(outdir / row["output"])
        assert (mesh.n_points, mesh.n_tets) == (row["vertices"], row["tets"])
    # the row with its own cell_size was meshed with it, the others with the call's
    records = {r["output"]: json.loads((outdir / ".imgmesh-done" / f"{r['output']}.json").read_text())
               for r in rows if r["status"] == "ok"}
    assert records["s2.mesh"]["request"]["options"]["cell_size"] == 4.5
    assert records["s0.vtu"]["request"]["options"]["cell_size"] == CRITERIA["cell_size"]
    assert not (outdir / ".imgmesh-done" / "corrupt.vtu.json").exists()
    # summary.csv and summary.json hold the same rows
    with open(outdir / "summary.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert list(table[0]) == list(batch.SUMMARY_FIELDS)
    assert [t["status"] for t in table] == [r["status"] for r in rows]
    assert table[3]["error"] == failed[0]["error"]
    data = json.loads((outdir / "summary.json").read_text())
    assert [r["output"] for r in data["rows"]] == [r["output"] for r in rows]
    assert data["failed"] == 1 and data["ok"] == 6


def test_local_cluster_batch_and_rerun(cohort, tmp_path):
    outdir = tmp_path / "out"
    seen = []
    summary = batch.run(cohort / "manifest.csv", outdir, n_workers=2, threads_per_worker=1, optimize=(),
                        progress=seen.append, **CRITERIA)
    _check_first_run(summary, outdir)
    assert _assert_complete_outputs(outdir) == sorted(OUTPUTS)
    assert seen[0]["done"] == 0 and seen[-1]["done"] == 7 == seen[-1]["of"]
    assert [s["done"] for s in seen] == list(range(8))
    assert "2 workers x 1 threads" in summary["scheduler"] and summary["threads_per_mesh"] == 1
    stamps = {name: (outdir / name).stat().st_mtime_ns for name in OUTPUTS}

    again = batch.run(cohort / "manifest.csv", outdir, n_workers=2, optimize=(), **CRITERIA)
    assert (again["ok"], again["skipped"], again["failed"]) == (0, 6, 1)
    for old, new in zip(summary["rows"], again["rows"]):
        if old["status"] == "ok":
            assert new["status"] == "skipped"
            assert (new["vertices"], new["tets"], new["min_dihedral"]) == (old["vertices"], old["tets"],
                                                                           old["min_dihedral"])
    assert {name: (outdir / name).stat().st_mtime_ns for name in OUTPUTS} == stamps  # untouched

    # a changed criterion is another request: that row is meshed again
    manifest = tmp_path / "changed.csv"
    lines = (cohort / "manifest.csv").read_text().splitlines()
    manifest.write_text("\n".join([lines[0], lines[1].replace("images/", f"{cohort}/images/") + "5.5"]) + "\n")
    changed = batch.run(manifest, outdir, n_workers=1, optimize=(), **CRITERIA)
    assert [r["status"] for r in changed["rows"]] == ["ok"]
    assert (outdir / "s0.vtu").stat().st_mtime_ns != stamps["s0.vtu"]


class _Interrupt:
    """A progress callback that interrupts the driver (as Ctrl-C would) once ``after`` subjects
    have finished."""

    def __init__(self, after: int):
        self.after = after

    def __call__(self, info):
        if info["done"] >= self.after:
            raise KeyboardInterrupt


def test_interrupted_driver_leaves_complete_outputs_and_a_rerun_finishes(cohort, tmp_path):
    outdir = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        batch.run(cohort / "manifest.csv", outdir, n_workers=2, optimize=(), progress=_Interrupt(2), **CRITERIA)
    meshes = _assert_complete_outputs(outdir)
    recorded = sorted(p.relative_to(outdir / ".imgmesh-done").as_posix()[:-len(".json")]
                      for p in (outdir / ".imgmesh-done").rglob("*.json"))
    assert set(recorded) <= set(meshes)  # a record only for a mesh that is in place
    assert 1 <= len(recorded) < 6
    assert not (outdir / "summary.csv").exists()

    summary = batch.run(cohort / "manifest.csv", outdir, n_workers=2, optimize=(), **CRITERIA)
    assert summary["skipped"] == len(recorded)
    assert (summary["ok"] + summary["skipped"], summary["failed"]) == (6, 1)
    assert sorted(r["output"] for r in summary["rows"] if r["status"] == "skipped") == recorded
    assert _assert_complete_outputs(outdir) == sorted(OUTPUTS)


def test_stale_temporaries_of_killed_tasks_are_removed(cohort, tmp_path):
    """What a killed worker leaves (a temporary beside an output) is removed by the next run;
    other files are not touched."""
    outdir = tmp_path / "out"
    (outdir / "deep").mkdir(parents=True)
    stale = [outdir / f"{TEMP_PREFIX}0badc0de-s0.vtu", outdir / "deep" / f"{TEMP_PREFIX}12345678-s3.npz"]
    for path in stale:
        path.write_bytes(b"partial")
    mine = outdir / f"{TEMP_PREFIX}12345678-notes.txt"
    mine.write_text("not ours")
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"input,output\n{cohort}/images/corrupt.nii.gz,s0.vtu\n{cohort}/images/corrupt.nii.gz,deep/s3.npz\n")
    summary = batch.run(manifest, outdir, n_workers=1, optimize=(), **CRITERIA)
    assert summary["failed"] == 2
    assert not any(p.exists() for p in stale) and mine.exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_workers(address: str, n: int, procs, timeout: float = 180.0) -> None:
    """Poll the scheduler until ``n`` workers are registered (or a process died, or time ran out)."""
    from distributed import Client

    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        dead = [p.args for p in procs if p.poll() is not None]
        assert not dead, f"exited early: {dead}"
        try:
            with Client(address, timeout="5s") as client:
                client.wait_for_workers(n, timeout=30)
                return
        except (OSError, TimeoutError) as exc:
            last = exc
            time.sleep(0.5)
    raise AssertionError(f"scheduler at {address} had not {n} workers after {timeout} s: {last}")


def test_real_scheduler_and_two_workers(cohort, tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = _env()
    logs = []

    def start(*args):
        log = open(tmp_path / f"dask-{len(logs)}.log", "w")
        logs.append(log)
        return subprocess.Popen([sys.executable, "-m", "dask", *args], env=env, stdout=log,
                                stderr=subprocess.STDOUT, cwd=tmp_path)

    procs = []
    try:
        procs.append(start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"))
        for _ in range(2):
            procs.append(start("worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                               "--host", "127.0.0.1"))
        _wait_for_workers(address, 2, procs)
        outdir = tmp_path / "out"
        cmd = [sys.executable, "-m", "imgmesh.cli", "batch", os.fspath(cohort / "manifest.csv"), os.fspath(outdir),
               "--scheduler", address, "--facet-size", "5", "--facet-distance", "1.5", "--cell-size", "6",
               "--optimize", "none"]
        result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        assert result.returncode == 1, result.stderr  # one subject failed
        data = json.loads((outdir / "summary.json").read_text())
        _check_first_run(data, outdir)
        assert data["scheduler"] == address
        table = result.stdout.splitlines()
        assert table[0].split()[:2] == ["status", "seconds"]
        assert sum(line.startswith("ok ") for line in table) == 6
        assert any(line.startswith("failed") and "corrupt.vtu" in line and "[read]" in line for line in table)
        assert "6 ok, 0 skipped, 1 failed" in table[-1]
        assert "Traceback" not in result.stderr and "INFO" not in result.stderr
        # the six alone: all skipped, exit code 0
        only = tmp_path / "six.csv"
        only.write_text("\n".join(line.replace("images/", f"{cohort}/images/")
                                  for line in (cohort / "manifest.csv").read_text().splitlines()
                                  if "corrupt" not in line) + "\n")
        cmd[4] = os.fspath(only)
        rerun = subprocess.run(cmd + ["--quiet"], capture_output=True, text=True, env=env, timeout=600)
        assert rerun.returncode == 0, rerun.stderr
        assert json.loads((outdir / "summary.json").read_text())["skipped"] == 6
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in reversed(procs):
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for log in logs:
            log.close()


# --------------------------------------------------------------------------------------------
# everything checked before any work


BAD_MANIFESTS = [
    ("output\nx.vtu\n", ["line 1", "missing column", "input"]),
    ("input,output,facet-size\na.nii.gz,a.vtu,2\n", ["unknown column", "facet-size", "facet_size"]),
    ("input,output,output\na.nii.gz,a.vtu,b.vtu\n", ["given twice", "output"]),
    ("input,output\na.nii.gz,a.vtu\nb.nii.gz,./a.vtu\n", ["line 3", "'a.vtu'", "line 2"]),
    ("input,output\na.nii.gz,../a.vtu\n", ["line 2", "column output", "inside OUTDIR"]),
    ("input,output\na.nii.gz,/tmp/a.vtu\n", ["inside OUTDIR"]),
    ("input,output\na.nii.gz,logs/a.vtu\n", ["keeps for itself"]),
    ("input,output\na.nii.gz,a.stl\n", ["line 2", "unknown mesh format"]),
    ("input,output\n,a.vtu\n", ["line 2", "column input", "empty"]),
    ("input,output\na.nii.gz\n", ["line 2", "1 cells for 2 columns"]),
    ("input,output,cell_size\na.nii.gz,a.vtu,abc\n", ["line 2", "column cell_size", "number"]),
    ("input,output,cell_size\na.nii.gz,a.vtu,nan\n", ["column cell_size", "finite"]),
    ("input,output,facet_size\na.nii.gz,a.vtu,-1\n", ["column facet_size", "positive"]),
    ("input,output,facet_angle\na.nii.gz,a.vtu,40\n", ["column facet_angle", "above 30"]),
    ("input,output,radius_edge\na.nii.gz,a.vtu,1.5\n", ["column radius_edge", "below 2"]),
    ("input,output\n", ["no subjects"]),
    ("", ["empty"]),
]


@pytest.mark.parametrize("text, fragments", BAD_MANIFESTS, ids=[f[0] for _, f in BAD_MANIFESTS])
def test_bad_manifests_are_refused_before_any_work(tmp_path, text, fragments):
    manifest = tmp_path / "m.csv"
    manifest.write_text(text)
    with pytest.raises(ManifestError) as info:
        batch.run(manifest, tmp_path / "out")
    for fragment in fragments:
        assert fragment in str(info.value), (fragment, str(info.value))
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("options, error, fragment", [
    ({"facet_size": 0}, CriteriaError, "facet_size"),
    ({"facet_sise": 1.0}, MeshingError, "facet_sise"),
    ({"n_workers": 0}, MeshingError, "n_workers"),
    ({"threads_per_worker": 1.5}, MeshingError, "threads_per_worker"),
    ({"threads": 0}, MeshingError, "threads"),
    ({"scheduler": "tcp://127.0.0.1:1", "n_workers": 2}, MeshingError, "local cluster"),
    ({"optimize": ("polish",)}, MeshingError, "polish"),
    ({"time_limit": -1}, MeshingError, "time_limit"),
    ({"progress": 3}, MeshingError, "progress"),
])
def test_bad_options_are_refused_before_any_work(tmp_path, options, error, fragment):
    manifest = tmp_path / "m.csv"
    manifest.write_text("input,output\na.nii.gz,a.vtu\n")
    with pytest.raises(error, match=fragment):
        batch.run(manifest, tmp_path / "out", **options)
    assert not (tmp_path / "out").exists()


def test_cli_usage_errors_exit_2(tmp_path, capsys):
    """The first case in a new interpreter (end to end), the others through ``cli.main`` in this
    process (the same code, exit code and stderr, without an interpreter start each)."""
    from imgmesh import cli

    manifest = tmp_path / "m.csv"
    manifest.write_text("input,output\na.nii.gz,a.vtu\na.nii.gz,a.vtu\n")
    args = ["batch", os.fspath(manifest), os.fspath(tmp_path / "out")]
    result = subprocess.run([sys.executable, "-m", "imgmesh.cli", *args], capture_output=True, text=True,
                            env=_env(), timeout=300)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("imgmesh: error: ") and "also the output of line 2" in result.stderr, result.stderr
    for extra, fragment in ((["--workers", "x"], "--workers"), (["--facet-size", "big"], "--facet-size"),
                            (["--optimize", "polish"], "polish")):
        capsys.readouterr()
        assert cli.main([*args, *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("imgmesh: error: ") and fragment in err, err
    assert not (tmp_path / "out").exists()


def test_one_run_at_a_time_per_outdir(cohort, tmp_path):
    import fcntl

    outdir = tmp_path / "out"
    (outdir / ".imgmesh-done").mkdir(parents=True)
    with open(outdir / ".imgmesh-done" / ".lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(MeshingError, match="another imgmesh batch"):
            batch.run(cohort / "manifest.csv", outdir, n_workers=1, **CRITERIA)
    assert _files(outdir) == [".imgmesh-done/.lock"]
