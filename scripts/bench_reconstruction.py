"""Benchmark reconstruction and evaluation on the built-in statue flight (1000 x 667, default
mild disturbances): sparse SfM alone, then with CPU dense stereo, each evaluated.

    python scripts/bench_reconstruction.py [--work DIR]

Prints per run: wall time of `vpsim reconstruct` (fresh process) with its step timings, the
registered share, points, mean reprojection error, alignment residual, and the evaluation at
tau = 0.5 % of the diagonal: accuracy (median, p90), precision, completeness, F-score, claimed
and realised patch coverage.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
from pathlib import Path

from bench_common import vpsim

from vpsim.core.records import MetricsRecord, PlanRecord, ReconSummary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-recon-"))
    vpsim("plan", "statue", "-o", str(work / "plan"))
    vpsim("fly", str(work / "plan"), "-o", str(work / "flight"))
    rows = []
    for name, dense in (("sparse", "off"), ("dense-cpu", "cpu")):
        recon = work / f"recon-{name}"
        wall = vpsim("reconstruct", str(work / "flight"), "-o", str(recon), "--dense", dense)
        vpsim("evaluate", str(work / "plan"), str(recon), "-o", str(work / f"eval-{name}"))
        rows.append((name, wall, ReconSummary.read(recon),
                     MetricsRecord.read(work / f"eval-{name}")))
    diagonal = PlanRecord.read(work / "plan").scene.diagonal_m
    print(f"statue flight: {rows[0][2].n_images} images; diagonal {diagonal:.3f} m; "
          f"tau = {1000 * rows[0][3].tau_m:.1f} mm")
    for name, wall, s, m in rows:
        acc = m.accuracy_m
        print(f"{name}: reconstruct {wall:.1f} s (" + ", ".join(
            f"{k} {v:.1f}" for k, v in s.timings_s.items()) + ")")
        print(f"  registered {s.registered}/{s.n_images} "
              f"({100 * s.registered / max(1, s.n_images):.1f} %), sparse points "
              f"{s.n_points}, dense points {(s.dense or {}).get('n_points', 0)}, "
              f"reprojection {s.mean_reprojection_error_px:.2f} px")
        print(f"  accuracy median {1000 * acc['median']:.2f} mm "
              f"({100 * acc['median'] / diagonal:.3f} % of diagonal), p90 "
              f"{1000 * acc['p90']:.2f} mm; precision {100 * m.precision:.1f} %, "
              f"completeness {100 * m.completeness:.1f} %, F {100 * m.f_score:.1f} %")
        print(f"  claimed coverage {100 * m.claimed_coverage:.1f} %, realised "
              f"{100 * m.realised_coverage:.1f} %; claimed but not realised "
              f"{m.patches['claimed_not_realised']} patches")
    print(f"peak RSS of the children: "
          f"{resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
