"""Fault injection for `vpsim run`: kill it at a seeded instant of a chosen stage (starting
from the state an uninterrupted run had when that stage began) and resume it; or damage one
artifact of a finished run and run it again.

A resume must complete, doing only what was left; no file with a final name may be partial;
plan, captures (records and image bytes) must equal those of an uninterrupted run, and the
reconstruction must register the same images with completeness within half a point. A damaged
artifact must be made again by the stage that owns it (same end result) or refused with one
line naming it (exit 2).

Used by tests/test_pipeline.py (in CI) and scripts/bench_faults.py (30 kills and more).
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpsim.core.artifacts import without_wall_clock
from vpsim.pipeline import FOLDERS, RECORDS, STAGES

STAGE_START = re.compile(r"stage \d/\d: (\w+)$")
STAGE_DONE = re.compile(r"stage (\w+): done in ([0-9.]+) s")
COMPLETENESS_TOLERANCE = 0.005  # half a percentage point


@dataclass
class Trial:
    """One kill and its resume: where it was aimed and where it landed, what the resume ran,
    and every check (name -> passed)."""

    stage: str
    delay_s: float
    signal: int = signal.SIGKILL
    landed: str | None = None  # the stage running when the signal came (None: run had ended)
    exit_code: int | None = None
    resume_code: int | None = None
    resume_ran: list[str] = field(default_factory=list)
    partial: list[str] = field(default_factory=list)
    checks: dict[str, bool] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def identical(self) -> bool:
        return bool(self.checks) and all(self.checks.values())


def vpsim_run(scene: Path, out: Path, extra: tuple[str, ...] = ()) -> subprocess.Popen:
    """`vpsim run` in a subprocess that takes Ctrl-C as a user's shell would: SIGINT at its
    default (a test run started in the background, ``cmd &``, inherits it ignored, and
    Python then installs no KeyboardInterrupt handler)."""
    return subprocess.Popen([sys.executable, "-m", "vpsim.cli", "run", str(scene), "-o",
                             str(out), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def stage_seconds(run_dir: Path) -> dict[str, float]:
    """How long each stage of the first run logged in ``run_dir``/vpsim.log took (s)."""
    found: dict[str, float] = {}
    for line in (run_dir / "vpsim.log").read_text().splitlines():
        hit = STAGE_DONE.search(line)
        if hit and hit.group(1) not in found:
            found[hit.group(1)] = float(hit.group(2))
    return found


def kill_during(scene: Path, out: Path, stage: str, delay_s: float,
                sig: int = signal.SIGKILL, extra: tuple[str, ...] = (),
                timeout_s: float = 600.0) -> tuple[str | None, int]:
    """Start `vpsim run`, send ``sig`` ``delay_s`` seconds after its log says ``stage``
    started; (the stage running at that instant or None when the run ended first, or ended
    well however late the signal came, exit code)."""
    log_path = out / "vpsim.log"
    offset = log_path.stat().st_size if log_path.is_file() else 0
    proc = vpsim_run(scene, out, extra)
    deadline = time.monotonic() + timeout_s
    running, fire_at = None, None
    while proc.poll() is None and time.monotonic() < deadline:
        if log_path.is_file():
            with log_path.open() as handle:
                handle.seek(offset)
                for line in handle.read().splitlines():
                    hit = STAGE_START.search(line)
                    if hit:
                        running = hit.group(1)
                        if running == stage and fire_at is None:
                            fire_at = time.monotonic() + delay_s
                offset = handle.tell()
        if fire_at is not None and time.monotonic() >= fire_at:
            proc.send_signal(sig)
            break
        time.sleep(0.02)
    else:
        if proc.poll() is None:
            proc.kill()
            raise TimeoutError(f"vpsim run never reached stage {stage}")
        running = None
    proc.communicate(timeout=120)
    if running is not None and proc.returncode == 0:
        running = None  # the signal came as the run ended: it interrupted nothing
    return running, proc.returncode


def partial_files(folder: Path) -> list[str]:
    """Files under ``folder`` with a final name whose content is not whole (unreadable as
    what the name says), each as 'path: why'. Temporaries (.NAME.XXXX.part) are not final."""
    import cv2
    import trimesh

    bad = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder)
        if any(part.startswith(".") and part.endswith(".part") for part in rel.parts):
            continue
        try:
            _check_whole(path, cv2, trimesh)
        except Exception as exc:  # noqa: BLE001 (any failure to read is the finding)
            bad.append(f"{rel}: {type(exc).__name__}: {exc}")
    sparse = [p for p in folder.rglob("sparse") if p.is_dir() and not p.name.endswith(".part")]
    for model in sparse:
        import pycolmap

        try:
            pycolmap.Reconstruction(str(model))
        except Exception as exc:  # noqa: BLE001
            bad.append(f"{model.relative_to(folder)}: {exc}")
    return bad


def _check_whole(path: Path, cv2, trimesh) -> None:
    suffix = path.suffix.lower()
    if suffix == ".json":
        json.loads(path.read_text())
    elif suffix in (".png", ".jpg"):
        if cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None:
            raise ValueError(f"not a decodable {suffix[1:].upper()}")
    elif suffix == ".npz":
        with np.load(path) as data:
            for key in data.files:
                data[key]
    elif suffix == ".ply":
        trimesh.load(path, process=False)
    elif suffix == ".csv":
        with path.open(newline="") as handle:
            rows = list(csv.reader(handle))
        if not rows or any(len(row) != len(rows[0]) for row in rows):
            raise ValueError("ragged or empty table")
    elif suffix == ".db":
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            if db.execute("PRAGMA integrity_check").fetchone()[0] != "ok":
                raise ValueError("sqlite integrity check failed")
    elif suffix == ".html":
        if not path.read_text().rstrip().endswith("</html>"):
            raise ValueError("the report ends early")


def _record(folder: Path, stage: str) -> dict:
    """A stage's record less its timings, its file paths resolved (a record names its inputs
    relative to its own folder)."""
    path = folder / FOLDERS[stage] / RECORDS[stage]
    record = without_wall_clock(json.loads(path.read_text()))
    if stage == "scene":
        record["source"] = str((path.parent / record["source"]).resolve())
    return record


def _image_digests(flight: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((flight / "images").glob("vp_*"))}


def compare_runs(reference: Path, folder: Path) -> dict[str, bool]:
    """The checks of a resumed run ``folder`` against an uninterrupted one (name -> passed)."""
    checks = {}
    for stage in ("scene", "plan", "fly"):
        checks[f"{stage} record"] = _record(reference, stage) == _record(folder, stage)
    checks["images"] = _image_digests(reference / "flight") == _image_digests(folder / "flight")
    a, b = _record(reference, "evaluate"), _record(folder, "evaluate")
    checks["registered images"] = a["registered_images"] == b["registered_images"]
    checks["claimed coverage"] = a["claimed_coverage"] == b["claimed_coverage"]
    checks["completeness"] = abs(a["completeness"] - b["completeness"]) <= \
        COMPLETENESS_TOLERANCE
    return checks


RAN_LINE = re.compile(r"ran ([\w, ]+); up to date: ([\w, ]+)")


def state_at_start_of(reference: Path, out: Path, stage: str) -> None:
    """Make ``out`` what the run in ``reference`` was when ``stage`` began: the folders of
    the stages before it (and config.json, the log) copied, nothing of the others. ``out``
    must sit beside ``reference`` (records name files by relative paths)."""
    later = {FOLDERS[s] for s in STAGES[STAGES.index(stage):]}
    shutil.copytree(reference, out, ignore=lambda folder, names: [
        n for n in names if Path(folder) == reference and (n in later or n == ".vpsim.lock")])


def run_trial(scene: Path, reference: Path, out: Path, stage: str, delay_s: float,
              sig: int = signal.SIGKILL, extra: tuple[str, ...] = ()) -> Trial:
    """From the state the uninterrupted run ``reference`` (of ``scene``, with the command-line
    options ``extra``) had when ``stage`` began, rerun into ``out`` and kill it ``delay_s`` s
    into ``stage`` (half as late, up to three times, when the run ends before: a stage can be
    quicker than in the reference); check what it left, resume it and compare it with
    ``reference``."""
    start = time.perf_counter()
    for _ in range(4):
        trial = Trial(stage, delay_s, sig)
        shutil.rmtree(out, ignore_errors=True)
        state_at_start_of(reference, out, stage)
        trial.landed, trial.exit_code = kill_during(scene, out, stage, delay_s, sig, extra)
        if trial.landed is not None:
            break
        delay_s /= 2
    trial.partial = partial_files(out)
    proc = vpsim_run(scene, out, extra)
    stdout, stderr = proc.communicate(timeout=900)
    trial.resume_code = proc.returncode
    hit = RAN_LINE.search(stdout)
    trial.resume_ran = [s.strip() for s in hit.group(1).split(",")] if hit else []
    trial.partial += [f"after the resume: {p}" for p in partial_files(out)]
    if proc.returncode == 0:
        trial.checks = compare_runs(reference, out)
        if trial.landed is not None:
            # the stages that had finished before the kill were not done again
            done_before = STAGES[:STAGES.index(trial.landed)]
            trial.checks["resumed, not restarted"] = not set(done_before) & set(
                trial.resume_ran) and "nothing" not in trial.resume_ran
    else:
        trial.checks = {"resume exits 0": False}
        trial.partial.append(f"resume failed: {stderr.strip()[-400:]}")
    trial.seconds = time.perf_counter() - start
    return trial


#: artifacts a later stage reads (path in a run folder, "*" for the first match), each with
#: the stage that owns it; config.json is read by `vpsim run --config`
ARTIFACTS = {
    "scene/scene.json": "scene",
    "plan/plan.json": "plan",
    "plan/candidates.npz": "plan",
    "plan/visibility.npz": "plan",
    "flight/captures.json": "fly",
    "flight/telemetry.csv": "fly",
    "flight/images/vp_*": "fly",
    "flight/masks/*.png": "fly",
    "recon/database.db": "reconstruct",
    "recon/sparse": "reconstruct",
    "recon/points.ply": "reconstruct",
    "config.json": None,
}
DAMAGES = ("truncate", "garbage", "delete")


def damage(folder: Path, artifact: str, how: str, rng: np.random.Generator) -> Path:
    """Damage ``artifact`` of the run in ``folder`` ("truncate": cut to a random part of its
    length, "garbage": random bytes of the same length, "delete"); a folder artifact by its
    largest file (delete: the whole folder). Returns the damaged path."""
    path = sorted(folder.glob(artifact))[0]
    if how == "delete":
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
        return path
    target = max((p for p in path.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size) \
        if path.is_dir() else path
    size = target.stat().st_size
    if how == "truncate":
        target.write_bytes(target.read_bytes()[:int(rng.integers(0, max(1, size)))])
    else:
        target.write_bytes(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
    return target


@dataclass
class Damage:
    """One damaged artifact and what the next run made of it: ``outcome`` "recomputed" (the
    run ended like the reference and the owner stage ran again), "refused" (exit 2, one line
    naming the file) or what went wrong."""

    artifact: str
    how: str
    outcome: str = ""
    detail: str = ""
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.outcome in ("recomputed", "refused")


def damage_trial(scene: Path, reference: Path, out: Path, artifact: str, how: str,
                 rng: np.random.Generator, extra: tuple[str, ...] = ()) -> Damage:
    """Copy the finished run ``reference`` to ``out`` (beside it), damage one artifact, run
    `vpsim run` again (with ``--config`` for config.json) and judge the outcome."""
    start = time.perf_counter()
    shutil.copytree(reference, out, ignore=shutil.ignore_patterns(".vpsim.lock"))
    path = damage(out, artifact, how, rng)
    if artifact == "config.json":  # (it holds the extra options)
        proc = subprocess.Popen([sys.executable, "-m", "vpsim.cli", "run", "--config",
                                 str(out / "config.json"), "-o", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    else:
        proc = vpsim_run(scene, out, extra)
    stdout, stderr = proc.communicate(timeout=900)
    result = Damage(artifact, how)
    lines = [line for line in stderr.strip().splitlines() if line.startswith("vpsim:")]
    if proc.returncode == 2:
        one_line = len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
        named = path.name in stderr or str(path.relative_to(out)) in stderr
        result.outcome = "refused" if one_line and named else "unclear refusal"
        result.detail = stderr.strip()[-300:]
    elif proc.returncode == 0:
        hit = RAN_LINE.search(stdout)
        ran = [s.strip() for s in hit.group(1).split(",")] if hit else []
        checks = compare_runs(reference, out)
        owner = ARTIFACTS[artifact]
        partial = partial_files(out)
        if owner in ran and all(checks.values()) and not partial:
            result.outcome = "recomputed"
        else:
            result.outcome = "not recomputed" if owner not in ran else "a wrong result"
        result.detail = f"ran {ran}; checks {checks}; partial {partial}"
    else:
        result.outcome = f"exit {proc.returncode}"
        result.detail = "\n".join(lines)[-300:] or stderr.strip()[-300:]
    result.seconds = time.perf_counter() - start
    return result
