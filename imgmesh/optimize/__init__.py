"""Optimizers: passes over a labelled complex after refinement (DESIGN.md, "Passes over the complex").

Each optimizer is ``f(complex_, *, time_limit=None, progress=None, ...) -> report`` and leaves
a valid :class:`imgmesh.complex.LabelledComplex`: every label's volume, every component and
every interface check are kept. :data:`OPTIMIZERS` maps the names accepted by
``imgmesh.mesh(optimize=...)`` and ``imgmesh mesh --optimize`` to them; they run in the order
asked.

- ``"perturb"``: sliver perturbation (:func:`perturb`, module
  :mod:`imgmesh.optimize.perturbation`), which moves interior vertices and interface vertices
  along their interface and keeps every patch's topology.
- ``"exude"``: sliver exudation (:func:`exude`, module :mod:`imgmesh.optimize.exudation`), which
  changes vertex weights only and keeps every label's region exactly the same polyhedron.

- ``"odt"``: ODT smoothing of the interior vertices (:func:`odt`, module
  :mod:`imgmesh.optimize.smoothing`), on request, before perturbation.

Lloyd smoothing is planned. Shared kernels are in ``_kernels``.
"""
from __future__ import annotations

from .exudation import exude
from .insertion import insert
from .perturbation import perturb
from .smoothing import odt

__all__ = ["DEFAULT", "OPTIMIZERS", "exude", "insert", "odt", "perturb"]

#: Optimizer name -> pass.
OPTIMIZERS = {"perturb": perturb, "exude": exude, "odt": odt, "insert": insert}
#: What ``imgmesh.mesh`` and ``imgmesh mesh`` run after refinement unless told otherwise:
#: perturbation moves vertices (interface vertices along their interface) out of slivers, then
#: exudation removes most of what is left with vertex weights (CGAL Mesh_3's default order).
DEFAULT = ("perturb", "exude")
