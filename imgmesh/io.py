"""Mesh files: one registry of readers and writers for the formats finite-element tools read.

The format follows the file extension (:data:`REGISTRY` maps each to its reader and writer):

========  ==============================================================================
``.vtu``  VTK XML unstructured grid (ParaView): the tets, cell data ``label``.
``.vtk``  legacy VTK, the same content.
``.mesh`` MEDIT (CGAL, iso2mesh, MMG): tets with reference = tet label, interface triangles with
          reference = patch id (1-based index of the patch in :func:`patch_table` order).
``.msh``  Gmsh 4.1 (default) or 2.2: one physical volume per label (tag = label, name
          ``label_4``) and one physical surface per interface patch (tag = patch id, name
          ``interface_3_4``; ``interface_0_4`` is the outer boundary of label 4). Each physical
          group is its own elementary entity with the same tag (:mod:`imgmesh.gmsh`).
``.inp``  Abaqus: the tets as C3D4 elements, one element set ``label_4`` per label.
``.xdmf`` XDMF 3 with the data inline as XML (one file, no HDF5 companion): one grid of tets with
          cell data ``label``, which FEniCS/dolfinx reads with ``XDMFFile.read_mesh`` and
          ``read_meshtags``.
``.npz``  our arrays (``points``, ``tets``, ``tet_labels``, ``faces``, ``face_patches``,
          ``vertex_dim``, and ``info`` as a JSON string); read back exactly.
========  ==============================================================================

VTU, VTK, MEDIT and Abaqus are written by meshio from :meth:`imgmesh.Mesh.to_meshio`, Gmsh 2.2 by
meshio from the physical groups; Gmsh 4.1, XDMF and npz are written here, each for the reason
given at its writer.

Writers take an :class:`imgmesh.Mesh` (or any object with its arrays and ``to_meshio``); readers
return plain arrays (:func:`read_arrays`), which :meth:`imgmesh.Mesh.read` and
:func:`imgmesh.read` turn into a mesh. This module builds no mesh itself, so that
:mod:`imgmesh.result` depends on it and not the other way round.

Every file is written atomically (:mod:`oracles.files`): into a temporary file in the target's
directory, renamed over the target only once everything was written. A failure or an
interruption (``KeyboardInterrupt`` included) removes the temporary files and leaves any
existing output untouched.
"""
from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from oracles.files import atomic_path, staged_files

from .arrays import unique
from .errors import MeshFormatError, MeshReadError
from .geometry import patch_table
from .gmsh import check_msh_version, write_gmsh

logger = logging.getLogger(__name__)

__all__ = [
    "FORMATS",
    "REGISTRY",
    "SURFACE_FORMATS",
    "MeshFormatError",
    "MeshReadError",
    "atomic_path",
    "mesh_format",
    "patch_table",
    "read_arrays",
    "staged_files",
    "write_mesh",
    "write_surfaces",
]

#: File extension -> format name.
FORMATS: dict[str, str] = {
    ".vtu": "vtu",
    ".vtk": "vtk",
    ".mesh": "medit",
    ".msh": "gmsh",
    ".inp": "abaqus",
    ".xdmf": "xdmf",
    ".xmf": "xdmf",
    ".npz": "npz",
}
SURFACE_FORMATS = ("stl", "ply")
_NPZ_ARRAYS = ("points", "tets", "tet_labels", "faces", "face_patches", "vertex_dim")
_MESH_MEMBERS = ("points", "tets", "tet_labels", "faces", "face_patches", "vertex_dim", "info", "to_meshio")


def mesh_format(path) -> str:
    """The format name (a value of :data:`FORMATS`) for a file name, from its extension.

    Raises
    ------
    MeshFormatError
        For an unknown extension, naming the path and the supported extensions.
    """
    suffix = Path(path).suffix.lower()
    try:
        return FORMATS[suffix]
    except KeyError:
        known = ", ".join(sorted(FORMATS))
        raise MeshFormatError(
            f"{os.fspath(path)!r}: unknown mesh format {suffix or '(no extension)'!r}; use one of {known}"
        ) from None


# ---------------------------------------------------------------------------------------------
# Writers: ``writer(mesh, path, *, binary, msh_version)`` writes ``path`` directly (write_mesh
# gives it a temporary path) and ignores the options its format does not have.


def _write_vtk_like(fmt: str, mesh, path: Path, *, binary: bool, **_) -> None:
    import meshio

    getattr(meshio, fmt).write(str(path), mesh.to_meshio(faces=False, cell_data=("label",)), binary=binary)


def _write_medit(mesh, path: Path, **_) -> None:
    import meshio

    meshio.medit.write(str(path), mesh.to_meshio(cell_data=("medit:ref",)))


def _write_abaqus(mesh, path: Path, **_) -> None:
    import meshio

    model = mesh.to_meshio(faces=False, cell_data=())
    model.cell_sets = {f"label_{lab}": [np.flatnonzero(mesh.tet_labels == lab)] for lab in unique(mesh.tet_labels)}
    meshio.abaqus.write(str(path), model)


def _xml_data_item(parent, array: np.ndarray, fmt: str) -> None:
    kind = "Float" if array.dtype.kind == "f" else "Int"
    item = ET.SubElement(parent, "DataItem", DataType=kind, Dimensions=" ".join(map(str, array.shape)),
                         Format="XML", Precision=str(array.dtype.itemsize))
    rows = array.reshape(len(array), -1)
    item.text = "\n" + "\n".join(" ".join(fmt % v for v in row) for row in rows.tolist()) + "\n"


def _write_xdmf(mesh, path: Path, **_) -> None:
    """XDMF with inline XML data, written here: meshio's XDMF writer imports h5py even for
    ``data_format="XML"``, and h5py (an HDF5 library) is not a dependency of imgmesh."""
    root = ET.Element("Xdmf", Version="3.0")
    grid = ET.SubElement(ET.SubElement(root, "Domain"), "Grid", Name="mesh", GridType="Uniform")
    topology = ET.SubElement(grid, "Topology", TopologyType="Tetrahedron",
                             NumberOfElements=str(mesh.n_tets), NodesPerElement="4")
    _xml_data_item(topology, mesh.tets.astype(np.int64), "%d")
    geometry = ET.SubElement(grid, "Geometry", GeometryType="XYZ")
    _xml_data_item(geometry, mesh.points, "%.17g")
    attribute = ET.SubElement(grid, "Attribute", Name="label", AttributeType="Scalar", Center="Cell")
    _xml_data_item(attribute, mesh.tet_labels.astype(np.int32), "%d")
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def _write_npz(mesh, path: Path, **_) -> None:
    """imgmesh's own arrays (not a meshio format), with ``info`` as JSON."""
    arrays = {name: getattr(mesh, name) for name in _NPZ_ARRAYS}
    info = json.dumps(mesh.info, default=str)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, info=np.array(info), **arrays)


def _write_msh(mesh, path: Path, *, binary: bool, msh_version: str, **_) -> None:
    write_gmsh(mesh, path, msh_version=msh_version, binary=binary)


# ---------------------------------------------------------------------------------------------
# Readers: ``reader(path) -> {"points", "tets", "tet_labels"}`` (the npz reader also returns
# ``faces``, ``face_patches``, ``vertex_dim`` and ``info``), for an existing file.


def _read_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in _NPZ_ARRAYS}
            arrays["info"] = json.loads(str(data["info"])) if "info" in data.files else {}
    except (KeyError, ValueError, OSError) as exc:
        raise MeshReadError(f"{os.fspath(path)!r}: not an imgmesh .npz mesh ({exc})") from exc
    return arrays


def _label_from_name(name) -> int | None:
    """``label_N`` -> N, anything else -> None."""
    if isinstance(name, str) and name.startswith("label_"):
        with contextlib.suppress(ValueError):
            return int(name[len("label_"):])
    return None


def _labels_from_meshio(m, path: Path, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    blocks = [i for i, block in enumerate(m.cells) if block.type == "tetra"]
    if not blocks:
        raise MeshReadError(f"{os.fspath(path)!r}: no tetrahedra in the file")
    tets = np.concatenate([m.cells[i].data for i in blocks])

    def per_block(name):
        data = m.cell_data.get(name)
        if data is None:
            return None
        return np.concatenate([np.asarray(data[i]).reshape(-1) for i in blocks])

    if fmt == "gmsh" and "gmsh:physical" in m.cell_data:
        tags, inverse = np.unique(per_block("gmsh:physical").astype(np.int64), return_inverse=True)
        names = {int(tag): name for name, (tag, dim) in m.field_data.items() if int(dim) == 3}
        mapped = [_label_from_name(names.get(int(tag))) for tag in tags]
        labels = np.array([int(tag) if lab is None else lab for tag, lab in zip(tags, mapped)], np.int64)
        return tets, labels[np.asarray(inverse).ravel()]
    if fmt == "abaqus" and m.cell_sets:
        labels = np.zeros(len(tets), np.int64)
        offsets = np.cumsum([0] + [len(m.cells[i].data) for i in blocks])
        found = False
        for name, sets in m.cell_sets.items():
            lab = _label_from_name(name)
            if lab is None:
                continue
            for j, i in enumerate(blocks):
                if i < len(sets) and len(sets[i]):
                    labels[offsets[j] + np.asarray(sets[i], np.int64)] = lab
                    found = True
        if found:
            return tets, labels
    for name in ("label", "medit:ref", "gmsh:physical", "gmsh:geometrical"):
        labels = per_block(name)
        if labels is not None:
            return tets, labels
    for name in m.cell_data:
        labels = per_block(name)
        if labels is not None and np.issubdtype(labels.dtype, np.integer):
            return tets, labels
    raise MeshReadError(f"{os.fspath(path)!r}: no per-tet label data in the file")


def _read_with_meshio(path: Path) -> dict:
    """Any format meshio reads, with the format module of the extension (``meshio.read()``
    prints and exits the process on failure)."""
    import meshio

    fmt = FORMATS[path.suffix.lower()]
    try:
        m = getattr(meshio, fmt).read(str(path))
    except (meshio.ReadError, ET.ParseError, ValueError, KeyError, IndexError, EOFError) as exc:
        raise MeshReadError(f"{os.fspath(path)!r}: cannot read as {fmt} ({exc})") from exc
    tets, labels = _labels_from_meshio(m, path, fmt)
    if m.points.ndim != 2 or m.points.shape[1] != 3:
        raise MeshReadError(f"{os.fspath(path)!r}: points are not 3D (shape {m.points.shape})")
    return {"points": m.points, "tets": tets, "tet_labels": labels}


def _xdmf_inline(path: Path):
    """Our own inline-XML XDMF (one uniform grid of labelled tets): ``(points, tets, labels)``,
    or None if the file uses another layout."""
    root = ET.parse(path).getroot()
    grids = root.findall("./Domain/Grid")
    if len(grids) != 1:
        return None
    grid = grids[0]

    def data(element):
        item = element.find("DataItem") if element is not None else None
        if item is None or item.get("Format") != "XML":
            return None
        dims = [int(d) for d in item.get("Dimensions").split()]
        dtype = np.float64 if item.get("DataType", "Float") == "Float" else np.int64
        return np.array((item.text or "").split(), dtype=dtype).reshape(dims)

    topology = grid.find("Topology")
    if topology is None or (topology.get("TopologyType") or topology.get("Type")) != "Tetrahedron":
        return None
    tets, points = data(topology), data(grid.find("Geometry"))
    if tets is None or points is None:
        return None
    for attribute in grid.findall("Attribute"):
        if attribute.get("Center") == "Cell" and attribute.get("Name") in ("label", "medit:ref", "gmsh:physical"):
            labels = data(attribute)
            return None if labels is None else (points, tets, labels)
    return None


def _read_xdmf(path: Path) -> dict:
    """Our inline XDMF with a small reader of its own (meshio's imports h5py even for inline
    data); any other XDMF layout through meshio."""
    try:
        parsed = _xdmf_inline(path)
    except (ET.ParseError, ValueError, KeyError, IndexError) as exc:
        raise MeshReadError(f"{os.fspath(path)!r}: cannot read as xdmf ({exc})") from exc
    if parsed is None:
        return _read_with_meshio(path)
    points, tets, labels = parsed
    return {"points": points, "tets": tets, "tet_labels": labels}


#: File extension -> ``(reader, writer)``; every extension of :data:`FORMATS` is here.
REGISTRY = {
    ".vtu": (_read_with_meshio, functools.partial(_write_vtk_like, "vtu")),
    ".vtk": (_read_with_meshio, functools.partial(_write_vtk_like, "vtk")),
    ".mesh": (_read_with_meshio, _write_medit),
    ".msh": (_read_with_meshio, _write_msh),
    ".inp": (_read_with_meshio, _write_abaqus),
    ".xdmf": (_read_xdmf, _write_xdmf),
    ".xmf": (_read_xdmf, _write_xdmf),
    ".npz": (_read_npz, _write_npz),
}


# ---------------------------------------------------------------------------------------------
# Writing and reading


def _check_parent(path: Path) -> None:
    parent = path.parent
    if not parent.is_dir():
        raise FileNotFoundError(2, f"{os.fspath(path)!r}: directory {os.fspath(parent)!r} does not exist",
                                os.fspath(path))
    if path.is_dir():
        raise IsADirectoryError(21, f"{os.fspath(path)!r} is a directory", os.fspath(path))


def _check_directory(directory) -> Path:
    """A directory that exists or can be created (its parent exists)."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(20, f"{os.fspath(directory)!r} is not a directory", os.fspath(directory))
    if not directory.parent.is_dir():
        raise FileNotFoundError(2, f"{os.fspath(directory)!r}: directory {os.fspath(directory.parent)!r} "
                                   "does not exist", os.fspath(directory))
    return directory


def _check_surface_format(value, option: str) -> None:
    if value not in SURFACE_FORMATS:
        raise MeshFormatError(f"{option} must be one of {', '.join(SURFACE_FORMATS)}, got {value!r}")


def _check_mesh(mesh) -> None:
    missing = [name for name in _MESH_MEMBERS if not hasattr(mesh, name)]
    if missing:
        raise TypeError(f"mesh must be an imgmesh.Mesh, got {type(mesh).__name__}")


def write_mesh(
    mesh,
    path,
    *,
    msh_version: str = "4.1",
    binary: bool = True,
    surfaces_dir=None,
    surface_format: str = "stl",
) -> Path:
    """Write a mesh to ``path`` in the format of its extension, atomically.

    Parameters
    ----------
    mesh : imgmesh.Mesh
    path : str or path-like
        ``.vtu``, ``.vtk``, ``.mesh``, ``.msh``, ``.inp``, ``.xdmf``/``.xmf`` or ``.npz``
        (see the module notes for what each holds).
    msh_version : {"4.1", "2.2"}
        Gmsh file version, for ``.msh``.
    binary : bool
        Binary rather than ASCII data for ``.msh``, ``.vtu`` and ``.vtk`` (the other formats have
        one encoding).
    surfaces_dir : str or path-like, optional
        Also write one surface file per interface patch into this directory (created if its
        parent exists); see :func:`write_surfaces`. The mesh and the surfaces are committed
        together.
    surface_format : {"stl", "ply"}

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    MeshFormatError
        Unknown extension, ``msh_version`` or ``surface_format``, before anything is written;
        a mesh the format cannot hold (Gmsh: a tet label that is not positive).
    FileNotFoundError
        The target's directory does not exist.
    """
    path = Path(path)
    mesh_format(path)
    msh_version = check_msh_version(msh_version)
    _check_surface_format(surface_format, "surface_format")
    _check_mesh(mesh)
    _check_parent(path)
    if surfaces_dir is not None:
        surfaces_dir = _check_directory(surfaces_dir)
    _, writer = REGISTRY[path.suffix.lower()]
    with staged_files() as staging:
        writer(mesh, staging.temp_for(path), binary=bool(binary), msh_version=msh_version)
        if surfaces_dir is not None:
            _stage_surfaces(mesh, surfaces_dir, surface_format, staging)
    logger.info("wrote %s (%d points, %d tets)", path, len(mesh.points), len(mesh.tets))
    return path


def _stage_surfaces(mesh, directory: Path, fmt: str, staging) -> list[Path]:
    import trimesh

    directory.mkdir(exist_ok=True)
    pairs, patch_ids = patch_table(mesh.face_patches)
    written = []
    for k, (a, b) in enumerate(pairs, start=1):
        faces = mesh.faces[patch_ids == k]
        used, local = np.unique(faces, return_inverse=True)
        surface = trimesh.Trimesh(vertices=mesh.points[used], faces=local.reshape(-1, 3), process=False)
        target = directory / f"interface_{a}_{b}.{fmt}"
        data = surface.export(file_type=fmt)
        staging.temp_for(target).write_bytes(data if isinstance(data, bytes) else data.encode())
        written.append(target)
    return written


def write_surfaces(mesh, directory, *, format: str = "stl") -> list[Path]:
    """Write one triangle surface per interface patch, ``interface_A_B.stl`` (or ``.ply``).

    Each surface holds the patch's faces with the orientation of ``mesh.faces`` (for meshes from
    :meth:`imgmesh.Mesh.from_tets` and :func:`imgmesh.read`, that of
    :func:`imgmesh.geometry.interface_faces`: normals from ``A`` to ``B``, so into the tissue for
    ``A = 0``). The files are written by trimesh, all or nothing.

    Parameters
    ----------
    mesh : imgmesh.Mesh
    directory : str or path-like
        Created if missing (its parent must exist).
    format : {"stl", "ply"}

    Returns
    -------
    list of pathlib.Path
        The files written, in patch order.
    """
    _check_surface_format(format, "format")
    directory = _check_directory(directory)
    with staged_files() as staging:
        written = _stage_surfaces(mesh, directory, format, staging)
    return written


def read_arrays(path) -> dict:
    """Read a labelled tet mesh file into arrays (:meth:`imgmesh.Mesh.read` makes them a mesh).

    ``.npz`` files come back exactly. Other formats are read with meshio (our inline XDMF with a
    small reader of its own, so that no HDF5 library is needed); labels come from the cell data
    ``label``, the MEDIT references, the Gmsh physical volumes (``label_N`` names give ``N``) or
    the Abaqus element sets ``label_N``.

    Returns
    -------
    dict
        ``points (N, 3)``, ``tets (M, 4)`` and ``tet_labels (M,)`` as stored; for ``.npz`` also
        ``faces``, ``face_patches``, ``vertex_dim`` and ``info``.

    Raises
    ------
    MeshFormatError
        Unknown extension (checked first).
    FileNotFoundError
        No such file.
    MeshReadError
        The file cannot be parsed or holds no labelled tetrahedra.
    """
    path = Path(path)
    mesh_format(path)
    if not path.is_file():
        raise FileNotFoundError(2, f"{os.fspath(path)!r}: no such mesh file", os.fspath(path))
    reader, _ = REGISTRY[path.suffix.lower()]
    return reader(path)
