"""Rasterise the analytic phantoms of ``oracles.phantoms`` into the small NIfTI label maps here.

Usage: ``python sample_volumes/make_phantoms.py [--out DIR]``. Deterministic: the same
files come out every time. The exact volumes, areas and Betti numbers of each phantom are
printed (and available from ``oracles.phantoms``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from oracles import phantoms

#: (file name, phantom, spacing in mm)
PHANTOMS = (
    ("phantom_nested_spheres_1mm.nii.gz", phantoms.nested_spheres(), 1.0),
    ("phantom_torus_0.5mm.nii.gz", phantoms.torus(), 0.5),
    ("phantom_three_junction_1mm.nii.gz", phantoms.three_junction(), 1.0),
    ("phantom_shepp_logan_1mm.nii.gz", phantoms.shepp_logan(), 1.0),
)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent, help="output directory")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, phantom, spacing in PHANTOMS:
        path = phantom.save(args.out / name, spacing=spacing)
        image = phantom.rasterize(spacing)
        print(f"{path.name}: shape {image.shape}, spacing {spacing} mm, {path.stat().st_size / 1024:.0f} kB")
        voxel = image.label_volumes()
        for label, exact in sorted(phantom.exact_volumes().items()):
            print(f"  label {label}: exact volume {exact:12.2f} mm^3, voxels {voxel.get(label, 0.0):12.2f} mm^3")
        for pair, area in sorted(phantom.exact_areas().items()):
            print(f"  patch {pair}: area {area:10.2f} mm^2, Betti {phantom.betti()[pair]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
