"""The examples run, from a clean clone, and give the answers they claim.

Each example runs as a subprocess with ``PYTHONPATH`` set to the repository root, on the
quick or coarse settings a user would use to try it, and prints its figures as JSON.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

pytest.importorskip("skfem", reason="the FEM examples need scikit-fem (the 'test' and 'fem' extras)")


def run_example(name: str, *args: str, cwd=None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("MPLBACKEND", "Agg")
    result = subprocess.run([sys.executable, str(EXAMPLES / name), *args, "--json"], capture_output=True,
                            text=True, env=env, cwd=cwd or ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout)


def test_exact_solution_meets_the_interface_conditions():
    """The layered-sphere coefficients solve the five conditions of the docstring."""
    sys.path.insert(0, str(EXAMPLES))
    try:
        import fem_conduction as fc
    finally:
        sys.path.remove(str(EXAMPLES))
    import numpy as np

    coef = fc.layered_sphere_coefficients()
    assert coef[0, 1] == 0.0
    for k, radius in enumerate(fc.RADII[:2]):
        x = np.array([[0.3 * radius], [0.4 * radius], [np.sqrt(0.75) * radius]])  # a point on the sphere
        n = x / radius
        inner, outer = coef[k], coef[k + 1]
        assert fc.exact_potential(x, *inner) == pytest.approx(fc.exact_potential(x, *outer), rel=1e-12)
        flux_in = fc.SIGMA[k] * np.sum(fc.exact_gradient(x, *inner) * n)
        flux_out = fc.SIGMA[k + 1] * np.sum(fc.exact_gradient(x, *outer) * n)
        assert flux_in == pytest.approx(flux_out, rel=1e-10)
    x = np.array([[1.0], [-2.0], [3.0]])
    x *= fc.RADII[2] / np.linalg.norm(x)
    assert fc.exact_potential(x, *coef[2])[0] == pytest.approx(fc.E0 * x[2, 0], rel=1e-12)
    # harmonic in each layer: the Laplacian by central differences vanishes
    p = np.array([[4.0], [5.0], [13.0]])
    step = 1e-3
    lap = sum(fc.exact_potential(p + step * e, *coef[1]) + fc.exact_potential(p - step * e, *coef[1])
              for e in np.eye(3)[:, :, None]) - 6 * fc.exact_potential(p, *coef[1])
    assert abs(lap[0]) / step**2 < 1e-4


def test_fem_conduction_quick_converges():
    r = run_example("fem_conduction.py", "--quick")
    coarse, fine = r["rows"]
    # the interface vertices lie on the true spheres (within the bisection tolerance)
    assert max(coarse["interface_vertex_off_sphere"], fine["interface_vertex_off_sphere"]) < 1e-2
    assert fine["h_mean_edge"] < coarse["h_mean_edge"]
    # error bounds at the coarse sizes (relative to the exact solution's norms)
    assert coarse["l2_relative"] < 2e-2 and coarse["energy_relative"] < 0.15
    assert fine["l2_relative"] < 1e-2 and fine["energy_relative"] < 0.1
    # errors decrease with the P1 orders: 2 in L2, 1 in energy
    assert fine["l2_error"] < coarse["l2_error"] and fine["energy_error"] < coarse["energy_error"]
    (rate,) = r["rates"]
    assert 1.6 < rate["l2"] < 2.6
    assert 0.7 < rate["energy"] < 1.4


def test_head_tdcs_coarse(tmp_path):
    r = run_example("head_tdcs.py", "--coarse", "--out", str(tmp_path))
    # charge conservation: the current injected at the anode leaves at the cathode
    assert r["injected_mA"] == pytest.approx(r["current_mA"], rel=1e-9)
    assert abs(r["injected_mA"] - r["extracted_mA"]) <= 0.01 * abs(r["injected_mA"])
    # maximum principle: the potential lies between the electrode potentials. P1 elements keep
    # it exactly only where the stiffness matrix is an M-matrix (no obtuse dihedral angles
    # facing an edge, roughly), which no mesher promises on a coarse head; the overshoot such
    # tets allow stays a fraction of a percent of the span (0.16% on one mesh of this head)
    assert r["anode_V"] > r["cathode_V"]
    span = r["anode_V"] - r["cathode_V"]
    assert r["potential_min_V"] >= r["cathode_V"] - 0.01 * span
    assert r["potential_max_V"] <= r["anode_V"] + 0.01 * span
    # electrodes on the scalp, on opposite sides
    anode, cathode = r["electrodes"]["anode"], r["electrodes"]["cathode"]
    assert anode["faces"] > 0 and cathode["faces"] > 0
    assert anode["centre_mm"][0] < 0 < cathode["centre_mm"][0]
    # every tissue is there and carries a field
    assert set(r["field_by_tissue"]) == {"scalp", "skull", "CSF", "grey matter", "white matter"}
    for s in r["field_by_tissue"].values():
        assert 0 < s["median"] <= s["p95"] <= s["p99"] <= s["max"]
    assert (tmp_path / "head_tdcs_E.png").stat().st_size > 10_000
    import meshio

    vtu = meshio.read(tmp_path / "head_tdcs.vtu")
    assert len(vtu.points) == r["vertices"]
    assert vtu.point_data["potential_V"].max() == pytest.approx(r["potential_max_V"])
    assert set(vtu.cell_data) >= {"label", "sigma_S_per_m", "E_magnitude_V_per_m"}
