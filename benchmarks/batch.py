"""Cohort throughput and threads of one mesh.

Usage::

    python benchmarks/batch.py                       # both parts, the defaults below
    python benchmarks/batch.py --part workers --optimize perturb,exude
    python benchmarks/batch.py --part threads --json

1. ``workers``: 8 subjects, variants of the 2 mm sample head made by this script into a
   temporary directory (the head itself, flipped along each axis, shifted by a few voxels,
   cropped), meshed by :func:`imgmesh.batch.run` on a LocalCluster with 1 worker and with 2
   workers (1 thread each, 1 numba thread per mesh): subjects per hour = 8 / wall time of the
   whole run, cluster start included. Target on the 2-core machine: 2 workers >= 1.7x.
2. ``threads``: the 1 mm sample head meshed once with ``threads=1`` and once with
   ``threads=2``, each in a fresh process (image loading and meshing both under the thread
   count); the figure is the wall time of ``imgmesh.mesh``. Target: 2 threads >= 1.3x faster.

Both need an otherwise idle machine: on a shared one the second worker or thread competes with
other processes for the same cores and the ratios say little. The script prints the load
average before and after each measurement so that a reader can tell. Each configuration runs
``--repeat`` times (default 1) and the best time counts; the ``threads`` runs alternate (1, 2, 1,
2, ...) so that a slower or faster spell of the machine falls on both, and each pair's ratio and
their median are printed as well (on a machine whose speed wanders by a third from run to run,
the spread of the pairs says how far the best-against-best figure can be trusted). A warm-up mesh first loads
every numba kernel from the disk cache (or compiles it once).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

HEAD_2MM = ROOT / "sample_volumes" / "mni_head_labels_2mm.nii.gz"
HEAD_1MM = ROOT / "sample_volumes" / "mni_head_labels_1mm.nii.gz"
#: Criteria of the README's 2 mm head example (workers part).
CRITERIA_2MM = dict(facet_angle=30.0, facet_size=4.0, facet_distance=1.0, radius_edge=3.0, cell_size=4.0)
#: Criteria of the 1 mm head (threads part).
CRITERIA_1MM = dict(facet_size=2.0, facet_distance=0.5, cell_size=3.0)


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def make_subjects(directory: Path) -> Path:
    """8 variants of the 2 mm head and their manifest; returns the manifest."""
    import nibabel as nib

    img = nib.load(HEAD_2MM)
    base = np.asarray(img.dataobj).astype(np.uint8)
    variants = {
        "head": base,
        "flip_x": base[::-1],
        "flip_y": base[:, ::-1],
        "flip_z": base[:, :, ::-1],
        "shift_x": np.roll(base, 3, axis=0),
        "shift_yz": np.roll(np.roll(base, -2, axis=1), 4, axis=2),
        "crop_top": base[:, :, : base.shape[2] - 8],
        "crop_front": base[:, 6:],
    }
    rows = ["input,output"]
    for name, array in variants.items():
        nib.save(nib.Nifti1Image(np.ascontiguousarray(array), img.affine), directory / f"{name}.nii.gz")
        rows.append(f"{name}.nii.gz,{name}.vtu")
    manifest = directory / "manifest.csv"
    manifest.write_text("\n".join(rows) + "\n")
    return manifest


def workers_part(repeat: int, optimize: tuple) -> dict:
    from imgmesh import batch

    results = {}
    with tempfile.TemporaryDirectory(prefix="imgmesh-batch-bench-") as tmp:
        tmp = Path(tmp)
        manifest = make_subjects(tmp)
        warm = tmp / "warm.csv"
        warm.write_text("input,output\nhead.nii.gz,warm.npz\n")
        batch.run(warm, tmp / "warm", n_workers=1, threads=1, optimize=optimize, facet_size=8.0,
                  facet_distance=3.0, cell_size=10.0)
        for workers in (1, 2):
            best = None
            for k in range(repeat):
                before = load()
                out = tmp / f"out-{workers}-{k}"
                t0 = time.perf_counter()
                summary = batch.run(manifest, out, n_workers=workers, threads_per_worker=1, threads=1,
                                    optimize=optimize, **CRITERIA_2MM)
                seconds = time.perf_counter() - t0
                assert summary["ok"] == 8, summary
                run = {"seconds": seconds, "subjects_per_hour": 8 * 3600.0 / seconds,
                       "mesh_seconds": [round(r["seconds"], 2) for r in summary["rows"]],
                       "load_before": before, "load_after": load()}
                print(f"  {workers} worker(s), run {k + 1}: {seconds:.1f} s, "
                      f"{run['subjects_per_hour']:.0f} subjects/hour (load {before} -> {run['load_after']})",
                      flush=True)
                if best is None or seconds < best["seconds"]:
                    best = run
            results[workers] = best
    results["ratio"] = results[2]["subjects_per_hour"] / results[1]["subjects_per_hour"]
    return results


_CHILD = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, sys.argv[1])
    import imgmesh
    from imgmesh.parallel import limited_threads
    from oracles import LabeledImage
    threads = int(sys.argv[3])
    criteria = json.loads(sys.argv[4])
    with limited_threads(threads):
        t0 = time.perf_counter()
        image = LabeledImage.from_file(sys.argv[2])
        t1 = time.perf_counter()
        mesh = imgmesh.mesh(image, threads=threads, **criteria)
        t2 = time.perf_counter()
    print(json.dumps({"load": t1 - t0, "mesh": t2 - t1, "vertices": mesh.n_points, "tets": mesh.n_tets,
                      "stages": mesh.info["seconds"]}))
""")


def threads_part(repeat: int, optimize: tuple) -> dict:
    criteria = {**CRITERIA_1MM, "optimize": list(optimize)}
    results = {}

    def child(threads):
        out = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT), str(HEAD_1MM), str(threads),
                              json.dumps(criteria)], capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    child(1)  # warm-up: the kernels from the disk cache
    # the runs alternate (1, 2, 1, 2, ...), so that a slower or faster spell of the machine
    # falls on both thread counts; the best run of each counts, and the ratio of each pair (a
    # run with 1 thread and the run with 2 right after it) is reported too, with their median
    pairs = []
    for k in range(repeat):
        pair = {}
        for threads in (1, 2):
            before = load()
            run = child(threads)
            run.update(load_before=before, load_after=load())
            print(f"  {threads} thread(s), run {k + 1}: mesh {run['mesh']:.1f} s, image {run['load']:.1f} s, "
                  f"{run['vertices']} vertices (load {before} -> {run['load_after']})", flush=True)
            if threads not in results or run["mesh"] < results[threads]["mesh"]:
                results[threads] = run
            pair[threads] = run["mesh"]
        pairs.append(pair[1] / pair[2])
    assert results[1]["vertices"] == results[2]["vertices"] and results[1]["tets"] == results[2]["tets"]
    results["speedup"] = results[1]["mesh"] / results[2]["mesh"]
    results["pair_speedups"] = pairs
    results["median_pair_speedup"] = float(np.median(pairs))
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", choices=("workers", "threads", "both"), default="both")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--optimize", default="none", help="optimizers of every mesh: none (default: "
                                                           "refinement and its passes) or e.g. perturb,exude")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    optimize = () if args.optimize == "none" else tuple(args.optimize.split(","))
    print(f"cores {os.cpu_count()}, load {load()}, optimize {','.join(optimize) or 'none'}", flush=True)
    report = {}
    if args.part in ("workers", "both"):
        print("8 variants of the 2 mm head, imgmesh.batch.run on a LocalCluster:", flush=True)
        report["workers"] = w = workers_part(args.repeat, optimize)
        print(f"  1 worker {w[1]['subjects_per_hour']:.0f}/h, 2 workers {w[2]['subjects_per_hour']:.0f}/h: "
              f"{w['ratio']:.2f}x (target 1.7x)", flush=True)
    if args.part in ("threads", "both"):
        print("the 1 mm head, imgmesh.mesh(threads=1 or 2), each in a fresh process:", flush=True)
        report["threads"] = t = threads_part(args.repeat, optimize)
        print(f"  1 thread {t[1]['mesh']:.1f} s, 2 threads {t[2]['mesh']:.1f} s: {t['speedup']:.2f}x "
              f"(target 1.3x); pair by pair {', '.join(f'{x:.2f}x' for x in t['pair_speedups'])}, median "
              f"{t['median_pair_speedup']:.2f}x", flush=True)
    if args.json:
        print(json.dumps(report, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
