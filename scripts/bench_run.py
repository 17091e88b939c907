"""Benchmark `vpsim run` with no arguments (the built-in statue) end to end, then again on the
same folder (which should do nothing).

    python scripts/bench_run.py [--work DIR]

Prints the wall time of each run (fresh process), the peak resident memory of the first, the
time of every stage from DIR/vpsim.log, what the second run did, and the headline numbers.
Targets (issue 5): first run <= 6 min and <= 4 GB on 2 cores; the second in seconds.
"""

from __future__ import annotations

import argparse
import re
import resource
import sys
import tempfile
from pathlib import Path

from bench_common import vpsim

from vpsim.core.records import MetricsRecord


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-run-"))
    out = work / "run"
    first = vpsim("run", "-o", str(out))
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    log_text = (out / "vpsim.log").read_text()
    stages = re.findall(r"stage (\w+): done in ([\d.]+) s", log_text)
    second = vpsim("run", "-o", str(out))
    log_text_after = (out / "vpsim.log").read_text()[len(log_text):]
    skipped = re.findall(r"stage (\w+): up to date, skipped", log_text_after)
    m = MetricsRecord.read(out / "eval")
    print(f"vpsim run (statue, defaults): {first:.1f} s wall, peak RSS {peak_mb:.0f} MB")
    print("  stages: " + ", ".join(f"{name} {float(s):.1f} s" for name, s in stages))
    print(f"  claimed coverage {100 * m.claimed_coverage:.1f} %, realised "
          f"{100 * m.realised_coverage:.1f} %, completeness {100 * m.completeness:.1f} %, "
          f"registered {m.registered_images} / {m.n_images}")
    print(f"second vpsim run on the same folder: {second:.1f} s wall; skipped "
          f"{len(skipped)} of 5 stages ({', '.join(skipped)}); ran "
          f"{'nothing' if 'done in' not in log_text_after else 'something'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
