"""Side-by-side Delaunay benchmark: scipy.spatial.Delaunay, CGAL's Delaunay_triangulation_3
(the ``cgal`` wheel, when some interpreter can import it) and imgmesh.delaunay.

Every (library, case) pair runs in its own subprocess so that the peak resident memory
(``ru_maxrss``) belongs to that run alone.  Times are wall clock and CPU time of the
triangulation call only (for CGAL, the conversion of the numpy array to ``Point_3`` objects is
reported separately and included in its total, since a Python user pays it; for imgmesh the
extraction of the finite tets is included, as scipy's ``simplices`` is).  Peak memory is the
whole process (interpreter and imports included, "base" is the peak before the call).
imgmesh runs with a warm numba cache (a tiny triangulation first); cold compilation is
measured separately.

Usage::

    python benchmarks/delaunay.py                    # all cases
    python benchmarks/delaunay.py --cases uniform_100k lattice_50
    python benchmarks/delaunay.py --cgal-python /path/to/venv/bin/python

The CGAL interpreter is, in order: ``--cgal-python``, ``$IMGMESH_CGAL_PYTHON``, this
interpreter if it can ``import CGAL``.  CGAL is skipped otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CASES = {
    "uniform_100k": "100k uniform points in the unit cube",
    "uniform_1M": "1M uniform points in the unit cube",
    "lattice_50": "50^3 integer lattice (125k points, all cospherical 5-sets)",
    "sphere_200k": "200k points on the unit sphere (rounded)",
}
LIBS = ("scipy", "cgal", "imgmesh")
TARGETS = {
    ("uniform_1M", "scipy"): 0.2,
    ("uniform_1M", "cgal"): 1.0,
    ("lattice_50", "scipy"): 0.1,
}
MEMORY_TARGET_MB = {"uniform_1M": 1536.0}


def make_points(case: str):
    import numpy as np

    if case == "uniform_100k":
        return np.random.default_rng(0).random((100_000, 3))
    if case == "uniform_1M":
        return np.random.default_rng(0).random((1_000_000, 3))
    if case == "uniform_200k":
        return np.random.default_rng(0).random((200_000, 3))
    if case == "lattice_50":
        return np.mgrid[0:50, 0:50, 0:50].reshape(3, -1).T.astype(float)
    if case == "sphere_200k":
        v = np.random.default_rng(0).normal(size=(200_000, 3))
        return v / np.linalg.norm(v, axis=1)[:, None]
    raise ValueError(f"unknown case {case!r}")


def _rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(lib: str, case: str) -> dict:
    """Run one triangulation in this process and return its figures."""
    pts = make_points(case)
    out = {"lib": lib, "case": case, "n": int(pts.shape[0])}
    if lib == "scipy":
        from scipy.spatial import Delaunay

        base = _rss_mb()
        t0, c0 = time.perf_counter(), time.process_time()
        tri = Delaunay(pts)
        out["wall"], out["cpu"] = time.perf_counter() - t0, time.process_time() - c0
        out["tets"] = int(tri.simplices.shape[0])
    elif lib == "cgal":
        from CGAL.CGAL_Kernel import Point_3
        from CGAL.CGAL_Triangulation_3 import Delaunay_triangulation_3

        base = _rss_mb()
        t0, c0 = time.perf_counter(), time.process_time()
        plist = [Point_3(x, y, z) for x, y, z in pts.tolist()]
        t1 = time.perf_counter()
        tri = Delaunay_triangulation_3()
        tri.insert(plist)
        out["wall"], out["cpu"] = time.perf_counter() - t0, time.process_time() - c0
        out["convert"] = t1 - t0
        out["tets"] = int(tri.number_of_finite_cells())
    else:
        import numpy as np

        from imgmesh.delaunay import Triangulation

        t0 = time.perf_counter()
        Triangulation.from_points(np.random.default_rng(1).random((100, 3)))
        out["warmup"] = time.perf_counter() - t0
        base = _rss_mb()
        t0, c0 = time.perf_counter(), time.process_time()
        tri = Triangulation.from_points(pts)
        tets = tri.finite_tets()
        out["wall"], out["cpu"] = time.perf_counter() - t0, time.process_time() - c0
        out["peak_mb"] = _rss_mb()
        out["tets"] = int(tets.shape[0])
        del tri
        p = pts[tets]
        vol = np.einsum("ij,ij->i", p[:, 1] - p[:, 0],
                        np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))
        out["min_volume"] = float(vol.min())
    out["base_mb"] = base
    out.setdefault("peak_mb", _rss_mb())
    return out


def check_equal_scipy(case: str = "uniform_200k") -> dict:
    """Our tets equal scipy's on uniform random points (unique in general position)."""
    import numpy as np
    from scipy.spatial import Delaunay

    from imgmesh.delaunay import Triangulation

    pts = make_points(case)
    ours = Triangulation.from_points(pts)
    ours.check()
    a = np.sort(ours.finite_tets(), axis=1)
    b = np.sort(Delaunay(pts).simplices, axis=1)
    sa = set(map(tuple, a.tolist()))
    sb = set(map(tuple, b.tolist()))
    return {"case": case, "ours": len(sa), "scipy": len(sb), "equal": sa == sb}


def startup(cache_dir: str) -> dict:
    """Fresh process: import, triangulate 1000 points, insert, remove, check."""
    code = (
        "import time; t0 = time.perf_counter()\n"
        "import numpy as np\n"
        "from imgmesh.delaunay import Triangulation\n"
        "tri = Triangulation.from_points(np.random.default_rng(0).random((1000, 3)))\n"
        "t1 = time.perf_counter()\n"
        "tri.insert([0.5, 0.5, 0.5]); tri.remove(3); tri.move(4, [0.1, 0.2, 0.3]);"
        " tri.set_weight(5, 0.001); tri.conflict_region([0.4, 0.4, 0.4]); tri.check()\n"
        "t2 = time.perf_counter()\n"
        "import json; print(json.dumps({'import_1000': t1 - t0, 'all_ops': t2 - t0}))\n"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _find_cgal_python(arg: str | None) -> str | None:
    for cand in (arg, os.environ.get("IMGMESH_CGAL_PYTHON"), sys.executable):
        if not cand:
            continue
        ok = subprocess.run([cand, "-c", "import CGAL.CGAL_Triangulation_3, numpy"],
                            capture_output=True).returncode == 0
        if ok:
            return cand
    return None


def _run(python: str, lib: str, case: str, timeout: float) -> dict | None:
    try:
        res = subprocess.run([python, os.path.abspath(__file__), "--worker", lib, case],
                             capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        print(f"  {lib:8s} timed out after {timeout:.0f} s")
        return None
    if res.returncode != 0:
        print(f"  {lib} {case} failed: {res.stderr.strip().splitlines()[-1:]}")
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=list(CASES))
    ap.add_argument("--libs", nargs="*", default=list(LIBS))
    ap.add_argument("--cgal-python", default=None)
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    ap.add_argument("--no-check", action="store_true", help="skip the 200k scipy equality check")
    ap.add_argument("--no-startup", action="store_true", help="skip cold/warm start timing")
    ap.add_argument("--worker", nargs=2, metavar=("LIB", "CASE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(*args.worker)))
        return 0

    cgal_python = _find_cgal_python(args.cgal_python) if "cgal" in args.libs else None
    print(f"python {sys.version.split()[0]}; CGAL interpreter: {cgal_python or 'not found'}")
    print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus")
    results = {}
    for case in args.cases:
        print(f"\n== {case}: {CASES.get(case, case)}")
        print(f"  {'library':8s} {'wall s':>8s} {'cpu s':>8s} {'peak MB':>8s} {'+MB':>7s}"
              f" {'tets':>9s}  notes")
        for lib in args.libs:
            if lib == "cgal" and cgal_python is None:
                print(f"  {'cgal':8s} skipped (no interpreter can import CGAL)")
                continue
            r = _run(cgal_python if lib == "cgal" else sys.executable, lib, case,
                     args.timeout)
            if r is None:
                continue
            results[(case, lib)] = r
            note = ""
            if lib == "cgal":
                note = f"convert {r['convert']:.2f}s included"
            if lib == "imgmesh":
                note = f"min tet volume {r['min_volume']:.3g}"
            print(f"  {lib:8s} {r['wall']:8.2f} {r['cpu']:8.2f} {r['peak_mb']:8.0f}"
                  f" {r['peak_mb'] - r['base_mb']:7.0f} {r['tets']:9d}  {note}")
        ours = results.get((case, "imgmesh"))
        if ours:
            for other in ("scipy", "cgal"):
                o = results.get((case, other))
                if not o:
                    continue
                rw, rc = ours["wall"] / o["wall"], ours["cpu"] / o["cpu"]
                tgt = TARGETS.get((case, other))
                verdict = ""
                if tgt is not None:
                    verdict = f"  target <= {tgt}: {'met' if rc <= tgt else 'NOT met'} (cpu)"
                print(f"  imgmesh / {other}: wall {rw:.3f}x, cpu {rc:.3f}x{verdict}")
            mt = MEMORY_TARGET_MB.get(case)
            if mt:
                ok = ours["peak_mb"] <= mt
                print(f"  imgmesh peak memory {ours['peak_mb']:.0f} MB, target <= {mt:.0f} MB:"
                      f" {'met' if ok else 'NOT met'}")
    if not args.no_check:
        print("\n== uniform_200k: tet set equal to scipy's")
        print("  ", check_equal_scipy())
    if not args.no_startup:
        with tempfile.TemporaryDirectory() as d:
            cold = startup(d)
            warm = startup(d)
        print("\n== fresh process, import + 1000 points (+ every operation once)")
        print(f"  cold cache: {cold['import_1000']:.2f}s (all ops {cold['all_ops']:.2f}s)")
        print(f"  warm cache: {warm['import_1000']:.2f}s (all ops {warm['all_ops']:.2f}s),"
              f" target < 2 s: {'met' if warm['import_1000'] < 2.0 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
