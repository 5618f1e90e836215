"""Gmsh files (``.msh``): physical groups, MSH 2.2 through meshio, MSH 4.1 written here.

Both versions hold one physical volume per label (tag = label, name ``label_4``) and one
physical surface per interface patch (tag = patch id, the 1-based index of the patch in
:func:`imgmesh.geometry.patch_table` order; name ``interface_3_4``, and ``interface_0_4`` for
the outer boundary of label 4). Each physical group is its own elementary entity with the same
tag. Gmsh tags must be positive, so every tet label must be.

:func:`write_gmsh` is the writer :mod:`imgmesh.io` registers for ``.msh``; the files are read back
by :func:`imgmesh.io.read_arrays` (through meshio).
"""
from __future__ import annotations

import os

import numpy as np

from .arrays import unique
from .errors import MeshFormatError
from .geometry import patch_table

__all__ = ["MSH_VERSIONS", "check_msh_version", "write_gmsh"]

#: The MSH file versions written, the default first.
MSH_VERSIONS = ("4.1", "2.2")


def check_msh_version(msh_version) -> str:
    """``msh_version`` as one of :data:`MSH_VERSIONS` (``2.2`` may be given as a number).

    Raises
    ------
    MeshFormatError
        Any other version.
    """
    version = str(msh_version)
    if version not in MSH_VERSIONS:
        raise MeshFormatError(f"msh_version must be one of {', '.join(MSH_VERSIONS)}, got {msh_version!r}")
    return version


def _physical_groups(mesh, path):
    """Physical groups: one per label (dim 3, tag = label) and one per patch (dim 2, tag = id).

    Returns ``labels, pairs, patch_ids, blocks`` with ``blocks`` a list of
    ``(dim, tag, name, cells)``, volumes first. Raises :class:`MeshFormatError` for a label that is not a valid tag.
    """
    if len(mesh.tet_labels) and mesh.tet_labels.min() <= 0:
        raise MeshFormatError(f"{os.fspath(path)!r}: Gmsh physical tags must be positive, "
                              f"the mesh has tet label {int(mesh.tet_labels.min())}")
    labels = unique(mesh.tet_labels)
    pairs, patch_ids = patch_table(mesh.face_patches)
    blocks = [(3, int(lab), f"label_{lab}", mesh.tets[mesh.tet_labels == lab].astype(np.int64))
              for lab in labels]
    blocks += [(2, k, f"interface_{a}_{b}", mesh.faces[patch_ids == k].astype(np.int64))
               for k, (a, b) in enumerate(pairs, start=1)]
    return labels, pairs, patch_ids, blocks


def _write_msh22(mesh, path, binary: bool) -> None:
    """MSH 2.2, written by meshio from one cell block per physical group (which it does right)."""
    import meshio

    *_, blocks = _physical_groups(mesh, path)
    cells = [("tetra" if dim == 3 else "triangle", cells) for dim, _, _, cells in blocks]
    physical = [np.full(len(cells), tag, np.int32) for _, tag, _, cells in blocks]
    model = meshio.Mesh(
        mesh.points,
        cells,
        cell_data={"gmsh:physical": physical, "gmsh:geometrical": [p.copy() for p in physical]},
        field_data={name: np.array([tag, dim]) for dim, tag, name, _ in blocks},
    )
    meshio.gmsh.write(str(path), model, fmt_version="2.2", binary=binary)


def _write_msh41(mesh, path, binary: bool) -> None:
    """MSH 4.1 with one elementary entity per physical group.

    Written here rather than by meshio, whose 4.1 writer lists only the entities that some node
    is classified on (and with empty bounding boxes), so that an entity all of whose nodes lie
    on other entities (a thin layer, a patch touching another everywhere) is missing and the
    file does not read back.
    """
    labels, pairs, patch_ids, blocks = _physical_groups(mesh, path)
    if not len(labels):
        raise MeshFormatError(f"{os.fspath(path)!r}: a Gmsh file needs at least one tet")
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

    with open(path, "wb") as fh:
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
            xyz = mesh.points[unique(cells)]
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


def write_gmsh(mesh, path, *, msh_version: str = "4.1", binary: bool = True) -> None:
    """Write a ``.msh`` file with the physical groups of the module notes.

    Parameters
    ----------
    mesh : imgmesh.Mesh
    path : str or path-like
        Written directly (:func:`imgmesh.io.write_mesh` makes it atomic).
    msh_version : {"4.1", "2.2"}
        One of :data:`MSH_VERSIONS`: 4.1 is written here, 2.2 by meshio.
    binary : bool
        Binary rather than ASCII data.

    Raises
    ------
    MeshFormatError
        An unknown version, or a tet label that is not positive.
    """
    writer = _write_msh41 if check_msh_version(msh_version) == "4.1" else _write_msh22
    writer(mesh, path, bool(binary))
