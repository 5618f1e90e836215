"""Small blobs: each one's volume in the mesh against its voxels (issue 11's blob target).

Usage::

    python benchmarks/blobs.py [--blobs 200] [--size 64] [--seed 1] [--json]

Builds a ``size``^3 label image: label 1 filling it but a two-voxel margin, and ``blobs`` balls
of label 2, 3 to 6 voxels across, placed at random without touching (at least two voxels
apart), 1 mm voxels; meshes it with ``imgmesh.mesh`` at the default sizes (no size given) and
no optimizer; then gives every label-2 tet to the blob nearest its centroid (the nearest
label-2 voxel, by scipy's Euclidean distance transform) and prints, per blob, the mesh volume
against the voxel count: median, worst, share within 5%, by blob size. Target of issue 11: every
blob of 3 to 6 voxels across within 5%.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi

ROOT = Path(__file__).resolve().parents[1]
# benchmarks/oracles.py would shadow the oracles package: keep this directory off the path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

import imgmesh  # noqa: E402
from imgmesh.geometry import signed_volumes  # noqa: E402
from oracles import LabeledImage  # noqa: E402

SIZE_BINS = (20, 50, 100)  # voxel counts separating the rows of the by-size table


def blob_image(n_blobs: int, size: int, seed: int) -> np.ndarray:
    """The label image described in the module docstring."""
    rng = np.random.default_rng(seed)
    vol = np.zeros((size, size, size), np.int32)
    vol[2:-2, 2:-2, 2:-2] = 1
    zz, yy, xx = np.mgrid[:size, :size, :size]
    placed = []
    for _ in range(100 * n_blobs):
        if len(placed) == n_blobs:
            break
        d = rng.uniform(3.0, 6.0)
        c = rng.uniform(5.0, size - 5.0, 3)
        if any(np.linalg.norm(c - p) < (d + q) / 2 + 2 for p, q in placed):
            continue
        placed.append((c, d))
    for c, d in placed:
        vol[(zz - c[0]) ** 2 + (yy - c[1]) ** 2 + (xx - c[2]) ** 2 <= (d / 2) ** 2] = 2
    return vol


def blob_errors(vol: np.ndarray, mesh) -> tuple[np.ndarray, np.ndarray]:
    """(voxels, relative volume error) per blob (face-connected component of label 2)."""
    comp, n = ndi.label(vol == 2)
    voxels = ndi.sum(np.ones_like(comp), comp, np.arange(1, n + 1))
    sel = mesh.tet_labels == 2
    tets = mesh.tets[sel]
    centroid = mesh.points[tets].mean(axis=1)  # 1 mm voxels, origin at voxel (0, 0, 0)
    volume = np.abs(signed_volumes(mesh.points, tets))
    ijk = np.clip(np.round(centroid).astype(int), 0, np.array(vol.shape) - 1)
    _, nearest = ndi.distance_transform_edt(comp == 0, return_indices=True)
    owner = comp[tuple(nearest[a][tuple(ijk.T)] for a in range(3))]
    made = np.bincount(owner, weights=volume, minlength=n + 1)[1:]
    return voxels, made / voxels - 1.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blobs", type=int, default=200)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    vol = blob_image(args.blobs, args.size, args.seed)
    image = LabeledImage(vol, spacing=1.0)
    t = time.perf_counter()
    mesh = imgmesh.mesh(image, optimize=())
    seconds = time.perf_counter() - t
    voxels, err = blob_errors(vol, mesh)
    within = np.abs(err) <= 0.05
    out = {"blobs": int(len(err)), "vertices": int(mesh.n_points), "seconds": round(seconds, 2),
           "median": float(np.median(err)), "worst": float(err[np.argmax(np.abs(err))]),
           "within_5_percent": float(within.mean()),
           "thin_structure_levels": mesh.info["thin_structures"].get("levels"), "by_size": []}
    bins = np.digitize(voxels, SIZE_BINS)
    edges = (0,) + SIZE_BINS + (None,)
    for b in range(len(SIZE_BINS) + 1):
        e = err[bins == b]
        if len(e):
            out["by_size"].append({"voxels": [edges[b], edges[b + 1]], "blobs": int(len(e)),
                                   "median": float(np.median(e)), "worst": float(e[np.argmax(np.abs(e))]),
                                   "within_5_percent": float(np.mean(np.abs(e) <= 0.05))})
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{out['blobs']} blobs, {out['vertices']:,} vertices, {seconds:.1f} s; volume vs voxels: median "
          f"{100 * out['median']:+.1f}%, worst {100 * out['worst']:+.1f}%, within 5%: {100 * out['within_5_percent']:.0f}%")
    for row in out["by_size"]:
        lo, hi = row["voxels"]
        span = f"{lo}-{hi}" if hi is not None else f">= {lo}"
        print(f"  {span:>8} voxels: {row['blobs']:4d} blobs, median {100 * row['median']:+.1f}%, worst "
              f"{100 * row['worst']:+.1f}%, within 5%: {100 * row['within_5_percent']:.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
