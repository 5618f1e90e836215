"""From a head label map to a tDCS field simulation: mesh, electrodes, P1 solve, |E| per tissue.

Run::

    python examples/head_tdcs.py                      # the 2 mm sample head, into head_tdcs/
    python examples/head_tdcs.py --out DIR --image LABELS.nii.gz --current 2
    python examples/head_tdcs.py --coarse --json      # coarse criteria, figures as JSON (the test)

Needs scikit-fem and matplotlib (``pip install -e ".[fem,report]"``). Writes into ``--out``:

- ``head_tdcs.vtu``: the mesh with the potential (V, point data) and per tet the tissue label,
  the conductivity (S/m), the field E (V/m) and its magnitude; open it in ParaView;
- ``head_tdcs_E.png``: |E| on the coronal slice through the two electrodes.

What it does, step by step (each step is a few lines below, to copy into your own script):

1. Read the label map (labels 1 scalp, 2 skull, 3 CSF, 4 grey matter, 5 white matter, see
   ``sample_volumes/README.md``) and mesh it with :func:`imgmesh.mesh`; tets keep their tissue
   label. Only the largest connected piece of the mesh is kept (the solve needs one piece).
2. Electrodes: the scalp's outer surface is the interface patch (0, 1) (``mesh.patch(0, 1)``).
   Two electrode centres are the scalp points seen from the brain's centre in the directions
   ``(-1, 0, 1)`` and ``(1, 0, 1)`` (left and right, above the ears, like C3 and C4); each
   electrode is the scalp faces whose centroid lies within ``--electrode-radius`` of its centre.
3. Conductivities (S/m): scalp 0.465, skull 0.01, CSF 1.654, grey matter 0.275, white matter
   0.126; one per tet by its label.
4. ``div(sigma grad u) = 0`` with P1 elements (scikit-fem), in SI units (the mesh in metres),
   insulating (zero-flux) elsewhere on the scalp. The electrodes are ideal conductors: the
   anode at a potential V and the cathode at 0 (Dirichlet), V chosen for the requested total
   current. The currents are the reactions of the Dirichlet rows, ``I = sum over the electrode's
   nodes of (K u)``: the current injected at the anode and the current extracted at the cathode
   must agree (charge conservation; the script prints both), and the potential must lie
   between the two electrode values everywhere (maximum principle).
5. ``E = -grad u`` per tet; the summary per tissue gives the volume-weighted median, 95th and
   99th percentile and the maximum of |E| (V/m).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import imgmesh  # noqa: E402
from oracles import LabeledImage  # noqa: E402

IMAGE = ROOT / "sample_volumes" / "mni_head_labels_2mm.nii.gz"
TISSUES = {1: "scalp", 2: "skull", 3: "CSF", 4: "grey matter", 5: "white matter"}
#: S/m
CONDUCTIVITY = {1: 0.465, 2: 0.01, 3: 1.654, 4: 0.275, 5: 0.126}
#: the example's default criteria (mm) and the coarse ones of --coarse
CRITERIA = {"facet_angle": 30.0, "facet_size": 4.0, "facet_distance": 1.0, "cell_radius_edge_ratio": 3.0,
            "cell_size": 6.0}
COARSE = {"facet_angle": 30.0, "facet_size": 8.0, "facet_distance": 2.0, "cell_radius_edge_ratio": 3.0,
          "cell_size": 10.0, "thin_structures": False}
DIRECTIONS = {"anode": (-1.0, 0.0, 1.0), "cathode": (1.0, 0.0, 1.0)}


def largest_piece(m: imgmesh.Mesh) -> imgmesh.Mesh:
    """The largest connected piece of a mesh (tets joined by shared vertices), unused points dropped."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = m.n_points
    rows = np.repeat(m.tets[:, 0], 3)
    cols = m.tets[:, 1:].ravel()
    _, comp = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    tet_comp = comp[m.tets[:, 0]]
    keep = tet_comp == np.bincount(tet_comp).argmax()
    used, tets = np.unique(m.tets[keep], return_inverse=True)
    return imgmesh.Mesh.from_tets(m.points[used], tets.reshape(-1, 4), m.tet_labels[keep], info=m.info)


def electrode_faces(m: imgmesh.Mesh, *, radius: float) -> dict:
    """Scalp faces of each electrode and its centre (mm), see the module docstring."""
    scalp = m.patch(0, 1)
    centroids = m.points[scalp].mean(axis=1)
    brain = np.isin(m.tet_labels, (4, 5))
    centre = m.points[m.tets[brain]].mean(axis=(0, 1))
    out = {}
    for name, direction in DIRECTIONS.items():
        d = np.asarray(direction) / np.linalg.norm(direction)
        v = centroids - centre
        dist = np.linalg.norm(v, axis=1)
        cosine = v @ d / dist
        # the outermost scalp face within 3 degrees of the direction
        near = np.flatnonzero(cosine > np.cos(np.radians(3.0)))
        point = centroids[near[np.argmax(dist[near])]]
        faces = scalp[np.linalg.norm(centroids - point, axis=1) <= radius]
        out[name] = {"centre": point, "faces": faces}
    return out


def solve_tdcs(m: imgmesh.Mesh, electrodes: dict, *, current: float) -> dict:
    """P1 solve with ideal electrodes; ``current`` in A. Returns the potential and the figures."""
    from scipy.sparse import diags
    from scipy.sparse.linalg import cg
    from skfem import Basis, BilinearForm, ElementTetP0, ElementTetP1, MeshTet, asm, condense
    from skfem.helpers import dot, grad

    points = m.points * 1e-3  # SI units: metres
    mesh = MeshTet(points.T.copy(), m.tets.T.astype(np.int64).copy())
    basis = Basis(mesh, ElementTetP1())
    sigma = np.array([CONDUCTIVITY[int(lab)] for lab in m.tet_labels])

    @BilinearForm
    def conduction(u, v, w):
        return w["sigma"] * dot(grad(u), grad(v))

    stiffness = asm(conduction, basis, sigma=basis.with_element(ElementTetP0()).interpolate(sigma)).tocsr()
    anode = np.unique(electrodes["anode"]["faces"])
    cathode = np.unique(electrodes["cathode"]["faces"])
    if np.intersect1d(anode, cathode).size:
        raise ValueError("the two electrodes touch; choose a smaller --electrode-radius")
    fixed = np.concatenate([anode, cathode])
    u = np.zeros(basis.N)
    u[anode] = 1.0  # 1 V first; the solution is linear in it and is scaled below
    t0 = time.perf_counter()
    A, b, x, interior = condense(stiffness, np.zeros(basis.N), x=u, D=fixed)
    # conjugate gradients, Jacobi-preconditioned, to a residual of 1e-10 of the right-hand side
    # (memory-light; a direct solve of the same system took about as long at 45k unknowns)
    solution, status = cg(A.tocsr(), b, rtol=1e-10, maxiter=20 * A.shape[0], M=diags(1.0 / A.diagonal()))
    if status != 0:
        raise RuntimeError(f"conjugate gradients did not converge ({status})")
    u[interior] = solution
    solve_seconds = time.perf_counter() - t0
    reaction = stiffness @ u
    scale = current / reaction[anode].sum()
    u *= scale
    reaction *= scale
    injected, extracted = float(reaction[anode].sum()), float(-reaction[cathode].sum())

    # E = -grad u, constant in each tet
    p = points[m.tets]
    jac = p[:, 1:] - p[:, :1]  # rows: the edge vectors from vertex 0; jac @ grad u = du
    du = u[m.tets[:, 1:]] - u[m.tets[:, :1]]
    field = -np.linalg.solve(jac, du[..., None])[..., 0]
    return {"potential": u, "field": field, "sigma": sigma, "injected": injected, "extracted": extracted,
            "anode_potential": float(u[anode[0]]), "cathode_potential": 0.0, "solve_seconds": solve_seconds,
            "dofs": int(basis.N), "anode_nodes": int(len(anode)), "cathode_nodes": int(len(cathode))}


def weighted_percentile(values, weights, q):
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, q / 100.0 * cumulative[-1])])


def field_summary(m: imgmesh.Mesh, field: np.ndarray) -> dict:
    """|E| per tissue: volume, volume-weighted median, 95th and 99th percentile, maximum (V/m)."""
    magnitude = np.linalg.norm(field, axis=1)
    volume = np.abs(imgmesh.metrics.signed_volumes(m.points, m.tets))
    out = {}
    for lab, name in TISSUES.items():
        sel = m.tet_labels == lab
        if not sel.any():
            continue
        e, w = magnitude[sel], volume[sel]
        out[name] = {"label": lab, "volume_mm3": float(w.sum()), "median": weighted_percentile(e, w, 50),
                     "p95": weighted_percentile(e, w, 95), "p99": weighted_percentile(e, w, 99),
                     "max": float(e.max())}
    return out


def plot_field(m: imgmesh.Mesh, field: np.ndarray, electrodes: dict, path: Path) -> Path:
    """|E| on the coronal plane through the electrode centres (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import LogNorm

    from imgmesh.report import tet_slice

    y = float(np.mean([e["centre"][1] for e in electrodes.values()]))
    polygons, ids = tet_slice(m.points, m.tets, axis=1, position=y)
    magnitude = np.linalg.norm(field, axis=1)[ids]
    fig, ax = plt.subplots(figsize=(7, 6))
    lo, hi = np.percentile(magnitude, [1, 99.9])
    collection = PolyCollection(polygons, array=magnitude, cmap="inferno", norm=LogNorm(max(lo, 1e-6), hi),
                                edgecolors="face", linewidths=0.3)
    ax.add_collection(collection)
    for name, e in electrodes.items():
        ax.plot(e["centre"][0], e["centre"][2], "o", ms=8, mfc="none", mec="cyan")
        ax.annotate(name, (e["centre"][0], e["centre"][2]), color="cyan", xytext=(0, 8),
                    textcoords="offset points", ha="center")
    ax.set_xlim(m.points[:, 0].min() - 5, m.points[:, 0].max() + 5)
    ax.set_ylim(m.points[:, 2].min() - 5, m.points[:, 2].max() + 15)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title(f"|E| (V/m) on the coronal plane y = {y:.0f} mm")
    fig.colorbar(collection, ax=ax, label="|E| (V/m)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_vtu(m: imgmesh.Mesh, result: dict, path: Path) -> Path:
    import meshio

    magnitude = np.linalg.norm(result["field"], axis=1)
    meshio.Mesh(m.points, [("tetra", m.tets.astype(np.int64))],
                point_data={"potential_V": result["potential"]},
                cell_data={"label": [m.tet_labels], "sigma_S_per_m": [result["sigma"]],
                           "E_V_per_m": [result["field"]], "E_magnitude_V_per_m": [magnitude]}).write(path)
    return path


def run(image_path=IMAGE, *, out=Path("head_tdcs"), criteria=CRITERIA, optimize=("perturb", "exude"),
        current_ma: float = 1.0, electrode_radius: float = 15.0, log=None) -> dict:
    """The whole example; returns the figures (JSON-friendly)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = {}
    t0 = time.perf_counter()
    image = LabeledImage.from_file(image_path)
    m = imgmesh.mesh(image, optimize=optimize, **criteria)
    seconds["mesh"] = time.perf_counter() - t0
    whole = m.n_tets
    m = largest_piece(m)
    if log:
        print(f"meshed {Path(image_path).name} in {seconds['mesh']:.1f} s: {m.n_points} vertices, {m.n_tets} tets "
              f"({whole - m.n_tets} tets outside the largest piece dropped)", file=log, flush=True)
    electrodes = electrode_faces(m, radius=electrode_radius)
    t0 = time.perf_counter()
    result = solve_tdcs(m, electrodes, current=current_ma * 1e-3)
    seconds["solve"] = time.perf_counter() - t0
    summary = field_summary(m, result["field"])
    t0 = time.perf_counter()
    png = plot_field(m, result["field"], electrodes, out / "head_tdcs_E.png")
    vtu = write_vtu(m, result, out / "head_tdcs.vtu")
    seconds["output"] = time.perf_counter() - t0
    u = result["potential"]
    areas = {}
    for name, e in electrodes.items():
        p = m.points[e["faces"]]
        areas[name] = float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())
    return {
        "image": str(image_path), "criteria": dict(criteria), "optimize": list(optimize),
        "vertices": m.n_points, "tets": m.n_tets, "dofs": result["dofs"],
        "electrodes": {name: {"centre_mm": e["centre"].tolist(), "faces": int(len(e["faces"])),
                              "area_mm2": areas[name]} for name, e in electrodes.items()},
        "current_mA": current_ma,
        "injected_mA": result["injected"] * 1e3, "extracted_mA": result["extracted"] * 1e3,
        "balance": abs(result["injected"] - result["extracted"]) / abs(result["injected"]),
        "anode_V": result["anode_potential"], "cathode_V": result["cathode_potential"],
        "potential_min_V": float(u.min()), "potential_max_V": float(u.max()),
        "field_by_tissue": summary, "seconds": seconds, "png": str(png), "vtu": str(vtu),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image", default=str(IMAGE), help="label map (default: the 2 mm sample head)")
    parser.add_argument("--out", default="head_tdcs", help="output folder (default ./head_tdcs)")
    parser.add_argument("--current", type=float, default=1.0, help="total current in mA (default 1)")
    parser.add_argument("--electrode-radius", type=float, default=15.0, help="electrode radius in mm (default 15)")
    parser.add_argument("--facet-size", type=float, default=CRITERIA["facet_size"])
    parser.add_argument("--facet-distance", type=float, default=CRITERIA["facet_distance"])
    parser.add_argument("--cell-size", type=float, default=CRITERIA["cell_size"])
    parser.add_argument("--optimize", default="perturb,exude", help="imgmesh optimizers, or 'none'")
    parser.add_argument("--coarse", action="store_true",
                        help=f"coarse criteria for a quick check ({COARSE}; at these sizes the "
                        "thin-structure sampling would refine the CSF and skull to about 2.5x the vertices) and no "
                        "optimizer")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    if args.coarse:
        criteria, optimize = dict(COARSE), ()
    else:
        criteria = {**CRITERIA, "facet_size": args.facet_size, "facet_distance": args.facet_distance,
                    "cell_size": args.cell_size}
        optimize = () if args.optimize == "none" else tuple(s.strip() for s in args.optimize.split(",") if s.strip())
    t0 = time.perf_counter()
    r = run(args.image, out=Path(args.out), criteria=criteria, optimize=optimize, current_ma=args.current,
            electrode_radius=args.electrode_radius, log=sys.stderr)
    r["seconds"]["total"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"mesh: {r['vertices']} vertices, {r['tets']} tets ({r['seconds']['mesh']:.1f} s); "
          f"P1 solve, {r['dofs']} unknowns ({r['seconds']['solve']:.1f} s)")
    for name, e in r["electrodes"].items():
        print(f"{name}: centre ({', '.join(f'{c:.1f}' for c in e['centre_mm'])}) mm, {e['faces']} scalp faces, "
              f"{e['area_mm2']:.0f} mm^2")
    print(f"current injected {r['injected_mA']:.6f} mA, extracted {r['extracted_mA']:.6f} mA "
          f"(relative difference {r['balance']:.1e})")
    print(f"electrode potentials: anode {r['anode_V']:.4f} V, cathode {r['cathode_V']:.4f} V; "
          f"potential range in the head {r['potential_min_V']:.4f} to {r['potential_max_V']:.4f} V")
    print(f"|E| per tissue (V/m, volume-weighted) for {r['current_mA']:g} mA:")
    print(f"  {'tissue':<13} {'volume cm^3':>11} {'median':>8} {'95%':>8} {'99%':>8} {'max':>8}")
    for name, s in r["field_by_tissue"].items():
        print(f"  {name:<13} {s['volume_mm3'] / 1000:11.1f} {s['median']:8.4f} {s['p95']:8.4f} "
              f"{s['p99']:8.4f} {s['max']:8.4f}")
    print(f"wrote {r['vtu']} and {r['png']}; {r['seconds']['total']:.1f} s in all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
