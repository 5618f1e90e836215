"""imgmesh and every installable peer mesher, side by side, on phantoms and the sample heads.

Usage::

    python benchmarks/compare.py --quick --peer-python /tmp/peers/bin/python     # under 5 minutes
    python benchmarks/compare.py --peer-python /tmp/peers/bin/python             # every case
    python benchmarks/compare.py --case spheres,head2mm --peers imgmesh,CGAL --out DIR

Peers (never dependencies of imgmesh; install them in their own virtual environment, see
``benchmarks/README.md``, and pass its interpreter as ``--peer-python``, or set
``$IMGMESH_PEER_PYTHON``):

- ``CGAL``: CGAL Mesh_3 through ``pygalmesh.generate_from_array`` on the label image, the
  same criteria under the same names, its default ``perturb=True, exude=True``, ``seed=0``;
- ``TetGen``: the ``tetgen`` package on per-label marching-cubes surfaces (scikit-image,
  ``marching_cubes`` of each label's indicator at level 0.5, at voxel resolution; the surfaces
  of all labels merged into one triangle set, shared vertices and triangles once) with one region
  seed per 6-connected component of each label (its voxel farthest from the component's border)
  and region attributes (``-pqAa``);
- ``fTetWild``: ``pytetwild.tetrahedralize`` on the same merged surface, its background mesh
  kept (``disable_filtering=True``: fTetWild meshes one domain, and its winding-number filter
  drops whole labels of nested input), each tet labelled by the image's voxel at its centroid
  and the tets in background voxels dropped;
- ``gmsh``: listed as skipped: gmsh meshes volumes bounded by surface loops, and a label map's
  per-label surfaces (hundreds of components, interfaces shared by two labels) would need their
  volume topology built by hand, which is not done here.

imgmesh runs ``imgmesh.mesh`` on the image with its default pipeline (perturbation and exudation),
in this interpreter's environment, after an untimed warm-up call on a small image (so the time
excludes loading the numba kernels from the on-disk cache).

Matched criteria. Each case gives CGAL's criteria (facet_angle, facet_size, facet_distance,
cell_radius_edge_ratio, cell_size, in mm); imgmesh and CGAL take them as they are. TetGen keeps
its input surface (the marching-cubes surface at voxel resolution, so facet_size, facet_angle and
facet_distance have no counterpart) and refines its volume with the radius-edge bound
``minratio = cell_radius_edge_ratio`` and the volume bound ``maxvolume`` of a regular tet of
circumradius cell_size (``8 sqrt(3) / 27 * cell_size^3``). fTetWild gets the ideal edge length
of that tet (``edge_length_abs = 4 / sqrt(6) * cell_size``) and an envelope of
``epsilon = facet_distance / bounding-box diagonal`` (its largest distance from the input
surface, as facet_distance is ours). Every peer runs with its own default optimization.

Every mesh is measured by the same code, here: the peer's points, tets and labels become an
:class:`imgmesh.Mesh` (``Mesh.from_tets``) measured by :func:`imgmesh.quality` with the label
image as oracle (vertices, tets, dihedral angles, per-label volumes against the voxel volumes,
non-manifold interface patch edges, image components of >= 8 voxels that no tet of their label
reaches), plus, for the phantoms, the per-label volume against the exact volume and the
Hausdorff distance between the mesh's interfaces and the phantom's true surfaces: the larger of
(a) the exact distance from points on the mesh's interface triangles (vertices, centroids and
random points) to the true interfaces and (b) the distance from area-uniform samples of each true
interface to the nearest of those points on the mesh patch of the same label pair (an upper
bound, within the sampling density). Time is wall clock of the meshing (for TetGen and fTetWild
including the marching cubes), peak memory the worker subprocess's peak resident set
(``VmHWM``; ``ru_maxrss`` would include the driver's memory, which Linux carries into the child).

Output: a markdown table on stdout (and in ``--out``/compare.md), a PNG chart
(``--out``/compare.png) and, with ``--json``, the figures as JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# benchmarks/oracles.py would shadow the oracles package: keep this directory off the path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

_HEAD = {"facet_angle": 30.0, "cell_radius_edge_ratio": 3.0}
CASES = {
    "spheres": {"phantom": "nested_spheres", "spacing": 1.0,
                "criteria": {**_HEAD, "facet_size": 3.0, "facet_distance": 0.5, "cell_size": 3.0}},
    "junction": {"phantom": "three_junction", "spacing": 1.0,
                 "criteria": {**_HEAD, "facet_size": 3.0, "facet_distance": 0.5, "cell_size": 3.0}},
    "head2mm": {"image": "sample_volumes/mni_head_labels_2mm.nii.gz",
                "criteria": {**_HEAD, "facet_size": 4.0, "facet_distance": 1.0, "cell_size": 4.0}},
    "head1mm": {"image": "sample_volumes/mni_head_labels_1mm.nii.gz",
                "criteria": {**_HEAD, "facet_size": 2.0, "facet_distance": 0.5, "cell_size": 3.0}},
}
QUICK_CASES = ("spheres", "junction")
PEERS = ("imgmesh", "CGAL", "TetGen", "fTetWild", "gmsh")
#: what each peer worker must import
PEER_MODULES = {"CGAL": "pygalmesh", "TetGen": "tetgen", "fTetWild": "pytetwild"}
NOT_RUN = {"gmsh": "gmsh meshes volumes bounded by surface loops; building the volume topology of a label "
                   "map's per-label surfaces (shared interfaces, many components) by hand is not done here"}


# ---------------------------------------------------------------------------------------------
# Workers: each runs in its own subprocess, writes points/tets/labels (world mm) to an .npz and
# prints one JSON line. The peers' workers use only numpy, scipy, nibabel, scikit-image and the peer.


def _peak_rss_mb() -> float:
    """Peak resident memory of this process (MB): ``VmHWM`` of ``/proc/self/status``.

    Not ``ru_maxrss``: Linux keeps it across ``fork`` and ``execve``, so a worker would report at
    least the driver's memory at the time it was started.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def _read_image(path):
    import nibabel as nib

    img = nib.load(path)
    return np.asarray(img.dataobj).astype(np.int32), np.asarray(img.affine, dtype=np.float64)


def _to_world(ijk, affine):
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def _voxel_labels(points, array, affine):
    """The label of the voxel containing each world point (0 outside the image)."""
    ijk = np.rint((points - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.array(array.shape)), axis=1)
    out = np.zeros(len(points), np.int32)
    out[inside] = array[tuple(ijk[inside].T)]
    return out


def label_surfaces(array, affine):
    """Per-label closed marching-cubes surfaces (scikit-image), outward, in world coordinates.

    Returns a list of ``(label, vertices (n, 3), faces (m, 3))``.
    """
    from skimage.measure import marching_cubes

    out = []
    for value in np.unique(array):
        if value == 0:
            continue
        indicator = np.pad(array == value, 1).astype(np.float32)
        verts, faces, _, _ = marching_cubes(indicator, 0.5, allow_degenerate=False)
        verts = _to_world(verts - 1.0, affine)
        a, b, c = (verts[faces[:, k]] for k in range(3))
        if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:  # orient outward (positive volume)
            faces = faces[:, ::-1]
        out.append((int(value), verts, faces.astype(np.int64)))
    return out


def merged_surface(surfaces):
    """One triangle set from per-label surfaces: coincident vertices merged, each triangle once."""
    verts = np.concatenate([v for _, v, _ in surfaces])
    offsets = np.cumsum([0] + [len(v) for _, v, _ in surfaces])
    faces = np.concatenate([f + o for (_, _, f), o in zip(surfaces, offsets)])
    _, first, inverse = np.unique(np.round(verts, 6), axis=0, return_index=True, return_inverse=True)
    verts, faces = verts[first], inverse.ravel()[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[keep]
    _, unique = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    return verts, faces[np.sort(unique)]


def region_seeds(array, affine):
    """One interior point per 6-connected component of each label: the voxel farthest from its border."""
    from scipy import ndimage as ndi

    seeds = []
    for value in np.unique(array):
        if value == 0:
            continue
        comp, n = ndi.label(array == value)
        depth = ndi.distance_transform_edt(comp > 0)
        for k, sl in enumerate(ndi.find_objects(comp), start=1):
            local = np.where(comp[sl] == k, depth[sl], -1.0)
            ijk = np.array(np.unravel_index(np.argmax(local), local.shape)) + [s.start for s in sl]
            seeds.append((int(value), _to_world(ijk.astype(np.float64), affine)))
    return seeds


def worker_imgmesh(image_path, criteria):
    import imgmesh
    from oracles import LabeledImage, phantoms
    from oracles.io import read_labels

    array, affine = read_labels(image_path)
    warm = phantoms.nested_spheres(radii=(4.0, 8.0, 12.0)).rasterize(2.0)  # loads the numba kernels, untimed
    imgmesh.mesh(LabeledImage(warm.array.astype(array.dtype), warm.affine), facet_size=4.0, facet_distance=1.0,
                 cell_size=4.0)
    t0 = time.perf_counter()
    mesh = imgmesh.mesh(LabeledImage(array, affine), **criteria)
    seconds = time.perf_counter() - t0
    return mesh.points, mesh.tets, mesh.tet_labels, {"seconds": seconds, "version": getattr(imgmesh, "__version__", "")}


def worker_cgal(image_path, criteria):
    import pygalmesh

    array, affine = _read_image(image_path)
    values = np.unique(array)
    values = values[values != 0]
    vol = np.zeros(array.shape, np.uint8)
    for k, v in enumerate(values, start=1):
        vol[array == v] = k
    spacing = tuple(float(s) for s in np.linalg.norm(affine[:3, :3], axis=0))
    t0 = time.perf_counter()
    mesh = pygalmesh.generate_from_array(
        vol, spacing, min_facet_angle=criteria["facet_angle"],
        max_radius_surface_delaunay_ball=criteria["facet_size"], max_facet_distance=criteria["facet_distance"],
        max_circumradius_edge_ratio=criteria["cell_radius_edge_ratio"],
        max_cell_circumradius={"default": criteria["cell_size"]}, perturb=True, exude=True, seed=0, verbose=False)
    seconds = time.perf_counter() - t0
    tets = np.concatenate([b.data for b in mesh.cells if b.type == "tetra"])
    refs = np.concatenate([mesh.cell_data["medit:ref"][i] for i, b in enumerate(mesh.cells) if b.type == "tetra"])
    # CGAL renumbers subdomains 1..n; map back by the image label at most of each one's tet centroids
    points = _to_world(mesh.points / np.asarray(spacing), affine)
    at_centroid = _voxel_labels(points[tets].mean(axis=1), array, affine)
    labels = np.zeros(len(tets), np.int32)
    for ref in np.unique(refs):
        sel = refs == ref
        counts = np.bincount(at_centroid[sel][at_centroid[sel] > 0], minlength=1)
        labels[sel] = np.argmax(counts) if counts.sum() else values[min(int(ref), len(values)) - 1]
    return points, tets, labels, {"seconds": seconds, "version": getattr(pygalmesh, "__version__", "")}


def worker_tetgen(image_path, criteria):
    import tetgen

    array, affine = _read_image(image_path)
    t0 = time.perf_counter()
    verts, faces = merged_surface(label_surfaces(array, affine))
    seeds = region_seeds(array, affine)
    surface_seconds = time.perf_counter() - t0
    maxvol = 8.0 * math.sqrt(3.0) / 27.0 * criteria["cell_size"] ** 3
    tg = tetgen.TetGen(verts, faces.astype(np.int32))
    for label, point in seeds:
        tg.add_region(label, point, maxvol)
    nodes, elem, attrib, _ = tg.tetrahedralize(plc=True, quality=True, minratio=criteria["cell_radius_edge_ratio"],
                                               maxvolume=maxvol, regionattrib=True, varvolume=True)
    seconds = time.perf_counter() - t0
    labels = np.rint(np.asarray(attrib).reshape(len(elem), -1)[:, 0]).astype(np.int32) if len(elem) else \
        np.zeros(0, np.int32)
    # tets of regions no seed reached: the voxel at the centroid
    unknown = ~np.isin(labels, np.unique(array[array > 0]))
    labels[unknown] = _voxel_labels(nodes[elem[unknown]].mean(axis=1), array, affine)
    return nodes, elem, labels, {"seconds": seconds, "surface_seconds": surface_seconds,
                                 "input_triangles": int(len(faces)), "regions": len(seeds),
                                 "tets_labelled_by_voxel": int(unknown.sum()), "version": tetgen.__version__}


def worker_ftetwild(image_path, criteria):
    import pytetwild

    array, affine = _read_image(image_path)
    t0 = time.perf_counter()
    verts, faces = merged_surface(label_surfaces(array, affine))
    faces = faces.astype(np.int32)
    surface_seconds = time.perf_counter() - t0
    diagonal = float(np.linalg.norm(verts.max(axis=0) - verts.min(axis=0)))
    points, tets = pytetwild.tetrahedralize(verts, faces, edge_length_abs=4.0 / math.sqrt(6.0) * criteria["cell_size"],
                                            epsilon=criteria["facet_distance"] / diagonal, quiet=True,
                                            disable_filtering=True)
    seconds = time.perf_counter() - t0
    labels = _voxel_labels(points[tets].mean(axis=1), array, affine)
    keep = labels > 0
    return points, tets[keep], labels[keep], {"seconds": seconds, "surface_seconds": surface_seconds,
                                              "input_triangles": int(len(faces)),
                                              "tets_dropped_in_background_voxels": int((~keep).sum()),
                                              "version": getattr(pytetwild, "__version__", "")}


WORKERS = {"imgmesh": worker_imgmesh, "CGAL": worker_cgal, "TetGen": worker_tetgen, "fTetWild": worker_ftetwild}


def run_worker_main(name, image_path, out, criteria):
    points, tets, labels, info = WORKERS[name](image_path, criteria)
    np.savez(out, points=np.asarray(points, np.float64), tets=np.asarray(tets, np.int64),
             labels=np.asarray(labels, np.int32))
    info["peak_rss_mb"] = _peak_rss_mb()
    print(json.dumps(info))


# ---------------------------------------------------------------------------------------------
# Driver


def probe_peers(python, wanted):
    """``{peer: (python or None, note)}``: where each peer runs, or why it is skipped."""
    out = {}
    for name in wanted:
        if name == "imgmesh":
            out[name] = (sys.executable, "this environment")
        elif name in NOT_RUN:
            out[name] = (None, f"skipped ({NOT_RUN[name]})")
        else:
            module = PEER_MODULES[name]
            probe = subprocess.run([python, "-c", f"import {module}, nibabel, skimage, scipy; "
                                    f"print(getattr({module}, '__version__', '?'))"], capture_output=True, text=True)
            if probe.returncode != 0:
                why = (probe.stderr.strip().splitlines() or ["?"])[-1]
                out[name] = (None, f"skipped (not installed: {python} cannot import {module}: {why}; "
                                   "see benchmarks/README.md)")
            else:
                out[name] = (python, f"{module} {probe.stdout.strip()}")
    return out


def run_worker(python, name, image_path, out, criteria, timeout):
    # in the output's folder: fTetWild and TetGen leave files in the working directory
    # (__tracked_surface.stl, _skipped.node / .face)
    cmd = [python, os.fspath(Path(__file__).resolve()), "--worker", name, "--image", os.fspath(image_path),
           "--npz", os.fspath(out), "--criteria", json.dumps(criteria)]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout,
                                cwd=Path(out).parent)
    except subprocess.TimeoutExpired:
        return None, f"stopped after {timeout:.0f} s"
    if result.returncode != 0:
        lines = [l for l in result.stderr.strip().splitlines() if l.strip()] or [f"exit code {result.returncode}"]
        return None, f"failed: {lines[-1][:200]}"
    return json.loads(result.stdout.strip().splitlines()[-1]), ""


def hausdorff(mesh, phantom, *, samples=20000, mesh_samples=300000, seed=0) -> dict:
    """Distances between the mesh's interfaces and the phantom's (see the module docstring).

    Returns ``{"mesh_to_true", "true_to_mesh", "hausdorff"}`` in world units. ``mesh_to_true`` is
    exact at the mesh's vertices, face centroids and ``mesh_samples`` random points (uniform by
    area); ``true_to_mesh`` measures ``samples`` area-uniform points of each true interface against
    those points of the mesh patch with the same label pair (an upper bound by at most the
    sampling's spacing, about 0.1 mm for the phantoms here).
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    tri = mesh.points[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    which = rng.choice(len(tri), size=mesh_samples, p=area / area.sum())
    bary = rng.dirichlet((1.0, 1.0, 1.0), size=mesh_samples)
    # each face's corners, centroid and random points, with the face's label pair
    corners = tri.reshape(-1, 3)
    points = np.concatenate([corners, tri.mean(axis=1), np.einsum("ij,ijk->ik", bary, tri[which])])
    pairs = np.concatenate([np.repeat(mesh.face_patches, 3, axis=0), mesh.face_patches, mesh.face_patches[which]])
    mesh_to_true = float(phantom.distance_to_interface(points).max())
    true_points, true_pairs = phantom.sample_interface(samples, seed=seed)
    true_to_mesh = 0.0
    for pair in np.unique(true_pairs, axis=0):
        mine = points[(pairs == pair).all(axis=1)]
        if not len(mine):
            true_to_mesh = math.inf
            break
        sel = (true_pairs == pair).all(axis=1)
        true_to_mesh = max(true_to_mesh, float(cKDTree(mine).query(true_points[sel])[0].max()))
    return {"mesh_to_true": mesh_to_true, "true_to_mesh": true_to_mesh, "hausdorff": max(mesh_to_true, true_to_mesh)}


def measure(npz, image, phantom=None) -> dict:
    """The figures of one mesh, the same code for every mesher."""
    import imgmesh
    from imgmesh.geometry import dihedral_angles
    from imgmesh.result import Mesh

    data = np.load(npz)
    mesh = Mesh.from_tets(data["points"], data["tets"], data["labels"])
    q = imgmesh.quality(mesh, image)
    per_tet_min = np.nanmin(dihedral_angles(mesh.points, mesh.tets), axis=1)
    reference = phantom.exact_volumes() if phantom is not None else q["voxel_volume_by_label"]
    errors = {int(k): (q["volume_by_label"].get(k, 0.0) - v) / v for k, v in reference.items()}
    return {
        "vertices": q["vertices"], "tets": q["tets"], "min_dihedral": q["min_dihedral"],
        "mean_min_dihedral": float(np.nanmean(per_tet_min)), "tets_under_10_degrees": q["tets_under_10_degrees"],
        "volume_error_by_label": errors, "worst_volume_error": max(abs(e) for e in errors.values()),
        "volume_reference": "exact" if phantom is not None else "voxels",
        **(hausdorff(mesh, phantom) if phantom is not None
           else {"hausdorff": None, "mesh_to_true": None, "true_to_mesh": None}),
        "non_manifold_patch_edges": q["non_manifold_patch_edges"],
        "missing_components": len(q["missing_components"]), "components": q["components_of_8_voxels_or_more"],
        "inverted_or_flat_tets": q["inverted_or_flat_tets"],
    }


def run_case(name, spec, peers, args, log):
    from oracles import LabeledImage, phantoms

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        phantom = None
        if "phantom" in spec:
            phantom = getattr(phantoms, spec["phantom"])()
            image_path = Path(tmp) / f"{spec['phantom']}.nii.gz"
            phantom.save(image_path, spacing=spec["spacing"])
        else:
            image_path = ROOT / spec["image"]
        image = LabeledImage.from_file(image_path)
        for peer, (python, note) in peers.items():
            if python is None:
                rows.append({"case": name, "mesher": peer, "status": note})
                continue
            print(f"[{name}] {peer} ...", file=log, flush=True)
            out = Path(tmp) / f"{peer}.npz"
            run, why = run_worker(python, peer, image_path, out, spec["criteria"], args.timeout)
            if run is None:
                rows.append({"case": name, "mesher": peer, "status": why})
                print(f"[{name}] {peer}: {why}", file=log, flush=True)
                continue
            figures = measure(out, image, phantom)
            rows.append({"case": name, "mesher": peer, "status": "ok", "run": run, **figures})
            print(f"[{name}] {peer}: {run['seconds']:.1f} s, {figures['tets']} tets", file=log, flush=True)
    return rows


def _f(value, spec, missing="-"):
    return missing if value is None else format(value, spec)


def markdown(rows) -> str:
    header = ["case", "mesher", "time s", "peak MB", "vertices", "tets", "min dih", "mean min dih", "tets < 10°",
              "worst vol. err. %", "Hausdorff mm", "NM patch edges", "missing comp."]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        if r["status"] != "ok":
            lines.append(f"| {r['case']} | {r['mesher']} | {r['status']} |" + " |" * (len(header) - 3))
            continue
        ref = "exact" if r["volume_reference"] == "exact" else "voxels"
        lines.append("| " + " | ".join([
            r["case"], r["mesher"], f"{r['run']['seconds']:.1f}", f"{r['run']['peak_rss_mb']:.0f}",
            f"{r['vertices']:,}", f"{r['tets']:,}", _f(r["min_dihedral"], ".2f"), f"{r['mean_min_dihedral']:.1f}",
            f"{r['tets_under_10_degrees']:,}", f"{100 * r['worst_volume_error']:.2f} ({ref})",
            _f(r["hausdorff"], ".2f"), str(r["non_manifold_patch_edges"]),
            f"{r['missing_components']} of {r['components']}"]) + " |")
    return "\n".join(lines)


def chart(rows, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["status"] == "ok"]
    cases = list(dict.fromkeys(r["case"] for r in ok))
    meshers = list(dict.fromkeys(r["mesher"] for r in ok))
    panels = [("time (s)", lambda r: r["run"]["seconds"], True), ("tets", lambda r: r["tets"], True),
              ("smallest dihedral (deg)", lambda r: r["min_dihedral"] or 0.0, False),
              ("tets under 10 deg", lambda r: r["tets_under_10_degrees"] + 0.5, True),
              ("worst volume error (%)", lambda r: 100 * r["worst_volume_error"], False),
              ("non-manifold patch edges", lambda r: r["non_manifold_patch_edges"] + 0.5, True),
              ("peak memory (MB)", lambda r: r["run"]["peak_rss_mb"], False),
              ("Hausdorff to the phantom (mm)", lambda r: np.nan if r["hausdorff"] is None else r["hausdorff"], False)]
    fig, axes = plt.subplots(2, 4, figsize=(17, 7))
    width = 0.8 / max(len(meshers), 1)
    for ax, (title, fn, log) in zip(axes.ravel(), panels):
        for k, mesher in enumerate(meshers):
            xs, ys = [], []
            for i, case in enumerate(cases):
                match = [r for r in ok if r["case"] == case and r["mesher"] == mesher]
                if match:
                    xs.append(i + (k - (len(meshers) - 1) / 2) * width)
                    ys.append(fn(match[0]))
            ax.bar(xs, ys, width, label=mesher)
        ax.set_xticks(range(len(cases)), cases)
        ax.set_title(title)
        if log:
            ax.set_yscale("log")
    axes[0, 0].legend(fontsize="small")
    fig.suptitle("imgmesh and its peers, matched criteria (log scales: counts + 0.5)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"cases {', '.join(QUICK_CASES)} only (under 5 minutes)")
    parser.add_argument("--case", help=f"cases separated by commas, from {', '.join(CASES)} (default: all)")
    parser.add_argument("--peers", default=",".join(PEERS), help=f"meshers to run (default {','.join(PEERS)})")
    parser.add_argument("--peer-python", help="interpreter of the peers' venv (default $IMGMESH_PEER_PYTHON, else this one)")
    parser.add_argument("--out", default="compare_out", help="folder for compare.md, compare.png and compare.json")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per mesher and case (default 900)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON instead of the table")
    parser.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    parser.add_argument("--image", help=argparse.SUPPRESS)
    parser.add_argument("--npz", help=argparse.SUPPRESS)
    parser.add_argument("--criteria", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        run_worker_main(args.worker, args.image, args.npz, json.loads(args.criteria))
        return 0

    names = list(QUICK_CASES) if args.quick else list(CASES)
    if args.case:
        names = [c.strip() for c in args.case.split(",") if c.strip()]
    unknown = [c for c in names if c not in CASES]
    wanted = [p.strip() for p in args.peers.split(",") if p.strip()]
    bad = [p for p in wanted if p not in PEERS]
    if unknown or bad or not names:
        parser.error(f"unknown case(s) {unknown} or mesher(s) {bad}; cases {list(CASES)}, meshers {list(PEERS)}")
    python = args.peer_python or os.environ.get("IMGMESH_PEER_PYTHON") or sys.executable
    peers = probe_peers(python, wanted)
    log = sys.stderr
    for peer, (_, note) in peers.items():
        print(f"{peer}: {note}", file=log)
    t0 = time.perf_counter()
    rows = []
    for name in names:
        rows.extend(run_case(name, CASES[name], peers, args, log))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown(rows)
    (out / "compare.md").write_text(table + "\n")
    (out / "compare.json").write_text(json.dumps(rows, indent=1, default=float))
    png = chart(rows, out / "compare.png")
    if args.json:
        print(json.dumps(rows, indent=1, default=float))
    else:
        print(table)
        print(f"\n{time.perf_counter() - t0:.0f} s in all; wrote {out / 'compare.md'}, {png}, {out / 'compare.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
