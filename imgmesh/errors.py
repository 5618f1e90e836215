"""Every exception type of imgmesh, in one place.

All but :class:`Interrupted` and :class:`UsageError` are ``ValueError`` / ``OSError`` subclasses, so existing ``except ValueError`` code keeps
working; each message names the offending argument and its value. The oracles' own errors
(:class:`oracles.base.OracleError`, :class:`oracles.base.ImageReadError`) are defined with the
oracle protocol, in the package that knows nothing of the mesher, and re-exported here, so that
``imgmesh.errors`` lists every error a meshing run can raise.

================================  ======================================================
:class:`CriteriaError`            a meshing criterion cannot be used (``imgmesh.mesh``)
:class:`MeshingError`             any other option or the request itself cannot be used
:class:`ManifestError`            a cohort manifest (``imgmesh batch``) cannot be used
:class:`MeshFormatError`          a mesh file extension or format option is not supported,
                                  or the format cannot hold the mesh (Gmsh: label <= 0)
:class:`MeshReadError`            a mesh file exists but cannot be read
:class:`NonManifoldSurfaceError`  Betti numbers asked of a non-manifold triangle surface
:class:`TriangulationError`       :meth:`imgmesh.delaunay.Triangulation.check` failed
:class:`UsageError`               a command-line mistake (exit code 2)
:class:`Interrupted`              the command line got SIGINT, SIGTERM, SIGHUP or hit its
                                  hard time limit (a ``KeyboardInterrupt``)
:class:`OracleError`              bad input to an oracle (from :mod:`oracles.base`)
:class:`ImageReadError`           a label file is missing, unreadable or truncated
================================  ======================================================
"""
from __future__ import annotations

from oracles.base import ImageReadError, OracleError

__all__ = [
    "CriteriaError",
    "ImageReadError",
    "Interrupted",
    "ManifestError",
    "MeshFormatError",
    "MeshReadError",
    "MeshingError",
    "NonManifoldSurfaceError",
    "OracleError",
    "TriangulationError",
    "UsageError",
]


class MeshingError(ValueError):
    """The meshing request cannot be carried out (names the offending argument)."""


class ManifestError(ValueError):
    """A cohort manifest (:func:`imgmesh.batch.run`) that cannot be used: a missing column, a
    bad value, a duplicate or escaping output; names the file, its line and the column."""


class CriteriaError(ValueError):
    """A meshing criterion has a value that cannot be used (names the criterion)."""


class MeshFormatError(ValueError):
    """A mesh file name whose extension (or a format option) is not supported, or a mesh that the
    format cannot hold (a Gmsh file needs positive labels)."""


class MeshReadError(OSError):
    """A mesh file that exists but cannot be read as a labelled tet mesh."""


class NonManifoldSurfaceError(ValueError):
    """A triangle surface with an edge in more than two triangles, where Betti numbers from the
    Euler characteristic are not determined."""


class TriangulationError(ValueError):
    """Raised by :meth:`imgmesh.delaunay.Triangulation.check` when the triangulation is invalid."""


class UsageError(Exception):
    """A command-line mistake: reported as one line, exit code 2."""


class Interrupted(KeyboardInterrupt):
    """A signal stopped the command line (raised by :class:`imgmesh.safety.SignalGuard`).

    A ``KeyboardInterrupt``, so that every cleanup written for Ctrl-C (the atomic writer's
    included) runs for SIGTERM too.

    Attributes
    ----------
    signum : int
    name : str
        ``"SIGINT"``, ``"SIGTERM"``, ``"SIGHUP"`` or ``"SIGALRM"`` (the hard time limit).
    """

    def __init__(self, signum: int, name: str):
        super().__init__(name)
        self.signum = int(signum)
        self.name = name
