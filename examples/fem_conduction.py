"""FEM validation: steady current conduction in the nested-sphere phantom, against the exact solution.

Run::

    python examples/fem_conduction.py            # three mesh sizes, then the convergence rates
    python examples/fem_conduction.py --quick    # the two coarsest sizes
    python examples/fem_conduction.py --json     # the figures as JSON (what the test reads)

Needs scikit-fem (``pip install -e ".[fem]"``).

The problem
-----------
The phantom :func:`oracles.phantoms.nested_spheres` has three concentric labels: a ball
``r < R1`` (label 1), the shells ``R1 < r < R2`` (label 2) and ``R2 < r < R3`` (label 3), with
``R1, R2, R3 = 10, 20, 30`` mm. Each label has its own constant conductivity ``sigma_i``
(defaults 1.0, 0.1 and 0.5 S/m: a resistive middle shell, like a skull). We solve

    div(sigma grad u) = 0   in the ball r < R3,        u = E0 z   on the sphere r = R3,

i.e. the outer sphere held at the potential of a uniform field ``-E0 e_z``.

The exact solution
------------------
In spherical coordinates the solution of the Laplace equation in each layer that has the
boundary data's ``cos(theta)`` dependence is

    u_i = (A_i r + B_i / r^2) cos(theta) = (A_i + B_i / r^3) z,

(the ``l = 1`` solid harmonics ``r cos(theta)`` and ``cos(theta) / r^2``); ``B_1 = 0`` so that
``u_1`` is regular at the centre. The five unknowns ``A1, A2, B2, A3, B3`` follow from five
linear conditions: continuity of the potential and of the normal current density
``sigma du/dr`` at ``r = R1`` and ``r = R2``,

    A_i R + B_i / R^2        = A_{i+1} R + B_{i+1} / R^2,
    sigma_i (A_i - 2 B_i / R^3) = sigma_{i+1} (A_{i+1} - 2 B_{i+1} / R^3),

and the boundary condition ``A3 R3 + B3 / R3^2 = E0 R3``. Each ``u_i`` is smooth (analytic away
from ``r = 0``, and ``u_1`` everywhere), so it extends smoothly a little beyond its layer, and
its gradient is

    grad u_i = (A_i + B_i / r^3) e_z - 3 B_i z x / r^5.

The discretisation
------------------
``imgmesh.mesh`` meshes the phantom's implicit oracle (not an image): interface vertices are
placed on the true spheres by the oracle's bisection (within its tolerance: 4e-4 mm here,
measured and printed as "off sphere"), so the interfaces and the outer boundary are polyhedra
inscribed in the spheres. P1 (continuous piecewise-linear) elements of scikit-fem, the conductivity of
each tet its label's ``sigma``, Dirichlet values ``u_3`` at the outer boundary vertices (exact
nodal values: the vertices lie on the sphere). The errors are integrated tet by tet against
the exact solution of the tet's own label (degree-4 quadrature), so that the polyhedral
interfaces count as what they are, a geometric error of order ``h^2`` in position:

    L2 error      ||u - u_h||                            over the mesh,
    energy error  (integral of sigma |grad(u - u_h)|^2)^(1/2),

both also relative to the same norms of ``u``. Each mesh size ``h`` sets facet_size and
cell_size (``facet_distance = h^2 / 40``, facet_angle 30); the rates are fitted against the mean
edge length of each mesh. P1 theory for a smooth solution: order 2 in L2 and 1 in energy; the
inscribed polyhedral interfaces change the coefficient in a layer of width ``O(h^2)``, which
costs ``O(h)`` in energy and ``O(h^2)`` in L2, the same orders.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import imgmesh  # noqa: E402
from oracles import phantoms  # noqa: E402

RADII = (10.0, 20.0, 30.0)
SIGMA = (1.0, 0.1, 0.5)
E0 = 1.0
#: mesh sizes (mm): facet_size = cell_size = h; --quick runs the first two
SIZES = (4.0, 2.8, 2.0)


def layered_sphere_coefficients(radii=RADII, sigma=SIGMA, e0=E0) -> np.ndarray:
    """``(A_i, B_i)`` of ``u_i = (A_i + B_i / r^3) z`` in each layer, shape (3, 2).

    Solves the five interface and boundary conditions of the module docstring.
    """
    r1, r2, r3 = radii
    s1, s2, s3 = sigma
    # unknowns: A1, A2, B2, A3, B3
    m = np.array([
        [r1, -r1, -r1**-2, 0.0, 0.0],                      # u continuous at R1
        [s1, -s2, 2 * s2 * r1**-3, 0.0, 0.0],              # sigma du/dr continuous at R1
        [0.0, r2, r2**-2, -r2, -r2**-2],                   # u continuous at R2
        [0.0, s2, -2 * s2 * r2**-3, -s3, 2 * s3 * r2**-3],  # sigma du/dr continuous at R2
        [0.0, 0.0, 0.0, r3, r3**-2],                       # u = E0 z on R3
    ])
    rhs = np.array([0.0, 0.0, 0.0, 0.0, e0 * r3])
    a1, a2, b2, a3, b3 = np.linalg.solve(m, rhs)
    return np.array([[a1, 0.0], [a2, b2], [a3, b3]])


def exact_potential(x, a, b):
    """``u = (a + b / r^3) z`` at points ``x`` of shape (3, ...)."""
    r = np.sqrt(np.sum(x * x, axis=0))
    return (a + b / r**3) * x[2]


def exact_gradient(x, a, b):
    """``grad u = (a + b / r^3) e_z - 3 b z x / r^5``, shape (3, ...)."""
    r = np.sqrt(np.sum(x * x, axis=0))
    g = -3.0 * b * x[2] * x / r**5
    g[2] += a + b / r**3
    return g


def mesh_phantom(h: float, *, radii=RADII):
    """The phantom and an imgmesh mesh of it at size ``h`` (facet_size = cell_size = h)."""
    ph = phantoms.nested_spheres(radii=radii)
    m = imgmesh.mesh(ph, facet_angle=30.0, facet_size=h, facet_distance=h * h / 40.0, cell_size=h,
                     cell_radius_edge_ratio=3.0)
    return ph, m


def solve(m, *, radii=RADII, sigma=SIGMA, e0=E0) -> dict:
    """P1 solution on the imgmesh mesh ``m`` and its errors against the exact solution."""
    from skfem import Basis, BilinearForm, ElementTetP0, ElementTetP1, Functional, MeshTet, asm, condense, solve
    from skfem.helpers import dot, grad

    used, tets = np.unique(m.tets, return_inverse=True)
    points = m.points[used]
    tets = tets.reshape(-1, 4)
    labels = m.tet_labels
    mesh = MeshTet(points.T.copy(), tets.T.astype(np.int64).copy())
    basis = Basis(mesh, ElementTetP1())
    conductivity = np.asarray(sigma, dtype=np.float64)[labels - 1]
    sigma0 = basis.with_element(ElementTetP0()).interpolate(conductivity)

    @BilinearForm
    def conduction(u, v, w):
        return w["sigma"] * dot(grad(u), grad(v))

    stiffness = asm(conduction, basis, sigma=sigma0)
    coef = layered_sphere_coefficients(radii, sigma, e0)
    boundary = mesh.boundary_nodes()
    u = np.zeros(basis.N)
    u[boundary] = exact_potential(points[boundary].T, *coef[2])
    t0 = time.perf_counter()
    u = solve(*condense(stiffness, np.zeros(basis.N), x=u, D=boundary))
    solve_seconds = time.perf_counter() - t0

    err2 = {"l2": 0.0, "energy": 0.0}
    norm2 = {"l2": 0.0, "energy": 0.0}
    for k in range(3):
        elements = np.nonzero(labels == k + 1)[0]
        if not len(elements):
            continue
        sub = Basis(mesh, ElementTetP1(), elements=elements, intorder=4)
        uh = sub.interpolate(u)
        a, b = coef[k]
        s = sigma[k]
        err2["l2"] += Functional(lambda w: (exact_potential(w.x, a, b) - w["uh"]) ** 2).assemble(sub, uh=uh)
        err2["energy"] += Functional(
            lambda w: s * np.sum((exact_gradient(w.x, a, b) - w["uh"].grad) ** 2, axis=0)).assemble(sub, uh=uh)
        norm2["l2"] += Functional(lambda w: exact_potential(w.x, a, b) ** 2).assemble(sub)
        norm2["energy"] += Functional(lambda w: s * np.sum(exact_gradient(w.x, a, b) ** 2, axis=0)).assemble(sub)

    edges = np.sort(tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2), axis=1)
    edges = np.unique(edges, axis=0)
    h_mean = float(np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1).mean())
    r = np.linalg.norm(m.points, axis=1)
    off_sphere = max(float(np.abs(r[np.unique(m.patch(*pair))] - radius).max())
                     for pair, radius in zip(((1, 2), (2, 3), (0, 3)), radii))
    return {
        "vertices": int(len(points)), "tets": int(len(tets)), "h_mean_edge": h_mean,
        "interface_vertex_off_sphere": off_sphere,
        "l2_error": math.sqrt(err2["l2"]), "energy_error": math.sqrt(err2["energy"]),
        "l2_relative": math.sqrt(err2["l2"] / norm2["l2"]),
        "energy_relative": math.sqrt(err2["energy"] / norm2["energy"]),
        "solve_seconds": solve_seconds,
    }


def rates(rows: list[dict]) -> list[dict]:
    """Observed orders between successive meshes: ``log(e_k-1 / e_k) / log(h_k-1 / h_k)``."""
    out = []
    for prev, cur in zip(rows, rows[1:]):
        dh = math.log(prev["h_mean_edge"] / cur["h_mean_edge"])
        out.append({"l2": math.log(prev["l2_error"] / cur["l2_error"]) / dh,
                    "energy": math.log(prev["energy_error"] / cur["energy_error"]) / dh})
    return out


def run(sizes=SIZES, *, log=None) -> dict:
    """Mesh, solve and measure at each size; returns ``{"rows": [...], "rates": [...]}``."""
    rows = []
    for h in sizes:
        t0 = time.perf_counter()
        _, m = mesh_phantom(h)
        mesh_seconds = time.perf_counter() - t0
        row = {"size": float(h), "mesh_seconds": mesh_seconds, **solve(m)}
        rows.append(row)
        if log is not None:
            print(f"h = {h:g}: {row['vertices']} vertices, {row['tets']} tets, meshed in {mesh_seconds:.1f} s, "
                  f"solved in {row['solve_seconds']:.1f} s", file=log, flush=True)
    return {"radii": list(RADII), "sigma": list(SIGMA), "e0": E0,
            "coefficients": layered_sphere_coefficients().tolist(), "rows": rows, "rates": rates(rows)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"the two coarsest sizes only ({SIZES[0]:g}, {SIZES[1]:g})")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    sizes = SIZES[:2] if args.quick else SIZES
    result = run(sizes, log=sys.stderr)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"nested spheres R = {RADII}, sigma = {SIGMA}, u = {E0:g} z on r = {RADII[2]:g}")
    print(f"{'h':>5} {'vertices':>9} {'tets':>8} {'mean edge':>10} {'off sphere':>10} "
          f"{'L2 error':>10} {'(rel)':>9} {'energy err':>10} {'(rel)':>9}")
    for r in result["rows"]:
        print(f"{r['size']:5.2f} {r['vertices']:9d} {r['tets']:8d} {r['h_mean_edge']:10.3f} "
              f"{r['interface_vertex_off_sphere']:10.1e} {r['l2_error']:10.3e} {r['l2_relative']:9.2e} "
              f"{r['energy_error']:10.3e} {r['energy_relative']:9.2e}")
    print("convergence rates (against the mean edge length):")
    for (a, b), rate in zip(zip(result["rows"], result["rows"][1:]), result["rates"]):
        print(f"  h {a['size']:g} -> {b['size']:g}: L2 {rate['l2']:.2f}, energy {rate['energy']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
