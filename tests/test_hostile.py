"""Issue 14: hostile but fair inputs, signals and limits. Every failure is clean (a documented
exit code and one line), nothing is lost (no temporary file, an existing output byte-identical
unless the new one was renamed into place, and then the message says so), nothing runs away.

Signals are sent to a child ``imgmesh`` at a named stage: the child pauses there
(``IMGMESH_TEST_PAUSE``, :func:`oracles.files.checkpoint`) and tells the test by creating a file,
so no test depends on timing. Time limits are tested with fake clocks.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings, strategies as st

import imgmesh
from imgmesh import cli, safety
from imgmesh.errors import MeshingError, OracleError
from oracles import LabeledImage
from oracles.base import Oracle
from oracles.files import TEMP_PREFIX

REPO = Path(__file__).resolve().parents[1]
COARSE = ["--facet-size", "3", "--cell-size", "3", "--facet-distance", "1", "--optimize", "none"]
DOCUMENTED = set(safety.EXIT_CODES)


def child_env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update({k: str(v) for k, v in extra.items()})
    return env


def run(*args, **env):
    return subprocess.run([sys.executable, "-m", "imgmesh", *map(str, args)], capture_output=True, text=True,
                          timeout=600, env=child_env(**env))


def one_line(result):
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def temporaries(directory):
    return [name for name in os.listdir(directory) if name.startswith(TEMP_PREFIX)]


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    """A 14 x 12 x 10 npz label map: a block of label 1 holding a block of label 2."""
    array = np.zeros((14, 12, 10), np.int16)
    array[2:12, 2:10, 2:8] = 1
    array[5:9, 4:8, 3:7] = 2
    path = tmp_path_factory.mktemp("volume") / "labels.npz"
    np.savez(path, labels=array, spacing=np.array([1.0, 1.0, 1.0]))
    return path


def signalled(volume, tmp_path, stage, signum, *extra):
    """Run ``imgmesh mesh`` paused at ``stage``, send ``signum`` to it there; returns the result,
    the output path (which held b"previous" before) and what the stage looked like."""
    out = tmp_path / "out.vtu"
    out.write_bytes(b"previous")
    marker = tmp_path / "paused"
    child = subprocess.Popen([sys.executable, "-m", "imgmesh", "mesh", str(volume), str(out), "--quiet",
                              *COARSE, *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=child_env(IMGMESH_TEST_PAUSE=stage, IMGMESH_TEST_PAUSE_FILE=marker))
    try:
        for _ in range(6000):  # the child creates the marker when it reaches the stage
            if marker.exists() or child.poll() is not None:
                break
            time.sleep(0.05)
        assert marker.exists(), child.communicate(timeout=60)
        seen = {"temporaries": temporaries(tmp_path), "output": out.read_bytes()}
        child.send_signal(signum)
        stdout, stderr = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return subprocess.CompletedProcess(child.args, child.returncode, stdout, stderr), out, seen


# --------------------------------------------------------------------------------------------
# 1, 2: signals


@pytest.mark.parametrize("signum, code, name", [(signal.SIGINT, 130, "SIGINT"), (signal.SIGTERM, 143, "SIGTERM")])
def test_signal_during_refinement(volume, tmp_path, signum, code, name):
    result, out, _ = signalled(volume, tmp_path, "refine", signum)
    assert result.returncode == code, result.stderr
    assert one_line(result) == f"imgmesh: interrupted ({name}); no output written"
    assert out.read_bytes() == b"previous" and temporaries(tmp_path) == []


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_while_writing(volume, tmp_path, signum, code):
    """Paused with the new mesh in its temporary file, not yet renamed: the signal removes it."""
    result, out, seen = signalled(volume, tmp_path, "commit", signum, "--surfaces", tmp_path / "surfaces")
    assert len(seen["temporaries"]) == 1 and seen["output"] == b"previous"  # it was mid-write
    assert result.returncode == code, result.stderr
    assert one_line(result).endswith("; no output written")
    assert out.read_bytes() == b"previous" and temporaries(tmp_path) == []
    assert not (tmp_path / "surfaces").exists() or temporaries(tmp_path / "surfaces") == []


def test_signal_just_after_the_rename_says_the_output_was_written(volume, tmp_path):
    result, out, seen = signalled(volume, tmp_path, "committed", signal.SIGINT)
    assert seen["output"] != b"previous"  # renamed into place before the signal
    assert result.returncode == 130
    assert one_line(result) == f"imgmesh: interrupted (SIGINT) after {out} was written completely"
    assert imgmesh.read(out).n_tets > 0 and temporaries(tmp_path) == []


def test_interrupt_wrapped_by_a_compiled_kernel_is_an_interrupt(volume, tmp_path, monkeypatch, capsys):
    """numba's dispatcher turns a KeyboardInterrupt raised while a kernel runs into ``SystemError:
    CPUDispatcher(...) returned a result with an exception set``; it is still an interrupt."""
    def kernel_interrupted(*args, **kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise SystemError("CPUDispatcher(select_independent) returned a result with an exception set")

    monkeypatch.setattr(imgmesh.api, "mesh", kernel_interrupted)
    out = tmp_path / "out.vtu"
    out.write_bytes(b"previous")
    assert cli.main(["mesh", str(volume), str(out), "--quiet"]) == 130
    assert capsys.readouterr().err.strip() == "imgmesh: interrupted (SIGINT); no output written"
    assert out.read_bytes() == b"previous"


def test_a_signal_swallowed_below_is_raised_again(volume, tmp_path, monkeypatch, capsys):
    """The handler records the signal: if code below swallows its exception, the next progress
    report raises it again, and the exit code is the signal's."""
    def swallowing(oracle, *, progress, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        except BaseException:  # noqa: BLE001 - what a careless library might do
            pass
        progress({"stage": "facets", "vertices": 1})
        raise AssertionError("not reached")

    monkeypatch.setattr(imgmesh.api, "mesh", swallowing)
    assert cli.main(["mesh", str(volume), str(tmp_path / "o.vtu"), "--quiet"]) == 143
    assert "interrupted (SIGTERM)" in capsys.readouterr().err


def test_a_signal_inside_a_finaliser_is_raised_just_after_it(volume, tmp_path, monkeypatch, capsys):
    """Python prints and ignores an exception raised in a ``__del__`` (numba and llvmlite free
    compiler objects in theirs, so a hard time limit firing while a kernel compiles lands there):
    the handler asks again just outside it, and stderr carries the one-line message only."""
    ignored = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: ignored.append(info))

    class Finalised:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            deadline = time.monotonic() + 0.2
            while time.monotonic() < deadline:  # (the handler runs here, inside __del__)
                pass

    reached = []

    def finalising(oracle, *, progress, **kwargs):
        Finalised()  # collected at once: its __del__ runs in this frame's callee
        time.sleep(5)  # the signal is raised again here
        reached.append(True)
        raise AssertionError("not reached")

    monkeypatch.setattr(imgmesh.api, "mesh", finalising)
    assert cli.main(["mesh", str(volume), str(tmp_path / "o.vtu"), "--quiet"]) == 143
    assert reached == [] and ignored == []
    assert capsys.readouterr().err.strip() == "imgmesh: interrupted (SIGTERM); no output written"
    assert not safety._in_finalizer(sys._getframe())


# --------------------------------------------------------------------------------------------
# 3: output = input


@pytest.mark.parametrize("how", ["same", "symlink", "hardlink"])
def test_output_that_is_the_input_is_refused(volume, tmp_path, how):
    source = tmp_path / "lab.npz"
    source.write_bytes(volume.read_bytes())
    target = {"same": lambda: source, "symlink": lambda: tmp_path / "link.npz",
              "hardlink": lambda: tmp_path / "hard.npz"}[how]()
    if how == "symlink":
        target.symlink_to(source)
    elif how == "hardlink":
        os.link(source, target)
    result = run("mesh", source, target, *COARSE)
    assert result.returncode == 2 and "is the input" in one_line(result)
    assert source.read_bytes() == volume.read_bytes() and temporaries(tmp_path) == []
    converted = run("convert", source, target)  # the same check for convert
    assert converted.returncode == 2 and source.read_bytes() == volume.read_bytes()


# --------------------------------------------------------------------------------------------
# 4: runaway criteria and option ranges, refused before any work


@pytest.mark.parametrize("options, fragments", [
    (["--facet-size", "1e-6"], ["facet_size", "below the refinement floor"]),
    (["--cell-size", "1e-6"], ["cell_size", "below the refinement floor"]),
    (["--facet-size", "0.3", "--cell-size", "0.3", "--max-vertices", "1000"], ["about", "vertices", "max_vertices=1,000"]),
    (["--smooth", "1e6"], ["--smooth", "at most 10"]),
    (["--smooth", "50"], ["--smooth", "at most 10"]),
    (["--time-limit", "1e300"], ["--time-limit", "at most"]),
    (["--max-vertices", "3"], ["--max-vertices", "at least 8"]),
    (["--max-vertices", "x"], ["--max-vertices", "integer"]),
])
def test_runaway_options_are_refused(volume, tmp_path, options, fragments):
    out = tmp_path / "out.vtu"
    out.write_bytes(b"previous")
    result = run("mesh", volume, out, "--quiet", *options)
    assert result.returncode == 2, result.stderr
    line = one_line(result)
    for fragment in fragments:
        assert fragment in line, line
    assert out.read_bytes() == b"previous" and sorted(os.listdir(tmp_path)) == ["out.vtu"]


def one_voxel(n, directory=None):
    """An n^3 image holding one voxel of label 1 in its middle (an npz file in ``directory``)."""
    array = np.zeros((n, n, n), np.int16)
    array[n // 2, n // 2, n // 2] = 1
    if directory is None:
        return LabeledImage(array)
    path = Path(directory) / f"voxel{n}.npz"
    np.savez(path, labels=array)
    return path


def test_smoothing_that_hides_every_interface_says_so(tmp_path):
    path = one_voxel(12, tmp_path)
    result = run("mesh", path, tmp_path / "o.vtu", "--smooth", "3", "--quiet")
    assert result.returncode == 2
    assert "smoothing with sigma 3 voxels hides every structure" in one_line(result)


# --------------------------------------------------------------------------------------------
# 5: the time limit bounds the whole run; a stopped run exits 3 and writes only when asked


class FakeTime:
    """A ``time`` module whose perf_counter advances ``step`` seconds at every call."""

    def __init__(self, step):
        self.now, self.step = 0.0, step

    def perf_counter(self):
        self.now += self.step
        return self.now

    monotonic = perf_counter


def test_time_limit_spent_while_reading_writes_nothing(volume, tmp_path, monkeypatch, capsys):
    clock = iter([0.0, 0.0, 100.0, 100.0, 100.0])
    monkeypatch.setattr(cli, "clock", lambda: next(clock, 100.0))
    out = tmp_path / "out.vtu"
    assert cli.main(["mesh", str(volume), str(out), "--quiet", "--time-limit", "20"]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("imgmesh: stopped: the time limit of 20 s ran out while reading")
    assert err.endswith("no output written") and os.listdir(tmp_path) == []


@pytest.mark.parametrize("allow", [False, True])
def test_time_limit_in_refinement_exits_3(volume, tmp_path, monkeypatch, capsys, allow):
    import imgmesh.api
    import imgmesh.refine

    fake = FakeTime(7.3)  # every clock reading is 7.3 s later: refinement stops at its first check
    monkeypatch.setattr(imgmesh.refine, "time", fake)
    monkeypatch.setattr(imgmesh.api, "time", fake)
    out = tmp_path / "out.npz"
    out.write_bytes(b"previous")
    argv = ["mesh", str(volume), str(out), "--time-limit", "100", *COARSE[:-2]]
    code = cli.main(argv + (["--allow-partial"] if allow else ["--quiet"]))
    captured = capsys.readouterr()
    assert code == 3, captured.err
    if allow:
        mesh = imgmesh.read(out)
        assert mesh.n_tets > 0 and mesh.info["complete"] is False
        assert "stopped: refinement stopped at its share (50%) of the time limit of" in captured.out
    else:
        assert out.read_bytes() == b"previous"
        line = captured.err.strip()
        assert line.startswith("imgmesh: stopped: refinement stopped at its share (50%) of the time limit of ")
        assert "--allow-partial" in line
    # the limits are printed rounded, not as raw floats ("19.91995606499995 s")
    import re

    for value in re.findall(r"time limit of ([0-9.]+) s", captured.err + captured.out):
        assert "." not in value or len(value.split(".")[1]) <= 1, value
    assert temporaries(tmp_path) == []


def test_hard_time_limit_stops_the_run_anywhere(volume, tmp_path):
    """Past 1.1 x --time-limit + 0.5 s the run stops wherever it is (here: paused in refinement,
    or earlier) with exit code 3 and nothing written."""
    out = tmp_path / "out.vtu"
    out.write_bytes(b"previous")
    result = run("mesh", volume, out, "--quiet", "--time-limit", "0.01", *COARSE,
                 IMGMESH_TEST_PAUSE="refine", IMGMESH_TEST_PAUSE_FILE=tmp_path / "paused")
    assert result.returncode == 3, result.stderr
    assert one_line(result).endswith("no output written")
    assert out.read_bytes() == b"previous" and temporaries(tmp_path) == []


# --------------------------------------------------------------------------------------------
# 6: unwritable targets are user errors found before meshing (and 9: write-protected output)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_unwritable_targets_are_user_errors_before_work(volume, tmp_path):
    result = run("mesh", volume, "/proc/imgmesh-out.vtu", *COARSE)
    assert result.returncode == 2 and "cannot create files" in one_line(result)
    result = run("mesh", volume, tmp_path / "o.vtu", "--surfaces", "/proc/imgmesh-surfaces", *COARSE)
    assert result.returncode == 2 and "--surfaces" in one_line(result)
    assert os.listdir(tmp_path) == []


def test_write_protected_output_is_not_replaced(volume, tmp_path):
    out = tmp_path / "out.vtu"
    out.write_bytes(b"previous")
    out.chmod(0o444)
    result = run("mesh", volume, out, *COARSE)
    assert result.returncode == 2 and "write-protected" in one_line(result)
    assert out.read_bytes() == b"previous" and (out.stat().st_mode & 0o777) == 0o444


# --------------------------------------------------------------------------------------------
# 7: one voxel is a component; an empty mesh is never returned as complete


def test_one_voxel_in_a_large_image_is_meshed(tmp_path):
    path = one_voxel(30, tmp_path)
    result = run("mesh", path, tmp_path / "voxel.vtu", "--quiet", "--optimize", "none")
    assert result.returncode == 0, result.stderr
    mesh = imgmesh.read(tmp_path / "voxel.vtu")
    assert mesh.n_tets > 0 and set(np.unique(mesh.tet_labels)) == {1}


def test_a_label_that_cannot_be_meshed_is_a_user_error_naming_it():
    image = one_voxel(30)
    with pytest.raises(MeshingError, match=r"label 1 \(1 voxel, volume 1\)"):
        imgmesh.mesh(image, min_size=5.0, facet_size=5.0, cell_size=5.0, facet_distance=5.0, optimize=())


class Box(Oracle):
    """Label 1 in [-1, 1]^3 inside a [-2, 2]^3 box; ``damage`` spoils one member's answer."""

    def __init__(self, damage=None):
        self.damage = damage

    bbox = property(lambda self: (np.full(3, -2.0), np.full(3, 2.0)))
    resolution = property(lambda self: 0.25)

    @property
    def label_values(self):
        return np.array([2 ** 31], np.int64) if self.damage == "int32 values" else np.array([1], np.int32)

    def labels(self, points):
        pts = np.asarray(points, dtype=np.float64)
        out = np.all(np.abs(pts) <= 1.0, axis=1).astype(np.int32)
        if self.damage == "shape":
            return out[:-1]
        if self.damage == "nan":
            return np.where(out == 1, np.nan, 0.0)
        if self.damage == "fraction":
            return out * 1.5
        if self.damage == "unknown":
            return out * 7
        if self.damage == "overflow":
            return out.astype(np.int64) * (2 ** 33)
        return out

    def seed_points(self):
        points = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        if self.damage == "seed outside":
            points[0] = [10.0, 0.0, 0.0]
        return points, np.array([[0, 1]] * 3, np.int32)


@pytest.mark.parametrize("damage, fragments", [
    ("shape", ["Box.labels", "shape"]),
    ("nan", ["Box.labels", "NaN"]),
    ("fraction", ["Box.labels", "whole number"]),
    ("unknown", ["Box.labels", "label 7", "label_values"]),
    ("overflow", ["Box.labels", "int32"]),
    ("int32 values", ["Box.label_values", "int32"]),
    ("seed outside", ["Box.seed_points", "outside the oracle's bbox"]),
])
def test_oracle_answers_are_checked_at_the_boundary(damage, fragments):
    kwargs = {"facet_size": 0.5, "cell_size": 0.5, "facet_distance": 0.1, "optimize": ()}
    assert imgmesh.mesh(Box(), **kwargs).n_tets > 0  # undamaged, it meshes
    with pytest.raises(OracleError) as info:
        imgmesh.mesh(Box(damage), **kwargs)
    for fragment in fragments:
        assert fragment in str(info.value), str(info.value)
    assert isinstance(info.value, imgmesh.errors.OracleError)


# --------------------------------------------------------------------------------------------
# 9: the smaller ones


def test_reader_errors_are_one_line(tmp_path):
    import nibabel as nib

    array = np.zeros((10, 10, 10), np.int16)
    array[3:6, 3:6, 3:6] = 1
    whole = tmp_path / "whole.nii"
    nib.save(nib.Nifti1Image(array, np.eye(4)), whole)
    (tmp_path / "cut.nii").write_bytes(whole.read_bytes()[:600])
    (tmp_path / "nodicom").mkdir()
    (tmp_path / "nodicom" / "x.txt").write_text("x")
    for target in ("cut.nii", "nodicom"):
        result = run("info", tmp_path / target)
        assert result.returncode == 2 and one_line(result).startswith("imgmesh: error: INPUT"), result.stderr


def test_nifti_with_zero_voxel_size_is_refused(tmp_path):
    import struct

    import nibabel as nib

    array = np.zeros((10, 10, 10), np.int16)
    array[3:6, 3:6, 3:6] = 1
    path = tmp_path / "pix0.nii"
    nib.save(nib.Nifti1Image(array, np.eye(4)), path)
    data = bytearray(path.read_bytes())
    struct.pack_into("<hh", data, 252, 0, 0)  # qform_code, sform_code: geometry from pixdim
    struct.pack_into("<f", data, 80, 0.0)  # pixdim[1]
    path.write_bytes(bytes(data))
    result = run("info", path)
    assert result.returncode == 2 and "pixdim" in one_line(result)


# --------------------------------------------------------------------------------------------
# The fuzz test: random small volumes and option values


OPTION_VALUES = {
    "--facet-size": ["2", "3", "0", "-1", "nan", "1e-6", "x"],
    "--cell-size": ["2", "4", "0", "1e-7", "inf"],
    "--facet-distance": ["0.5", "1", "0", "1e-9"],
    "--facet-angle": ["20", "30", "31", "0"],
    "--radius-edge": ["2", "3", "1.5"],
    "--smooth": ["1", "0", "11", "1e6"],
    "--time-limit": ["60", "0", "-3", "1e300"],
    "--max-vertices": ["5", "100000", "10", "y"],
    "--labels": ["1", "1,2", "9", "x"],
}


@st.composite
def volumes(draw):
    shape = tuple(draw(st.integers(1, 24)) for _ in range(3))
    dtype = draw(st.sampled_from([np.uint8, np.int16, np.int32, np.float32, np.float64]))
    labels = draw(st.lists(st.integers(0, 3), min_size=1, max_size=4))
    seed = draw(st.integers(0, 2 ** 16))
    rng = np.random.default_rng(seed)
    array = np.zeros(shape, dtype)
    for lab in labels:  # a few boxes of random labels
        lo = [int(rng.integers(0, s)) for s in shape]
        hi = [int(rng.integers(l + 1, s + 1)) for l, s in zip(lo, shape)]
        array[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = lab
    spacing = [draw(st.sampled_from([0.5, 1.0, 1.5, 2.0])) for _ in range(3)]
    return array, spacing


def check_run(code, err, out, directory, existing):
    assert code in DOCUMENTED, (code, err)
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if not line.startswith("imgmesh: WARNING")]
    if code != 0:
        assert len(lines) == 1 and lines[0].startswith("imgmesh: "), err
    assert temporaries(directory) == []
    now = out.read_bytes() if out.exists() else None
    if code == 0 or (code == 3 and now != existing):
        assert imgmesh.read(out).n_tets > 0  # a complete, readable output
    else:
        assert now == existing  # failed: no output, or the existing one untouched


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(volumes(), st.dictionaries(st.sampled_from(sorted(OPTION_VALUES)), st.integers(0, 10), max_size=3),
       st.booleans(), st.booleans())
def test_fuzz_the_command_line(tmp_path_factory, volume_spacing, picks, allow_partial, previous):
    array, spacing = volume_spacing
    directory = tmp_path_factory.mktemp("fuzz")
    path = directory / "in.npz"
    np.savez(path, labels=array, spacing=np.array(spacing))
    out = directory / "out.npz"
    existing = b"previous" if previous else None
    if previous:
        out.write_bytes(existing)
    options = ["--facet-size", "3", "--cell-size", "3", "--facet-distance", "1", "--optimize", "none"]
    for option, k in picks.items():
        values = OPTION_VALUES[option]
        options += [option, values[k % len(values)]]
    if allow_partial:
        options.append("--allow-partial")
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(["mesh", str(path), str(out), "--quiet", *options])
    event(f"exit code {code}")
    check_run(code, err.getvalue(), out, directory, existing)


@pytest.mark.parametrize("shape, options", [
    ((6, 5, 4), []),
    ((1, 1, 1), []),
    ((8, 8, 8), ["--facet-size", "nan"]),
])
def test_fuzz_cases_through_the_real_command(tmp_path, shape, options):
    array = np.zeros(shape, np.uint8)
    array[tuple(s // 2 for s in shape)] = 2
    path = tmp_path / "in.npz"
    np.savez(path, labels=array)
    out = tmp_path / "out.npz"
    out.write_bytes(b"previous")
    result = run("mesh", path, out, "--quiet", *COARSE, *options)
    check_run(result.returncode, result.stderr, out, tmp_path, b"previous")
