"""The mesher's result: plain arrays describing a labelled tetrahedral mesh."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Mesh"]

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
        return np.unique(self.tet_labels)

    def patch(self, a: int, b: int) -> np.ndarray:
        """Faces of the interface patch between labels ``a`` and ``b`` (in either order), (K, 3)."""
        lo, hi = min(a, b), max(a, b)
        sel = (self.face_patches[:, 0] == lo) & (self.face_patches[:, 1] == hi)
        return self.faces[sel]

    def write(self, path, **options):
        """Write the mesh to ``path``, the format chosen by its extension (atomically).

        See :func:`imgmesh.io.write_mesh` for the formats and options.
        """
        from .io import write_mesh

        return write_mesh(self, path, **options)

    @classmethod
    def read(cls, path) -> "Mesh":
        """Read a mesh written by :meth:`write` (see :func:`imgmesh.io.read_mesh`)."""
        from .io import read_mesh

        return read_mesh(path)

    def to_meshio(self):
        """The mesh as a :class:`meshio.Mesh`: one tetra block and one triangle block.

        Cell data ``label`` holds the tet label (and, for triangles, the larger label of the pair),
        ``patch`` the ordered label pair as ``a * 65536 + b`` (0 for tets), and ``medit:ref``
        the label, so that MEDIT writers keep the references.
        """
        import meshio

        cells = [("tetra", self.tets.astype(np.int64))]
        label = [self.tet_labels]
        patch = [np.zeros(len(self.tets), np.int64)]
        if len(self.faces):
            cells.append(("triangle", self.faces.astype(np.int64)))
            label.append(self.face_patches[:, 1].astype(np.int32))
            patch.append(self.face_patches[:, 0].astype(np.int64) * 65536 + self.face_patches[:, 1])
        return meshio.Mesh(
            self.points,
            cells,
            cell_data={"label": label, "patch": patch, "medit:ref": [lab.copy() for lab in label]},
        )
