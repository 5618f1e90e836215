"""Throughput of the image oracle: label queries, bisection and seeding.

Usage: ``python benchmarks/oracles.py [--points N] [--segments N]``

- label queries (nearest / linear / smooth sigma=1) on a 200^3 label volume (the Shepp-Logan-
  like phantom sampled on 200^3 voxel centres), for uniformly random points (cache-hostile)
  and for the same points sorted by voxel (cache-friendly, as batched refinement queries are);
- bisection of segments ~2 voxels long whose ends carry different labels, to 1e-3 voxel;
- ``seed_points()`` on ``sample_volumes/mni_head_labels_1mm.nii.gz``.

All kernels are single-threaded numba; every figure is the best of three runs after a
warm-up call (compilation excluded; numba caches it on disk), measured in process CPU time
(the machine may be shared; wall-clock figures are printed too).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# this script is itself called oracles.py: keep its directory from shadowing the package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from oracles import LabeledImage, phantoms  # noqa: E402


WALL: list[float] = []


def best_of(fn, repeat=3):
    """Best CPU time of ``repeat`` runs (after a warm-up); the matching wall time goes to WALL."""
    fn()
    runs = []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        runs.append((time.process_time() - c0, time.perf_counter() - w0))
    cpu, wall = min(runs)
    WALL.append(wall)
    return cpu


def volume_200():
    ph = phantoms.shepp_logan()
    lo, hi = ph.bbox
    n = 200
    spacing = (hi - lo) / n
    axes = [lo[d] + spacing[d] * (np.arange(n) + 0.5) for d in range(3)]
    array = np.empty((n, n, n), dtype=np.int32)
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), -1).reshape(-1, 2)
    pts = np.empty((len(yz), 3))
    pts[:, 1:] = yz
    for i, x in enumerate(axes[0]):
        pts[:, 0] = x
        array[i] = ph.labels(pts).reshape(n, n)
    return array, spacing, lo + 0.5 * spacing


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=4_000_000)
    parser.add_argument("--segments", type=int, default=1_000_000)
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    array, spacing, origin = volume_200()
    print(f"200^3 phantom volume built in {time.perf_counter() - t0:.1f} s; labels {np.unique(array).tolist()}, "
          f"spacing {np.round(spacing, 3).tolist()} mm")
    rng = np.random.default_rng(0)
    base = LabeledImage(array, spacing=spacing, origin=origin, interpolation="nearest")
    lo, hi = base.bbox
    points = rng.uniform(lo, hi, (args.points, 3))
    idx = np.floor(base.world_to_index(points) + 0.5).astype(np.int64)
    order = np.argsort(np.ravel_multi_index(tuple(np.clip(idx, 0, 199).T), array.shape), kind="stable")
    sorted_points = np.ascontiguousarray(points[order])

    # segments ~2 voxels long across interfaces
    seg_a, seg_b = [], []
    have = 0
    while have < args.segments:
        a = rng.uniform(lo, hi, (4 * args.segments, 3))
        d = rng.normal(size=a.shape)
        d *= (2.0 * spacing.min() / np.linalg.norm(d, axis=1))[:, None]
        b = a + d
        keep = base.labels(a) != base.labels(b)
        seg_a.append(a[keep])
        seg_b.append(b[keep])
        have += int(keep.sum())
    seg_a = np.concatenate(seg_a)[: args.segments]
    seg_b = np.concatenate(seg_b)[: args.segments]

    print(f"{'labeling':<10} {'random M pts/s':>15} {'sorted M pts/s':>15} {'bisection M seg/s':>18}")
    for name, kw in (("nearest", {"interpolation": "nearest"}), ("linear", {"interpolation": "linear"}),
                     ("smooth", {"smooth": 1.0})):
        img = LabeledImage(array, spacing=spacing, origin=origin, **kw)
        t_rand = best_of(lambda: img.labels(points))
        t_sort = best_of(lambda: img.labels(sorted_points))
        t_bis = best_of(lambda: img.intersect(seg_a, seg_b, relative_error=1e-3))
        w_rand, w_sort, w_bis = WALL[-3:]
        print(f"{name:<10} {len(points) / t_rand / 1e6:15.1f} {len(points) / t_sort / 1e6:15.1f} "
              f"{len(seg_a) / t_bis / 1e6:18.2f}   (wall: {len(points) / w_rand / 1e6:.1f}, "
              f"{len(points) / w_sort / 1e6:.1f}, {len(seg_a) / w_bis / 1e6:.2f})")
    steps = np.ceil(np.log2(2.0 / 1e-3))
    print(f"(bisection: {len(seg_a)} segments of 2 voxels to 1e-3 voxel = {steps:.0f} halvings each, "
          "end-label queries included)")

    head = ROOT / "sample_volumes" / "mni_head_labels_1mm.nii.gz"
    t0 = time.perf_counter()
    img = LabeledImage.from_file(head)
    t_read = time.perf_counter() - t0
    for name in ("linear", "nearest"):
        oracle = LabeledImage(img.array, img.affine, interpolation=name)
        t_seed = best_of(oracle.seed_points, repeat=2)
        pts, pairs = oracle.seed_points()
        pair_set = sorted({tuple(p) for p in pairs.tolist()})
        print(f"seed_points on {head.name} {img.shape} ({name}): {t_seed:.2f} s CPU ({WALL[-1]:.2f} s wall), "
              f"{len(pts)} seeds on {len(pair_set)} label pairs (file read {t_read:.2f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
