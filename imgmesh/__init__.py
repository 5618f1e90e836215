"""imgmesh: consistent multi-domain tetrahedral meshes from segmented volumes.

The one front door is :func:`imgmesh.mesh`; the domain is described by a labeling-function
oracle from the :mod:`oracles` package. ``imgmesh.quality(mesh, oracle=None)`` measures a
mesh (:mod:`imgmesh.metrics` holds that function and every figure it is made of), and every
exception type is in :mod:`imgmesh.errors`.
"""
from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger("imgmesh").addHandler(logging.NullHandler())

from .api import mesh  # noqa: E402
from .criteria import SizingImage  # noqa: E402
from .errors import CriteriaError, MeshFormatError, MeshingError  # noqa: E402
from .io import write_mesh  # noqa: E402
from .metrics import quality  # noqa: E402
from .result import Mesh, read_mesh as read  # noqa: E402

__all__ = [
    "CriteriaError",
    "Mesh",
    "MeshFormatError",
    "MeshingError",
    "SizingImage",
    "__version__",
    "mesh",
    "quality",
    "read",
    "write_mesh",
]
