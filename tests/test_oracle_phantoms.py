"""Phantoms: exact volumes, areas, topology, distances, sampling, rasterisation, seeds."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from oracles import LabeledImage, LabelOracle, OracleError, phantoms
from oracles.phantoms import SHEPP_LOGAN_ELLIPSOIDS, ellipsoid_area


def all_phantoms():
    return [
        phantoms.nested_spheres(),
        phantoms.torus(),
        phantoms.three_junction(),
        phantoms.shepp_logan(resolution=1.5),
    ]


PHANTOMS = {p.name: p for p in all_phantoms()}


@pytest.fixture(params=sorted(PHANTOMS))
def phantom(request):
    return PHANTOMS[request.param]


def test_is_an_oracle(phantom):
    assert isinstance(phantom, LabelOracle)
    assert set(phantom.exact_volumes()) == set(phantom.label_values.tolist())
    assert set(phantom.exact_areas()) == set(phantom.betti())
    assert len(phantom.label_values) >= (5 if phantom.name == "shepp_logan" else 1)


def test_volumes_monte_carlo(phantom):
    rng = np.random.default_rng(0)
    lo, hi = phantom.bbox
    n = 400_000
    labs = phantom.labels(rng.uniform(lo, hi, (n, 3)))
    box = float(np.prod(hi - lo))
    for lab, vol in phantom.exact_volumes().items():
        p = vol / box
        est = np.count_nonzero(labs == lab) / n
        sigma = math.sqrt(p * (1 - p) / n)
        assert abs(est - p) < 5 * sigma + 1e-12, (lab, est * box, vol)


def test_rasterised_volumes_converge(phantom):
    """Voxel-count volumes approach the exact ones; each error stays within the band of
    voxels the interfaces cut (half a spacing times the label's boundary area)."""
    exact = phantom.exact_volumes()
    boundary = {k: 0.0 for k in exact}
    for (a, b), area in phantom.exact_areas().items():
        for lab in (a, b):
            if lab:
                boundary[lab] += area
    errors = []
    for factor in (4.0, 2.0, 1.0):
        h = factor * phantom.resolution
        vols = phantom.rasterize(h).label_volumes()
        err = {k: abs(vols.get(k, 0.0) - v) for k, v in exact.items()}
        for k in exact:
            assert err[k] <= 0.5 * h * boundary[k], (k, h, err[k])
        errors.append(sum(err[k] / exact[k] for k in exact))
    assert errors[2] < errors[1] < errors[0]


def _mesh_euler(mask, spacing):
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(np.pad(mask.astype(np.float32), 1), 0.5, spacing=spacing)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    n_edges = len(np.unique(edges, axis=0))
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(verts),) * 2)
    n_comp = connected_components(graph, directed=False)[0]
    return len(verts) - n_edges + len(faces), n_comp


@pytest.mark.parametrize(
    "name,label,pair", [("torus", 1, (0, 1)), ("nested_spheres", 1, (1, 2)), ("shepp_logan", 6, (2, 6)), ("shepp_logan", 3, (2, 3))]
)
def test_betti_numbers_match_rasterised_topology(name, label, pair):
    ph = PHANTOMS[name]
    img = ph.rasterize(ph.resolution * (2.0 / 3.0 if name == "shepp_logan" else 1.0), interpolation="nearest")
    euler, comps = _mesh_euler(img.array == label, tuple(img.spacing))
    b0, b1, b2 = ph.betti()[pair]
    assert euler == b0 - b1 + b2
    assert comps == b0


def test_areas_from_thin_shell_volume(phantom):
    """Sum of interface areas = lim vol{d < eps} / (2 eps), estimated on a fine grid."""
    lo, hi = phantom.bbox
    h = phantom.resolution / 1.5
    axes = [np.arange(lo[d] + h / 2, hi[d], h) for d in range(3)]
    total = 0
    eps = phantom.resolution
    for x in axes[0]:
        yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), -1).reshape(-1, 2)
        pts = np.column_stack([np.full(len(yz), x), yz])
        total += np.count_nonzero(phantom.distance_to_interface(pts) < eps)
    est = total * h**3 / (2 * eps)
    exact = sum(phantom.exact_areas().values())
    assert est == pytest.approx(exact, rel=0.02)


def test_ellipsoid_area_against_quadrature():
    for axes in [(3.0, 2.0, 1.0), (5.0, 5.0, 1.0), (4.0, 1.0, 1.0), (2.0, 2.0, 2.0), (1.0, 7.0, 3.0)]:
        a, b, c = axes

        def element(theta, phi):
            st, ct, sp, cp = math.sin(theta), math.cos(theta), math.sin(phi), math.cos(phi)
            # |r_theta x r_phi| for r = (a st cp, b st sp, c ct)
            return st * math.sqrt((b * c * st * cp) ** 2 + (a * c * st * sp) ** 2 + (a * b * ct) ** 2)

        ref, _ = integrate.dblquad(element, 0, 2 * math.pi, 0, math.pi, epsabs=1e-10)
        assert ellipsoid_area(axes) == pytest.approx(ref, rel=1e-8)


def test_sample_interface_on_the_interfaces(phantom):
    pts, pairs = phantom.sample_interface(3000, seed=1)
    assert pts.shape == (3000, 3) and pairs.shape == (3000, 2) and pairs.dtype == np.int32
    assert np.all(phantom.distance_to_interface(pts) < 1e-9)
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    r = 1e-3 * phantom.resolution
    for k in rng.choice(len(pts), 200, replace=False):
        around = phantom.labels(pts[k] + r * dirs)
        assert pairs[k, 0] in around and pairs[k, 1] in around, (pts[k], pairs[k])
    # uniform by area: the share of each patch matches its area
    areas = phantom.exact_areas()
    total = sum(areas.values())
    for pair, area in areas.items():
        share = np.mean((pairs[:, 0] == pair[0]) & (pairs[:, 1] == pair[1]))
        assert share == pytest.approx(area / total, abs=4 * math.sqrt(area / total / 3000) + 1e-3)


def test_distance_exact_for_spheres_and_planes():
    rng = np.random.default_rng(3)
    for ph in (PHANTOMS["nested_spheres"], PHANTOMS["three_junction"], PHANTOMS["torus"]):
        lo, hi = ph.bbox
        q = rng.uniform(lo, hi, (100, 3))
        d = ph.distance_to_interface(q)
        dense, _ = ph.sample_interface(100_000, seed=4)
        brute = np.array([np.sqrt(np.min(np.sum((dense - p) ** 2, axis=1))) for p in q])
        assert np.all(d <= brute + 1e-9)
        # the dense sample is ~0.4 mm apart
        assert np.all(brute - d < 0.6)


def test_distance_first_order_for_ellipsoids():
    ph = PHANTOMS["shepp_logan"]
    pts, _ = ph.sample_interface(2000, seed=5)
    rng = np.random.default_rng(6)
    offset = rng.normal(size=pts.shape)
    offset *= (0.2 * ph.resolution / np.linalg.norm(offset, axis=1))[:, None]
    d = ph.distance_to_interface(pts + offset)
    assert np.all(d <= 0.2 * ph.resolution * 1.05)


def test_shepp_logan_nesting_is_strict():
    ph = phantoms.shepp_logan()
    shapes = ph.functions
    parents = [e[1] for e in SHEPP_LOGAN_ELLIPSOIDS]
    for k, shape in enumerate(shapes):
        surface = phantoms._EllipsoidSurface(shape, (0, 0)).sample(4000, np.random.default_rng(k))
        if parents[k] >= 0:
            assert np.all(shapes[parents[k]](surface) < -0.01), k
        for j, other in enumerate(shapes):
            if j != k and parents[j] == parents[k]:
                assert np.all(other(surface) > 0.01), (k, j)


def test_three_junction_meets_along_a_circle():
    ph = phantoms.three_junction(radius=20.0, cut=4.0)
    rim = math.sqrt(20.0**2 - 4.0**2)
    t = np.linspace(0, 2 * math.pi, 50)
    circle = np.column_stack([rim * np.cos(t), rim * np.sin(t), np.full_like(t, 4.0)])
    rng = np.random.default_rng(7)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    for p in circle:
        assert set(ph.labels(p + 0.05 * dirs).tolist()) == {1, 2, 3}
    areas = ph.exact_areas()
    assert areas[(1, 2)] == pytest.approx(math.pi * rim**2)
    assert areas[(1, 3)] + areas[(2, 3)] == pytest.approx(4 * math.pi * 400.0)


def test_seeds_on_every_interface_component(phantom):
    points, pairs = phantom.seed_points()
    assert np.all(pairs[:, 0] < pairs[:, 1])
    assert np.all(phantom.distance_to_interface(points) < 1e-2 * phantom.resolution)
    for piece in phantom._pieces:
        sel = (pairs[:, 0] == piece.pair[0]) & (pairs[:, 1] == piece.pair[1])
        assert sel.any(), piece.pair
        assert piece.distance(points[sel]).min() < 1e-2 * phantom.resolution, piece.pair


def test_rasterize_and_save(tmp_path):
    from oracles import read_labels

    ph = phantoms.torus(R=10.0, r=4.0)
    img = ph.rasterize(1.0)
    assert isinstance(img, LabeledImage)
    lo, hi = ph.bbox
    ilo, ihi = img.bbox
    assert np.all(ilo <= lo + 1e-9) and np.all(ihi >= hi - 1e-9)
    path = ph.save(tmp_path / "torus.nii.gz", spacing=1.0)
    arr, aff = read_labels(path)
    np.testing.assert_array_equal(arr, img.array)
    np.testing.assert_allclose(aff, img.affine, atol=1e-5)


def test_bad_phantom_arguments():
    with pytest.raises(OracleError, match="radii"):
        phantoms.nested_spheres((3.0, 2.0, 4.0))
    with pytest.raises(OracleError, match="r"):
        phantoms.torus(R=2.0, r=3.0)
    with pytest.raises(OracleError, match="cut"):
        phantoms.three_junction(radius=5.0, cut=6.0)
    with pytest.raises(OracleError, match="scale"):
        phantoms.shepp_logan(scale=-1.0)
    with pytest.raises(OracleError, match="n"):
        phantoms.torus().sample_interface(-3)
