"""Mesh files: writers and readers for the formats finite-element tools read.

The format follows the file extension:

========  ==============================================================================
``.vtu``  VTK XML unstructured grid (ParaView): the tets, cell data ``label``.
``.vtk``  legacy VTK, the same content.
``.mesh`` MEDIT (CGAL, iso2mesh, MMG): tets with reference = tet label, interface triangles with
          reference = patch id (1-based index of the patch in :func:`patch_table` order).
``.msh``  Gmsh 4.1 (default) or 2.2: one physical volume per label (tag = label, name
          ``label_4``) and one physical surface per interface patch (tag = patch id, name
          ``interface_3_4``; ``interface_0_4`` is the outer boundary of label 4). Each physical
          group is its own elementary entity with the same tag.
``.inp``  Abaqus: the tets as C3D4 elements, one element set ``label_4`` per label.
``.xdmf`` XDMF 3 with the data inline as XML (one file, no HDF5 companion): one grid of tets with
          cell data ``label``, which FEniCS/dolfinx reads with ``XDMFFile.read_mesh`` and
          ``read_meshtags``.
``.npz``  our arrays (``points``, ``tets``, ``tet_labels``, ``faces``, ``face_patches``,
          ``vertex_dim``, and ``info`` as a JSON string); read back exactly.
========  ==============================================================================

Every file is written atomically: into a temporary file in the target's directory, renamed over
the target only once everything was written. A failure or an interruption (``KeyboardInterrupt``
included) removes the temporary files and leaves any existing output untouched.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from .result import Mesh
from .errors import MeshFormatError, MeshReadError
from .geometry import interface_faces, signed_volumes, vertex_dim

logger = logging.getLogger(__name__)

__all__ = [
    "FORMATS",
    "MeshFormatError",
    "MeshReadError",
    "mesh_format",
    "patch_table",
    "mesh_from_tets",
    "write_mesh",
    "read_mesh",
    "write_surfaces",
    "atomic_path",
    "staged_files",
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
MSH_VERSIONS = ("4.1", "2.2")
SURFACE_FORMATS = ("stl", "ply")
_NPZ_ARRAYS = ("points", "tets", "tet_labels", "faces", "face_patches", "vertex_dim")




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
# Atomic writes


class _Staging:
    """Temporary files beside their targets, renamed over them together on commit."""

    def __init__(self) -> None:
        self._staged: list[tuple[Path, Path]] = []

    def temp_for(self, target) -> Path:
        """Reserve a temporary file in ``target``'s directory; its name ends with target's name,
        so that writers choosing by extension (``.nii.gz`` too) see the right one."""
        target = Path(target)
        while True:
            tmp = target.with_name(f".imgmesh-tmp-{secrets.token_hex(4)}-{target.name}")
            try:
                # 0o666 so that the final file gets the usual permissions under the umask.
                os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            except FileExistsError:
                continue
            break
        self._staged.append((tmp, target))
        return tmp

    def commit(self) -> None:
        for tmp, target in self._staged:
            os.replace(tmp, target)
        self._staged.clear()

    def abort(self) -> None:
        for tmp, _ in self._staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        self._staged.clear()


@contextlib.contextmanager
def staged_files():
    """Context manager for writing several files at once, all or nothing.

    Yields an object whose ``temp_for(target)`` reserves a temporary path next to ``target``.
    On a normal exit every temporary file is renamed over its target; on any exception
    (``KeyboardInterrupt`` included) they are all removed and the targets are untouched.
    """
    staging = _Staging()
    try:
        yield staging
        staging.commit()
    except BaseException:
        staging.abort()
        raise


@contextlib.contextmanager
def atomic_path(target):
    """Context manager yielding a temporary path to write ``target`` into, atomically.

    Examples
    --------
    >>> with atomic_path("out.json") as tmp:            # doctest: +SKIP
    ...     tmp.write_text("{}")
    """
    with staged_files() as staging:
        yield staging.temp_for(target)


def _check_parent(path: Path) -> None:
    parent = path.parent
    if not parent.is_dir():
        raise FileNotFoundError(2, f"{os.fspath(path)!r}: directory {os.fspath(parent)!r} does not exist",
                                os.fspath(path))
    if path.is_dir():
        raise IsADirectoryError(21, f"{os.fspath(path)!r} is a directory", os.fspath(path))


# ---------------------------------------------------------------------------------------------
# Building meshes


def patch_table(face_patches) -> tuple[np.ndarray, np.ndarray]:
    """Number the interface patches.

    Parameters
    ----------
    face_patches : (F, 2) int array

    Returns
    -------
    pairs : (P, 2) int32 array
        The distinct label pairs, in lexicographic order.
    patch_ids : (F,) int32 array
        Patch id of each face, 1-based (the MEDIT reference and the Gmsh physical surface tag).
    """
    face_patches = np.asarray(face_patches, dtype=np.int32).reshape(-1, 2)
    if len(face_patches) == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.int32)
    pairs, inverse = np.unique(face_patches, axis=0, return_inverse=True)
    return pairs.astype(np.int32), (np.asarray(inverse).ravel() + 1).astype(np.int32)


def mesh_from_tets(points, tets, tet_labels, *, info: dict | None = None) -> Mesh:
    """A :class:`~imgmesh.Mesh` from points, tets and labels, deriving everything else.

    Negatively oriented tets are flipped (two vertices swapped); interface faces and patches come
    from :func:`imgmesh.geometry.interface_faces`, vertex dimensions from
    :func:`imgmesh.geometry.vertex_dim`.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array
    tet_labels : (M,) int array
    info : dict, optional
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tets = np.array(tets, dtype=np.int64).reshape(-1, 4)
    tet_labels = np.asarray(tet_labels).reshape(-1)
    if len(tet_labels) != len(tets):
        raise ValueError(f"tet_labels has {len(tet_labels)} entries for {len(tets)} tets")
    negative = signed_volumes(points, tets) < 0
    tets[negative] = tets[negative][:, [0, 1, 3, 2]]
    faces, patches = interface_faces(tets, tet_labels)
    return Mesh(points, tets, tet_labels, faces, patches, vertex_dim(tets, tet_labels, len(points)),
                info=dict(info or {}))


# ---------------------------------------------------------------------------------------------
# Writers


def _meshio_tets(mesh: Mesh, **extra):
    import meshio

    return meshio.Mesh(mesh.points, [("tetra", mesh.tets.astype(np.int64))], **extra)


def _write_vtk_like(mesh: Mesh, tmp: Path, fmt: str, binary: bool) -> None:
    out = _meshio_tets(mesh, cell_data={"label": [mesh.tet_labels.astype(np.int32)]})
    import meshio

    getattr(meshio, fmt).write(str(tmp), out, binary=binary)


def _write_medit(mesh: Mesh, tmp: Path) -> None:
    import meshio

    _, patch_ids = patch_table(mesh.face_patches)
    cells = [("tetra", mesh.tets.astype(np.int64))]
    refs = [mesh.tet_labels.astype(np.int32)]
    if len(mesh.faces):
        cells.append(("triangle", mesh.faces.astype(np.int64)))
        refs.append(patch_ids)
    meshio.medit.write(str(tmp), meshio.Mesh(mesh.points, cells, cell_data={"medit:ref": refs}))


def _gmsh_groups(mesh: Mesh):
    """Physical groups: one per label (dim 3, tag = label) and one per patch (dim 2, tag = id).

    Returns ``labels, pairs, patch_ids, blocks`` with ``blocks`` a list of
    ``(dim, tag, name, cells)``, volumes first.
    """
    labels = np.unique(mesh.tet_labels)
    pairs, patch_ids = patch_table(mesh.face_patches)
    blocks = [(3, int(lab), f"label_{lab}", mesh.tets[mesh.tet_labels == lab].astype(np.int64))
              for lab in labels]
    blocks += [(2, k, f"interface_{a}_{b}", mesh.faces[patch_ids == k].astype(np.int64))
               for k, (a, b) in enumerate(pairs, start=1)]
    return labels, pairs, patch_ids, blocks


def _write_gmsh22(mesh: Mesh, tmp: Path, binary: bool) -> None:
    import meshio

    _, _, _, blocks = _gmsh_groups(mesh)
    cells = [("tetra" if dim == 3 else "triangle", cells) for dim, _, _, cells in blocks]
    physical = [np.full(len(cells), tag, np.int32) for _, tag, _, cells in blocks]
    model = meshio.Mesh(
        mesh.points,
        cells,
        cell_data={"gmsh:physical": physical, "gmsh:geometrical": [p.copy() for p in physical]},
        field_data={name: np.array([tag, dim]) for dim, tag, name, _ in blocks},
    )
    meshio.gmsh.write(str(tmp), model, fmt_version="2.2", binary=binary)


def _write_gmsh41(mesh: Mesh, tmp: Path, binary: bool) -> None:
    """MSH 4.1 with one elementary entity per physical group.

    Written here rather than by meshio, whose 4.1 writer lists only the entities that some node is
    classified on, so that an entity all of whose nodes lie on other entities (a thin layer, a
    patch touching another everywhere) is missing and the file does not read back.
    """
    labels, pairs, patch_ids, blocks = _gmsh_groups(mesh)
    if not len(labels):
        raise ValueError("a Gmsh file needs at least one tet")
    # Each node is classified on one entity: the lowest-numbered patch it lies on, else the
    # volume of one of its tets; nodes in no tet go to the first volume.
    node_dim = np.full(mesh.n_points, 3, np.int64)
    node_tag = np.full(mesh.n_points, int(labels[0]), np.int64)
    node_tag[mesh.tets.ravel()] = np.repeat(mesh.tet_labels, 4)
    if len(mesh.faces):
        on_surface = np.full(mesh.n_points, np.iinfo(np.int64).max)
        np.minimum.at(on_surface, mesh.faces.ravel(), np.repeat(patch_ids, 3).astype(np.int64))
        hit = on_surface != np.iinfo(np.int64).max
        node_dim[hit], node_tag[hit] = 2, on_surface[hit]
    size_t, c_int, c_double = np.uint64, np.int32, np.float64

    def ints(values, dtype):
        values = np.asarray(values)
        return values.astype(dtype).tobytes() if binary else (" ".join(map(str, values.ravel().tolist())) + " ").encode()

    def floats(values):
        values = np.asarray(values, np.float64)
        return values.tobytes() if binary else (" ".join(repr(float(v)) for v in values.ravel()) + " ").encode()

    def end_line():
        return b"" if binary else b"\n"

    with open(tmp, "wb") as fh:
        fh.write(b"$MeshFormat\n")
        fh.write(f"4.1 {int(binary)} 8\n".encode())
        if binary:
            fh.write(np.array([1], c_int).tobytes() + b"\n")
        fh.write(b"$EndMeshFormat\n")
        fh.write(b"$PhysicalNames\n" + f"{len(blocks)}\n".encode())
        for dim, tag, name, _ in sorted(blocks, key=lambda blk: blk[:2]):
            fh.write(f'{dim} {tag} "{name}"\n'.encode())
        fh.write(b"$EndPhysicalNames\n")

        fh.write(b"$Entities\n")
        n_surfaces = len(pairs)
        fh.write(ints([0, 0, n_surfaces, len(labels)], size_t) + end_line())
        for dim, tag, _, cells in sorted(blocks, key=lambda blk: blk[:2]):
            xyz = mesh.points[np.unique(cells)]
            fh.write(ints([tag], c_int) + floats(np.concatenate([xyz.min(axis=0), xyz.max(axis=0)])))
            fh.write(ints([1], size_t) + ints([tag], c_int))
            if dim == 2:
                fh.write(ints([0], size_t))
            else:
                # Bounding surfaces, signed: + where the patch normal points out of this volume
                # (the volume is the larger label of the pair).
                bound = [k if b == tag else -k for k, (a, b) in enumerate(pairs, start=1) if tag in (a, b)]
                fh.write(ints([len(bound)], size_t) + (ints(bound, c_int) if bound else b""))
            fh.write(end_line())
        fh.write(b"$EndEntities\n")

        fh.write(b"$Nodes\n")
        entity_keys = np.unique(np.stack([node_dim, node_tag], axis=1), axis=0)
        fh.write(ints([len(entity_keys), mesh.n_points, 1, mesh.n_points], size_t) + end_line())
        for dim, tag in entity_keys:
            ids = np.flatnonzero((node_dim == dim) & (node_tag == tag))
            fh.write(ints([dim, tag, 0], c_int) + ints([len(ids)], size_t) + end_line())
            if binary:
                fh.write((ids + 1).astype(size_t).tobytes() + mesh.points[ids].astype(c_double).tobytes())
            else:
                np.savetxt(fh, ids + 1, fmt="%d")
                np.savetxt(fh, mesh.points[ids], fmt="%.17g")
        fh.write(b"\n$EndNodes\n" if binary else b"$EndNodes\n")

        fh.write(b"$Elements\n")
        total = sum(len(cells) for *_, cells in blocks)
        fh.write(ints([len(blocks), total, 1, total], size_t) + end_line())
        next_tag = 1
        for dim, tag, _, cells in blocks:
            element_type = 4 if dim == 3 else 2
            fh.write(ints([dim, tag, element_type], c_int) + ints([len(cells)], size_t) + end_line())
            rows = np.column_stack([np.arange(next_tag, next_tag + len(cells)), cells + 1])
            if binary:
                fh.write(rows.astype(size_t).tobytes())
            else:
                np.savetxt(fh, rows, fmt="%d")
            next_tag += len(cells)
        fh.write(b"\n$EndElements\n" if binary else b"$EndElements\n")


def _write_gmsh(mesh: Mesh, tmp: Path, version: str, binary: bool) -> None:
    if version == "4.1":
        _write_gmsh41(mesh, tmp, binary)
    else:
        _write_gmsh22(mesh, tmp, binary)


def _write_abaqus(mesh: Mesh, tmp: Path) -> None:
    cell_sets = {f"label_{lab}": [np.flatnonzero(mesh.tet_labels == lab)] for lab in np.unique(mesh.tet_labels)}
    import meshio

    meshio.abaqus.write(str(tmp), _meshio_tets(mesh, cell_sets=cell_sets))


def _xml_data_item(parent, array: np.ndarray, fmt: str) -> None:
    kind = "Float" if array.dtype.kind == "f" else "Int"
    item = ET.SubElement(parent, "DataItem", DataType=kind, Dimensions=" ".join(map(str, array.shape)),
                         Format="XML", Precision=str(array.dtype.itemsize))
    rows = array.reshape(len(array), -1)
    item.text = "\n" + "\n".join(" ".join(fmt % v for v in row) for row in rows.tolist()) + "\n"


def _write_xdmf(mesh: Mesh, tmp: Path) -> None:
    root = ET.Element("Xdmf", Version="3.0")
    grid = ET.SubElement(ET.SubElement(root, "Domain"), "Grid", Name="mesh", GridType="Uniform")
    topology = ET.SubElement(grid, "Topology", TopologyType="Tetrahedron",
                             NumberOfElements=str(mesh.n_tets), NodesPerElement="4")
    _xml_data_item(topology, mesh.tets.astype(np.int64), "%d")
    geometry = ET.SubElement(grid, "Geometry", GeometryType="XYZ")
    _xml_data_item(geometry, mesh.points, "%.17g")
    attribute = ET.SubElement(grid, "Attribute", Name="label", AttributeType="Scalar", Center="Cell")
    _xml_data_item(attribute, mesh.tet_labels.astype(np.int32), "%d")
    ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)


def _write_npz(mesh: Mesh, tmp: Path) -> None:
    arrays = {name: getattr(mesh, name) for name in _NPZ_ARRAYS}
    info = json.dumps(mesh.info, default=str)
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, info=np.array(info), **arrays)


def _check_gmsh_labels(mesh: Mesh, path: Path) -> None:
    if len(mesh.tet_labels) and mesh.tet_labels.min() <= 0:
        raise ValueError(f"{os.fspath(path)!r}: Gmsh physical tags must be positive, "
                         f"the mesh has tet label {int(mesh.tet_labels.min())}")


def write_mesh(
    mesh: Mesh,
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
        Unknown extension, ``msh_version`` or ``surface_format``, before anything is written.
    FileNotFoundError
        The target's directory does not exist.
    """
    path = Path(path)
    fmt = mesh_format(path)
    msh_version = str(msh_version)
    if msh_version not in MSH_VERSIONS:
        raise MeshFormatError(f"msh_version must be one of {', '.join(MSH_VERSIONS)}, got {msh_version!r}")
    if surface_format not in SURFACE_FORMATS:
        raise MeshFormatError(f"surface_format must be one of {', '.join(SURFACE_FORMATS)}, got {surface_format!r}")
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh must be an imgmesh.Mesh, got {type(mesh).__name__}")
    _check_parent(path)
    if fmt == "gmsh":
        _check_gmsh_labels(mesh, path)
    if surfaces_dir is not None:
        surfaces_dir = _prepare_directory(surfaces_dir)

    with staged_files() as staging:
        tmp = staging.temp_for(path)
        if fmt in ("vtu", "vtk"):
            _write_vtk_like(mesh, tmp, fmt, binary)
        elif fmt == "medit":
            _write_medit(mesh, tmp)
        elif fmt == "gmsh":
            _write_gmsh(mesh, tmp, msh_version, binary)
        elif fmt == "abaqus":
            _write_abaqus(mesh, tmp)
        elif fmt == "xdmf":
            _write_xdmf(mesh, tmp)
        else:
            _write_npz(mesh, tmp)
        if surfaces_dir is not None:
            _stage_surfaces(mesh, surfaces_dir, surface_format, staging)
    logger.info("wrote %s (%d points, %d tets)", path, mesh.n_points, mesh.n_tets)
    return path


def _prepare_directory(directory) -> Path:
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(20, f"{os.fspath(directory)!r} is not a directory", os.fspath(directory))
    if not directory.parent.is_dir():
        raise FileNotFoundError(2, f"{os.fspath(directory)!r}: directory {os.fspath(directory.parent)!r} "
                                   "does not exist", os.fspath(directory))
    directory.mkdir(exist_ok=True)
    return directory


def _stage_surfaces(mesh: Mesh, directory: Path, fmt: str, staging) -> list[Path]:
    import trimesh

    pairs, patch_ids = patch_table(mesh.face_patches)
    written = []
    for k, (a, b) in enumerate(pairs, start=1):
        faces = mesh.faces[patch_ids == k]
        used, local = np.unique(faces, return_inverse=True)
        surface = trimesh.Trimesh(vertices=mesh.points[used], faces=local.reshape(-1, 3), process=False)
        target = directory / f"interface_{a}_{b}.{fmt}"
        data = surface.export(file_type=fmt)
        tmp = staging.temp_for(target)
        tmp.write_bytes(data if isinstance(data, bytes) else data.encode())
        written.append(target)
    return written


def write_surfaces(mesh: Mesh, directory, *, format: str = "stl") -> list[Path]:
    """Write one triangle surface per interface patch, ``interface_A_B.stl`` (or ``.ply``).

    Each surface holds the patch's faces with the orientation of ``mesh.faces`` (for meshes from
    :func:`mesh_from_tets` and :func:`read_mesh`, that of :func:`imgmesh.geometry.interface_faces`:
    normals from ``A`` to ``B``, so into the tissue for ``A = 0``). The files are written by
    trimesh, all or nothing.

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
    if format not in SURFACE_FORMATS:
        raise MeshFormatError(f"format must be one of {', '.join(SURFACE_FORMATS)}, got {format!r}")
    directory = _prepare_directory(directory)
    with staged_files() as staging:
        written = _stage_surfaces(mesh, directory, format, staging)
    return written


# ---------------------------------------------------------------------------------------------
# Readers


def _read_xdmf_xml(path: Path):
    """Our own inline-XML XDMF (one uniform grid); None if the file uses another layout."""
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
    labels = None
    for attribute in grid.findall("Attribute"):
        if attribute.get("Center") == "Cell" and attribute.get("Name") in ("label", "medit:ref", "gmsh:physical"):
            labels = data(attribute)
            break
    return points, tets, labels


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


def read_mesh(path) -> Mesh:
    """Read a labelled tet mesh written by :func:`write_mesh` (or any file like it).

    ``.npz`` files come back exactly. Other formats are read with meshio (our inline XDMF with a
    small reader of its own, so that no HDF5 library is needed); labels come from the cell data
    ``label``, the MEDIT references, the Gmsh physical volumes (``label_N`` names give ``N``) or
    the Abaqus element sets ``label_N``; faces, patches and vertex dimensions are recomputed from
    the tets and labels (:func:`mesh_from_tets`).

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
    fmt = mesh_format(path)
    if not path.is_file():
        raise FileNotFoundError(2, f"{os.fspath(path)!r}: no such mesh file", os.fspath(path))
    if fmt == "npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in _NPZ_ARRAYS}
                info = json.loads(str(data["info"])) if "info" in data.files else {}
        except (KeyError, ValueError, OSError) as exc:
            raise MeshReadError(f"{os.fspath(path)!r}: not an imgmesh .npz mesh ({exc})") from exc
        return Mesh(**arrays, info=info)
    import meshio

    try:
        if fmt == "xdmf":
            parsed = _read_xdmf_xml(path)
            if parsed is not None and parsed[2] is not None:
                points, tets, labels = parsed
                return mesh_from_tets(points, tets, labels)
        # The format modules' own readers: meshio.read() prints and exits the process on failure.
        m = getattr(meshio, fmt).read(str(path))
    except (meshio.ReadError, ET.ParseError, ValueError, KeyError, IndexError, EOFError) as exc:
        raise MeshReadError(f"{os.fspath(path)!r}: cannot read as {fmt} ({exc})") from exc
    tets, labels = _labels_from_meshio(m, path, fmt)
    if m.points.ndim != 2 or m.points.shape[1] != 3:
        raise MeshReadError(f"{os.fspath(path)!r}: points are not 3D (shape {m.points.shape})")
    return mesh_from_tets(m.points, tets, labels)
