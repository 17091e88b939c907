"""The whole mission in one call: scene -> plan -> fly -> reconstruct -> evaluate.

``run_pipeline(config, DIR)`` writes DIR/config.json (the resolved settings of every stage)
and runs the stages into DIR/{scene,plan,flight,recon,eval}. Every stage records a content
hash of its inputs and settings beside its output and skips itself when that record is current,
and every file is written atomically (vpsim.core.artifacts), so a run that was killed resumes where
it stopped and a finished run repeated does nothing. ``force`` reruns one stage, by removing
its record first; the stages after it rerun when what it made changed (hashes cover content,
not how long it took).

An inspection task (gamma = 1: every patch seen once) is judged by the inspection, from the
images, not by a reconstruction (one view a patch cannot triangulate it): there ``dense =
"auto"`` means no dense stereo (``run_settings``), so a building-scale inspection run takes
minutes, not the better part of an hour; structure from motion still runs and its sparse
model is evaluated. An explicit ``--dense cpu`` or ``cuda`` runs dense stereo anyway.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import logging
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.records import CapturesRecord, MetricsRecord, PlanRecord, ReconSummary
from vpsim.core.settings import ReconSettings, SceneFile

log = logging.getLogger(__name__)

STAGES = ("scene", "plan", "fly", "reconstruct", "evaluate")
FOLDERS = {"scene": "scene", "plan": "plan", "fly": "flight", "reconstruct": "recon",
           "evaluate": "eval"}
RECORDS = {"scene": "scene.json", "plan": PlanRecord.FILE, "fly": CapturesRecord.FILE,
           "reconstruct": ReconSummary.FILE, "evaluate": MetricsRecord.FILE}


@dataclass
class RunResult:
    """What a run did: per stage its record's path and whether it ran or was up to date."""

    out_dir: Path
    records: dict[str, Path] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    failure: str | None = None  # the reconstruction's failure reason, if it failed

    @property
    def report(self) -> Path:
        return self.out_dir / FOLDERS["evaluate"] / "report.html"


def stage_record(out_dir: Path, stage: str) -> Path:
    """The record file that marks ``stage`` of the run in ``out_dir`` as done."""
    return Path(out_dir) / FOLDERS[stage] / RECORDS[stage]


def run_pipeline(config: SceneFile, out_dir: Path, force: str | None = None,
                 until: str = STAGES[-1]) -> RunResult:
    """Run the stages of ``config`` into ``out_dir``, every one up to and including ``until``;
    see the module docstring.

    Raises InputError for bad input (naming the file). A reconstruction that registers too
    few images is not an exception here: the evaluation still writes its report, and
    ``RunResult.failure`` says why.
    """
    if force is not None and force not in STAGES:
        raise InputError(f"--force takes one of {', '.join(STAGES)}, not {force!r}")
    if until not in STAGES:
        raise InputError(f"--until takes one of {', '.join(STAGES)}, not {until!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with _exclusive(out_dir):
        return _run_stages(config, out_dir, force, STAGES[:STAGES.index(until) + 1])


@contextlib.contextmanager
def _exclusive(out_dir: Path) -> Iterator[None]:
    """Hold DIR/.vpsim.lock for the run (a second run on the same folder is refused); the
    kernel releases it however the process ends. Temporary files a killed run left behind
    (``.NAME.XXXX.part`` files and folders, never a final name) are removed."""
    lock = open(out_dir / ".vpsim.lock", "a")  # noqa: SIM115 (held for the whole run)
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise InputError("another vpsim run is using this folder", out_dir) from exc
        for stale in sorted(out_dir.rglob(".*.part"), key=lambda path: len(path.parts)):
            if stale.is_dir() and not stale.is_symlink():  # a folder being written: sparse/
                shutil.rmtree(stale, ignore_errors=True)
            else:
                stale.unlink(missing_ok=True)
        yield
    finally:
        lock.close()


def reconstruction_settings(config: SceneFile) -> ReconSettings:
    """The reconstruction settings a run uses: ``config``'s, with ``dense = "auto"`` turned
    off for an inspection task (gamma = 1; see the module docstring)."""
    settings = config.reconstruct
    if settings.dense == "auto" and config.plan.gamma < 2:
        log.info("an inspection task (gamma = %d): no dense stereo (the verdict is the "
                 "inspection; --dense cpu or cuda for it)", config.plan.gamma)
        return dataclasses.replace(settings, dense="off")
    return settings


def _run_stages(config: SceneFile, out_dir: Path, force: str | None,
                stages: tuple[str, ...]) -> RunResult:
    from vpsim.eval.stage import run_evaluation
    from vpsim.fly.stage import run_flight
    from vpsim.plan.stage import run_plan
    from vpsim.recon.stage import ReconstructionFailed, run_reconstruction
    from vpsim.scene.stage import build_scene

    artifacts.write_json(out_dir / "config.json", config.to_json(out_dir))
    if force is not None:
        stage_record(out_dir, force).unlink(missing_ok=True)
    folder = {stage: out_dir / name for stage, name in FOLDERS.items()}
    result = RunResult(out_dir)
    from vpsim.recon.stage import dense_backend

    recon_settings, dense = dense_backend(reconstruction_settings(config))

    def reconstruct() -> Path:
        try:
            return run_reconstruction(folder["fly"], folder["reconstruct"], recon_settings,
                                      dense=dense)
        except ReconstructionFailed as exc:
            result.failure = str(exc)
            log.error("reconstruction failed: %s", exc)
            return stage_record(out_dir, "reconstruct")

    steps = {
        "scene": lambda: build_scene(config.mesh, folder["scene"], config.scene, config.name),
        "plan": lambda: run_plan(folder["scene"], folder["plan"], config.camera, config.plan),
        "fly": lambda: run_flight(folder["plan"] / RECORDS["plan"], folder["fly"], config.fly),
        "reconstruct": reconstruct,
        "evaluate": lambda: run_evaluation(folder["plan"] / RECORDS["plan"],
                                           folder["reconstruct"], folder["evaluate"],
                                           config.evaluate.tau_m,
                                           samples=config.evaluate.samples,
                                           seed=config.evaluate.seed),
    }
    for number, stage in enumerate(stages, start=1):
        record = stage_record(out_dir, stage)
        before = _stamp(record)
        log.info("stage %d/%d: %s", number, len(stages), stage)
        start = time.perf_counter()
        result.records[stage] = steps[stage]()
        result.seconds[stage] = time.perf_counter() - start
        if before is not None and _stamp(record) == before:
            result.skipped.append(stage)
            log.info("stage %s: up to date, skipped", stage)
        else:
            result.ran.append(stage)
            log.info("stage %s: done in %.1f s", stage, result.seconds[stage])
            if stage == "reconstruct":
                _fold_colmap_log(folder["reconstruct"] / "colmap.log")
    return result


def _stamp(path: Path) -> tuple[int, int] | None:
    """(mtime in ns, inode) of a file, None when there is none: changes when it is rewritten."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_mtime_ns, st.st_ino


def _fold_colmap_log(path: Path) -> None:
    """COLMAP's own log lines into vpsim's log (DEBUG: the run's log file, not the console)."""
    if not path.is_file():
        return
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        log.debug("colmap | %s", line)
