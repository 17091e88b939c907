"""What a sweep's worker does (:func:`execute`): one :class:`Job`, the stages of one folder
run by ``vpsim run`` in a subprocess of its own.

PyBullet and COLMAP keep native state, and a crash in either must not take the worker's Python
down: each job is a fresh ``python -m vpsim.cli run --config ... --until STAGE``, which dies
with the worker (``PR_SET_PDEATHSIG``), so a worker killed mid-run leaves no orphan holding
the run folder's lock when the job is retried elsewhere. The stage folders a job shares with
others (the scene, the plan) are made by upstream jobs and linked into its folder (hard links:
every stage writes by atomic rename, never in place); ``vpsim run`` then finds their records
current and skips them.

With a shared filesystem (:attr:`Place.shared`) the job works in the sweep folder itself.
Without one it works in a scratch folder on the worker and hands back what the client
writes (:attr:`Outcome.files`): a run's records, or an upstream job's stage folders (which the
jobs downstream of it unpack where they run).
"""

from __future__ import annotations

import ctypes
import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vpsim.pipeline import FOLDERS, stage_record

log = logging.getLogger(__name__)

#: what a run hands back without a shared filesystem (relative to its folder); the flight's
#: images only with keep_images
RUN_RECORDS = ("config.json", "vpsim.log", "vpsim.out", "attempts.log", "scene/scene.json",
               "scene/patches.ply", "plan/plan.json",
               "flight/captures.json", "recon/summary.json", "eval/metrics.json",
               "eval/patches.csv", "eval/report.html")
OUTPUT_FILE = "vpsim.out"  # the subprocess's stdout and stderr, in the job's folder
ATTEMPTS_FILE = "attempts.log"  # a line per start of a job in its folder: sweep, time, worker
PR_SET_PDEATHSIG = 1  # prctl(2)
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass(frozen=True)
class Job:
    """The stages of one folder up to ``until`` (a pipeline stage): ``kind`` "scene", "plan"
    (shared by the runs that agree on them) or "run"; ``folder`` relative to the sweep's root;
    ``reuse`` the stage folders (``pipeline.FOLDERS`` names) linked from the upstream job."""

    kind: str
    key: str
    config: dict[str, Any]  # config.json, its mesh an absolute path on the client
    until: str
    folder: str
    reuse: tuple[str, ...] = ()


@dataclass(frozen=True)
class Place:
    """Where and how workers work: the sweep folder ``root`` (the client's path), whether the
    workers see it (``shared``), the mesh's files for workers that do not ({name: bytes}, the
    mesh first), whether a finished run keeps its dense depth maps (recon/depth/: most of a
    run's disk, read by nothing downstream), the cores each local worker's runs are pinned to
    (worker name -> cores)."""

    root: str
    token: str
    sweep_id: str = ""  # this invocation of the sweep (a job's starts are counted per sweep)
    shared: bool = True
    inputs: dict[str, bytes] | None = None
    keep_images: bool = False
    keep_depth_maps: bool = False
    cores: dict[str, list[int]] | None = None


@dataclass
class Outcome:
    """What a job did: ``status`` "ok", "failed" (the run failed by itself: exit 1, e.g. a
    reconstruction that did not register) or "error" (exit 2: settings a stage rejected);
    ``reason`` its last error line; wall and CPU seconds and peak memory (MB) of the
    subprocess; ``files`` what the client writes under the job's folder when the workers
    share no filesystem (a tar of stage folders upstream, the records of a run)."""

    kind: str
    key: str
    folder: str
    status: str
    exit_code: int
    reason: str | None
    wall_s: float
    cpu_s: float
    peak_mb: float
    worker: str
    engine_s: float = 0.0  # the job's own time around the subprocess (links, files)
    starts: int = 1  # times this sweep started the job (a scheduler reruns a dead worker's)
    files: dict[str, bytes] = field(default_factory=dict)


class RunCrashed(RuntimeError):
    """The run's subprocess died by a signal (a native crash, the out-of-memory killer): the
    engine retries it, like a job whose worker died."""


def execute(job: Job, place: Place, *upstream: Outcome) -> Outcome:
    """Run ``job`` on this worker (``upstream``: the outcomes of the jobs it reuses)."""
    start = time.perf_counter()
    worker = _worker_name()
    root = Path(place.root) if place.shared else scratch_root(place.token, worker)
    folder = root / job.folder
    folder.mkdir(parents=True, exist_ok=True)
    starts = _count_start(folder, place.sweep_id, worker)
    config = dict(job.config)
    if not place.shared:
        config["mesh"] = str(_materialise_inputs(root, job, place))
        for outcome in upstream:
            unpack(outcome.files.get("stages.tar", b""), root / outcome.folder)
    for outcome in upstream:
        for name in job.reuse:
            link_stage(root / outcome.folder / name, folder / name)
    config["mesh"] = os.path.relpath(config["mesh"], folder)
    (folder / "config.json").write_text(json.dumps(config, indent=2), encoding="utf-8")
    cores = (place.cores or {}).get(worker)
    prepared = time.perf_counter()
    code, wall, cpu, peak = _run_vpsim(folder, job.until, cores)
    finished = time.perf_counter()
    if code < 0 or code not in (0, 1, 2):
        raise RunCrashed(f"vpsim run in {job.folder} exited {_exit_name(code)}: "
                         f"{_last_error(folder) or 'no message'}")
    status = {0: "ok", 1: "failed", 2: "error"}[code]
    if job.kind == "run" and not place.keep_depth_maps:
        shutil.rmtree(folder / "recon" / "depth", ignore_errors=True)
    outcome = Outcome(job.kind, job.key, job.folder, status, code,
                      _last_error(folder) if code else None, wall, cpu, peak, worker,
                      starts=starts)
    if not place.shared:
        outcome.files = (_run_files(folder, place.keep_images) if job.kind == "run"
                         else {"stages.tar": pack(folder, _made_stages(job))})
    outcome.engine_s = (prepared - start) + (time.perf_counter() - finished)
    return outcome


def scratch_root(token: str, worker: str) -> Path:
    """A worker's own folder for a sweep whose folder it cannot see (one per worker: two
    workers of one machine never unpack into the same folder)."""
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in worker)
    return Path(tempfile.gettempdir()) / f"vpsim-sweep-{token}" / name


def sees_sweep_folder(root: str, token: str) -> bool:
    """Whether this machine sees the client's sweep folder (its token file, same content)."""
    try:
        return (Path(root) / ".sweep-token").read_text(encoding="utf-8") == token
    except OSError:
        return False


def link_stage(source: Path, target: Path) -> None:
    """Stage folder ``source`` at ``target`` as hard links (copies across filesystems),
    unless ``target`` already holds the same record."""
    record = _record_in(source)
    if record is None:
        return
    mine = target / record.name
    if mine.is_file() and mine.read_bytes() == record.read_bytes():
        return
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(source, target, copy_function=_link_or_copy)


def pack(folder: Path, names: tuple[str, ...]) -> bytes:
    """The stage folders ``names`` of ``folder`` as an uncompressed tar."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name in names:
            if (folder / name).is_dir():
                tar.add(folder / name, arcname=name)
    return buffer.getvalue()


def unpack(data: bytes, folder: Path) -> None:
    """A :func:`pack`ed tar into ``folder`` (stage folders whose record is the same kept)."""
    if not data:
        return
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        members = tar.getmembers()
        for name in sorted({Path(m.name).parts[0] for m in members}):
            packed = [m for m in members if m.isfile() and Path(m.name).parts[0] == name]
            record = next((m for m in packed if Path(m.name).name in _RECORD_NAMES
                           and len(Path(m.name).parts) == 2), None)
            mine = folder / name / Path(record.name).name if record else None
            if mine is not None and mine.is_file() and \
                    mine.read_bytes() == tar.extractfile(record).read():
                continue
            shutil.rmtree(folder / name, ignore_errors=True)
            tar.extractall(folder, members=[m for m in members
                                            if Path(m.name).parts[0] == name],
                           filter="data")


# -- helpers ---------------------------------------------------------------------------------

_RECORD_NAMES = {stage_record(Path("."), stage).name for stage in FOLDERS}


def _count_start(folder: Path, sweep_id: str, worker: str) -> int:
    """Note a start of the job in its folder's attempts.log; the starts of this sweep's."""
    with open(folder / ATTEMPTS_FILE, "a", encoding="utf-8") as handle:
        handle.write(f"{sweep_id} {time.strftime('%Y-%m-%dT%H:%M:%S')} worker {worker}\n")
    lines = (folder / ATTEMPTS_FILE).read_text(encoding="utf-8").splitlines()
    return sum(1 for line in lines if line.split(" ", 1)[0] == sweep_id)


def _record_in(folder: Path) -> Path | None:
    for name in _RECORD_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def _link_or_copy(source: str, target: str) -> str:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)
    return target


def _made_stages(job: Job) -> tuple[str, ...]:
    """The stage folders an upstream job made: the scene, or the scene and the plan."""
    return ("scene",) if job.until == "scene" else ("scene", "plan")


def _materialise_inputs(root: Path, job: Job, place: Place) -> Path:
    """The mesh's files written once per worker under ``root``/inputs/; the mesh's path."""
    assert place.inputs, "a worker without the sweep folder needs the mesh's files"
    folder = root / "inputs"
    for name, data in place.inputs.items():
        path = folder / name
        if not (path.is_file() and path.stat().st_size == len(data)
                and path.read_bytes() == data):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
    return folder / next(iter(place.inputs))


def _run_files(folder: Path, keep_images: bool) -> dict[str, bytes]:
    files = {name: (folder / name).read_bytes() for name in RUN_RECORDS
             if (folder / name).is_file()}
    if keep_images:
        for path in sorted((folder / "flight" / "images").glob("*")):
            files[path.relative_to(folder).as_posix()] = path.read_bytes()
    return files


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return "local"


def _child_setup(cores: list[int] | None):
    """The subprocess's set-up: die with its parent (Linux), run on ``cores``."""
    def setup() -> None:
        if sys.platform.startswith("linux"):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if cores and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, cores)
    return setup


def _run_environment(cores: list[int] | None) -> dict[str, str]:
    """The run's environment: the worker's, less what a Dask nanny sets for its worker
    (``distributed.nanny.pre-spawn-environ``): OMP_NUM_THREADS and the like go back to the
    cores the run may use (COLMAP and OpenCV use them all), and MALLOC_TRIM_THRESHOLD_ goes
    (glibc returning every freed block over 64 kB made a run's numpy-heavy steps a quarter
    slower)."""
    threads = len(cores) if cores else len(os.sched_getaffinity(0)) \
        if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    env = dict(os.environ)
    for name, value in _dask_worker_environment().items():
        if env.get(name) == str(value):
            del env[name]
    env.update({name: str(threads) for name in THREAD_VARIABLES})
    return env


def _dask_worker_environment() -> dict[str, Any]:
    try:
        import dask
        import distributed  # noqa: F401  (its configuration's defaults)
    except ImportError:
        return {}
    return dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})


def _run_vpsim(folder: Path, until: str,
               cores: list[int] | None) -> tuple[int, float, float, float]:
    """``vpsim run --config folder/config.json -o folder --until until`` in a subprocess:
    (exit code, wall s, CPU s, peak resident memory MB)."""
    command = [sys.executable, "-m", "vpsim.cli", "run", "--config",
               str(folder / "config.json"), "-o", str(folder), "--until", until]
    start = time.perf_counter()
    with open(folder / OUTPUT_FILE, "wb") as output:
        proc = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True,
                                env=_run_environment(cores), preexec_fn=_child_setup(cores))
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    peak_mb = usage.ru_maxrss / (1024.0 if sys.platform != "darwin" else 1024.0 ** 2)  # KiB
    return proc.returncode, wall, usage.ru_utime + usage.ru_stime, peak_mb


def _last_error(folder: Path) -> str | None:
    """The subprocess's last "vpsim: ..." line (its error), else its last line."""
    try:
        lines = (folder / OUTPUT_FILE).read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return None
    errors = [line for line in lines if line.startswith("vpsim: ")]
    chosen = errors[-1] if errors else (lines[-1] if lines else None)
    return chosen.removeprefix("vpsim: ").strip() if chosen else None


def _exit_name(code: int) -> str:
    if code < 0:
        try:
            return f"by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"by signal {-code}"
    return f"with code {code}"

