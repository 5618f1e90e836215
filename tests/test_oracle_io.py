"""Readers: round trips for every format, the hand-written INR file, and every bad input."""
from __future__ import annotations

import gzip
import os
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk

from oracles import ImageReadError, LabeledImage, OracleError, read_labels, write_nifti
from oracles.base import make_affine

ROOT = Path(__file__).resolve().parents[1]

SPACING = (0.6, 1.25, 2.5)
ORIGIN = (-41.5, 17.25, 6.0)


def rotation():
    a, b, c = 0.3, -0.8, 1.1
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    ry = np.array([[np.cos(c), 0, np.sin(c)], [0, 1, 0], [-np.sin(c), 0, np.cos(c)]])
    return rz @ rx @ ry


def label_volume(shape=(7, 5, 4)):
    rng = np.random.default_rng(0)
    arr = rng.integers(0, 6, size=shape).astype(np.int16)
    arr[0, 0, 0] = 300  # more than a byte
    return arr


def all_ijk(shape):
    return np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3)


def world_of(affine, ijk):
    return ijk @ affine[:3, :3].T + affine[:3, 3]


# ----------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("ext", [".nii", ".nii.gz"])
def test_nifti_round_trip(tmp_path, ext):
    arr = label_volume()
    aff = make_affine(SPACING, ORIGIN, rotation())
    path = tmp_path / f"labels{ext}"
    nib.save(nib.Nifti1Image(arr, aff), path)
    got, got_aff = read_labels(path)
    np.testing.assert_array_equal(got, arr)
    ref = nib.load(path)
    ijk = all_ijk(arr.shape)
    np.testing.assert_allclose(world_of(got_aff, ijk), nib.affines.apply_affine(ref.affine, ijk), atol=1e-9)
    img = LabeledImage.from_file(path, interpolation="nearest")
    np.testing.assert_array_equal(img.labels(nib.affines.apply_affine(ref.affine, ijk)), arr.reshape(-1))


def itk_image(arr):
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(arr, (2, 1, 0))))
    img.SetSpacing(SPACING)
    img.SetOrigin(ORIGIN)
    img.SetDirection(rotation().reshape(-1).tolist())
    return img


def itk_world_ras(img, shape):
    lps = np.array([img.TransformIndexToPhysicalPoint([int(v) for v in ijk]) for ijk in all_ijk(shape)])
    return lps * np.array([-1.0, -1.0, 1.0])


@pytest.mark.parametrize("ext", [".nrrd", ".nhdr", ".mha", ".mhd"])
def test_simpleitk_round_trip(tmp_path, ext):
    arr = label_volume()
    path = tmp_path / f"labels{ext}"
    sitk.WriteImage(itk_image(arr), str(path))
    got, got_aff = read_labels(path)
    np.testing.assert_array_equal(got, arr)
    ref = sitk.ReadImage(str(path))
    np.testing.assert_allclose(world_of(got_aff, all_ijk(arr.shape)), itk_world_ras(ref, arr.shape), atol=1e-6)


def test_dicom_series_round_trip(tmp_path):
    arr = label_volume((6, 5, 4))
    vol = itk_image(arr)
    rot = rotation()
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    series = "1.2.826.0.1.3680043.2.1125.1.42"
    for k in range(arr.shape[2]):
        sl = vol[:, :, k]
        sl.SetMetaData("0008|0060", "MR")
        sl.SetMetaData("0020|000d", "1.2.826.0.1.3680043.2.1125.1.41")
        sl.SetMetaData("0020|000e", series)
        sl.SetMetaData("0008|0018", f"{series}.{k + 1}")
        sl.SetMetaData("0020|0013", str(k + 1))
        sl.SetMetaData("0020|0037", "\\".join(f"{v:.10f}" for v in (*rot[:, 0], *rot[:, 1])))
        sl.SetMetaData("0020|0032", "\\".join(f"{v:.10f}" for v in vol.TransformIndexToPhysicalPoint((0, 0, k))))
        sl.SetMetaData("0018|0050", str(SPACING[2]))
        writer.SetFileName(str(tmp_path / f"slice{k:03d}.dcm"))
        writer.Execute(sl)
    got, got_aff = read_labels(tmp_path)
    np.testing.assert_array_equal(got, arr)
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(tmp_path)))
    ref = reader.Execute()
    np.testing.assert_allclose(world_of(got_aff, all_ijk(arr.shape)), itk_world_ras(ref, arr.shape), atol=1e-5)
    # and the geometry is the one written
    np.testing.assert_allclose(got_aff, np.diag([-1.0, -1.0, 1.0, 1.0]) @ make_affine(SPACING, ORIGIN, rot), atol=1e-5)


def inr_bytes(arr, voxel, *, kind="unsigned fixed", bits=8, cpu="decm", extra_lines=0):
    lines = [
        "#INRIMAGE-4#{",
        f"XDIM={arr.shape[0]}",
        f"YDIM={arr.shape[1]}",
        f"ZDIM={arr.shape[2]}",
        "VDIM=1",
        f"TYPE={kind}",
        f"PIXSIZE={bits} bits",
        "SCALE=2**0",
        f"CPU={cpu}",
        f"VX={voxel[0]}",
        f"VY={voxel[1]}",
        f"VZ={voxel[2]}",
    ] + [f"#comment line {n} padding the header beyond one block" for n in range(extra_lines)]
    text = "\n".join(lines) + "\n"
    size = 256 * ((len(text) + 4 + 255) // 256)
    header = (text + "\n" * (size - len(text) - 4) + "##}\n").encode("ascii")
    assert len(header) % 256 == 0
    order = "<" if cpu in ("decm", "pc", "alpha") else ">"
    code = {"unsigned fixed": "u", "signed fixed": "i", "float": "f"}[kind]
    # x fastest: Fortran order of the (x, y, z) array
    data = np.asarray(arr).astype(f"{order}{code}{bits // 8}").tobytes(order="F")
    return header + data


@pytest.mark.parametrize(
    "kind,bits,cpu,gz,extra",
    [
        ("unsigned fixed", 8, "decm", False, 0),
        ("unsigned fixed", 16, "sun", True, 0),
        ("signed fixed", 32, "pc", False, 12),
        ("float", 32, "sgi", True, 0),
    ],
)
def test_inr_hand_written(tmp_path, kind, bits, cpu, gz, extra):
    arr = label_volume().astype(np.int32) % (256 if bits == 8 else 1000)
    voxel = (0.5, 0.75, 1.5)
    raw = inr_bytes(arr, voxel, kind=kind, bits=bits, cpu=cpu, extra_lines=extra)
    path = tmp_path / ("labels.inr.gz" if gz else "labels.inr")
    if gz:
        with gzip.open(path, "wb") as fh:
            fh.write(raw)
    else:
        path.write_bytes(raw)
    got, aff = read_labels(path)
    np.testing.assert_array_equal(got, arr)
    np.testing.assert_allclose(aff, np.diag([*voxel, 1.0]))
    # voxel (i, j, k) is byte offset header + (i + X*(j + Y*k)) * size: check one by hand
    i, j, k = 3, 2, 1
    size = bits // 8
    header = raw.index(b"##}\n") + 4
    off = header + (i + arr.shape[0] * (j + arr.shape[1] * k)) * size
    order = "<" if cpu in ("decm", "pc") else ">"
    code = {"unsigned fixed": "u", "signed fixed": "i", "float": "f"}[kind]
    assert np.frombuffer(raw[off : off + size], dtype=f"{order}{code}{size}")[0] == got[i, j, k]


def test_npy_npz_round_trip(tmp_path):
    arr = label_volume()
    aff = make_affine(SPACING, ORIGIN, rotation())
    np.save(tmp_path / "a.npy", arr)
    got, got_aff = read_labels(tmp_path / "a.npy", spacing=SPACING, origin=ORIGIN)
    np.testing.assert_array_equal(got, arr)
    np.testing.assert_allclose(got_aff, make_affine(SPACING, ORIGIN))
    np.testing.assert_allclose(read_labels(tmp_path / "a.npy")[1], np.eye(4))
    np.savez(tmp_path / "b.npz", labels=arr, affine=aff)
    got, got_aff = read_labels(tmp_path / "b.npz")
    np.testing.assert_array_equal(got, arr)
    np.testing.assert_allclose(world_of(got_aff, all_ijk(arr.shape)), world_of(aff, all_ijk(arr.shape)))
    np.savez(tmp_path / "c.npz", labels=arr, spacing=SPACING, origin=ORIGIN)
    np.testing.assert_allclose(read_labels(tmp_path / "c.npz")[1], make_affine(SPACING, ORIGIN))
    img = LabeledImage.from_file(tmp_path / "a.npy", spacing=2.0)
    np.testing.assert_allclose(img.spacing, [2.0, 2.0, 2.0])


def test_write_nifti_atomic_round_trip(tmp_path):
    arr = label_volume().astype(np.int32)
    aff = make_affine(SPACING, ORIGIN, rotation())
    path = write_nifti(arr, aff, tmp_path / "out.nii.gz")
    got, got_aff = read_labels(path)
    np.testing.assert_array_equal(got, arr)
    np.testing.assert_allclose(got_aff, aff, atol=1e-5)
    assert sorted(os.listdir(tmp_path)) == ["out.nii.gz"]
    # a failed write leaves the old file and no temporary behind
    with pytest.raises(OracleError):
        write_nifti(np.full((2, 2, 2), -1), aff, path)
    with pytest.raises(OracleError, match="path"):
        write_nifti(arr, aff, tmp_path / "out.png")
    assert sorted(os.listdir(tmp_path)) == ["out.nii.gz"]
    np.testing.assert_array_equal(read_labels(path)[0], arr)


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_write_nifti_interrupted_mid_write_leaves_nothing(tmp_path, monkeypatch, error):
    arr = label_volume().astype(np.int32)
    aff = make_affine(SPACING, ORIGIN)
    path = tmp_path / "out.nii.gz"
    path.write_bytes(b"previous")
    seen = []

    def half_then_fail(img, filename, *args, **kwargs):
        seen.append(Path(filename))
        Path(filename).write_bytes(b"partial")
        raise error

    monkeypatch.setattr(nib, "save", half_then_fail)
    with pytest.raises(type(error)):
        write_nifti(arr, aff, path)
    # nibabel was given a temporary file beside the target that keeps its extension
    assert seen[0].parent == tmp_path and seen[0].name.endswith(".nii.gz") and seen[0] != path
    assert path.read_bytes() == b"previous"
    assert os.listdir(tmp_path) == ["out.nii.gz"]


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_atomic_helper_all_or_nothing(tmp_path, error):
    from oracles.files import atomic_path, staged_files

    (tmp_path / "a.txt").write_text("old a")
    with pytest.raises(type(error)):
        with atomic_path(tmp_path / "a.txt") as tmp:
            assert tmp.parent == tmp_path and tmp.name.endswith("a.txt") and tmp.is_file()
            tmp.write_text("new a, half")
            raise error
    assert os.listdir(tmp_path) == ["a.txt"] and (tmp_path / "a.txt").read_text() == "old a"
    # several files: none is replaced unless all were written
    with pytest.raises(type(error)):
        with staged_files() as staging:
            staging.temp_for(tmp_path / "a.txt").write_text("new a")
            staging.temp_for(tmp_path / "b.txt").write_text("new b")
            raise error
    assert os.listdir(tmp_path) == ["a.txt"] and (tmp_path / "a.txt").read_text() == "old a"
    with staged_files() as staging:
        staging.temp_for(tmp_path / "a.txt").write_text("new a")
        staging.temp_for(tmp_path / "b.txt").write_text("new b")
        assert len(os.listdir(tmp_path)) == 3  # a.txt and two temporary files, no b.txt yet
    assert sorted(os.listdir(tmp_path)) == ["a.txt", "b.txt"]
    assert (tmp_path / "a.txt").read_text() == "new a" and (tmp_path / "b.txt").read_text() == "new b"


def test_atomic_helper_gives_the_usual_permissions(tmp_path):
    from oracles.files import atomic_path

    umask = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "x.bin") as tmp:
            tmp.write_bytes(b"x")
    finally:
        os.umask(umask)
    assert (tmp_path / "x.bin").stat().st_mode & 0o777 == 0o644


def test_sample_head_volumes():
    img = LabeledImage.from_file(ROOT / "sample_volumes" / "mni_head_labels_2mm.nii.gz")
    assert img.shape == (99, 117, 95) and img.label_values.tolist() == [1, 2, 3, 4, 5]
    np.testing.assert_allclose(img.spacing, [2.0, 2.0, 2.0])


# ----------------------------------------------------------------------------------------
# bad input: every case of the list


def _nifti(tmp_path, data, affine=None, name="x.nii.gz"):
    path = tmp_path / name
    nib.save(nib.Nifti1Image(np.asarray(data), np.eye(4) if affine is None else affine), path)
    return path


def test_missing_file(tmp_path):
    with pytest.raises(ImageReadError, match="no such file") as err:
        read_labels(tmp_path / "missing.nii.gz")
    assert isinstance(err.value, OSError) and "missing.nii.gz" in str(err.value)
    with pytest.raises(ImageReadError, match="missing"):
        LabeledImage.from_file(tmp_path / "missing.nrrd")


def test_unknown_extension(tmp_path):
    path = tmp_path / "labels.png"
    path.write_bytes(b"\x89PNG....")
    with pytest.raises(ImageReadError, match="unknown label-map format") as err:
        read_labels(path)
    assert "labels.png" in str(err.value)


@pytest.mark.parametrize("ext", [".nii", ".nii.gz", ".mha", ".nrrd", ".inr", ".npy"])
def test_unreadable_file(tmp_path, ext):
    path = tmp_path / f"garbage{ext}"
    path.write_bytes(b"this is not an image at all" * 10)
    with pytest.raises(ImageReadError, match="garbage"):
        read_labels(path)


def test_empty_dicom_directory(tmp_path):
    with pytest.raises(ImageReadError, match="DICOM"):
        read_labels(tmp_path)


@pytest.mark.parametrize("ext", [".nii", ".nii.gz", ".mha", ".inr"])
def test_truncated_file(tmp_path, ext):
    arr = np.random.default_rng(1).integers(0, 200, size=(20, 20, 20)).astype(np.uint8)
    path = tmp_path / f"full{ext}"
    if ext in (".nii", ".nii.gz"):
        nib.save(nib.Nifti1Image(arr, np.eye(4)), path)
    elif ext == ".mha":
        sitk.WriteImage(sitk.GetImageFromArray(arr), str(path))
    else:
        path.write_bytes(inr_bytes(arr, (1, 1, 1)))
    raw = path.read_bytes()
    cut = tmp_path / f"cut{ext}"
    cut.write_bytes(raw[: len(raw) * 2 // 3])
    with pytest.raises(ImageReadError, match="cut"):
        read_labels(cut)


def test_2d_data(tmp_path):
    with pytest.raises(OracleError, match="3D"):
        read_labels(_nifti(tmp_path, np.ones((5, 6), dtype=np.uint8)))
    sitk.WriteImage(sitk.GetImageFromArray(np.ones((5, 6), dtype=np.uint8)), str(tmp_path / "flat.mha"))
    with pytest.raises(OracleError, match="flat.mha.*3D"):
        read_labels(tmp_path / "flat.mha")
    with pytest.raises(OracleError, match="array.*3D"):
        LabeledImage(np.ones((5, 6)))


def test_4d_data(tmp_path):
    data = np.ones((4, 4, 4, 2), dtype=np.uint8)
    with pytest.raises(OracleError, match="4th"):
        read_labels(_nifti(tmp_path, data))
    # a singleton fourth axis is fine
    arr, _ = read_labels(_nifti(tmp_path, np.ones((4, 4, 4, 1), dtype=np.uint8), name="one.nii"))
    assert arr.shape == (4, 4, 4)
    with pytest.raises(OracleError, match="4th"):
        LabeledImage(data)


def test_float_labels(tmp_path):
    data = np.ones((3, 3, 3), dtype=np.float32)
    arr, _ = read_labels(_nifti(tmp_path, data * 2))  # whole numbers are fine
    assert arr.dtype == np.int32 and np.all(arr == 2)
    data[1, 1, 1] = 1.5
    with pytest.raises(OracleError, match="whole numbers"):
        read_labels(_nifti(tmp_path, data, name="frac.nii"))
    data[1, 1, 1] = np.nan
    with pytest.raises(OracleError, match="NaN"):
        LabeledImage(data)


def test_negative_labels(tmp_path):
    data = np.ones((3, 3, 3), dtype=np.int16)
    data[0, 0, 0] = -1
    with pytest.raises(OracleError, match="negative"):
        read_labels(_nifti(tmp_path, data))
    with pytest.raises(OracleError, match="negative"):
        LabeledImage(data)


def test_all_background(tmp_path):
    with pytest.raises(OracleError, match="only background"):
        read_labels(_nifti(tmp_path, np.zeros((3, 3, 3), dtype=np.uint8)))
    with pytest.raises(OracleError, match="only background"):
        LabeledImage(np.zeros((3, 3, 3)))


@pytest.mark.parametrize("spacing", [0.0, -1.0, np.nan, (1.0, 0.0, 1.0), (1.0, 1.0, -2.0), (np.nan, 1.0, 1.0)])
def test_bad_spacing(tmp_path, spacing):
    arr = np.ones((3, 3, 3), dtype=np.uint8)
    with pytest.raises(OracleError, match="spacing"):
        LabeledImage(arr, spacing=spacing)
    np.save(tmp_path / "a.npy", arr)
    with pytest.raises(OracleError, match="spacing"):
        read_labels(tmp_path / "a.npy", spacing=spacing)


def test_bad_spacing_in_files(tmp_path):
    arr = np.ones((3, 3, 3), dtype=np.uint8)
    img = nib.Nifti1Image(arr, None)
    img.header.set_sform(np.diag([1.0, 0.0, 1.0, 1.0]), code=2)  # a zero voxel size in the sform
    nib.save(img, tmp_path / "zero.nii")
    with pytest.raises(OracleError, match="spacing"):
        read_labels(tmp_path / "zero.nii")
    np.savez(tmp_path / "b.npz", labels=arr, spacing=[1.0, -1.0, 1.0])
    with pytest.raises(OracleError, match="spacing"):
        read_labels(tmp_path / "b.npz")


def test_bad_direction(tmp_path):
    arr = np.ones((3, 3, 3), dtype=np.uint8)
    singular = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    sheared = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(OracleError, match="singular"):
        LabeledImage(arr, direction=singular)
    with pytest.raises(OracleError, match="orthonormal"):
        LabeledImage(arr, direction=sheared)
    aff = np.eye(4)
    aff[:3, :3] = sheared * 2.0
    with pytest.raises(OracleError, match="orthonormal"):
        LabeledImage(arr, aff)
    with pytest.raises(OracleError, match="orthonormal"):
        read_labels(_nifti(tmp_path, arr, aff))
    aff[:3, :3] = singular
    with pytest.raises(OracleError, match="singular|spacing"):
        LabeledImage(arr, aff)


def test_labels_beyond_int32(tmp_path):
    data = np.ones((3, 3, 3), dtype=np.int64)
    data[0, 0, 0] = 2**31
    with pytest.raises(OracleError, match="int32"):
        LabeledImage(data)
    np.save(tmp_path / "big.npy", data)
    with pytest.raises(OracleError, match="int32"):
        read_labels(tmp_path / "big.npy")
    data = np.ones((3, 3, 3), dtype=np.uint32)
    data[0, 0, 0] = 2**32 - 1
    with pytest.raises(OracleError, match="int32"):
        read_labels(_nifti(tmp_path, data))
    ok = np.ones((3, 3, 3), dtype=np.int64)
    ok[0, 0, 0] = 2**31 - 1
    assert LabeledImage(ok).label_values.tolist() == [1, 2**31 - 1]


def test_bad_arguments():
    arr = np.ones((3, 3, 3), dtype=np.uint8)
    with pytest.raises(OracleError, match="interpolation"):
        LabeledImage(arr, interpolation="cubic")
    with pytest.raises(OracleError, match="smooth"):
        LabeledImage(arr, smooth=-1.0)
    with pytest.raises(OracleError, match="affine"):
        LabeledImage(arr, np.eye(4), spacing=1.0)
    with pytest.raises(OracleError, match="affine"):
        LabeledImage(arr, np.eye(3))
    with pytest.raises(OracleError, match="labels must be integers"):
        LabeledImage(np.full((2, 2, 2), "a"))
    with pytest.raises(OracleError, match="spacing/origin"):
        read_labels(ROOT / "sample_volumes" / "mni_head_labels_2mm.nii.gz", spacing=1.0)


def test_byte_label_maps_are_kept_as_bytes(tmp_path):
    """A label map whose labels fit in a byte is read and kept as one byte per voxel (the
    Fortran-ordered NIfTI copied by tiles straight into uint8); ``array`` is still the int32
    grid, read-only, equal to the file; ``read_labels`` gives int32 unless asked for bytes; a
    caller's array is neither frozen nor shared; int32 grids are shown without a copy."""
    from oracles.base import TILED_COPY_VOXELS

    rng = np.random.default_rng(3)
    shape = (128, 128, 64)  # 2**20 voxels: the tiled copy
    assert np.prod(shape) >= TILED_COPY_VOXELS
    labels = np.zeros(shape, np.uint8)
    labels[20:100, 30:90, 10:50] = 7
    labels[40:60, 40:60, 20:30] = 250
    labels[rng.random(shape) < 0.001] = 3
    path = write_nifti(labels, np.diag([0.8, 0.8, 2.0, 1.0]), tmp_path / "bytes.nii.gz")
    arr, _ = read_labels(path)
    assert arr.dtype == np.int32 and arr.flags.c_contiguous
    small, _ = read_labels(path, compact=True)
    assert small.dtype == np.uint8 and small.flags.c_contiguous
    np.testing.assert_array_equal(small, arr)
    image = LabeledImage.from_file(path)
    assert image._grid.dtype == np.uint8  # (one byte per voxel kept)
    shown = image.array
    assert shown.dtype == np.int32 and shown.flags.c_contiguous and not shown.flags.writeable
    np.testing.assert_array_equal(shown, labels)
    assert image.array is shown  # (made once)
    twin = LabeledImage(arr, image.affine)
    np.testing.assert_array_equal(twin.array, shown)
    assert twin.label_offsets == image.label_offsets  # (the same calibration from either grid)
    # the caller's array: neither frozen nor read later
    mine = labels.copy()
    held = LabeledImage(mine, spacing=1.0, interpolation="nearest")
    assert mine.flags.writeable
    centre = np.array([[50.0, 50.0, 25.0]])
    before = held.labels(centre)
    mine[:] = 0
    np.testing.assert_array_equal(held.labels(centre), before)
    # labels above a byte: int32, and ``array`` a read-only view of the grid
    wide = labels.astype(np.int32) * 2
    big = LabeledImage(wide, spacing=1.0)
    assert big._grid.dtype == np.int32 and np.shares_memory(big.array, big._grid) and not big.array.flags.writeable
    np.testing.assert_array_equal(big.array, wide)
    # a background value other than 0, in a byte grid
    shifted = np.where(labels == 0, 255, labels).astype(np.uint8)
    shifted[labels == 250] = 200
    moved = LabeledImage(shifted, spacing=1.0, background=255)
    assert moved._grid.dtype == np.uint8 and sorted(moved.label_values) == [3, 7, 200]
    assert int((moved.array == 0).sum()) == int((labels == 0).sum())


def test_from_file_does_not_keep_a_memory_map(tmp_path):
    """An uncompressed NIfTI is memory-mapped by nibabel; where its data are already in C order
    (here two axes of length 1) the grid would be a view of the file: the oracle copies it, so
    rewriting the file leaves the oracle as it was."""
    labels = np.zeros((40, 1, 1), np.uint8)
    labels[10:20] = 3
    path = write_nifti(labels, np.eye(4), tmp_path / "thin.nii")
    image = LabeledImage.from_file(path, interpolation="nearest")
    assert image._grid.base is None  # (its own memory)
    offset = os.path.getsize(path) - labels.size  # (the voxels end the single file)
    with open(path, "r+b") as f:  # the file's voxels rewritten in place
        f.seek(offset)
        f.write(bytes([5]) * labels.size)
    assert int(np.asanyarray(nib.load(path).dataobj).max()) == 5
    np.testing.assert_array_equal(image.array, labels)
    np.testing.assert_array_equal(image.labels(np.array([[15.0, 0.0, 0.0], [30.0, 0.0, 0.0]])), [3, 0])
