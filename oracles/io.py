"""Readers of label maps (NIfTI, NRRD, MetaImage, DICOM series, INR, npy/npz) and a NIfTI writer.

Every reader returns ``(array, affine)``: an ``(I, J, K) int32`` label volume in the file's
index order and the ``(4, 4)`` affine mapping voxel centre ``(i, j, k)`` to world ``(x, y, z)``
in **RAS** millimetres (NIfTI's convention: x grows towards the patient's right, y towards
anterior, z towards superior).

World frames
------------
- NIfTI: the affine nibabel resolves from the header (sform if its code is set, else qform).
- NRRD, MetaImage and DICOM (through SimpleITK): ITK's physical space is **LPS**; the affine
  returned is ``diag(-1, -1, 1) @ [direction @ diag(spacing) | origin]``, i.e. the same voxel
  centres expressed in RAS, so that a NIfTI and an NRRD export of one segmentation agree.
- INR: no orientation or origin is stored; the affine is ``diag(VX, VY, VZ)`` with the
  origin at 0, axes taken as RAS.
- npy: spacing (default 1 mm) and origin come from keywords; npz files may carry ``affine``
  or ``spacing`` (and ``origin``) arrays beside ``labels``.
"""
from __future__ import annotations

import gzip
import logging
import os
import zlib
from pathlib import Path

import numpy as np

from .base import ImageReadError, OracleError, as_label_array, check_affine, label_grid, make_affine
from .files import atomic_path

logger = logging.getLogger(__name__)

__all__ = ["read_labels", "write_nifti", "LPS_TO_RAS", "EXTENSIONS"]

#: Multiply an ITK (LPS) affine on the left by this to get RAS.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

EXTENSIONS = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".inr", ".inr.gz", ".npy", ".npz")

_READ_ERRORS: tuple[type[BaseException], ...] = (OSError, EOFError, ValueError, zlib.error, RuntimeError, KeyError)


def _extension(path: Path) -> str:
    name = path.name.lower()
    for ext in (".nii.gz", ".inr.gz"):
        if name.endswith(ext):
            return ext
    return path.suffix.lower()


def read_labels(path, *, spacing=None, origin=None, compact: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Read a label map.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.nii``, ``.nii.gz``, ``.nrrd``, ``.nhdr``, ``.mha``, ``.mhd``, ``.inr``,
        ``.inr.gz``, ``.npy`` or ``.npz`` file, or a directory holding a DICOM series.
    spacing, origin : sequence of 3 floats, optional
        Geometry for files that carry none (``.npy``, and ``.npz`` without ``affine`` or
        ``spacing``); giving them for any other file is an error.
    compact : bool, default False
        Return the labels as uint8 when they all fit in a byte (see
        :func:`oracles.base.label_grid`; what :meth:`oracles.LabeledImage.from_file` reads).

    Returns
    -------
    array : (I, J, K) int32 (uint8 with ``compact`` where the labels fit)
        Labels, C-contiguous, in the file's index order.
    affine : (4, 4) float64
        Voxel centre ``(i, j, k)`` to world RAS ``(x, y, z)``.

    Raises
    ------
    ImageReadError
        Missing path, unknown extension, unreadable or truncated file.
    OracleError
        Invalid content (see :func:`oracles.base.as_label_array` and
        :func:`oracles.base.check_affine`).
    """
    p = Path(os.fspath(path))
    if not p.exists():
        raise ImageReadError(f"{p}: no such file or directory")
    if p.is_dir():
        ext = "dicom"
    else:
        ext = _extension(p)
    readers = {
        ".nii": _read_nifti,
        ".nii.gz": _read_nifti,
        ".nrrd": _read_itk,
        ".nhdr": _read_itk,
        ".mha": _read_itk,
        ".mhd": _read_itk,
        "dicom": _read_dicom,
        ".inr": _read_inr,
        ".inr.gz": _read_inr,
        ".npy": _read_npy,
        ".npz": _read_npz,
    }
    if ext not in readers:
        raise ImageReadError(
            f"{p}: unknown label-map format {ext!r}; expected one of {', '.join(EXTENSIONS)} "
            "or a DICOM series directory"
        )
    if (spacing is not None or origin is not None) and ext not in (".npy", ".npz"):
        raise OracleError(f"spacing/origin: only .npy/.npz files take geometry from keywords, not {p}")
    try:
        if ext in (".npy", ".npz"):
            data, affine = readers[ext](p, spacing, origin)
        else:
            data, affine = readers[ext](p)
    except (ImageReadError, OracleError):
        raise
    except _READ_ERRORS as exc:
        reason = " ".join(str(exc).split())  # one line: some readers put newlines in their messages
        raise ImageReadError(f"{p}: cannot read the file ({type(exc).__name__}: {reason})") from exc
    affine, _, _ = check_affine(affine, f"{p}: affine")
    array = label_grid(data, str(p), compact=bool(compact))
    logger.debug("read %s: shape %s, %s", p, array.shape, array.dtype)
    return array, affine


# ----------------------------------------------------------------------------------------
# NIfTI


def _read_nifti(p: Path):
    import nibabel as nib
    from nibabel.filebasedimages import ImageFileError

    # nibabel logs its own header fixes ("setting 0 dims to 1"); the one that matters is refused
    # below, on one line of ours
    quiet = logging.getLogger("nibabel.global")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        img = nib.load(str(p))
        _check_nifti_voxel_size(img, p)
        data = np.asanyarray(img.dataobj)
    except ImageFileError as exc:
        raise ImageReadError(f"{p}: not a NIfTI file ({exc})") from exc
    finally:
        quiet.setLevel(level)
    return data, np.asarray(img.affine, dtype=np.float64)


def _check_nifti_voxel_size(img, p: Path) -> None:
    """Refuse a NIfTI header whose geometry comes from ``pixdim`` (no sform) with a zero or
    non-finite voxel size (nibabel would take 1 instead, and say so on its own line)."""
    from nibabel.openers import ImageOpener

    with ImageOpener(str(p)) as f:
        raw = type(img.header).from_fileobj(f, check=False)  # the header as stored, unfixed
    pixdim = np.asarray(raw["pixdim"][1:4], dtype=np.float64)
    if int(raw["sform_code"]) == 0 and not np.all(np.isfinite(pixdim) & (pixdim != 0)):
        raise ImageReadError(
            f"{p}: the header's voxel size pixdim[1:4] = {pixdim.tolist()} has a zero or non-finite entry "
            "and no sform gives the geometry")


# ----------------------------------------------------------------------------------------
# SimpleITK formats


def _itk_to_array_affine(img, p: Path):
    import SimpleITK as sitk

    if img.GetNumberOfComponentsPerPixel() != 1:
        raise OracleError(
            f"{p}: vector image with {img.GetNumberOfComponentsPerPixel()} components per voxel; "
            "expected one label per voxel"
        )
    dim = img.GetDimension()
    if dim < 3:
        raise OracleError(f"{p}: expected a 3D label volume, got {dim}D data of size {img.GetSize()}")
    if dim > 3:
        size = list(img.GetSize())
        if any(s != 1 for s in size[3:]):
            raise OracleError(
                f"{p}: expected a 3D label volume, got {dim}D data of size {tuple(size)} "
                "(a 4th axis with more than one entry)"
            )
        img = sitk.Extract(img, size[:3] + [0] * (dim - 3), [0] * dim)
    data = sitk.GetArrayViewFromImage(img)
    data = np.transpose(data, (2, 1, 0))
    direction = np.array(img.GetDirection(), dtype=np.float64).reshape(3, 3)
    spacing = np.array(img.GetSpacing(), dtype=np.float64)
    origin = np.array(img.GetOrigin(), dtype=np.float64)
    lps = np.eye(4)
    lps[:3, :3] = direction * spacing[None, :]
    lps[:3, 3] = origin
    return np.array(data), LPS_TO_RAS @ lps


def _read_itk(p: Path):
    import SimpleITK as sitk

    img = sitk.ReadImage(str(p))
    return _itk_to_array_affine(img, p)


def _read_dicom(p: Path):
    import SimpleITK as sitk

    reader = sitk.ImageSeriesReader()
    shown = sitk.ProcessObject_GetGlobalWarningDisplay()
    sitk.ProcessObject_SetGlobalWarningDisplay(False)  # ITK's own "No Series were found" warning
    try:
        ids = reader.GetGDCMSeriesIDs(str(p))
    finally:
        sitk.ProcessObject_SetGlobalWarningDisplay(shown)
    if not ids:
        raise ImageReadError(f"{p}: directory holds no DICOM series")
    if len(ids) > 1:
        logger.warning("%s: %d DICOM series found; reading the first (%s)", p, len(ids), ids[0])
    names = reader.GetGDCMSeriesFileNames(str(p), ids[0])
    reader.SetFileNames(names)
    img = reader.Execute()
    return _itk_to_array_affine(img, p)


# ----------------------------------------------------------------------------------------
# INR (INRIMAGE-4), as CGAL's examples use


_INR_MAGIC = b"#INRIMAGE-4#{"
_INR_END = b"##}\n"
_INR_LITTLE = {"decm", "alpha", "pc"}
_INR_BIG = {"sun", "sgi", "mips"}


def parse_inr_header(header: bytes) -> dict:
    """Parse the ``KEY=value`` lines of an INRIMAGE-4 header."""
    fields = {}
    for line in header.decode("ascii", errors="replace").splitlines()[1:]:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "=" not in line:
            continue
        key, value = line.split("=", 1)
        fields[key.strip().upper()] = value.strip()
    return fields


def _read_inr(p: Path):
    opener = gzip.open if p.name.lower().endswith(".gz") else open
    with opener(p, "rb") as fh:
        raw = fh.read()
    if not raw.startswith(_INR_MAGIC):
        raise ImageReadError(f"{p}: not an INRIMAGE-4 file (missing '#INRIMAGE-4#{{' header)")
    end = raw.find(_INR_END)
    if end < 0:
        raise ImageReadError(f"{p}: truncated INR header (no closing '##}}')")
    header_len = end + len(_INR_END)
    if header_len % 256:
        raise ImageReadError(f"{p}: INR header is {header_len} bytes, not a multiple of 256")
    fields = parse_inr_header(raw[:end])
    try:
        dims = [int(fields[k]) for k in ("XDIM", "YDIM", "ZDIM")]
        vdim = int(fields.get("VDIM", "1"))
        bits = int(fields.get("PIXSIZE", "8 bits").split()[0])
        voxel = [float(fields.get(k, "1")) for k in ("VX", "VY", "VZ")]
    except (KeyError, ValueError) as exc:
        raise ImageReadError(f"{p}: bad INR header field ({exc})") from None
    kind = fields.get("TYPE", "unsigned fixed").lower()
    cpu = fields.get("CPU", "decm").lower()
    if cpu in _INR_LITTLE:
        order = "<"
    elif cpu in _INR_BIG:
        order = ">"
    else:
        raise ImageReadError(f"{p}: unknown INR CPU {cpu!r}")
    codes = {"unsigned fixed": "u", "signed fixed": "i", "float": "f"}
    if kind not in codes or bits not in (8, 16, 32, 64) or (kind == "float" and bits < 32):
        raise ImageReadError(f"{p}: unsupported INR TYPE={kind!r} PIXSIZE={bits} bits")
    if min(dims) < 1 or vdim < 1:
        raise ImageReadError(f"{p}: bad INR dimensions {dims}, VDIM={vdim}")
    if vdim != 1:
        raise OracleError(f"{p}: VDIM={vdim}: a vector image, expected one label per voxel")
    dtype = np.dtype(f"{order}{codes[kind]}{bits // 8}")
    count = dims[0] * dims[1] * dims[2]
    if len(raw) - header_len < count * dtype.itemsize:
        raise ImageReadError(
            f"{p}: truncated INR data ({len(raw) - header_len} bytes, expected {count * dtype.itemsize})"
        )
    data = np.frombuffer(raw, dtype=dtype, count=count, offset=header_len)
    data = data.reshape(dims[2], dims[1], dims[0]).transpose(2, 1, 0)
    return data, make_affine(voxel)


# ----------------------------------------------------------------------------------------
# numpy


def _npy_affine(spacing, origin, p: Path):
    try:
        return make_affine(1.0 if spacing is None else spacing, origin)
    except OracleError as exc:
        raise OracleError(f"{p}: {exc}") from None


def _read_npy(p: Path, spacing, origin):
    data = np.load(p, allow_pickle=False)
    return data, _npy_affine(spacing, origin, p)


def _read_npz(p: Path, spacing, origin):
    with np.load(p, allow_pickle=False) as npz:
        keys = list(npz.keys())
        if "labels" in keys:
            data = npz["labels"]
        elif len(keys) == 1:
            data = npz[keys[0]]
        else:
            raise OracleError(f"{p}: npz file has no 'labels' array (arrays: {keys})")
        has_geometry = "affine" in keys or "spacing" in keys
        if has_geometry and (spacing is not None or origin is not None):
            raise OracleError(f"spacing/origin: {p} carries its own geometry; do not pass keywords")
        if "affine" in keys and "spacing" in keys:
            raise OracleError(f"{p}: npz holds both 'affine' and 'spacing'; keep one")
        if "affine" in keys:
            affine = np.asarray(npz["affine"], dtype=np.float64)
        elif "spacing" in keys:
            affine = _npy_affine(npz["spacing"], npz["origin"] if "origin" in keys else None, p)
        else:
            affine = _npy_affine(spacing, origin, p)
        data = np.array(data)
    return data, affine


# ----------------------------------------------------------------------------------------
# writing


def _smallest_dtype(array: np.ndarray):
    hi = int(array.max()) if array.size else 0
    if hi <= np.iinfo(np.uint8).max:
        return np.uint8
    if hi <= np.iinfo(np.int16).max:
        return np.int16
    return np.int32


def write_nifti(array, affine, path) -> Path:
    """Write a label volume as NIfTI-1, atomically (:func:`oracles.files.atomic_path`).

    Parameters
    ----------
    array : (I, J, K) integer array
    affine : (4, 4) float64
        Voxel centre to world RAS; stored as both sform and qform (code 1, scanner).
    path : str or os.PathLike
        Ends with ``.nii`` or ``.nii.gz``.

    Returns
    -------
    Path
    """
    import nibabel as nib

    p = Path(os.fspath(path))
    ext = _extension(p)
    if ext not in (".nii", ".nii.gz"):
        raise OracleError(f"path: {p} must end with .nii or .nii.gz")
    arr = as_label_array(array, "array", allow_empty=True)
    aff, _, _ = check_affine(affine, "affine")
    if not p.parent.is_dir():
        raise ImageReadError(f"{p.parent}: no such directory")
    img = nib.Nifti1Image(arr.astype(_smallest_dtype(arr)), aff)
    img.set_qform(aff, code=1)
    img.set_sform(aff, code=1)
    img.header.set_xyzt_units("mm")
    with atomic_path(p) as tmp:
        nib.save(img, tmp)
    return p
