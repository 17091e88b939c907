"""Benchmark the photometric conditions: one plan per scene, flown, reconstructed and evaluated
under each preset and capture mode, and under each effect switched on alone from `ideal`.

    python scripts/bench_conditions.py [--work DIR] [--scenes statue statue-field]
                                       [--presets ideal overcast sunny harsh]
                                       [--modes stop fly-through] [--plans default paper]
                                       [--effects] [--dense cpu]

Each stage runs as its own `vpsim` process. Prints one markdown row per run: registered
images, mean reprojection error, dense completeness, realised vs claimed coverage, median
accuracy, simulated flight time, the median motion blur and the flight's wall time; and,
per material, the surface contrast measure (RMS luminance contrast, SIFT keypoints per MP).
Targets (issue 15): under `overcast` the statue registers >= 95 % of its images and realises
within 5 points of the claim; a `harsh` flight takes at most 2x the `ideal` one.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from bench_common import vpsim_measured

from vpsim.core.records import CapturesRecord, MetricsRecord, ReconSummary
from vpsim.scene.materials import MATERIALS, Material, material_contrast

#: the plans flown: the default planner, and the paper's algorithm (greedy alone, plain count)
PLANS = {
    "default": [],
    "paper": ["--no-improve", "--triangulation-angle", "off", "--view-graph-k", "off"],
}

#: each effect of the harsh preset alone, on top of `ideal` (command-line options)
EFFECTS = {
    "sun and shadows (250°, 12°)": ["--sun", "250,12", "--shadows"],
    "low-contrast surface (× 0.35)": ["--surface-contrast", "0.35"],
    "auto exposure": ["--exposure", "auto"],
    "shutter 1/100 s": ["--shutter", "0.01"],
    "rolling shutter 30 µs a row": ["--rolling-shutter", "3e-5"],
    "noise ISO 800": ["--iso", "800"],
    "JPEG 85": ["--jpeg-quality", "85"],
}


def run(work: Path, plan: Path, name: str, conditions: list[str], dense: str) -> str:
    """Fly ``plan`` under ``conditions`` into work/name, reconstruct, evaluate; the row."""
    folder = work / "".join(c if c.isalnum() else "-" for c in name)
    flight, recon, out = folder / "flight", folder / "recon", folder / "eval"
    fly = vpsim_measured("fly", str(plan), "-o", str(flight), *conditions)
    vpsim_measured("reconstruct", str(flight), "-o", str(recon), "--dense", dense, check=False)
    vpsim_measured("evaluate", str(plan), str(recon), "-o", str(out))
    captures = CapturesRecord.read(flight)
    summary = ReconSummary.read(recon)
    m = MetricsRecord.read(out)
    blur = [c.camera.get("blur_px", 0.0) for c in captures.captures if c.camera]
    accuracy = (m.accuracy_m or {}).get("median")
    return (f"| {name} | {summary.registered} / {summary.n_images} | "
            f"{summary.mean_reprojection_error_px or float('nan'):.2f} px | "
            f"{100 * m.completeness:.1f} % | {100 * (m.realised_coverage or 0):.1f} % / "
            f"{100 * m.claimed_coverage:.1f} % | "
            f"{'n/a' if accuracy is None else f'{1000 * accuracy:.2f} mm'} | "
            f"{captures.summary['sim_time_s']:.0f} s | "
            f"{np.median(blur) if blur else 0.0:.2f} px | {fly.wall_s:.0f} s |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--scenes", nargs="+", default=["statue", "statue-field"])
    parser.add_argument("--presets", nargs="+", default=["ideal", "overcast", "sunny", "harsh"])
    parser.add_argument("--modes", nargs="+", default=["stop", "fly-through"])
    parser.add_argument("--plans", nargs="+", default=list(PLANS), choices=list(PLANS))
    parser.add_argument("--effects", action="store_true",
                        help="also each effect of harsh alone from ideal (default plan, stop)")
    parser.add_argument("--dense", default="cpu")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-conditions-"))
    print("| material | RMS contrast | SIFT keypoints / MP |\n|---|---|---|")
    for name in MATERIALS:
        stats = material_contrast(Material(name))
        print(f"| {name} | {stats['rms_contrast']:.3f} | {stats['sift_per_mp']:.0f} |")
    for scene in args.scenes:
        print(f"\n{scene}\n\n| run | registered | reprojection | completeness | realised / "
              "claimed | accuracy (median) | flight (simulated) | blur (median) | fly wall |"
              "\n|---|---|---|---|---|---|---|---|---|")
        for plan_name in args.plans:
            plan = work / scene / f"plan-{plan_name}"
            vpsim_measured("plan", scene, "-o", str(plan), *PLANS[plan_name])
            for preset in args.presets:
                for mode in args.modes:
                    name = f"{plan_name}, {preset}, {mode}"
                    print(run(work / scene, plan, name,
                              ["--conditions", preset, "--capture-mode", mode], args.dense),
                          flush=True)
        if args.effects:
            plan = work / scene / "plan-default"
            if not plan.exists():
                vpsim_measured("plan", scene, "-o", str(plan))
            for effect, options in EFFECTS.items():
                print(run(work / scene, plan, f"ideal + {effect}",
                          ["--conditions", "ideal", *options], args.dense), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
