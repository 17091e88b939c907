"""Fault injection on `vpsim run` (issue 12): seeded SIGKILLs spread over all five stages, each
followed by a resume, and every artifact a later stage reads damaged in every way.

    python scripts/bench_faults.py [--kills 30] [--seed 0] [--scene tests/data/small_statue.toml]
                                   [--work DIR] [--no-damage] [--dense off]

A reference run first; then ``--kills`` trials, the stages in turn (kills / 5 each), each at a
seeded instant of its stage (uniform over 5-95 % of the stage's time in the reference run),
started from the state the reference had when that stage began, then resumed; then each
artifact of tests/fault_injection.py's list truncated, filled with garbage and deleted, and
`vpsim run` again. Prints one line per trial and the totals: kills, landed per stage, resumed,
identical; damages recomputed or refused with one line naming the file.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from fault_injection import (  # noqa: E402
    ARTIFACTS,
    DAMAGES,
    damage_trial,
    run_trial,
    stage_seconds,
    vpsim_run,
)

from vpsim.pipeline import STAGES  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scene", type=Path, default=ROOT / "tests/data/small_statue.toml")
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--no-damage", action="store_true", help="kills only")
    parser.add_argument("--dense", default=None, help="--dense for every run (e.g. off)")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-faults-"))
    extra = ("--dense", args.dense) if args.dense else ()
    scene = args.scene.resolve()
    reference = work / "reference"
    start = time.perf_counter()
    proc = vpsim_run(scene, reference, extra)
    _, err = proc.communicate()
    if proc.returncode != 0:
        print(f"the reference run failed: {err.strip()[-400:]}")
        return 1
    seconds = stage_seconds(reference)
    print(f"reference run: {time.perf_counter() - start:.0f} s; stages "
          + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()))
    rng = np.random.default_rng(args.seed)
    trials = []
    for number in range(args.kills):
        stage = STAGES[number % len(STAGES)]
        delay = float(rng.uniform(0.05, 0.95)) * seconds[stage]
        trial = run_trial(scene, reference, work / f"kill{number:03d}", stage, delay,
                          extra=extra)
        trials.append(trial)
        failed = [name for name, ok in trial.checks.items() if not ok]
        print(f"kill {number + 1:3d}: {delay:6.2f} s into {stage:<11} landed in "
              f"{trial.landed or 'nothing (run ended)':<11} exit {trial.exit_code}; resume "
              f"exit {trial.resume_code}, ran {', '.join(trial.resume_ran) or '-'}; "
              f"{'identical' if trial.identical else 'DIFFERENT: ' + ', '.join(failed)}"
              f"{'; PARTIAL: ' + '; '.join(trial.partial) if trial.partial else ''} "
              f"({trial.seconds:.0f} s)", flush=True)
    landed = Counter(t.landed or "none" for t in trials)
    print(f"kills: {len(trials)} (landed: " + ", ".join(f"{s} {landed[s]}" for s in
                                                       [*STAGES, "none"] if landed[s])
          + f"); resumed: {sum(t.resume_code == 0 for t in trials)}; identical: "
          f"{sum(t.identical for t in trials)}; partial files: "
          f"{sum(len(t.partial) for t in trials)}")
    damages = []
    if not args.no_damage:
        for artifact in ARTIFACTS:
            for how in DAMAGES:
                name = artifact.replace("/", "_").replace("*", "x")
                result = damage_trial(scene, reference, work / f"damage-{name}-{how}",
                                      artifact, how, rng, extra)
                damages.append(result)
                print(f"damage {artifact:<22} {how:<8}: {result.outcome}"
                      f"{'' if result.ok else ' (' + result.detail + ')'} "
                      f"({result.seconds:.0f} s)", flush=True)
        outcomes = Counter(d.outcome for d in damages)
        print(f"damages: {len(damages)} ({len(ARTIFACTS)} artifacts x {len(DAMAGES)}); "
              + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
    print(f"total {time.perf_counter() - start:.0f} s; work folder {work}")
    good = all(t.identical and not t.partial for t in trials) and all(d.ok for d in damages)
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
