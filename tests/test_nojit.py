"""Compiled kernels against their own Python source: ``NUMBA_DISABLE_JIT=1`` in a subprocess.

A few kernels of every kernel module run on fixed inputs twice: compiled, in this process, and
as plain Python (the same source, with ``NUMBA_DISABLE_JIT=1``) in a child process that writes
its results to an ``.npz``. This catches kernels whose compiled behaviour departs from what the
source says (integer overflow or wrap-around, typed-container or casting surprises, reliance on
uninitialised ``np.empty`` memory) and keeps the kernels runnable under a Python debugger.

Kernels: the exact predicates (``imgmesh/delaunay/_predicates.py``: orient3d, power_test,
power_test_sos, on lattices where every stage up to the symbolic perturbation is needed and on
nearly degenerate float input that needs the double-double and expansion stages), the
circumspheres (``imgmesh/_geometry.py::tet_geometry``), the refinement's ``facet_shape`` and
``select_independent`` (``imgmesh/_refine.py``), the oracle's voxel lookups and bisection
(``oracles/_kernels.py``: labels_nearest, labels_linear with volume offsets, bisect_linear,
interface_face_components), the oracle's voxel passes and calibration pair counting
(``oracles/_image.py``: label_faces, label_runs, run_components, reached_components, pair_groups,
pair_calibration_counts and _jacobian, solve_dense) and ``imgmesh/_topology.py::star_table``.

Every result must be *identical*, floats included, with no tolerance: the compiled code
evaluates the same IEEE-754 double operations in the same order as the interpreter (numba
compiles without ``fastmath``, so LLVM neither reassociates nor contracts ``a * b + c`` into a
fused multiply-add, and ``sqrt`` and division are correctly rounded in both), so any
difference is a real departure. NaNs compare equal to NaNs at the same places.
"""
from __future__ import annotations

import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np

from imgmesh import _geometry, _refine, _topology
from imgmesh.delaunay import Triangulation
from imgmesh.delaunay import _predicates as P
from oracles import _image
from oracles import _kernels as OK

TESTS = Path(__file__).resolve().parent
KIND_SURFACE = 2


# ------------------------------------------------------------------------------ inputs
def make_inputs() -> dict:
    """Fixed inputs (built once, in the parent, so that both runs read the very same bits)."""
    rng = np.random.default_rng(20240917)
    out = {}

    # predicates: 5-point tuples (a, b, c, d, e) with weights and vertex ids
    lattice = np.stack(np.meshgrid(*(np.arange(3.0),) * 3, indexing="ij"), -1).reshape(-1, 3)
    rows = []
    for _ in range(60):  # integer lattice: cospherical and coplanar everywhere
        rows.append(lattice[rng.choice(len(lattice), 5, replace=False)])
    for _ in range(40):  # dyadic, non-integer lattice: exact ties beyond the integer stage
        rows.append(lattice[rng.choice(len(lattice), 5, replace=False)] * 0.75 + 2.0**-10)
    for _ in range(40):  # rounded points on a sphere: nearly cospherical
        v = rng.normal(size=(5, 3))
        rows.append(3.0 * v / np.linalg.norm(v, axis=1, keepdims=True) + 0.1)
    for _ in range(40):  # nearly coplanar: d and e in the plane of a, b, c up to rounding
        a, b, c = rng.random((3, 3))
        s = rng.random((2, 2))
        d = a + s[0, 0] * (b - a) + s[0, 1] * (c - a)
        e = a + s[1, 0] * (b - a) + s[1, 1] * (c - a)
        rows.append(np.stack([a, b, c, d, e]))
    for _ in range(20):  # generic
        rows.append(rng.random((5, 3)))
    out["pred_points"] = np.ascontiguousarray(np.array(rows))
    w = np.zeros((len(rows), 5))
    w[::3] = rng.integers(0, 3, (len(w[::3]), 5)) * 0.25  # some weighted, dyadic weights
    out["pred_weights"] = w
    out["pred_ids"] = np.array([rng.permutation(50)[:5] for _ in rows], np.int64)

    # circumspheres: random tets, flat ones, infinite ones
    pts = rng.random((30, 3))
    pts[25:] = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 3, 0]], float)
    tv = rng.integers(0, 25, (60, 4))
    tv[50:55] = [[25, 26, 27, 28], [25, 26, 27, 29], [26, 27, 28, 29], [25, 25, 26, 27], [0, 1, 1, 2]]
    tv[55:] = np.c_[np.full(5, -1), rng.integers(0, 25, (5, 3))]
    out["geo_points"] = pts
    out["geo_tv"] = tv.astype(np.int32)
    out["geo_ids"] = np.flatnonzero(rng.random(60) < 0.9).astype(np.int64)

    # facet_shape: rows over the same table with infinite partners, centres, vertex kinds
    n = len(tv)
    tv2 = np.concatenate([tv, np.c_[np.full(n, -1), np.zeros((n, 3), int)]]).astype(np.int32)
    rows_ = np.array([[t, int(rng.integers(4)), n + t, 0] if t % 3 else [n + t, 0, t, int(rng.integers(4))]
                      for t in range(n)], np.int64)
    out["fs_tv"] = tv2
    out["fs_rows"] = rows_
    out["fs_centers"] = rng.random((n, 3))
    out["fs_kind"] = np.where(rng.random(len(pts)) < 0.6, KIND_SURFACE, 3).astype(np.int8)

    # select_independent on a triangulation with restricted facets and candidates of every kind
    tri = Triangulation.from_points(rng.integers(0, 5, (40, 3)).astype(float))
    cap = tri.capacity
    tv3, tn3 = tri.tet_vertices.copy(), tri.tet_neighbors.copy()
    alive = tri.tet_alive
    cc = np.full((cap, 3), np.nan)
    r2 = np.full(cap, np.inf)
    me2 = np.full(cap, np.inf)
    _geometry.tet_geometry(tv3, tri.points, np.flatnonzero(alive).astype(np.int64), cc, r2, me2)
    finite = alive & (tv3 >= 0).all(axis=1)
    labels = np.where(finite, rng.integers(0, 3, cap), 0).astype(np.int32)
    mark = alive.copy()
    rows3, a, b = _refine.facet_segments(np.flatnonzero(alive).astype(np.int64), mark, tv3, tn3, labels, cc,
                                         tri.points, tri.points.min(0), tri.points.max(0),
                                         np.zeros((cap, 4), np.bool_))
    centers = a + rng.random((len(rows3), 1)) * (b - a)
    rf2 = _refine.facet_shape(rows3, tv3, tri.points, np.ascontiguousarray(centers),
                              np.zeros(tri.n_vertices, np.int8), KIND_SURFACE)[0]
    restricted = np.zeros((cap, 4), np.bool_)
    f_center = np.full((cap, 4, 3), np.nan)
    f_r2 = np.zeros((cap, 4))
    f_ref = np.zeros((cap, 4), np.bool_)
    refinable = rng.random(len(rows3)) < 0.7
    for tt, ii in ((rows3[:, 0], rows3[:, 1]), (rows3[:, 2], rows3[:, 3])):
        restricted[tt, ii] = True
        f_center[tt, ii] = centers
        f_r2[tt, ii] = rf2
        f_ref[tt, ii] = refinable
    cells = np.flatnonzero(finite & (labels != 0)).astype(np.int64)
    out.update(sel_tv=tv3, sel_tn=tn3, sel_cc=cc, sel_r2=r2, sel_restricted=restricted,
               sel_f_center=f_center, sel_f_r2=f_r2, sel_f_refinable=f_ref, sel_cells=cells,
               sel_order=rng.permutation(len(cells)).astype(np.int64))

    # oracle kernels: a small label grid under a rotated, scaled affine with volume offsets
    grid = rng.integers(0, 4, (6, 7, 5)).astype(np.uint8)
    grid[2:4, 2:5, 1:4] = 2  # a block, so that the grid has uniform cells too
    ang = 0.3
    rot = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    aff = rot @ np.diag([0.8, 1.1, 1.5])
    out["img_grid"] = grid
    out["img_minv"] = np.ascontiguousarray(np.linalg.inv(aff))
    out["img_t"] = np.array([0.25, -1.0, 2.0])
    out["img_bias"] = np.array([0.0, 0.013, -0.021, 0.007])
    box = aff @ (np.array(grid.shape, float) - 1) + out["img_t"]
    lo = np.minimum(out["img_t"], box) - 1.0
    hi = np.maximum(out["img_t"], box) + 1.0
    q = lo + rng.random((400, 3)) * (hi - lo)
    # points exactly at voxel centres and half-voxel boundaries: ties in both labelings
    idx = rng.integers(0, 6, (100, 3)) + rng.integers(0, 2, (100, 1)) * 0.5
    q = np.concatenate([q, (aff @ idx.T).T + out["img_t"]])
    out["img_points"] = np.ascontiguousarray(q)
    out["img_lo"] = np.ascontiguousarray(q[:200])
    out["img_hi"] = np.ascontiguousarray(q[200:400])
    out["img_steps"] = rng.integers(0, 30, 200).astype(np.int32)

    # star_table: cells of 4 and of 3 vertices, some vertices unused
    out["star_tets"] = rng.integers(0, 40, (70, 4)).astype(np.int64)
    out["star_tris"] = rng.integers(0, 45, (50, 3)).astype(np.int64)
    return out


# ------------------------------------------------------------------------------- kernels
def run_kernels(inp: dict) -> dict:
    """Run every kernel on ``inp``; compiled or not depends on the process."""
    res = {}
    pp, pw, pid = inp["pred_points"], inp["pred_weights"], inp["pred_ids"]
    o3, pt, sos = [], [], []
    for p, w, ids in zip(pp, pw, pid):
        (ax, ay, az), (bx, by, bz), (cx, cy, cz), (dx, dy, dz), (ex, ey, ez) = (tuple(float(x) for x in r) for r in p)
        aw, bw, cw, dw, ew = (float(x) for x in w)
        ia, ib, ic, id_, ie = (int(x) for x in ids)
        o3.append(P.orient3d(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz))
        o3.append(P.orient3d(bx, by, bz, cx, cy, cz, dx, dy, dz, ex, ey, ez))
        pt.append(P.power_test(ax, ay, az, aw, bx, by, bz, bw, cx, cy, cz, cw, dx, dy, dz, dw, ex, ey, ez, ew))
        sos.append(P.power_test_sos(ax, ay, az, aw, ia, bx, by, bz, bw, ib, cx, cy, cz, cw, ic,
                                    dx, dy, dz, dw, id_, ex, ey, ez, ew, ie))
    res["orient3d"] = np.array(o3, np.int64)
    res["power_test"] = np.array(pt, np.int64)
    res["power_test_sos"] = np.array(sos, np.int64)

    tv = inp["geo_tv"]
    cc = np.full((len(tv), 3), -1.0)
    r2 = np.full(len(tv), -1.0)
    me2 = np.full(len(tv), -1.0)
    _geometry.tet_geometry(tv, inp["geo_points"], inp["geo_ids"], cc, r2, me2)
    res.update(geo_cc=cc, geo_r2=r2, geo_me2=me2)

    fs = _refine.facet_shape(inp["fs_rows"], inp["fs_tv"], inp["geo_points"], inp["fs_centers"],
                             inp["fs_kind"], KIND_SURFACE)
    for name, arr in zip(("rf2", "dist", "sin_min", "off", "verts"), fs):
        res[f"fs_{name}"] = np.asarray(arr)

    cap = inp["sel_tv"].shape[0]
    cells = inp["sel_cells"]
    for enc in (False, True):
        for limit in (2, 16):
            visit = np.zeros(cap, np.int64)
            claim = np.zeros(cap, np.int64)
            stack = np.zeros(cap, np.int64)
            acc, pts, fac, drop, vs = _refine.select_independent(
                np.ascontiguousarray(inp["sel_cc"][cells]), cells, np.zeros((len(cells), 2), np.int64),
                inp["sel_order"], enc, inp["sel_tn"], inp["sel_cc"], inp["sel_r2"],
                inp["sel_restricted"], inp["sel_f_center"], inp["sel_f_r2"], inp["sel_f_refinable"],
                visit, claim, stack, 1, 0, limit)
            key = f"sel_{int(enc)}_{limit}"
            res.update({f"{key}_accepted": acc, f"{key}_points": np.where(acc[:, None], pts, 0.0),
                        f"{key}_facet": fac, f"{key}_dropped": drop, f"{key}_vs": np.array(int(vs)),
                        f"{key}_claim": claim, f"{key}_visit": visit})

    grid, minv, t, bias = inp["img_grid"], inp["img_minv"], inp["img_t"], inp["img_bias"]
    q = inp["img_points"]
    lab = np.empty(len(q), np.int32)
    OK.labels_nearest(grid, minv, t, q, lab)
    res["img_nearest"] = lab
    lab = np.empty(len(q), np.int32)
    OK.labels_linear(grid, minv, t, bias, q, lab)
    res["img_linear"] = lab
    lab = np.empty(len(q), np.int32)
    OK.labels_linear(grid, minv, t, np.zeros(0), q, lab)
    res["img_linear_nobias"] = lab
    lo, hi = inp["img_lo"].copy(), inp["img_hi"].copy()
    la = np.empty(len(lo), np.int32)
    lb = np.empty(len(lo), np.int32)
    OK.bisect_linear(grid, minv, t, bias, lo, hi, la, lb, inp["img_steps"])
    res.update(bis_lo=lo, bis_hi=hi, bis_la=la, bis_lb=lb)
    for name, arr in zip(("axis", "lower", "comp", "ncomp"), OK.interface_face_components(grid)):
        res[f"ifc_{name}"] = np.asarray(arr)
    # single passes over the voxels (oracles/_image.py)
    g32 = grid.astype(np.int32)
    counts, faces = np.zeros(4, np.int64), np.zeros((3, 4), np.int64)
    _image.label_faces(g32, counts, faces)
    res.update(vox_counts=counts, vox_faces=faces)
    runs = _image.label_runs(g32)
    for conn in (1, 3):
        comp, ncomp = _image.run_components(*runs, g32.shape[1], conn)
        res[f"vox_comp{conn}"], res[f"vox_ncomp{conn}"] = comp, np.asarray(ncomp)
    reached = np.zeros(int(res["vox_ncomp3"]), np.bool_)
    linear = np.ascontiguousarray(np.linalg.inv(minv))
    _image.reached_components(*runs, comp, g32.shape[1], g32.shape[2], linear, t, minv, q[:50],
                              lab[:50].astype(np.int32), 1.2, reached)
    res["vox_reached"] = reached
    # the calibration's pair counting on the grid's own samples
    size = 4
    n, out_l, out_w = OK.linear_calibration_samples(grid, 2, 0.2, np.zeros(size), -1)
    out_l, out_w = out_l[:n], out_w[:n]
    groups = _image.pair_groups(out_l, out_w, size)
    pc = np.zeros(size)
    res["pair_total"] = np.asarray(_image.pair_calibration_counts(*groups[:8], bias, pc))
    res["pair_counts"] = pc
    jac = np.zeros((3, 3))
    _image.pair_calibration_jacobian(*groups[:6], bias, 0.05, np.arange(size) - 1, jac)
    res["pair_jac"] = jac
    res["solve_dense"] = _image.solve_dense(np.array([[2.0, 1.0, 0.5], [1.0, 3.0, 0.25], [0.5, 0.25, 4.0]]),
                                            np.array([1.0, -2.0, 0.5]))

    for key, cells_ in (("tets", inp["star_tets"]), ("tris", inp["star_tris"])):
        start, of = _topology.star_table(cells_, int(cells_.max()) + 3)
        res[f"star_{key}_start"] = start
        res[f"star_{key}_of"] = of
    return res


def kernels_are_python() -> bool:
    return all(isinstance(f, types.FunctionType) for f in
               (P.power_test_sos, _geometry.tet_geometry, _refine.facet_shape_rows, _refine.select_independent,
                OK.labels_linear, _topology.star_table))


_CHILD = """
import sys
import numpy as np
sys.path.insert(0, sys.argv[1])
import test_nojit as M
inp = {k: v for k, v in np.load(sys.argv[2]).items()}
out = M.run_kernels(inp)
out["__python__"] = np.array(M.kernels_are_python())
np.savez(sys.argv[3], **out)
"""


def test_kernels_without_jit_give_identical_results(tmp_path):
    inp = make_inputs()
    np.savez(tmp_path / "inputs.npz", **inp)
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(TESTS), str(tmp_path / "inputs.npz"),
                           str(tmp_path / "python.npz")], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert not kernels_are_python()  # here they are compiled ...
    with np.load(tmp_path / "python.npz") as f:
        python = {k: f[k] for k in f.files}
    assert bool(python.pop("__python__"))  # ... there they were not
    compiled = run_kernels(make_inputs())
    assert set(python) == set(compiled)
    # the inputs exercise what they should
    assert {-1, 0, 1} <= set(compiled["orient3d"].tolist()) and {-1, 0, 1} <= set(compiled["power_test"].tolist())
    assert 0 not in set(compiled["power_test_sos"][compiled["orient3d"][::2] != 0].tolist())
    assert np.isnan(compiled["geo_cc"]).any() and np.isfinite(compiled["geo_cc"]).any()
    assert compiled["sel_1_16_accepted"].any() and (compiled["sel_1_16_facet"][:, 0] >= 0).any()
    assert len(np.unique(compiled["img_linear"])) >= 3
    mismatched = differences(compiled, python)
    assert not mismatched, f"compiled and interpreted kernels differ: {mismatched}"


def differences(a: dict, b: dict) -> list:
    """Keys whose arrays are not identical: dtype, shape, values (NaN = NaN at the same
    places) and, for floats, the sign bit (so -0.0 differs from 0.0)."""
    out = []
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            out.append(key)
            continue
        x, y = np.asarray(a[key]), np.asarray(b[key])
        if x.dtype != y.dtype or x.shape != y.shape:
            out.append(key)
        elif x.dtype.kind == "f":
            if not (np.array_equal(x, y, equal_nan=True) and np.array_equal(np.signbit(x), np.signbit(y))):
                out.append(key)
        elif not np.array_equal(x, y):
            out.append(key)
    return out


def test_differences_notices_every_kind_of_departure():
    base = {"f": np.array([1.0, np.nan, 0.0]), "i": np.array([1, 2], np.int64)}
    assert differences(base, {k: v.copy() for k, v in base.items()}) == []
    assert differences(base, {"f": np.array([1.0, np.nan, -0.0]), "i": base["i"]}) == ["f"]
    assert differences(base, {"f": np.array([np.nan, 1.0, 0.0]), "i": base["i"]}) == ["f"]
    assert differences(base, {"f": np.array([np.nextafter(1.0, 2.0), np.nan, 0.0]), "i": base["i"]}) == ["f"]
    assert differences(base, {"f": base["f"], "i": base["i"].astype(np.int32)}) == ["i"]
    assert differences(base, {"f": base["f"]}) == ["i"]
