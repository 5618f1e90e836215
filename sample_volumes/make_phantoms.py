"""Build the phantom label maps here: the analytic phantoms of ``oracles.phantoms``, rasterised,
and two synthetic label maps made with numpy/scipy (a 48-label partition of a box and a large
anisotropic abdominal map).

Usage: ``python sample_volumes/make_phantoms.py [--out DIR] [--only NAME ...]``. Deterministic:
the same files come out every time (fixed seeds, gzip without time stamp). The exact volumes,
areas and Betti numbers of each analytic phantom are printed (and available from
``oracles.phantoms``); for the synthetic maps, the voxel count and the number of 26-connected
components of every label.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from oracles import phantoms
from oracles.io import write_nifti

#: (file name, phantom, spacing in mm)
PHANTOMS = (
    ("phantom_nested_spheres_1mm.nii.gz", phantoms.nested_spheres(), 1.0),
    ("phantom_torus_0.5mm.nii.gz", phantoms.torus(), 0.5),
    ("phantom_three_junction_1mm.nii.gz", phantoms.three_junction(), 1.0),
    ("phantom_shepp_logan_1mm.nii.gz", phantoms.shepp_logan(), 1.0),
)


def _centred_affine(shape, spacing) -> np.ndarray:
    """Axis-aligned RAS affine with the given spacing and the volume centred on the origin."""
    sp = np.asarray(spacing, dtype=np.float64)
    affine = np.diag([*sp, 1.0])
    affine[:3, 3] = -0.5 * sp * (np.asarray(shape) - 1)
    return affine


def _world_axes(shape, affine):
    """World coordinate of the voxel centres along each (axis-aligned) index axis."""
    return [affine[d, d] * np.arange(shape[d]) + affine[d, 3] for d in range(3)]


# ---------------------------------------------------------------------------------------------
# A many-label partition of a box


def partition_48labels(*, shape=(160, 150, 140), spacing=1.0, n_labels=48, min_distance=24.0,
                       seed=20261214) -> tuple[np.ndarray, np.ndarray]:
    """Random Voronoi partition of a box into ``n_labels`` convex cells, no background inside.

    Seeds are drawn uniformly in the box by dart throwing (no two closer than ``min_distance``
    mm, so no cell is tiny); every voxel takes the label (1..n_labels, in random order) of its
    nearest seed. Cells meet three by three along junction curves and four by four at corners,
    and the cells next to the box's faces are cut by the image border (background outside).

    Returns
    -------
    array : (I, J, K) uint8
    affine : (4, 4) float64
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    affine = _centred_affine(shape, [spacing] * 3)
    axes = _world_axes(shape, affine)
    lo = np.array([a[0] for a in axes]) - 0.5 * spacing
    hi = np.array([a[-1] for a in axes]) + 0.5 * spacing
    seeds: list[np.ndarray] = []
    while len(seeds) < n_labels:
        p = lo + (hi - lo) * rng.random(3)
        if all(np.linalg.norm(p - q) >= min_distance for q in seeds):
            seeds.append(p)
    values = rng.permutation(n_labels) + 1
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    _, nearest = cKDTree(np.array(seeds)).query(grid)
    return values[nearest].reshape(shape).astype(np.uint8), affine


# ---------------------------------------------------------------------------------------------
# A large anisotropic abdominal label map

ABDOMEN_LABELS = {0: "background (air)", 1: "body (soft tissue)", 2: "liver",
                  3: "vessel tree (portal-vein-like)", 4: "tumour", 5: "calcifications"}


def _smooth_noise(rng, lo, hi, *, cell=4.0, sigma=3.0):
    """A smooth random field of unit standard deviation over the box [lo, hi] (mm).

    Gaussian-filtered white noise on a coarse grid of ``cell`` mm, sampled trilinearly; returns
    ``f(points (N, 3)) -> (N,)``.
    """
    from scipy import ndimage as ndi

    n = np.ceil((hi - lo) / cell).astype(int) + 3
    field = ndi.gaussian_filter(rng.standard_normal(n), sigma, mode="wrap")
    field /= field.std()

    def f(points):
        idx = (np.asarray(points, dtype=np.float64) - lo) / cell + 1.0
        return ndi.map_coordinates(field, idx.T, order=1, mode="nearest")

    return f


def _liver_field(rng, lo, hi):
    """Smooth implicit liver (> 0 inside): a soft union of three ellipsoids (right lobe, left
    lobe across the midline, posterior bulge) with a low-frequency random perturbation."""
    lobes = [  # centre (mm), semi-axes (mm)
        (np.array([-55.0, 5.0, 0.0]), np.array([74.0, 66.0, 37.0])),
        (np.array([10.0, 28.0, 6.0]), np.array([60.0, 34.0, 25.0])),
        (np.array([-85.0, -20.0, -8.0]), np.array([34.0, 38.0, 28.0])),
    ]
    noise = _smooth_noise(rng, lo, hi, cell=4.0, sigma=3.0)  # ~12 mm correlation length

    def f(points):
        points = np.asarray(points, dtype=np.float64)
        terms = np.stack([1.0 - (((points - c) / s) ** 2).sum(axis=1) for c, s in lobes])
        beta = 6.0
        top = terms.max(axis=0)
        union = top + np.log(np.exp(beta * (terms - top)).sum(axis=0)) / beta
        return union + 0.06 * noise(points)

    return f


def _tree_segments(rng, liver, *, r_max=4.0, r_min=1.0, generations=7):
    """Segments ``(p0, p1, radius)`` of a branching tree: a trunk entering the slab from below
    and reaching the liver's hilum, then binary branching inside the liver, radius falling
    geometrically from ``r_max`` to ``r_min`` over ``generations``; branches that would leave
    the liver are turned (up to 20 tries) or stopped."""
    trunk = [np.array([5.0, -15.0, -60.0]), np.array([-8.0, -6.0, -28.0]), np.array([-30.0, 2.0, -10.0])]
    segments = [(trunk[0], trunk[1], r_max), (trunk[1], trunk[2], r_max)]
    radii = r_max * (r_min / r_max) ** (np.arange(generations) / (generations - 1))

    def perpendicular(d):
        a = np.cross(d, rng.standard_normal(3))
        return a / np.linalg.norm(a)

    def rotate(d, axis, angle):  # Rodrigues
        return d * np.cos(angle) + np.cross(axis, d) * np.sin(angle) + axis * (axis @ d) * (1 - np.cos(angle))

    def grow(p, d, g):
        if g >= generations:
            return
        r = radii[g]
        axis = perpendicular(d)
        spread = np.deg2rad(rng.uniform(25.0, 40.0))
        for side in (+1.0, -1.0):
            for _ in range(20):
                c = rotate(d, axis, side * spread)
                c = rotate(c, d, rng.uniform(-0.4, 0.4))  # twist the branching plane a little
                length = (4.0 + rng.uniform(0.0, 2.0)) * r + 6.0
                q = p + length * c
                along = p + np.linspace(0.25, 1.0, 4)[:, None] * (q - p)
                if np.all(liver(along) > 0.12):  # keep well inside the organ
                    segments.append((p, q, r))
                    grow(q, c, g + 1)
                    break
                axis = perpendicular(d)

    # at the hilum the trunk splits into a right and a left branch (as the portal vein does),
    # each of which then branches at random
    for target in (np.array([-75.0, 0.0, 6.0]), np.array([25.0, 28.0, 8.0])):
        d = target - trunk[2]
        d /= np.linalg.norm(d)
        q = trunk[2] + (7.0 * radii[1] + 6.0) * d
        segments.append((trunk[2], q, radii[1]))
        grow(q, d, 2)
    return segments


def _paint_capsule(array, axes, p0, p1, radius, value):
    """Set to ``value`` the voxels whose centre lies within ``radius`` of the segment [p0, p1]."""
    lo, hi = np.minimum(p0, p1) - radius, np.maximum(p0, p1) + radius
    sl, sub = [], []
    for d in range(3):
        a = axes[d]
        i0, i1 = np.searchsorted(a, lo[d]), np.searchsorted(a, hi[d], side="right")
        if i0 >= i1:
            return
        sl.append(slice(i0, i1))
        sub.append(a[i0:i1])
    x, y, z = np.meshgrid(*sub, indexing="ij", sparse=True)
    v = p1 - p0
    t = np.clip(((x - p0[0]) * v[0] + (y - p0[1]) * v[1] + (z - p0[2]) * v[2]) / (v @ v), 0.0, 1.0)
    dist2 = (x - p0[0] - t * v[0]) ** 2 + (y - p0[1] - t * v[1]) ** 2 + (z - p0[2] - t * v[2]) ** 2
    array[tuple(sl)][dist2 <= radius**2] = value


def abdomen(*, shape=(512, 384, 64), spacing=(0.7, 0.7, 1.5), seed=20261215):
    """Abdominal-like label map (labels :data:`ABDOMEN_LABELS`), 0.7 x 0.7 x 1.5 mm.

    - 1 body: a super-ellipse cross-section (semi-axes about 158 x 112 mm, exponent 2.3) through
      every slice (cut by the top and bottom of the slab), air around it in-plane;
    - 2 liver: a smooth blob (soft union of three ellipsoids, randomly perturbed), about 0.9 l,
      inside the body and the slab;
    - 3 vessels: a branching tree of round tubes (capsules), trunk radius 4 mm entering through the
      bottom face of the slab, seven generations of radius 4 mm down to 1 mm (1.4 to 5.7 voxels
      in-plane, 0.7 to 2.7 slices), branching inside the liver;
    - 4 tumour: a lumpy ball (radius 16 mm +- 15 %) inside the liver; vessels cross it;
    - 5 calcifications: twelve small blobs, 2 to 6 voxels across in-plane and 2 or 3 slices
      thick: eight in the liver, three in the tumour, one in soft tissue beside the trunk.

    Returns
    -------
    array : (I, J, K) uint8
    affine : (4, 4) float64
    """
    from scipy import ndimage as ndi

    rng = np.random.default_rng(seed)
    affine = _centred_affine(shape, spacing)
    axes = _world_axes(shape, affine)
    lo = np.array([a[0] for a in axes])
    hi = np.array([a[-1] for a in axes])
    array = np.zeros(shape, np.uint8)

    # 1 body, slice by slice (the outline drifts a little along z)
    x, y = np.meshgrid(axes[0], axes[1], indexing="ij")
    for k, z in enumerate(axes[2]):
        a = 158.0 + 4.0 * np.sin(z / 30.0)
        b = 112.0 + 2.0 * np.cos(z / 25.0)
        inside = (np.abs(x) / a) ** 2.3 + (np.abs(y - 5.0) / b) ** 2.3 <= 1.0
        array[:, :, k][inside] = 1

    # 2 liver, evaluated in its bounding box only
    liver = _liver_field(rng, lo, hi)
    box = [(-140.0, 80.0), (-75.0, 80.0), (-45.0, 45.0)]
    sl = tuple(slice(np.searchsorted(axes[d], box[d][0]), np.searchsorted(axes[d], box[d][1], side="right"))
               for d in range(3))
    sub = [axes[d][sl[d]] for d in range(3)]
    grid = np.stack(np.meshgrid(*sub, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = (liver(grid) > 0).reshape([len(s) for s in sub])
    array[sl][inside] = 2

    # 4 tumour: lumpy ball inside the liver
    centre, radius = np.array([-75.0, 20.0, 4.0]), 16.0
    lumps = _smooth_noise(rng, centre - 40, centre + 40, cell=3.0, sigma=2.0)
    r = int(np.ceil(radius * 1.3 / min(spacing)))
    c_idx = [int(np.argmin(np.abs(axes[d] - centre[d]))) for d in range(3)]
    sl = tuple(slice(max(0, c_idx[d] - r), min(shape[d], c_idx[d] + r + 1)) for d in range(3))
    sub = [axes[d][sl[d]] for d in range(3)]
    grid = np.stack(np.meshgrid(*sub, indexing="ij"), axis=-1).reshape(-1, 3)
    rho = np.linalg.norm(grid - centre, axis=1)
    direction = (grid - centre) / np.maximum(rho, 1e-9)[:, None]
    bound = radius * (1.0 + 0.15 * np.clip(lumps(centre + radius * direction), -2.0, 2.0))
    tumour = (rho <= bound).reshape([len(s) for s in sub]) & (array[sl] == 2)
    array[sl][tumour] = 4

    # 3 vessel tree (over body, liver and tumour)
    segments = _tree_segments(rng, liver)
    for p0, p1, rad in segments:
        _paint_capsule(array, axes, p0, p1, rad, 3)

    # 5 calcifications: ellipsoids in index space, d voxels across in-plane, 2-3 slices thick
    diameters = [2, 3, 4, 5, 6, 2, 3, 4, 5, 6, 3, 4]
    where = ["liver"] * 8 + ["tumour"] * 3 + ["body"]
    vessels = array == 3
    clearance = ndi.distance_transform_edt(~vessels, sampling=spacing)
    taken = np.zeros(shape, bool)
    host_label = {"liver": 2, "tumour": 4, "body": 1}
    trunk_mid = 0.5 * (segments[0][0] + segments[0][1])
    for d, host in zip(diameters, where):
        slices = max(2, int(round(d * spacing[0] / spacing[2])))
        half = np.array([d / 2.0, d / 2.0, slices / 2.0])
        candidates = np.flatnonzero(array == host_label[host])
        for _ in range(2000):
            if host == "body":  # beside the trunk, as a calcified vessel wall
                p = trunk_mid + rng.uniform(-12.0, 12.0, 3) * [1.0, 1.0, 0.5]
            else:
                p = np.array([axes[k][i] for k, i in
                              enumerate(np.unravel_index(candidates[rng.integers(len(candidates))], shape))])
            # corner-aligned centre for even extents, voxel-centred for odd ones
            c = np.array([np.searchsorted(axes[k], p[k]) for k in range(3)], dtype=np.float64)
            c -= np.where(np.array([d, d, slices]) % 2 == 0, 0.5, 0.0)
            i0 = np.floor(c - half + 0.5).astype(int) - 1
            i1 = np.ceil(c + half - 0.5).astype(int) + 2
            if np.any(i0 < 0) or np.any(i1 > np.array(shape)):
                continue
            box = tuple(slice(i0[k], i1[k]) for k in range(3))
            ii, jj, kk = np.meshgrid(*[np.arange(i0[k], i1[k]) for k in range(3)], indexing="ij", sparse=True)
            blob = (((ii - c[0]) / (half[0] - 0.05)) ** 2 + ((jj - c[1]) / (half[1] - 0.05)) ** 2
                    + ((kk - c[2]) / (half[2] - 0.05)) ** 2) <= 1.0 + 1e-9
            # the blob and a margin around it (2 voxels in-plane, 1 slice) must lie in its host,
            # away from vessels and from the other calcifications
            pad = (2, 2, 1)
            margin = tuple(slice(max(0, i0[k] - pad[k]), min(shape[k], i1[k] + pad[k])) for k in range(3))
            if not np.all(array[margin] == host_label[host]) or taken[margin].any():
                continue
            if host != "body" and clearance[box][blob].min() < 3.0:
                continue
            array[box][blob] = 5
            taken[box] |= blob
            break
        else:
            raise RuntimeError(f"no room for a {d}-voxel calcification in the {host}")
    return array, affine


#: (file name, builder () -> (array, affine))
LABEL_MAPS = (
    ("phantom_partition_48labels_1mm.nii.gz", partition_48labels),
    ("phantom_abdomen_0.7x1.5mm.nii.gz", abdomen),
)


def describe(array: np.ndarray) -> list[tuple[int, int, int]]:
    """``[(label, voxels, 26-connected components)]`` of every label but 0."""
    from scipy import ndimage as ndi

    rows = []
    objects = ndi.find_objects(array.astype(np.int32))
    for label, box in enumerate(objects, start=1):
        if box is None:
            continue
        mask = array[box] == label
        _, n = ndi.label(mask, structure=np.ones((3, 3, 3), bool))
        rows.append((label, int(mask.sum()), int(n)))
    return rows


def main(argv=None) -> int:
    names = [name for name, _, _ in PHANTOMS] + [name for name, _ in LABEL_MAPS]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent, help="output directory")
    parser.add_argument("--only", nargs="+", choices=names, metavar="NAME",
                        help=f"build only these files (of {', '.join(names)})")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    wanted = set(args.only or names)
    for name, phantom, spacing in PHANTOMS:
        if name not in wanted:
            continue
        path = phantom.save(args.out / name, spacing=spacing)
        image = phantom.rasterize(spacing)
        print(f"{path.name}: shape {image.shape}, spacing {spacing} mm, {path.stat().st_size / 1024:.0f} kB")
        voxel = image.label_volumes()
        for label, exact in sorted(phantom.exact_volumes().items()):
            print(f"  label {label}: exact volume {exact:12.2f} mm^3, voxels {voxel.get(label, 0.0):12.2f} mm^3")
        for pair, area in sorted(phantom.exact_areas().items()):
            print(f"  patch {pair}: area {area:10.2f} mm^2, Betti {phantom.betti()[pair]}")
    for name, build in LABEL_MAPS:
        if name not in wanted:
            continue
        array, affine = build()
        path = write_nifti(array, affine, args.out / name)
        spacing = np.abs(np.diag(affine)[:3])
        print(f"{path.name}: shape {array.shape} ({array.size:,} voxels), spacing "
              f"{' x '.join(f'{s:g}' for s in spacing)} mm, {path.stat().st_size / 1024:.0f} kB")
        print(f"  label 0: {int((array == 0).sum()):,} voxels")
        for label, voxels, components in describe(array):
            print(f"  label {label}: {voxels:,} voxels ({voxels * np.prod(spacing):,.1f} mm^3), "
                  f"{components} component(s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
