"""Does a reconstruction shortcut change the answer? One flight per scene, reconstructed with
the full pipeline (exhaustive matching, SIFT on images upsampled 2x: COLMAP's defaults) and
with each shortcut, each evaluated against the ground truth.

    python scripts/bench_shortcuts.py [--work DIR] [--scenes statue statue-field]
                                      [--variants full sift-native overlap both]

Prints per scene and variant: registered images, matched / verified pairs, dense
completeness, realised vs claimed coverage, median accuracy and the reconstruction's wall
and extraction + matching time; and, for each variant that matches only the pairs that can
overlap (vpsim.recon.overlap), the pairs that exhaustive matching verifies and it skips
(lost pairs; should be none). A shortcut is kept when it registers the same images,
completeness stays within 0.5 points and median accuracy within 10 % (issue 16).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from bench_common import vpsim_measured

from vpsim.core.records import MetricsRecord, ReconSummary
from vpsim.recon.sfm import verified_pairs

#: the variants: name -> (what it is, `vpsim reconstruct` options); "full" runs first (the
#: reference, and the pairs it verifies)
VARIANTS = {
    "full": ("full (exhaustive, upsampled SIFT)",
             ["--matching", "exhaustive", "--sift-upsampling"]),
    "sift-native": ("SIFT at image resolution",
                    ["--matching", "exhaustive", "--no-sift-upsampling"]),
    "overlap": ("overlap pairs", ["--matching", "overlap", "--sift-upsampling"]),
    "both": ("both (overlap pairs, SIFT at image resolution)",
             ["--matching", "overlap", "--no-sift-upsampling"]),
}


def verified_pairs_of(database: Path) -> set[frozenset[str]]:
    """:func:`vpsim.recon.sfm.verified_pairs` of a finished reconstruction's database, read
    from a copy (opening it writes to it, and the reconstruction's output digest would no
    longer match)."""
    with tempfile.TemporaryDirectory() as tmp:
        return verified_pairs(Path(shutil.copy(database, Path(tmp) / database.name)))


def listed_pairs(pairs_txt: Path) -> set[frozenset[str]]:
    """The image-name pairs a reconstruction's pairs.txt lists for matching."""
    return {frozenset(line.split()) for line in pairs_txt.read_text().splitlines() if line}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--scenes", nargs="+", default=["statue", "statue-field"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-shortcuts-"))
    for scene in args.scenes:
        plan, flight = work / scene / "plan", work / scene / "flight"
        vpsim_measured("plan", scene, "-o", str(plan))
        vpsim_measured("fly", str(plan), "-o", str(flight))
        print(f"\n{scene}\n\n| variant | registered | pairs matched / verified | "
              "completeness | realised / claimed | accuracy (median) | reconstruct wall | "
              "extraction + matching | verified pairs lost |\n" + "|---" * 9 + "|", flush=True)
        exhaustive: set[frozenset[str]] = set()
        for key in ["full", *(v for v in args.variants if v != "full")]:
            name, options = VARIANTS[key]
            folder = work / scene / key
            recon, out = folder / "recon", folder / "eval"
            measured = vpsim_measured("reconstruct", str(flight), "-o", str(recon),
                                      "--dense", "cpu", *options, check=False)
            vpsim_measured("evaluate", str(plan), str(recon), "-o", str(out))
            summary, metrics = ReconSummary.read(recon), MetricsRecord.read(out)
            if "exhaustive" in options:
                exhaustive |= verified_pairs_of(recon / "database.db")
                lost = ""
            else:
                lost = str(len(exhaustive - listed_pairs(recon / "pairs.txt")))
            accuracy = (metrics.accuracy_m or {}).get("median")
            t = summary.timings_s
            print(f"| {name} | {summary.registered} / {summary.n_images} | "
                  f"{summary.matching['n_pairs']} / {summary.matching['n_verified_pairs']} | "
                  f"{100 * metrics.completeness:.1f} % | "
                  f"{100 * (metrics.realised_coverage or 0):.1f} % / "
                  f"{100 * metrics.claimed_coverage:.1f} % | "
                  f"{'n/a' if accuracy is None else f'{1000 * accuracy:.2f} mm'} | "
                  f"{measured.wall_s:.0f} s | {t['extraction'] + t['matching']:.0f} s | "
                  f"{lost} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
