"""Analytic multi-label phantoms with exact volumes, interface areas and topology.

Every phantom is an :class:`oracles.implicit.Implicit` oracle (lengths in mm) that also knows
its ground truth: ``exact_volumes()``, ``exact_areas()`` and ``betti()`` per interface patch
(label pair ``(a, b)``, ``a < b``, 0 = outside), ``distance_to_interface(points)`` and
``sample_interface(n)``; ``rasterize(spacing)`` turns it into a :class:`LabeledImage` and
``save(path, spacing=...)`` into a NIfTI file.

- :func:`nested_spheres`: three concentric labels (three spheres).
- :func:`torus`: one genus-1 region.
- :func:`three_junction`: a ball cut by a plane into two labels inside a third (shell)
  label: three labels meet along one circle; every volume and area is a closed formula
  (spherical caps, a disk).
- :func:`shepp_logan`: a Shepp-Logan-like head of nine ellipsoids and six labels, strictly
  nested or disjoint, so that every volume is a difference of ellipsoid volumes and every
  interface area is a sum of ellipsoid surface areas (Legendre's elliptic-integral formula).
"""
from __future__ import annotations

import logging
import math
from collections import defaultdict

import numpy as np
from scipy import special

from .base import OracleError, as_points, check_positive, check_vec3
from .image import LabeledImage
from .implicit import Ellipsoid, HalfSpace, Implicit, Sphere, Torus, intersection
from .io import write_nifti

logger = logging.getLogger(__name__)

__all__ = ["Phantom", "nested_spheres", "torus", "three_junction", "shepp_logan", "ellipsoid_area"]


# ----------------------------------------------------------------------------------------
# interface pieces: exact area, distance and area-uniform sampling


class _SphereZone:
    """The part of a sphere above (``side=+1``) or below (``-1``) the plane ``z = c_z + cut``,
    or the whole sphere (``side=0``)."""

    def __init__(self, center, radius, pair, *, cut=0.0, side=0):
        self.center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)
        self.pair = pair
        self.cut = float(cut)
        self.side = side

    @property
    def area(self) -> float:
        r, h = self.radius, self.cut
        if self.side == 0:
            return 4.0 * math.pi * r * r
        return 2.0 * math.pi * r * (r - h if self.side > 0 else r + h)

    def distance(self, points) -> np.ndarray:
        q = points - self.center
        norm = np.sqrt(np.sum(q * q, axis=1))
        radial = np.abs(norm - self.radius)
        if self.side == 0:
            return radial
        with np.errstate(invalid="ignore", divide="ignore"):
            proj_z = np.where(norm > 0, self.radius * q[:, 2] / norm, self.cut)
        in_zone = self.side * (proj_z - self.cut) >= 0
        rim = math.sqrt(max(self.radius**2 - self.cut**2, 0.0))
        rho = np.hypot(q[:, 0], q[:, 1])
        to_rim = np.hypot(rho - rim, q[:, 2] - self.cut)
        return np.where(in_zone, radial, to_rim)

    def sample(self, n, rng) -> np.ndarray:
        # Archimedes: the area of a sphere zone is uniform in z
        r = self.radius
        zlo, zhi = -r, r
        if self.side > 0:
            zlo = self.cut
        elif self.side < 0:
            zhi = self.cut
        z = rng.uniform(zlo, zhi, n)
        phi = rng.uniform(0.0, 2.0 * math.pi, n)
        rho = np.sqrt(np.maximum(r * r - z * z, 0.0))
        return self.center + np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


class _Disk:
    """The disk ``z = c_z + cut``, ``rho <= radius`` (normal along z)."""

    def __init__(self, center, radius, pair, *, cut=0.0):
        self.center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)
        self.pair = pair
        self.cut = float(cut)

    @property
    def area(self) -> float:
        return math.pi * self.radius**2

    def distance(self, points) -> np.ndarray:
        q = points - self.center
        rho = np.hypot(q[:, 0], q[:, 1])
        dz = q[:, 2] - self.cut
        return np.where(rho <= self.radius, np.abs(dz), np.hypot(rho - self.radius, dz))

    def sample(self, n, rng) -> np.ndarray:
        rho = self.radius * np.sqrt(rng.uniform(0.0, 1.0, n))
        phi = rng.uniform(0.0, 2.0 * math.pi, n)
        z = np.full(n, self.cut)
        return self.center + np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


class _TorusSurface:
    def __init__(self, center, R, r, pair):
        self.center = np.asarray(center, dtype=np.float64)
        self.R = float(R)
        self.r = float(r)
        self.pair = pair

    @property
    def area(self) -> float:
        return 4.0 * math.pi**2 * self.R * self.r

    def distance(self, points) -> np.ndarray:
        q = points - self.center
        rho = np.hypot(q[:, 0], q[:, 1])
        return np.abs(np.hypot(rho - self.R, q[:, 2]) - self.r)

    def sample(self, n, rng) -> np.ndarray:
        # tube angle theta has density proportional to R + r cos(theta): rejection sampling
        out = np.empty(0)
        while out.size < n:
            theta = rng.uniform(0.0, 2.0 * math.pi, 2 * n + 16)
            accept = rng.uniform(0.0, self.R + self.r, theta.size) < self.R + self.r * np.cos(theta)
            out = np.concatenate([out, theta[accept]])
        theta = out[:n]
        phi = rng.uniform(0.0, 2.0 * math.pi, n)
        rho = self.R + self.r * np.cos(theta)
        return self.center + np.stack([rho * np.cos(phi), rho * np.sin(phi), self.r * np.sin(theta)], axis=1)


def ellipsoid_area(axes) -> float:
    """Surface area of an ellipsoid with semi-axes ``axes``, by Legendre's formula.

    With ``a >= b >= c``, ``phi = arccos(c / a)`` and ``m = a^2 (b^2 - c^2) / (b^2 (a^2 - c^2))``:
    ``S = 2 pi c^2 + 2 pi a b / sin(phi) * (E(phi, m) sin^2(phi) + F(phi, m) cos^2(phi))``
    (incomplete elliptic integrals of the first and second kind).
    """
    a, b, c = sorted((float(x) for x in axes), reverse=True)
    if a - c <= 1e-12 * a:
        return 4.0 * math.pi * a * a
    phi = math.acos(c / a)
    m = a * a * (b * b - c * c) / (b * b * (a * a - c * c))
    s = math.sin(phi)
    return 2.0 * math.pi * c * c + 2.0 * math.pi * a * b / s * (
        special.ellipeinc(phi, m) * s * s + special.ellipkinc(phi, m) * math.cos(phi) ** 2
    )


class _EllipsoidSurface:
    """Distance to an ellipsoid by the first-order estimate ``|F| / |grad F|`` of
    ``F(q) = |q / axes| - 1``: exact for spheres, within O(d^2 / curvature radius) otherwise
    (and the smallest semi-axis at the centre)."""

    def __init__(self, ellipsoid: Ellipsoid, pair):
        self.ellipsoid = ellipsoid
        self.pair = pair

    @property
    def area(self) -> float:
        return ellipsoid_area(self.ellipsoid.axes)

    def distance(self, points) -> np.ndarray:
        e = self.ellipsoid
        q = e.local(points)
        s = np.sqrt(np.sum((q / e.axes) ** 2, axis=1))
        g = np.sqrt(np.sum((q / e.axes**2) ** 2, axis=1))
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.abs(s - 1.0) * s / g
        return np.where(g > 0, d, e.axes.min())

    def sample(self, n, rng) -> np.ndarray:
        # map the unit sphere by diag(axes) and accept with the area-element ratio
        # abc * |u / axes| (relative to its maximum abc / min(axes))
        e = self.ellipsoid
        out = np.empty((0, 3))
        while out.shape[0] < n:
            u = rng.normal(size=(2 * n + 16, 3))
            u /= np.linalg.norm(u, axis=1)[:, None]
            ratio = np.sqrt(np.sum((u / e.axes) ** 2, axis=1)) * e.axes.min()
            out = np.concatenate([out, u[rng.uniform(0.0, 1.0, ratio.size) < ratio]])
        local = out[:n] * e.axes
        return local @ e.rotation.T + e.center


# ----------------------------------------------------------------------------------------
# the phantom oracle


class Phantom(Implicit):
    """An implicit oracle with known ground truth (see the module docstring).

    Parameters
    ----------
    functions, labels, bbox, resolution, priorities
        As for :class:`oracles.implicit.Implicit`.
    volumes : dict label -> float
        Exact volume of each label.
    pieces : list
        Interface pieces, each with ``pair``, ``area``, ``distance(points)`` and
        ``sample(n, rng)``; together they form the whole interface set.
    betti : dict (a, b) -> (b0, b1, b2)
        Betti numbers of each interface patch (a closed set).
    name : str
    """

    def __init__(self, functions, *, labels, bbox, resolution, priorities=None, volumes, pieces, betti, name):
        super().__init__(functions, labels=labels, bbox=bbox, resolution=resolution, priorities=priorities)
        self._volumes = {int(k): float(v) for k, v in volumes.items()}
        self._pieces = list(pieces)
        self._betti = {tuple(k): tuple(v) for k, v in betti.items()}
        self.name = name

    def exact_volumes(self) -> dict[int, float]:
        """Exact volume of each non-zero label (mm^3)."""
        return dict(self._volumes)

    def exact_areas(self) -> dict[tuple[int, int], float]:
        """Exact area of each interface patch ``(a, b)``, ``a < b`` (mm^2)."""
        areas: dict[tuple[int, int], float] = defaultdict(float)
        for piece in self._pieces:
            areas[piece.pair] += piece.area
        return dict(areas)

    def betti(self) -> dict[tuple[int, int], tuple[int, int, int]]:
        """Betti numbers ``(b0, b1, b2)`` of each interface patch."""
        return dict(self._betti)

    def distance_to_interface(self, points) -> np.ndarray:
        """Unsigned distance ``(N,)`` from world points to the union of all interfaces
        (exact for spheres, tori, caps and disks; first-order for ellipsoids)."""
        pts = as_points(points)
        return np.minimum.reduce([piece.distance(pts) for piece in self._pieces])

    def sample_interface(self, n: int, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points on the true interfaces, uniform by area, with their label pairs.

        Returns
        -------
        points : (n, 3) float64
        pairs : (n, 2) int32
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise OracleError(f"n: expected a non-negative integer, got {n!r}")
        rng = np.random.default_rng(seed)
        areas = np.array([p.area for p in self._pieces])
        counts = rng.multinomial(int(n), areas / areas.sum())
        points = [p.sample(int(c), rng) for p, c in zip(self._pieces, counts)]
        pairs = [np.tile(np.array(p.pair, dtype=np.int32), (int(c), 1)) for p, c in zip(self._pieces, counts)]
        order = rng.permutation(int(n))
        return np.concatenate(points)[order], np.concatenate(pairs).reshape(-1, 2)[order]

    def rasterize(self, spacing, *, interpolation: str = "linear") -> LabeledImage:
        """Label volume sampled at voxel centres of a grid of ``spacing`` centred on the bbox.

        Parameters
        ----------
        spacing : float or (3,) floats
        interpolation : str
            Interpolation of the returned :class:`LabeledImage`.
        """
        from .base import check_spacing

        sp = check_spacing(spacing, "spacing")
        lo, hi = self.bbox
        n = np.ceil((hi - lo) / sp - 1e-9).astype(np.int64)
        n = np.maximum(n, 1)
        if int(np.prod(n)) > 512**3:
            raise OracleError(f"spacing: {sp.tolist()} gives a grid of {n.tolist()} voxels; too large")
        origin = 0.5 * (lo + hi) - 0.5 * sp * (n - 1)
        axes = [origin[d] + sp[d] * np.arange(n[d]) for d in range(3)]
        array = np.empty(tuple(n), dtype=np.int32)
        yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 2)
        pts = np.empty((yz.shape[0], 3))
        pts[:, 1:] = yz
        for i, x in enumerate(axes[0]):
            pts[:, 0] = x
            array[i] = self.labels(pts).reshape(n[1], n[2])
        return LabeledImage(array, spacing=sp, origin=origin, interpolation=interpolation)

    def save(self, path, *, spacing):
        """Rasterise at ``spacing`` and write NIfTI (atomically). Returns the path."""
        image = self.rasterize(spacing)
        return write_nifti(image.array, image.affine, path)


def _default_resolution(resolution, feature: float) -> float:
    return feature / 10.0 if resolution is None else check_positive(resolution, "resolution")


def nested_spheres(radii=(10.0, 20.0, 30.0), *, center=(0.0, 0.0, 0.0), resolution=None) -> Phantom:
    """Three concentric labels: 1 inside ``radii[0]``, 2 up to ``radii[1]``, 3 up to ``radii[2]``.

    Interfaces: (1, 2) sphere ``radii[0]``, (2, 3) sphere ``radii[1]``, (0, 3) sphere
    ``radii[2]``, each with Betti numbers (1, 0, 1).
    """
    r = np.asarray(radii, dtype=np.float64)
    if r.shape != (3,) or not np.all(np.isfinite(r)) or r[0] <= 0 or not (r[0] < r[1] < r[2]):
        raise OracleError(f"radii: expected three increasing positive radii, got {radii!r}")
    c = check_vec3(center, "center")
    res = _default_resolution(resolution, float(min(r[0], r[1] - r[0], r[2] - r[1])))
    r1, r2, r3 = (float(x) for x in r)
    ball = lambda x: 4.0 / 3.0 * math.pi * x**3  # noqa: E731
    margin = 2.0 * res
    return Phantom(
        [Sphere(c, r3), Sphere(c, r2), Sphere(c, r1)],
        labels=[3, 2, 1],
        bbox=(c - r3 - margin, c + r3 + margin),
        resolution=res,
        volumes={1: ball(r1), 2: ball(r2) - ball(r1), 3: ball(r3) - ball(r2)},
        pieces=[_SphereZone(c, r1, (1, 2)), _SphereZone(c, r2, (2, 3)), _SphereZone(c, r3, (0, 3))],
        betti={(1, 2): (1, 0, 1), (2, 3): (1, 0, 1), (0, 3): (1, 0, 1)},
        name="nested_spheres",
    )


def torus(R: float = 20.0, r: float = 8.0, *, center=(0.0, 0.0, 0.0), resolution=None) -> Phantom:
    """A solid torus (label 1) about the z axis: volume ``2 pi^2 R r^2``, area ``4 pi^2 R r``,
    interface (0, 1) with Betti numbers (1, 2, 1)."""
    shape = Torus(center, R, r)
    c = shape.center
    res = _default_resolution(resolution, shape.r)
    margin = 2.0 * res
    ext = np.array([shape.R + shape.r, shape.R + shape.r, shape.r]) + margin
    return Phantom(
        [shape],
        labels=[1],
        bbox=(c - ext, c + ext),
        resolution=res,
        volumes={1: 2.0 * math.pi**2 * shape.R * shape.r**2},
        pieces=[_TorusSurface(c, shape.R, shape.r, (0, 1))],
        betti={(0, 1): (1, 2, 1)},
        name="torus",
    )


def three_junction(
    radius: float = 20.0, *, outer_radius: float = 30.0, cut: float = 4.0, center=(0.0, 0.0, 0.0), resolution=None
) -> Phantom:
    """Two half-balls touching inside a third region; three labels meet along one circle.

    A ball of ``radius`` is cut by the plane ``z = center_z + cut``: label 1 above the plane,
    label 2 below (and on it); label 3 fills the shell up to ``outer_radius``. With
    ``h = cut`` and ``R = radius``:

    - volumes: ``V1 = pi (R - h)^2 (2R + h) / 3`` (a spherical cap), ``V2 = 4/3 pi R^3 - V1``,
      ``V3 = 4/3 pi (outer^3 - R^3)``;
    - areas: (1, 2) the disk ``pi (R^2 - h^2)``, (1, 3) the cap ``2 pi R (R - h)``,
      (2, 3) the cap ``2 pi R (R + h)``, (0, 3) the outer sphere ``4 pi outer^2``;
    - Betti numbers: the disk and the two caps (1, 0, 0), the outer sphere (1, 0, 1);
    - the junction curve of labels 1, 2, 3 is the circle of radius ``sqrt(R^2 - h^2)``.
    """
    R = check_positive(radius, "radius")
    Ro = check_positive(outer_radius, "outer_radius")
    if Ro <= R:
        raise OracleError(f"outer_radius: must exceed radius ({Ro} <= {R})")
    try:
        h = float(cut)
    except (TypeError, ValueError):
        raise OracleError(f"cut: expected a number, got {cut!r}") from None
    if not abs(h) < R:
        raise OracleError(f"cut: the plane must cut the ball, |cut| < radius, got {cut!r}")
    c = check_vec3(center, "center")
    res = _default_resolution(resolution, min(R - abs(h), Ro - R))
    margin = 2.0 * res
    upper = intersection(Sphere(c, R), HalfSpace((0.0, 0.0, -1.0), -(c[2] + h)))
    v1 = math.pi * (R - h) ** 2 * (2.0 * R + h) / 3.0
    ball = 4.0 / 3.0 * math.pi * R**3
    return Phantom(
        [Sphere(c, Ro), Sphere(c, R), upper],
        labels=[3, 2, 1],
        bbox=(c - Ro - margin, c + Ro + margin),
        resolution=res,
        volumes={1: v1, 2: ball - v1, 3: 4.0 / 3.0 * math.pi * Ro**3 - ball},
        pieces=[
            _Disk(c, math.sqrt(R * R - h * h), (1, 2), cut=h),
            _SphereZone(c, R, (1, 3), cut=h, side=+1),
            _SphereZone(c, R, (2, 3), cut=h, side=-1),
            _SphereZone(c, Ro, (0, 3)),
        ],
        betti={(1, 2): (1, 0, 0), (1, 3): (1, 0, 0), (2, 3): (1, 0, 0), (0, 3): (1, 0, 1)},
        name="three_junction",
    )


def _rot_z(degrees: float) -> np.ndarray:
    t = math.radians(degrees)
    return np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])


#: (label, parent index or -1, centre, semi-axes, rotation about z in degrees), in mm for scale 1.
#: Loosely after the 3D Shepp-Logan head, rearranged so that every ellipsoid lies strictly
#: inside its parent and apart from its siblings.
SHEPP_LOGAN_ELLIPSOIDS = (
    (1, -1, (0.0, 0.0, 0.0), (69.0, 92.0, 90.0), 0.0),  # skull/scalp shell
    (2, 0, (0.0, 0.0, 0.0), (64.0, 86.0, 85.0), 0.0),  # brain
    (3, 1, (22.0, 0.0, 0.0), (11.0, 31.0, 20.0), -18.0),  # right ventricle
    (3, 1, (-22.0, 0.0, 0.0), (16.0, 41.0, 22.0), 18.0),  # left ventricle
    (4, 1, (0.0, 50.0, 35.0), (18.0, 22.0, 16.0), 0.0),  # tumour
    (5, 4, (0.0, 50.0, 35.0), (8.0, 10.0, 7.0), 30.0),  # its core
    (6, 1, (-10.0, -60.0, -10.0), (4.6, 2.3, 2.3), 0.0),  # three small lesions
    (6, 1, (0.0, -60.0, -10.0), (2.3, 2.3, 2.3), 0.0),
    (6, 1, (9.0, -60.0, -10.0), (2.3, 4.6, 2.3), 0.0),
)


def shepp_logan(scale: float = 1.0, *, center=(0.0, 0.0, 0.0), resolution=None) -> Phantom:
    """A Shepp-Logan-like head: nine ellipsoids, labels 1..6 (see ``SHEPP_LOGAN_ELLIPSOIDS``).

    Ellipsoids are strictly nested or disjoint; a label's volume is the sum over its
    ellipsoids of their volume minus their children's, and each ellipsoid surface is one
    interface component between its label and its parent's. Patches: (0, 1), (1, 2),
    (2, 3) two components, (2, 4), (4, 5), (2, 6) three components; each component a sphere.
    Lengths scale with ``scale`` (1: a head of about 140 x 184 x 180 mm).
    """
    s = check_positive(scale, "scale")
    c = check_vec3(center, "center")
    shapes = []
    for _, _, ctr, axes, deg in SHEPP_LOGAN_ELLIPSOIDS:
        shapes.append(Ellipsoid(c + s * np.asarray(ctr), s * np.asarray(axes), _rot_z(deg)))
    labels = [e[0] for e in SHEPP_LOGAN_ELLIPSOIDS]
    parents = [e[1] for e in SHEPP_LOGAN_ELLIPSOIDS]
    depth = []
    for k in range(len(shapes)):
        d, p = 0, parents[k]
        while p >= 0:
            d, p = d + 1, parents[p]
        depth.append(d)
    volumes: dict[int, float] = defaultdict(float)
    for k, shape in enumerate(shapes):
        volumes[labels[k]] += shape.volume
        if parents[k] >= 0:
            volumes[labels[parents[k]]] -= shape.volume
    pieces = []
    count: dict[tuple[int, int], int] = defaultdict(int)
    for k, shape in enumerate(shapes):
        outside = labels[parents[k]] if parents[k] >= 0 else 0
        pair = (min(outside, labels[k]), max(outside, labels[k]))
        pieces.append(_EllipsoidSurface(shape, pair))
        count[pair] += 1
    # 1 mm at scale 1: the smallest semi-axis (the lesions, 2.3 mm) spans a few grid steps
    res = _default_resolution(resolution, 10.0 * s)
    margin = 2.0 * res
    ext = s * np.asarray(SHEPP_LOGAN_ELLIPSOIDS[0][3])
    return Phantom(
        shapes,
        labels=labels,
        bbox=(c - ext - margin, c + ext + margin),
        resolution=res,
        priorities=depth,
        volumes=dict(volumes),
        pieces=pieces,
        betti={pair: (n, 0, n) for pair, n in count.items()},
        name="shepp_logan",
    )
