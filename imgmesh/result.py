"""The mesher's result: plain arrays describing a labelled tetrahedral mesh.

:class:`Mesh` holds the arrays; files go through :mod:`imgmesh.io` (:meth:`Mesh.write`,
:meth:`Mesh.read`, :func:`read_mesh`, which :mod:`imgmesh` exports as ``imgmesh.read``), which
knows nothing of this module: its readers return arrays that :meth:`Mesh.read` wraps.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .arrays import unique
from .io import read_arrays, write_mesh
from .geometry import interface_faces, patch_table, signed_volumes, vertex_dim

__all__ = ["Mesh", "read_mesh"]

#: The cell data :meth:`Mesh.to_meshio` can attach.
MESHIO_CELL_DATA = ("label", "patch", "medit:ref")

# Values of Mesh.vertex_dim.
CORNER, JUNCTION, SURFACE, INTERIOR = 0, 1, 2, 3


@dataclass(eq=False)
class Mesh:
    """A labelled tetrahedral mesh.

    Attributes
    ----------
    points : (N, 3) float64 array
        Vertex coordinates in world units.
    tets : (M, 4) int32 array
        Vertex ids of each tetrahedron, positively oriented (``orient3d > 0``).
    tet_labels : (M,) int32 array
        Label of each tetrahedron, the original label values of the oracle.
    faces : (F, 3) int32 array
        Interface triangles: faces between tets of different labels, or between a labelled tet
        and the outside (label 0).
    face_patches : (F, 2) int32 array
        Ordered label pair ``(a, b)`` with ``a < b`` on the two sides of each face; each face's
        right-hand normal points from the side of label ``a`` to the side of label ``b`` (so
        faces against the outside, label 0, point into the tissue).
    vertex_dim : (N,) int8 array
        0 corner, 1 junction curve, 2 surface, 3 interior.
    info : dict
        Free-form run information (criteria, timings, counts).
    """

    points: np.ndarray
    tets: np.ndarray
    tet_labels: np.ndarray
    faces: np.ndarray
    face_patches: np.ndarray
    vertex_dim: np.ndarray
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float64).reshape(-1, 3)
        self.tets = np.ascontiguousarray(self.tets, dtype=np.int32).reshape(-1, 4)
        self.tet_labels = np.ascontiguousarray(self.tet_labels, dtype=np.int32).reshape(-1)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32).reshape(-1, 3)
        self.face_patches = np.ascontiguousarray(self.face_patches, dtype=np.int32).reshape(-1, 2)
        self.vertex_dim = np.ascontiguousarray(self.vertex_dim, dtype=np.int8).reshape(-1)
        if len(self.tet_labels) != len(self.tets):
            raise ValueError(f"tet_labels has {len(self.tet_labels)} entries for {len(self.tets)} tets")
        if len(self.face_patches) != len(self.faces):
            raise ValueError(f"face_patches has {len(self.face_patches)} rows for {len(self.faces)} faces")
        if len(self.vertex_dim) != len(self.points):
            raise ValueError(f"vertex_dim has {len(self.vertex_dim)} entries for {len(self.points)} points")

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_tets(self) -> int:
        return len(self.tets)

    def labels(self) -> np.ndarray:
        """The distinct tet labels, sorted."""
        return unique(self.tet_labels)

    def patch(self, a: int, b: int) -> np.ndarray:
        """Faces of the interface patch between labels ``a`` and ``b`` (in either order), (K, 3)."""
        lo, hi = min(a, b), max(a, b)
        sel = (self.face_patches[:, 0] == lo) & (self.face_patches[:, 1] == hi)
        return self.faces[sel]

    @classmethod
    def from_tets(cls, points, tets, tet_labels, *, info: dict | None = None) -> "Mesh":
        """A mesh from points, tets and labels, deriving everything else.

        Negatively oriented tets are flipped (two vertices swapped); interface faces and patches
        come from :func:`imgmesh.geometry.interface_faces`, vertex dimensions from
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
        return cls(points, tets, tet_labels, faces, patches, vertex_dim(tets, tet_labels, len(points)),
                   info=dict(info or {}))

    def write(self, path, **options):
        """Write the mesh to ``path``, the format chosen by its extension (atomically).

        See :func:`imgmesh.io.write_mesh` for the formats and options.
        """
        return write_mesh(self, path, **options)

    @classmethod
    def read(cls, path) -> "Mesh":
        """Read a mesh written by :meth:`write` (or any file like it).

        The file is read by :func:`imgmesh.io.read_arrays` (which names the errors raised).
        ``.npz`` files come back exactly; from the other formats come the points, tets and
        labels, with faces, patches and vertex dimensions recomputed (:meth:`from_tets`).
        """
        arrays = read_arrays(path)
        if "faces" in arrays:
            return cls(**arrays)
        return cls.from_tets(**arrays)

    def to_meshio(self, *, faces: bool = True, cell_data=MESHIO_CELL_DATA):
        """The mesh as a :class:`meshio.Mesh`: one tetra block and one triangle block.

        Parameters
        ----------
        faces : bool, default True
            Include the interface triangles (a second block, when there are any).
        cell_data : sequence of str
            Which of :data:`MESHIO_CELL_DATA` to attach, each with one array per block:

            - ``label``: the tet label; for triangles the larger label of the pair.
            - ``patch``: the ordered label pair as ``a * 65536 + b`` (0 for tets).
            - ``medit:ref``: the tet label; for triangles the patch id (1-based index of the
              patch in :func:`imgmesh.geometry.patch_table` order), the references of imgmesh's
              ``.mesh`` files, which meshio's MEDIT writer takes from this name.
        """
        import meshio

        unknown = sorted(set(cell_data) - set(MESHIO_CELL_DATA))
        if unknown:
            raise ValueError(f"cell_data: unknown name(s) {unknown}; use some of {list(MESHIO_CELL_DATA)}")
        cells = [("tetra", self.tets.astype(np.int64))]
        data = {"label": [self.tet_labels], "patch": [np.zeros(len(self.tets), np.int64)],
                "medit:ref": [self.tet_labels.copy()]}
        if faces and len(self.faces):
            cells.append(("triangle", self.faces.astype(np.int64)))
            data["label"].append(self.face_patches[:, 1].copy())
            data["patch"].append(self.face_patches[:, 0].astype(np.int64) * 65536 + self.face_patches[:, 1])
            data["medit:ref"].append(patch_table(self.face_patches)[1])
        return meshio.Mesh(self.points, cells, cell_data={name: data[name] for name in cell_data})


def read_mesh(path) -> Mesh:
    """Read a mesh file (``imgmesh.read``); see :meth:`Mesh.read`."""
    return Mesh.read(path)
