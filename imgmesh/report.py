"""Quality report of a mesh: a JSON file and PNG figures (matplotlib, Agg canvas).

The figures are drawn on matplotlib's object-oriented API with an Agg canvas, so that nothing
here touches pyplot's global state or the user's chosen backend.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from oracles.files import atomic_path

from .geometry import EDGES, dihedral_angles, radius_ratio
from .metrics import quality

logger = logging.getLogger(__name__)

__all__ = ["tet_slice", "plot_histograms", "plot_slice", "write_report"]


def _figure(width: float = 7.0, height: float = 4.5):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(figure)
    return figure


def _save(figure, path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    return path


def label_colors(labels) -> dict[int, tuple]:
    """A fixed colour per label: matplotlib's tab20, strong shades first, in sorted label order."""
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    order = list(range(0, 20, 2)) + list(range(1, 20, 2))
    return {int(lab): cmap(order[k % 20]) for k, lab in enumerate(sorted(set(int(v) for v in labels)))}


def plot_histograms(mesh, path, *, kind: str = "dihedral", bins: int = 60) -> Path:
    """Per-label histograms of dihedral angles (degrees) or radius ratios, as a PNG.

    Parameters
    ----------
    mesh : imgmesh.Mesh
    path : str or path-like
        The PNG to write (atomically).
    kind : {"dihedral", "radius_ratio"}
    bins : int
    """
    if kind not in ("dihedral", "radius_ratio"):
        raise ValueError(f"kind must be 'dihedral' or 'radius_ratio', got {kind!r}")
    if kind == "dihedral":
        values, lo, hi = dihedral_angles(mesh.points, mesh.tets), 0.0, 180.0
        xlabel, title = "dihedral angle (degrees)", "Dihedral angles by label"
    else:
        values, lo, hi = radius_ratio(mesh.points, mesh.tets)[:, None], 0.0, 1.0
        xlabel, title = "radius ratio 3 r / R (1 = regular tet)", "Radius ratios by label"
    colors = label_colors(mesh.tet_labels)
    figure = _figure()
    ax = figure.add_subplot()
    edges = np.linspace(lo, hi, bins + 1)
    for lab, color in colors.items():
        sel = values[mesh.tet_labels == lab].ravel()
        sel = sel[np.isfinite(sel)]
        if not len(sel):
            continue
        ax.hist(sel, bins=edges, histtype="step", density=True, color=color, linewidth=1.5,
                label=f"label {lab}: min {sel.min():.1f}" if kind == "dihedral" else
                f"label {lab}: min {sel.min():.3f}")
    ax.set_xlim(lo, hi)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.set_title(f"{title} ({mesh.n_tets} tets)")
    ax.legend(fontsize="small", loc="upper right" if kind == "dihedral" else "upper left")
    figure.tight_layout()
    return _save(figure, path)


def tet_slice(points, tets, *, axis: int = 2, position: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Cross-sections of tets with the plane ``x[axis] = position``.

    Parameters
    ----------
    points : (N, 3) float array
    tets : (M, 4) int array
    axis : {0, 1, 2}
    position : float

    Returns
    -------
    polygons : list of (3, 2) or (4, 2) float arrays
        Each cut tet's section, in the two remaining coordinates (in increasing axis order),
        vertices in angular order.
    tet_ids : (K,) int array
        The tet each polygon belongs to.
    """
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    points = np.asarray(points, float)
    tets = np.asarray(tets, np.int64)
    d = points[tets][:, :, axis] - position
    above = d >= 0
    cut = np.flatnonzero(above.any(axis=1) & ~above.all(axis=1))
    if not len(cut):
        return [], cut
    p, d, above = points[tets[cut]], d[cut], above[cut]
    others = [a for a in range(3) if a != axis]
    crossings = np.full((len(cut), 6, 2), np.nan)
    for k, (a, b, _, _) in enumerate(EDGES):
        crosses = above[:, a] != above[:, b]
        t = np.where(crosses, d[:, a] / np.where(crosses, d[:, a] - d[:, b], 1.0), np.nan)
        xyz = p[:, a] + t[:, None] * (p[:, b] - p[:, a])
        crossings[:, k] = xyz[:, others]
    centre = np.nanmean(crossings, axis=1)
    angle = np.arctan2(crossings[..., 1] - centre[:, 1:2], crossings[..., 0] - centre[:, 0:1])
    angle = np.where(np.isnan(angle), np.inf, angle)
    ordered = np.take_along_axis(crossings, np.argsort(angle, axis=1)[..., None], axis=1)
    counts = np.sum(~np.isnan(crossings[..., 0]), axis=1)
    return [ordered[i, :n] for i, n in enumerate(counts)], cut


def _image_slice(image, axis: int, position: float, extent: tuple) -> np.ndarray:
    """Nearest-voxel labels of ``image`` on a world grid in the plane ``x[axis] = position``."""
    (u0, u1), (v0, v1) = extent
    step = float(image.resolution) / 2.0
    nu = int(min(max((u1 - u0) / step, 2), 1200))
    nv = int(min(max((v1 - v0) / step, 2), 1200))
    u = np.linspace(u0, u1, nu)
    v = np.linspace(v0, v1, nv)
    grid = np.empty((nv, nu, 3))
    others = [a for a in range(3) if a != axis]
    grid[..., axis] = position
    grid[..., others[0]] = u[None, :]
    grid[..., others[1]] = v[:, None]
    ijk = np.rint(image.world_to_index(grid.reshape(-1, 3))).astype(np.int64)
    shape = np.array(image.array.shape)
    inside = np.all((ijk >= 0) & (ijk < shape), axis=1)
    values = np.zeros(len(ijk), np.int64)
    values[inside] = image.array[tuple(ijk[inside].T)]
    return values.reshape(nv, nu)


def plot_slice(mesh, path, *, image=None, axis: int = 2, position: float | None = None) -> Path:
    """The mesh cut by an axis-aligned plane, coloured by label, over the label image if given.

    Parameters
    ----------
    mesh : imgmesh.Mesh
    path : str or path-like
        The PNG to write (atomically).
    image : oracles.LabeledImage, optional
        Drawn underneath in grey (nearest voxel).
    axis : {0, 1, 2}
        The plane's normal axis (2: an axial slice z = position).
    position : float, optional
        Default: the middle of the mesh's extent along ``axis``.
    """
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Patch

    lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
    if position is None:
        position = float(0.5 * (lo[axis] + hi[axis]))
    others = [a for a in range(3) if a != axis]
    polygons, tet_ids = tet_slice(mesh.points, mesh.tets, axis=axis, position=position)
    colors = label_colors(mesh.tet_labels)
    figure = _figure(6.5, 6.5)
    ax = figure.add_subplot()
    extent = [(lo[others[0]], hi[others[0]]), (lo[others[1]], hi[others[1]])]
    if image is not None:
        ilo, ihi = (np.asarray(b, float) for b in image.bbox)
        extent = [(min(extent[0][0], ilo[others[0]]), max(extent[0][1], ihi[others[0]])),
                  (min(extent[1][0], ilo[others[1]]), max(extent[1][1], ihi[others[1]]))]
        background = _image_slice(image, axis, position, extent)
        ax.imshow(background, origin="lower", cmap="gray", interpolation="nearest",
                  extent=(*extent[0], *extent[1]), vmin=0, vmax=max(int(background.max()), 1))
    if polygons:
        faces = [colors[int(lab)] for lab in mesh.tet_labels[tet_ids]]
        ax.add_collection(PolyCollection(polygons, facecolors=faces, edgecolors="k", linewidths=0.2,
                                         alpha=0.55 if image is not None else 0.9))
    ax.set_xlim(*extent[0])
    ax.set_ylim(*extent[1])
    ax.set_aspect("equal")
    names = "xyz"
    ax.set_xlabel(f"{names[others[0]]} (mm)")
    ax.set_ylabel(f"{names[others[1]]} (mm)")
    ax.set_title(f"Mesh cut at {names[axis]} = {position:.1f}" + (" over the label image" if image is not None else ""))
    ax.legend(handles=[Patch(color=c, label=f"label {lab}") for lab, c in colors.items()],
              fontsize="small", loc="upper right")
    figure.tight_layout()
    return _save(figure, path)


def write_report(mesh, out_dir, *, oracle=None) -> dict[str, Path]:
    """Write ``quality.json``, ``dihedral_angles.png``, ``radius_ratio.png`` and ``slice.png``.

    Parameters
    ----------
    mesh : imgmesh.Mesh
    out_dir : str or path-like
        Created if missing (its parent must exist).
    oracle : optional
        Passed to :func:`imgmesh.metrics.quality`; a label image is also drawn under the slice.

    Returns
    -------
    dict
        ``{"json": path, "dihedral": path, "radius_ratio": path, "slice": path}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(exist_ok=True)
    figures = quality(mesh, oracle)
    written = {"json": out_dir / "quality.json"}
    with atomic_path(written["json"]) as tmp:
        tmp.write_text(json.dumps(figures, indent=1))
    written["dihedral"] = plot_histograms(mesh, out_dir / "dihedral_angles.png", kind="dihedral")
    written["radius_ratio"] = plot_histograms(mesh, out_dir / "radius_ratio.png", kind="radius_ratio")
    image = oracle if oracle is not None and hasattr(oracle, "array") and hasattr(oracle, "world_to_index") else None
    written["slice"] = plot_slice(mesh, out_dir / "slice.png", image=image)
    logger.info("wrote report to %s", out_dir)
    return written
