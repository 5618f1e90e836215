"""Plain-Python and exact references for the refinement kernels (``imgmesh/_refine.py``) and
the circumsphere kernel (``imgmesh/_geometry.py``), used by ``tests/test_refine_kernels.py``.

Each reference is written from the kernel's documented contract and from what its caller in
``imgmesh/refine.py`` relies on, not by translating the loop: facets are found from a table of
vertex triples rather than ``tet_neighbors``, geometry is exact (:class:`fractions.Fraction`
of the float inputs), conflict walks use Python sets and queues.
"""
from __future__ import annotations

from collections import deque
from fractions import Fraction

import numpy as np

EPS = 2.0**-53  # unit roundoff of float64

# local vertices of the face opposite local vertex i, as in imgmesh._refine.FACE_VERTICES
FACE_VERTICES = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))


# ------------------------------------------------------------------------- exact helpers
def F(x) -> Fraction:
    return Fraction(float(x))


def fvec(p):
    return tuple(F(c) for c in p)


def sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def det3(m):
    return dot(m[0], cross(m[1], m[2]))


def perm3(m):
    """Permanent of |m| (the determinant with every term made positive), a float."""
    a = [[abs(float(x)) for x in row] for row in m]
    return (a[0][0] * (a[1][1] * a[2][2] + a[1][2] * a[2][1])
            + a[0][1] * (a[1][0] * a[2][2] + a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] + a[1][1] * a[2][0]))


def solve_exact(m, rhs):
    """Exact solution of the square system ``m x = rhs`` (Gaussian elimination in Fractions);
    ``None`` when ``m`` is singular."""
    n = len(m)
    a = [list(row) + [r] for row, r in zip(m, rhs)]
    for c in range(n):
        piv = next((r for r in range(c, n) if a[r][c] != 0), None)
        if piv is None:
            return None
        a[c], a[piv] = a[piv], a[c]
        for r in range(n):
            if r != c and a[r][c] != 0:
                f = a[r][c] / a[c][c]
                a[r] = [x - f * y for x, y in zip(a[r], a[c])]
    return tuple(a[r][n] / a[r][r] for r in range(n))


def exact_circumsphere(pa, pb, pc, pd):
    """Exact circumcentre offset ``x`` (centre = ``pa + x``) of four points given as Fraction
    triples, with the matrix of edge vectors; ``None`` offset for coplanar points."""
    b, c, d = sub(pb, pa), sub(pc, pa), sub(pd, pa)
    m = (b, c, d)
    x = solve_exact(m, (dot(b, b) / 2, dot(c, c) / 2, dot(d, d) / 2))
    return x, m


def exact_triangle_circumcentre(pa, pb, pc):
    """Circumcentre of a triangle in its plane (``pa + s u + t v`` from the 2x2 Gram system);
    ``None`` for a degenerate triangle."""
    u, v = sub(pb, pa), sub(pc, pa)
    st = solve_exact(((dot(u, u), dot(u, v)), (dot(u, v), dot(v, v))), (dot(u, u) / 2, dot(v, v) / 2))
    if st is None:
        return None
    s, t = st
    return tuple(a + s * x + t * y for a, x, y in zip(pa, u, v))


# ------------------------------------------------------------------- triangulation facets
def is_infinite_row(row) -> bool:
    return bool(min(int(v) for v in row) < 0)


def facet_table(tet_vertices, tet_alive):
    """``{sorted vertex triple: [(t, i), (n, j)]}`` over the live tets (the infinite vertex is
    -1 and shared), found from vertex ids alone."""
    table: dict[tuple, list] = {}
    for t in np.flatnonzero(tet_alive):
        row = [int(v) for v in tet_vertices[t]]
        for i in range(4):
            key = tuple(sorted(row[:i] + row[i + 1:]))
            table.setdefault(key, []).append((int(t), i))
    for key, sides in table.items():
        assert len(sides) == 2, f"facet {key} has {len(sides)} sides: not a closed triangulation"
    return table


def other_side(table, tet_vertices, t, i):
    row = [int(v) for v in tet_vertices[t]]
    a, b = table[tuple(sorted(row[:i] + row[i + 1:]))]
    return b if a == (t, i) else a


# ------------------------------------------------------------------------------ references
def ref_snapshot_changed(tet_vertices, tet_alive, snap_vertices, snap_alive, n_tets):
    """Live tets whose vertices differ from a snapshot (or whose slot was dead in it), and the
    updated snapshot: what ``Triangulation.pop_changed`` must return (numpy, no loop)."""
    tv = np.asarray(tet_vertices)[:n_tets]
    alive = np.asarray(tet_alive)[:n_tets]
    differs = (tv != np.asarray(snap_vertices)[:n_tets]).any(axis=1)
    changed = alive & (~np.asarray(snap_alive)[:n_tets] | differs)
    new_snap = np.array(snap_vertices, copy=True)
    new_alive = np.array(snap_alive, copy=True)
    new_snap[:n_tets][alive] = tv[alive]
    new_alive[:n_tets] = alive
    return np.flatnonzero(changed).astype(np.int64), new_snap, new_alive


def ref_collect_bad_cells(c_bad, c_stuck, tet_alive, n_tets):
    c_bad = np.asarray(c_bad)[:n_tets]
    with np.errstate(invalid="ignore"):
        bad = c_bad > 0.0
    return np.flatnonzero(np.asarray(tet_alive)[:n_tets] & bad & ~np.asarray(c_stuck)[:n_tets]).astype(np.int64)


def ref_merge_bad_cells(a, b, c_bad, c_stuck, tet_alive, n_tets):
    """``merge_bad_cells``: the ids of ``a`` and ``b`` that ``collect_bad_cells`` would list."""
    keys = np.union1d(np.asarray(a, np.int64), np.asarray(b, np.int64))
    return np.intersect1d(keys, ref_collect_bad_cells(c_bad, c_stuck, tet_alive, n_tets)).astype(np.int64)


def ref_facet_segments_visit(table, tet_vertices, ids, labels):
    """What ``facet_segments`` must do for changed tets ``ids``.

    Returns
    -------
    rows : dict {frozenset of the two sides: (t, i, n, j)} of the facets it must report, with
        ``(t, i)`` a changed side (the smaller tet id when both sides changed)
    cleared : set of (t, i) whose ``restricted`` flag it must clear
    """
    changed = {int(t) for t in ids}
    rows, cleared = {}, set()
    for sides in table.values():
        (t, i), (n, j) = sides
        if t not in changed and n not in changed:
            continue
        if t in changed and n in changed:
            if n < t:
                (t, i), (n, j) = (n, j), (t, i)
        elif t not in changed:
            (t, i), (n, j) = (n, j), (t, i)
        t_inf = is_infinite_row(tet_vertices[t])
        n_inf = is_infinite_row(tet_vertices[n])
        if labels[t] == labels[n] or (t_inf and n_inf):
            cleared.update({(t, i), (n, j)})
        else:
            rows[frozenset({(t, i), (n, j)})] = (t, i, n, j)
    return rows, cleared


def outward_normal_exact(points, tet_vertices, f, fi):
    """Exact normal of facet ``fi`` of finite tet ``f``, pointing away from its fourth vertex."""
    row = [int(v) for v in tet_vertices[f]]
    p0, p1, p2 = (fvec(points[row[c]]) for c in FACE_VERTICES[fi])
    q = fvec(points[row[fi]])
    nrm = cross(sub(p1, p0), sub(p2, p0))
    if dot(nrm, sub(q, p0)) > 0:
        nrm = tuple(-x for x in nrm)
    return nrm


def ref_facet_shape_exact(pa, pb, pc, center):
    """Exact figures of triangle ``pa pb pc`` (Fraction triples) against a ball centre:
    ``rf2`` (the ball's squared radius through ``pa``), ``dist2`` (squared distance from the
    triangle's circumcentre, ``None`` when degenerate), ``sin2`` (squared sine of the smallest
    angle, 0 when degenerate) and ``n2`` (squared norm of ``(pb - pa) x (pc - pa)``)."""
    rf2 = dot(sub(center, pa), sub(center, pa))
    u, v = sub(pb, pa), sub(pc, pa)
    n = cross(u, v)
    n2 = dot(n, n)
    if n2 == 0:
        return rf2, None, Fraction(0), n2
    cc = exact_triangle_circumcentre(pa, pb, pc)
    dist2 = dot(sub(center, cc), sub(center, cc))
    e2 = sorted([dot(u, u), dot(v, v), dot(sub(pc, pb), sub(pc, pb))])
    # the smallest angle is opposite the shortest edge, between the two longer ones:
    # sin^2 = |u x v|^2 / (|e1|^2 |e2|^2) (Lagrange's identity with the area 2A = |u x v|)
    return rf2, dist2, n2 / (e2[1] * e2[2]), n2


def conflict_walk(start, p, tet_vertices, tet_neighbors, cc, r2, limit):
    """Breadth-first conflict walk of the refinement: from ``start`` over finite neighbours
    whose circumball strictly contains ``p``, expanding at most ``limit`` tets (``None``: all).

    Returns the list of tets found, in breadth-first order (neighbours in local index order).
    The in-ball test is the kernel's float expression ``|p - cc|^2 < r2`` evaluated in the same
    order, so that the reference decides exactly the same tets.
    """
    found = [int(start)]
    seen = {int(start)}
    queue = deque(found)
    expanded = 0
    while queue and (limit is None or expanded < limit):
        t = queue.popleft()
        expanded += 1
        for i in range(4):
            n = int(tet_neighbors[t, i])
            if n < 0 or n in seen or is_infinite_row(tet_vertices[n]):
                continue
            e0 = p[0] - cc[n, 0]
            e1 = p[1] - cc[n, 1]
            e2 = p[2] - cc[n, 2]
            if e0 * e0 + e1 * e1 + e2 * e2 < r2[n]:
                seen.add(n)
                found.append(n)
                queue.append(n)
    return found


def ref_select_independent(cand_points, cand_tet, order, use_encroachment, tet_vertices, tet_neighbors,
                           cc, r2, restricted, f_center, f_r2, f_refinable, claim_limit, claimed=()):
    """Greedy choice of candidates in ``order`` (the documented rule of ``select_independent``).

    A candidate walks its conflict region (:func:`conflict_walk`). With ``use_encroachment``
    the region is walked first, up to its first claimed tet (breadth-first), where the walk
    stops: the candidate then waits unless a facet it encroaches was met before; if ``p`` lies strictly inside the surface ball of a
    restricted facet of a walked tet, the largest such ball (first found on ties) decides: a
    facet that is not refinable drops the candidate, otherwise its centre replaces the
    candidate and a new walk starts at that facet's tet. The candidate is accepted unless a tet
    it examined (the first ``claim_limit`` of the walk, or the whole region for a first walk
    with the encroachment test) is claimed; an accepted candidate claims the first
    ``claim_limit`` tets of its walk, and the rest of what its walk found is doomed: with the
    encroachment test, a candidate whose own tet is doomed or claimed waits without a walk.

    Returns accepted, out_points, out_facet, dropped, the number of walks, per candidate the
    claimed tets (accepted ones) or the examined tets (others), the doomed tets left unclaimed,
    and the candidates that waited because their tet was doomed.
    """
    k_total = len(cand_points)
    accepted = np.zeros(k_total, bool)
    dropped = np.zeros(k_total, bool)
    out_points = np.full((k_total, 3), np.nan)
    out_facet = np.full((k_total, 2), -1, np.int64)
    claimed = set(claimed)
    doomed = set()
    waited = set()
    examined = {}
    walks = 0
    for k in order:
        k = int(k)
        p = tuple(float(x) for x in cand_points[k])
        start = int(cand_tet[k])
        if use_encroachment and start in doomed and start not in claimed:
            examined[k] = [start]
            waited.add(k)
            continue
        limit = None if use_encroachment else claim_limit
        walk = conflict_walk(start, p, tet_vertices, tet_neighbors, cc, r2, limit)
        walks += 1
        clash = False
        if use_encroachment:
            # the walk stops at the first claimed tet (breadth-first order): the candidate waits
            # unless a facet it encroaches was met before that
            hit = [n for n, t in enumerate(walk) if t in claimed]
            if hit:
                met = walk[hit[0]]
                walk, clash = walk[:hit[0]], True
            best, best_r2 = None, -1.0
            for t in walk:
                for i in range(4):
                    if restricted[t, i]:
                        e = [p[c] - f_center[t, i, c] for c in range(3)]
                        if e[0] * e[0] + e[1] * e[1] + e[2] * e[2] < f_r2[t, i] and f_r2[t, i] > best_r2:
                            best, best_r2 = (t, i), f_r2[t, i]
            if best is None and clash:  # its region reached a claimed tet: it waits
                examined[k] = walk + [met]
                continue
            if best is not None:
                if not f_refinable[best]:
                    dropped[k] = True
                    examined[k] = walk
                    continue
                p = tuple(float(x) for x in f_center[best])
                out_facet[k] = best
                limit = claim_limit
                walk = conflict_walk(best[0], p, tet_vertices, tet_neighbors, cc, r2, limit)
                walks += 1
        looked = walk if limit is None else walk[:limit]
        examined[k] = looked
        if claimed.intersection(looked):
            continue
        mine = walk[:claim_limit]
        claimed.update(mine)
        doomed.update(walk[claim_limit:])
        examined[k] = mine
        accepted[k] = True
        out_points[k] = p
    return accepted, out_points, out_facet, dropped, walks, examined, doomed - claimed, waited


def ref_collect_restricted_faces(table, tet_vertices, restricted, labels):
    """Sorted rows ``(a, b, c, la, lb, fin, fi)`` of every restricted facet once, taken from the
    smaller tet id unless that one is infinite (then from the other side)."""
    out = []
    for sides in table.values():
        (t, i), (n, j) = sorted(sides)
        if not restricted[t, i]:
            continue
        f, li = (n, j) if is_infinite_row(tet_vertices[t]) else (t, i)
        face = tuple(int(tet_vertices[f, c]) for c in FACE_VERTICES[li])
        la, lb = sorted((int(labels[t]), int(labels[n])))
        out.append(face + (la, lb, f, li))
    return sorted(out)
