"""The front door: ``imgmesh.mesh(oracle, **criteria) -> Mesh``.

It validates everything before any work starts, then runs the pipeline of DESIGN.md, one call
per arrow: ``oracle.seed_points()`` -> :func:`imgmesh.refine.refine` (a
:class:`~imgmesh.complex.LabelledComplex`) -> :func:`imgmesh.relabel.relabel` ->
:func:`imgmesh.topology.repair` -> the optimizers asked for, in the order asked
(:data:`imgmesh.optimize.OPTIMIZERS`) -> :meth:`LabelledComplex.to_mesh`.
"""
from __future__ import annotations

import functools
import logging
import inspect
import numbers
import time

import numba
import numpy as np

from oracles.base import CheckedOracle, Oracle

from .arrays import unique
from . import limits
from .audit import audit
from .criteria import Criteria
from .errors import MeshingError
from .fit import fit_volumes as fit_volumes_pass, fitted_volume_errors
from .optimize import DEFAULT as DEFAULT_OPTIMIZE, OPTIMIZERS
from .parallel import DEFAULT_THREADS, check_threads, limited_threads
from .refine import refine
from .relabel import RelabelCache, relabel
from .result import Mesh
from .thin import THIN_TOLERANCE, label_volume_errors, thin_criteria, thin_report, thin_sizing
from .topology import repair

logger = logging.getLogger(__name__)

__all__ = ["mesh", "default_sizes"]

_TOPOLOGIES = ("manifold", "any")
_LABELINGS = ("volume", "circumcenter")
_ORACLE_MEMBERS = ("bbox", "resolution", "label_values", "labels", "intersect", "seed_points")



# Default facet size of a label, in units of its thickness (``oracle.label_thickness()``).
FACET_SIZE_PER_THICKNESS = 1.0


def default_sizes(oracle, *, per_label: bool = True) -> dict:
    """The sizes used when none are given, derived from the oracle.

    With ``d`` the diagonal of ``oracle.bbox`` and ``h`` its resolution:

    - ``facet_size = max(d / 40, 2 h)``
    - ``facet_distance = max(h, d / 500)``
    - ``cell_size = facet_size``
    - ``min_size = h / 4``: no facet whose surface ball, and no tet whose circumball, is smaller
      is refined further, which bounds refinement on staircase and noisy interfaces.

    An oracle that knows the thickness ``t`` of its labels (``oracle.label_thickness()``, as
    :class:`oracles.LabeledImage` does) gets per-label values for labels thinner than that:
    ``facet_size = clip(t, 2 h, max(d / 40, 2 h))``, ``facet_distance = max(h / 2,
    min(max(h, d / 500), facet_size / 4))`` and ``cell_size`` = that label's facet_size,
    returned as ``{label: value, "default": value}`` mappings. Thin layers (the CSF of a head,
    ``t`` about one voxel) need surface samples about as far apart as they are thick
    (``per_label=False`` skips this). Measured
    with the defaults on the 2 mm sample head: every label within 1.5% of its voxel volume at
    67,641 vertices (bounding-box sizes alone: CSF -14.6% at 40,969 vertices).
    """
    lo, hi = oracle.bbox
    d = float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)))
    h = float(oracle.resolution)
    facet_size = max(d / 40.0, 2.0 * h)
    facet_distance = max(h, d / 500.0)
    sizes = {"facet_size": facet_size, "facet_distance": facet_distance, "cell_size": facet_size,
             "min_size": h / 4.0}
    thickness = getattr(oracle, "label_thickness", None) if per_label else None
    if callable(thickness):
        per_size, per_distance = {}, {}
        for label, t in sorted(thickness().items()):
            fs = min(max(FACET_SIZE_PER_THICKNESS * float(t), 2.0 * h), facet_size)
            if fs < facet_size:
                per_size[int(label)] = fs
                per_distance[int(label)] = max(0.5 * h, min(facet_distance, fs / 4.0))
        if per_size:
            sizes["facet_size"] = {**per_size, "default": facet_size}
            sizes["facet_distance"] = {**per_distance, "default": facet_distance}
            sizes["cell_size"] = dict(sizes["facet_size"])
    return sizes


def _check_oracle(oracle) -> CheckedOracle:
    """``oracle`` behind the one check of everything it returns (:class:`oracles.base.CheckedOracle`)."""
    missing = [m for m in _ORACLE_MEMBERS if not hasattr(oracle, m)]
    if missing:
        raise TypeError(
            f"oracle: {type(oracle).__name__} is not a label oracle (missing {', '.join(missing)}); "
            "use oracles.LabeledImage, oracles.Implicit or a phantom"
        )
    return oracle if isinstance(oracle, CheckedOracle) else CheckedOracle(oracle)


def _label_sizes(oracle, labels) -> dict[int, str]:
    """``{label: "N voxels, V mm^3"}`` (what the oracle knows of them) for messages."""
    counts = getattr(oracle, "voxel_counts", None)
    volumes = getattr(oracle, "label_volumes", None)
    counts = counts() if callable(counts) else {}
    volumes = volumes() if callable(volumes) else {}
    out = {}
    for lab in labels:
        parts = []
        if lab in counts:
            parts.append(f"{counts[lab]} voxel{'s' if counts[lab] != 1 else ''}")
        if lab in volumes:
            parts.append(f"volume {volumes[lab]:.4g}")
        out[lab] = ", ".join(parts) if parts else "size unknown"
    return out


def _no_seeds_message(oracle) -> str:
    sigma = getattr(oracle, "sigma", None)
    base = (f"{type(oracle.oracle).__name__}.seed_points() found no interface: the labeling shows no "
            f"boundary between labels {np.asarray(oracle.label_values).tolist()[:20]} and the background")
    if sigma:
        return base + f" (smoothing with sigma {sigma:g} voxels hides every structure; use a smaller --smooth)"
    return base


def _label_list(name, value, label_values) -> list[int]:
    if isinstance(value, numbers.Integral):
        value = [value]
    try:
        items = [int(v) for v in value]
    except (TypeError, ValueError):
        raise MeshingError(f"{name}: expected a sequence of integer labels, got {value!r}") from None
    known = set(int(v) for v in label_values)
    unknown = sorted(set(items) - known)
    if unknown:
        raise MeshingError(f"{name}: label(s) {unknown} are not among the oracle's labels {sorted(known)}")
    return items


class _RemappedOracle:
    """An oracle whose labels pass through a mapping (label -> new label, 0 = background)."""

    def __init__(self, base, mapping: dict[int, int]):
        self._base = base
        self._intersect = Oracle.intersect
        values = np.asarray(base.label_values, np.int64)
        top = int(values.max()) if len(values) else 0
        self._lut = np.arange(top + 1, dtype=np.int32)
        for old, new in mapping.items():
            self._lut[old] = new
        kept = unique(self._lut[values])
        self._values = kept[kept != 0].astype(np.int32)

    @property
    def bbox(self):
        return self._base.bbox

    @property
    def resolution(self):
        return self._base.resolution

    @property
    def label_values(self):
        return self._values

    def labels(self, points):
        lab = np.asarray(self._base.labels(points), np.int64)
        return self._lut[np.clip(lab, 0, len(self._lut) - 1)]

    def intersect(self, a, b, *, relative_error=1e-3):
        return self._intersect(self, a, b, relative_error=relative_error)

    def label_thickness(self):
        """The base oracle's label thicknesses, for the labels kept as they are."""
        base = getattr(self._base, "label_thickness", None)
        if not callable(base):
            return {}
        return {lab: t for lab, t in base().items() if 0 < lab < len(self._lut) and self._lut[lab] == lab}

    def local_thickness(self, *, cap, labels=None):
        """The base oracle's local thickness: a kept label's thickness is the same in the
        remapped partition (its interfaces with removed labels become interfaces with the
        background, and the background's own thickness is never used)."""
        return self._base.local_thickness(cap=cap, labels=labels)

    def seed_points(self):
        pts, pairs = self._base.seed_points()
        pairs = self._lut[np.asarray(pairs, np.int64)]
        keep = pairs[:, 0] != pairs[:, 1]
        return np.asarray(pts)[keep], np.sort(pairs[keep], axis=1).astype(np.int32)


def _optimizer_plan(optimize) -> list[tuple[str, object, dict]]:
    """``optimize`` as ``[(name, pass, options)]`` in the order asked, checked before any work."""
    if optimize is None:
        return []
    if isinstance(optimize, str):
        items = [(optimize, {})]
    elif isinstance(optimize, dict):
        items = list(optimize.items())
    else:
        try:
            items = [(name, {}) for name in optimize]
        except TypeError:
            raise MeshingError(f"optimize must be a name, a sequence of names or a mapping "
                               f"{{name: options}}, got {optimize!r}") from None
    plan, seen = [], set()
    for name, options in items:
        if name not in OPTIMIZERS:
            raise MeshingError(
                f"optimize={optimize!r}: available optimizers are {tuple(OPTIMIZERS)}"
            )
        if name in seen:
            raise MeshingError(f"optimize={optimize!r}: {name!r} is asked for twice")
        seen.add(name)
        if options is None:
            options = {}
        if not isinstance(options, dict):
            raise MeshingError(f"optimize[{name!r}] must be a dict of options, got {options!r}")
        fn = OPTIMIZERS[name]
        allowed = [p for p, spec in inspect.signature(fn).parameters.items()
                   if spec.kind is inspect.Parameter.KEYWORD_ONLY and p not in ("progress", "criteria")]
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise MeshingError(f"optimize[{name!r}]: unknown option(s) {unknown}; {name} takes {allowed}")
        tl = options.get("time_limit")
        if tl is not None and (isinstance(tl, bool) or not isinstance(tl, numbers.Real) or not tl > 0):
            raise MeshingError(f"optimize[{name!r}]['time_limit'] must be a positive number of seconds, got {tl!r}")
        plan.append((name, fn, dict(options)))
    return plan


def _threads_option(fn):
    """Run ``fn`` with ``threads=`` numba threads (checked first), the previous count restored."""

    @functools.wraps(fn)
    def run(oracle, **options):
        threads = options.get("threads")
        with limited_threads(DEFAULT_THREADS if threads is None else check_threads(threads)):
            return fn(oracle, **options)

    return run


@_threads_option
def mesh(
    oracle,
    *,
    facet_angle: float = 25.0,
    facet_size=None,
    facet_distance=None,
    cell_radius_edge_ratio: float = 3.0,
    cell_size=None,
    facet_topology: str = "manifold",
    labeling: str = "volume",
    min_size: float | None = None,
    relative_error: float = 1e-3,
    labels=None,
    exclude=None,
    optimize=DEFAULT_OPTIMIZE,
    progress=None,
    time_limit: float | None = None,
    max_vertices: int | None = None,
    threads: int | None = None,
    thin_structures: bool = True,
    fit_volumes: bool = True,
) -> Mesh:
    """Mesh the partition described by ``oracle`` into labelled tetrahedra.

    Restricted Delaunay refinement (Rule 1 on interface faces, Rule 2 on tets), tets labelled
    by the oracle at their circumcentres (then, by default, the volume-faithful relabelling
    of ``labeling``), so that every interface and junction is watertight and consistent by
    construction. See :mod:`imgmesh.refine`. The passes run in this order: seeds, refinement,
    relabelling (``labeling="volume"``), manifold repair (``facet_topology="manifold"``), the
    optimizers of ``optimize`` in the order given; each reports in ``mesh.info["passes"]``.

    Parameters
    ----------
    oracle : LabelOracle
        ``oracles.LabeledImage``, ``oracles.Implicit``, a phantom, or any object with the
        protocol's members.
    facet_angle : float, default 25
        Lower bound on interface triangle angles, degrees (at most 30).
    facet_size : float, {label: float, "default": float}, callable or SizingImage, optional
        Upper bound on the radius of each interface face's surface Delaunay ball (world units).
        A face is judged by the criteria of both labels it separates.
    facet_distance : same forms as facet_size, optional
        Upper bound on the distance between a face's circumcentre and its surface ball centre.
    cell_radius_edge_ratio : float, default 3
        Upper bound on circumradius / shortest edge of tets (at least 2).
    cell_size : same forms as facet_size, optional
        Upper bound on the circumradius of tets.
    facet_topology : {"manifold", "any"}
        "manifold" makes every interface patch a 2-manifold (each patch edge in two of the
        patch's faces except on junction curves, vertex links single fans): refinement around
        non-manifold places down to one voxel, then the manifold repair pass
        (:func:`imgmesh.topology.repair`) for what the labeling itself makes non-manifold
        (reported in ``mesh.info["manifold_repair"]``). "any" skips both.
    labeling : {"volume", "circumcenter"}
        How the refined tets get their labels. "circumcenter" is Del|P(E) as refined: each
        tet has the oracle's label at its circumcentre. "volume" (default) then runs
        :func:`imgmesh.relabel.relabel`: a tet takes the label at its centroid where the two
        differ, largest tets first, whenever every interface face this makes (or changes)
        still meets facet_size and facet_angle: tets that span a layer thinner than the
        sampling have circumcentres outside it, and circumcentre labels lose such layers
        (-4.2% of the CSF of the 2 mm sample head, -1.5% with "volume"). The relabelled count
        is ``mesh.info["volume_relabelled"]``.
    min_size : float, optional
        Elements smaller than this (ball radius) are not refined further.
    relative_error : float, default 1e-3
        Bisection tolerance, relative to ``oracle.resolution``.
    labels, exclude : sequence of int, optional
        Mesh only these labels / all labels but these (the others become background).
    optimize : str, sequence of str or {str: dict}, default ("perturb", "insert", "exude")
        Optimizers run after refinement, in the order given (``()`` for none): ``"perturb"``
        (:func:`imgmesh.optimize.perturb`) moves vertices out of slivers, interface vertices
        along their interface, keeping every patch's topology; ``"insert"``
        (:func:`imgmesh.optimize.insert`) puts points in the slivers left; ``"exude"``
        (:func:`imgmesh.optimize.exude`) changes vertex weights and keeps every label's region
        exactly as it is. A mapping gives each its options, e.g.
        ``{"perturb": {"sliver_bound": 12}, "exude": {"time_limit": 10}}``
        (``time_limit``, ``sliver_bound``, ``max_iterations``, and for ``perturb`` ``seed``).
        ``"odt"`` and ``"lloyd"`` (:func:`imgmesh.optimize.odt`, :func:`imgmesh.optimize.lloyd`)
        smooth the interior vertices on request, before perturbation.
    progress : callable, optional
        ``progress(info: dict)`` after each refinement round (keys ``stage``, ``round``,
        ``vertices``, ``bad_facets``, ``bad_cells``, ``inserted``) and during each optimizer
        (``stage`` its name, with its own keys).
    time_limit : float, optional
        Seconds for the whole run. Refinement stops there and the passes after it get what is
        left: the relabelling and the manifold repair always run (single compiled passes that
        keep the mesh faithful and manifold), each optimizer stops within the time left (or its
        own ``time_limit``, whichever is less) and is skipped when none is left. A run cut
        short has ``mesh.info["complete"] = False`` and says why in ``mesh.info["stop_reason"]``.
    max_vertices : int, optional
        The most vertices the run may make: criteria whose estimated vertex count
        (:func:`imgmesh.limits.estimate_vertices`) is beyond it are refused before any work,
        and refinement stops there (``complete`` False). Default
        :func:`imgmesh.limits.default_max_vertices`, what half of this machine's memory holds.
    threads : int, optional
        Threads of the compiled kernels that work on independent elements (the image oracle's
        label queries and bisections, the circumspheres; see :mod:`imgmesh.parallel`; the image's
        volume calibration runs when the image is built, under the caller's setting), from 1
        to ``numba.config.NUMBA_NUM_THREADS``. Default :data:`imgmesh.parallel.DEFAULT_THREADS`
        (1: measured, more threads did not pay on 2 cores and their kernels cost compile time).
        The previous setting is restored afterwards. The mesh is the same, array for array,
        whatever the count; ``mesh.info["threads"]`` records it.

    thin_structures : bool, default True
        Sizes are upper bounds: where a label is locally thinner than the sampling (vessels,
        sheets, small blobs), the sizes there are bounded by its local thickness so that it
        keeps its volume (:mod:`imgmesh.thin`; oracles with ``local_thickness``, i.e.
        :class:`oracles.LabeledImage`). ``mesh.info["thin_structures"]`` says how many vertices
        lie where that made the mesh finer, by label and where. False meshes at the sizes given.
    fit_volumes : bool, default True
        The last pass (:func:`imgmesh.fit.fit_volumes`): interface vertices move a little
        along their normals so that every connected piece of every label has the volume of the
        image component it stands for (a mesh inscribed in a curved interface loses the volume
        between its chords and the surface: most on structures a few samples across). Bounded
        per vertex and held back wherever a tet or an interface triangle would lose angle or
        break a criterion it met; ``mesh.info["volume_fit"]`` reports groups, errors before and
        after and the largest displacement. Oracles without ``components_at`` fit whole labels
        to ``label_volumes()``; oracles with neither are left as they are. False keeps every
        surface vertex on the oracle's interface.

    Defaults for sizes not given: see :func:`default_sizes`.

    Returns
    -------
    Mesh
        ``mesh.info`` holds the criteria used, counts, timings (``seconds``) and one report per
        pass (``passes``: ``{name: report}`` in the order run).

    Raises
    ------
    TypeError
        ``oracle`` is not an oracle.
    CriteriaError, MeshingError
        A criterion or option has a value that cannot be used, sizes below the refinement
        floor ``min_size``, an estimate beyond ``max_vertices``
        (:func:`imgmesh.limits.check_sizes`); after refinement, a label that got no tet although
        the run was not stopped by a limit (the message names it and its size).
    OracleError
        The oracle returned something unusable (wrong shape, NaN, a fractional label, a label
        not in ``label_values`` or beyond int32, a seed outside its bbox); names the member.
    """
    t_start = time.perf_counter()
    oracle = _check_oracle(oracle)
    checked = oracle
    if facet_topology not in _TOPOLOGIES:
        raise MeshingError(f"facet_topology must be one of {_TOPOLOGIES}, got {facet_topology!r}")
    if labeling not in _LABELINGS:
        raise MeshingError(f"labeling must be one of {_LABELINGS}, got {labeling!r}")
    plan = _optimizer_plan(optimize)
    if time_limit is not None and (isinstance(time_limit, bool) or not isinstance(time_limit, numbers.Real)
                                   or not time_limit > 0):
        raise MeshingError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    if max_vertices is None:
        max_vertices = limits.default_max_vertices()
    if isinstance(max_vertices, bool) or not isinstance(max_vertices, numbers.Integral) or max_vertices < 8:
        raise MeshingError(f"max_vertices must be an integer >= 8, got {max_vertices!r}")
    if progress is not None and not callable(progress):
        raise MeshingError("progress must be callable")
    if not isinstance(thin_structures, (bool, np.bool_)):
        raise MeshingError(f"thin_structures must be True or False, got {thin_structures!r}")
    if not isinstance(fit_volumes, (bool, np.bool_)):
        raise MeshingError(f"fit_volumes must be True or False, got {fit_volumes!r}")
    try:
        rel = float(relative_error)
    except (TypeError, ValueError):
        rel = float("nan")
    if not (0 < rel < 1):
        raise MeshingError(f"relative_error must be in (0, 1), got {relative_error!r}")

    values = np.asarray(oracle.label_values, np.int64)
    if labels is not None or exclude is not None:
        keep = set(int(v) for v in values)
        if labels is not None:
            keep = set(_label_list("labels", labels, values))
        if exclude is not None:
            keep -= set(_label_list("exclude", exclude, values))
        if not keep:
            raise MeshingError("labels/exclude leave no label to mesh")
        oracle = _RemappedOracle(oracle, {int(v): (int(v) if int(v) in keep else 0) for v in values})
        values = np.asarray(oracle.label_values, np.int64)

    # the per-label defaults cost a pass over the image: only when a size is left to them
    defaults = default_sizes(oracle, per_label=any(v is None for v in (facet_size, facet_distance, cell_size)))
    used = {
        "facet_size": facet_size if facet_size is not None else defaults["facet_size"],
        "facet_distance": facet_distance if facet_distance is not None else defaults["facet_distance"],
        "cell_size": cell_size if cell_size is not None else defaults["cell_size"],
        "min_size": min_size if min_size is not None else defaults["min_size"],
    }
    criteria = Criteria.build(
        facet_angle=facet_angle,
        facet_size=used["facet_size"],
        facet_distance=used["facet_distance"],
        cell_radius_edge_ratio=cell_radius_edge_ratio,
        cell_size=used["cell_size"],
        min_size=used["min_size"],
        label_values=values,
    )
    estimate = limits.check_sizes(oracle, criteria, max_vertices=int(max_vertices))
    thin = None
    if thin_structures:
        thin = thin_sizing(oracle, criteria, fallback_size=float(np.max(
            [v for v in (defaults["facet_size"], defaults["cell_size"]) if isinstance(v, (int, float))] or [1.0])))
    logger.info("meshing %s with %s (about %d vertices)", type(checked.oracle).__name__, used, estimate["vertices"])
    deadline = None if time_limit is None else t_start + float(time_limit)

    def remaining():
        return None if deadline is None else deadline - time.perf_counter()

    # thin-structure sampling: once refinement at the sizes given completes, labels that lost
    # volume (after the volume relabelling) and have thin places are refined further there
    thin_state = {}
    # the thin-structure checks relabel the same triangulation after every continuation: what
    # one relabelling measured on tets still there is not measured again
    relabel_cache = RelabelCache() if thin is not None else None

    def followup(cx_now):
        if thin is None:
            return None
        relabelled = relabel(cx_now, oracle, criteria, cache=relabel_cache) if labeling == "volume" else None
        t0 = time.perf_counter()
        errors = label_volume_errors(cx_now, oracle)
        thin_state.setdefault("errors_before", errors)
        thin_state.setdefault("vertices_before", int(cx_now.triangulation.n_vertices))
        thin_state["relabelled"] = (cx_now, relabelled)
        off = [lab for lab, e in errors.items() if abs(e) > THIN_TOLERANCE]
        if fit_volumes and off:
            # the volume fit mends what it can at the end: of the labels off, refine only those
            # it leaves off, as a whole or in a piece of 8 voxels or more. A label that an
            # earlier trial fit mended and whose volume has not changed since (the same error:
            # refinement did not touch its tets) counts as mended again; the trial fits the
            # others only
            mended = thin_state.setdefault("mended", {})  # label -> its error when mended
            ask = [lab for lab in off if mended.get(lab) != errors[lab]]
            fitted = fitted_volume_errors(cx_now, oracle, criteria, labels=ask) if ask else ({}, set())
            if fitted is not None:
                after, uneven = fitted
                if ask:
                    thin_state.setdefault("errors_after_fit", after)
                fixed = {lab for lab in ask if abs(after.get(lab, errors[lab])) <= THIN_TOLERANCE and lab not in uneven}
                for lab in ask:
                    if lab in fixed:
                        mended[lab] = errors[lab]
                    else:
                        mended.pop(lab, None)
                thin_state["trial_fits"] = thin_state.get("trial_fits", 0) + bool(ask)
                thin_state["trial_fitted_labels"] = thin_state.get("trial_fitted_labels", 0) + len(ask)
                errors = {lab: (0.0 if lab in mended and mended[lab] == err
                                else err if abs(after.get(lab, err)) > THIN_TOLERANCE or lab in uneven else 0.0)
                          for lab, err in errors.items()}
        changed = thin.escalate(errors)
        thin_state["seconds"] = thin_state.get("seconds", 0.0) + time.perf_counter() - t0
        if not changed:
            return None
        logger.info("thin structures: labels %s are off in volume (%s); their thin places are sampled more "
                    "finely (levels %s)", changed, {lab: round(errors[lab], 4) for lab in changed},
                    {lab: thin.levels[lab] for lab in changed})
        if relabelled is not None:
            relabel_cache.keep(cx_now)  # refinement goes on: the next check reads these rows again
        return thin_criteria(criteria, thin), changed

    t0 = time.perf_counter()
    seeds, seed_pairs = oracle.seed_points()
    if len(seeds) == 0:
        raise MeshingError(_no_seeds_message(checked))
    seed_seconds = time.perf_counter() - t0
    cx, refinement = refine(oracle, criteria, seeds, seed_pairs, relative_error=rel,
                            facet_topology=facet_topology, progress=progress,
                            time_limit=limits.refinement_budget(remaining()), max_vertices=max_vertices,
                            followup=followup, expected_vertices=estimate["vertices"])
    refinement["seconds"]["seeds"] = seed_seconds
    if thin is not None:
        refinement["seconds"]["thin_structures"] = thin_state.get("seconds", 0.0)
        thin_state["vertices_after"] = int(cx.triangulation.n_vertices)
    if time_limit is not None and not refinement["complete"] and refinement["stop_reason"].startswith("time limit"):
        refinement["stop_reason"] = (f"refinement stopped at its share ({limits.REFINEMENT_SHARE:.0%}) of the "
                                     f"time limit of {float(time_limit):.1f} s")
    passes = {"refine": refinement}
    seconds = dict(refinement["seconds"])
    if labeling == "volume" and "relabelled" in thin_state and refinement["complete"]:
        # refinement ended at the thin-structure check, which relabelled this very complex
        cx, passes["relabel"] = thin_state["relabelled"]
        seconds["volume_relabel"] = passes["relabel"]["seconds"]
    elif labeling == "volume":
        passes["relabel"] = relabel(cx, oracle, criteria, cache=relabel_cache)
        seconds["volume_relabel"] = passes["relabel"]["seconds"]
    if facet_topology == "manifold":
        passes["repair"] = repair(cx)
        seconds["manifold_repair"] = passes["repair"]["seconds"]
    for name, fn, options in plan:
        options = dict(options)
        left = remaining()
        own = options.pop("time_limit", None)
        limit = own if left is None else (left if own is None else min(own, left))
        if limit is not None and limit <= 0:
            report = {"complete": False, "skipped": True,
                      "stop_reason": f"time limit of {float(time_limit):.3g} s reached before {name} started"}
            logger.warning("%s skipped: %s", name, report["stop_reason"])
        else:
            def pass_progress(info, _name=name):
                progress({"stage": _name, "vertices": int(cx.triangulation.n_vertices), **info})

            context = {"facet_angle": criteria.facet_angle, "relative_error": rel, "criteria": criteria}
            accepted = inspect.signature(fn).parameters
            options = {**{k: v for k, v in context.items() if k in accepted}, **options}
            report = fn(cx, oracle, time_limit=limit, progress=pass_progress if progress is not None else None,
                        **options)
            seconds[name] = report["seconds"]
        passes[name] = report

    unfinished = [(name, r["stop_reason"]) for name, r in passes.items() if not r.get("complete", True)]
    info = {key: refinement[key] for key in ("rounds", "seeds", "seeds_deferred", "deferred_seeds_inserted",
                                             "facet_insertions", "cell_insertions",
                                             "seed_insertions", "manifold_insertions", "duplicates", "rounds_by_stage")}
    info.update({
        "complete": not unfinished,
        "stop_reason": "; ".join(reason if name == "refine" else f"{name}: {reason}" for name, reason in unfinished)
        if unfinished else refinement["stop_reason"],
        "seconds": seconds,
        "volume_relabelled": passes["relabel"]["relabelled"] if "relabel" in passes else 0,
        "manifold_repair": passes.get("repair"),
        "exudation": passes.get("exude"),
        "passes": passes,
        "criteria": {
            "facet_angle": facet_angle,
            "cell_radius_edge_ratio": cell_radius_edge_ratio,
            "facet_topology": facet_topology,
            "labeling": labeling,
            "relative_error": rel,
            "optimize": [name for name, _, _ in plan],
            **{k: (v if isinstance(v, (int, float, dict)) else repr(v)) for k, v in used.items()},
        },
    })
    info["estimated_vertices"] = estimate["vertices"]
    info["max_vertices"] = int(max_vertices)
    info["threads"] = int(numba.get_num_threads())
    result, neighbours = cx.to_mesh(info=info, return_neighbours=True)
    if fit_volumes:
        points, fit_report = fit_volumes_pass(result.points, result.tets, result.tet_labels, result.faces,
                                              result.face_patches, oracle, criteria, neighbours=neighbours)
        result.points = points
        result.info["volume_fit"] = fit_report
        result.info["seconds"]["volume_fit"] = fit_report["seconds"]
    t0 = time.perf_counter()
    final_audit = audit(result.points, result.tets, result.tet_labels, result.faces, result.face_patches, criteria)
    result.info["criteria_exceptions"] = _exceptions_report(final_audit, refinement, criteria)
    result.info["seconds"]["audit"] = time.perf_counter() - t0
    result.info["thin_structures"] = thin_report(result, thin, criteria, thin_state)
    present = set(unique(result.tet_labels).tolist())
    lost = [int(v) for v in values if int(v) not in present]
    if lost:
        if not unfinished:  # never an empty or label-less mesh marked complete
            sizes = _label_sizes(checked, lost)
            raise MeshingError(
                "no tetrahedron of label " + ", ".join(f"{lab} ({sizes[lab]})" for lab in lost)
                + " was made: the structure is smaller than these criteria resolve (min_size "
                  f"{criteria.min_size:.3g}, oracle resolution {checked.resolution:.3g})")
        result.info["lost_labels"] = lost
    result.info["seconds_total"] = time.perf_counter() - t_start
    return result


def _exceptions_report(final: dict, refinement: dict, criteria: Criteria) -> dict:
    """``mesh.info["criteria_exceptions"]``: for each audited criterion (:func:`imgmesh.audit.audit`
    of the final mesh) the elements that break it, by cause.

    A completed refinement leaves every element it could refine within the criteria, so an
    exception is at the ``min_size`` floor, or was made after refinement (volume relabelling,
    manifold repair, optimizers) or given up by refinement beside the floor; a refinement
    stopped early (time or vertex limit) leaves its own.
    """
    report = {}
    for key in ("facet_angle", "facet_size", "cell_size", "cell_radius_edge_ratio"):
        entry = final[key]
        why = {}
        if entry["at_min_size"]:
            why[f"at the refinement floor (min_size {criteria.min_size:.3g})"] = entry["at_min_size"]
        rest = entry["exceptions"] - entry["at_min_size"]
        if rest > 0:
            if refinement["complete"]:
                why["made after refinement (volume relabelling, manifold repair, optimizers) "
                    "or given up by refinement beside the floor"] = rest
            else:
                why["refinement stopped early: " + refinement["stop_reason"]] = rest
        report[key] = {"exceptions": entry["exceptions"], "worst_ratio": entry["worst_ratio"], "causes": why}
    report["audited"] = {"faces": final["faces"], "tets": final["tets"]}
    report["not_audited"] = {"facet_distance": "defined by the surface Delaunay balls of restricted facets, "
                                               "which only refinement knows; met by every restricted facet "
                                               "when refinement completes"}
    return report
