"""Running a sweep on Dask (dask.distributed): :func:`run_sweep`.

The client (this process) walks the runs' little graph itself: a scene job per scene that
several plans share, a plan job per plan that several runs share, then the runs, each job
submitted once what it reuses is done (:mod:`vpsim.sweep.tasks` runs them on the workers).
Default cluster: a LocalCluster of ``workers`` single-threaded worker processes on 127.0.0.1,
each worker's runs pinned to ``threads_per_run`` cores of their own. ``scheduler`` connects to
a running cluster instead (``tcp://`` or ``tls://``, Dask's security settings from its
configuration), whose workers write the sweep folder directly when they see it (a shared
filesystem: they find its token file) and hand their records back otherwise.

Faults: a job whose worker died (Dask's KilledWorker) or whose subprocess crashed is submitted
again, up to ``retries`` times; a run that fails by itself (exit 1) or is refused by a stage
(exit 2) is a result with its reason. Every finished run writes ``runs/<key>/result.json``, so
an interrupted sweep (Ctrl-C: the futures cancelled, the cluster closed) resumes with the
same command, running only what is missing or failed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import secrets
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.progress import progress
from vpsim.pipeline import STAGES
from vpsim.scene.loading import referenced_files
from vpsim.sweep.spec import Run, Spec
from vpsim.sweep.tasks import Job, Outcome, Place, execute, sees_sweep_folder, unpack

log = logging.getLogger(__name__)

RESULT_FILE = "result.json"  # runs/<key>/result.json: a finished run (ok or not)
RESULT_SCHEMA = "vpsim.sweep-run/1"
TOKEN_FILE = ".sweep-token"
SCHEDULER_TIMEOUT = "15s"  # to reach a running scheduler
DEFAULT_THREADS_PER_RUN = 2  # reconstruction's steps keep two cores busy (docs/benchmarks.md)


@dataclass(frozen=True)
class SweepOptions:
    """How to run a sweep: the cluster (``workers`` local ones, or a ``scheduler`` address),
    retries after a worker's death, the cores a local run uses, whether the flights' images
    come back from workers that share no filesystem, whether runs keep their depth maps, and
    ``shared_fs`` (None: found out)."""

    workers: int | None = None
    scheduler: str | None = None
    retries: int = 2
    threads_per_run: int = DEFAULT_THREADS_PER_RUN
    keep_images: bool = False
    keep_depth_maps: bool = False
    shared_fs: bool | None = None

    def validate(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise InputError(f"--workers must be >= 1, not {self.workers}")
        if self.retries < 0:
            raise InputError(f"--retries must be >= 0, not {self.retries}")
        if self.threads_per_run < 1:
            raise InputError(f"--threads-per-run must be >= 1, not {self.threads_per_run}")
        if self.workers is not None and self.scheduler is not None:
            raise InputError("--workers sizes a local cluster: not with --scheduler")


@dataclass
class SweepResult:
    """What a sweep did: every run's result (key -> result.json content), how many ran now,
    were already done, were retried; the dashboard's address when there was one."""

    results: dict[str, dict[str, Any]]
    ran: int = 0
    already_done: int = 0
    retried: int = 0
    dashboard: str | None = None
    wall_s: float = 0.0
    shared: dict[str, Outcome] = field(default_factory=dict)  # the upstream jobs' outcomes

    @property
    def counts(self) -> Counter:
        return Counter(r["status"] for r in self.results.values())


def local_cores() -> list[int]:
    """The cores this process may use."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(
        range(os.cpu_count() or 1))


def default_workers(threads_per_run: int) -> int:
    """Local workers: the cores ÷ the threads a run uses (at least one)."""
    return max(1, len(local_cores()) // threads_per_run)


def read_result(out_dir: Path, key: str) -> dict[str, Any] | None:
    """A run's result.json, None when it has none (or a broken one)."""
    try:
        result = json.loads((Path(out_dir) / "runs" / key / RESULT_FILE).read_text("utf-8"))
    except (OSError, ValueError):
        return None
    return result if isinstance(result, dict) and result.get("schema") == RESULT_SCHEMA \
        else None


def run_sweep(spec: Spec, runs: list[Run], out_dir: Path, options: SweepOptions) -> SweepResult:
    """Run what ``runs`` still need into ``out_dir`` (see the module docstring)."""
    options.validate()
    out_dir = Path(out_dir).resolve()
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results = {run.key: r for run in runs if (r := read_result(out_dir, run.key)) is not None
               and r["status"] == "ok" and _reached(r, spec.until)}
    todo = [run for run in runs if run.key not in results]
    sweep = SweepResult(results, already_done=len(results))
    log.info("sweep: %d runs, %d already done, %d to run", len(runs), len(results), len(todo))
    if todo:
        with _client(options) as (client, cores):
            sweep.dashboard = _dashboard(client)
            if sweep.dashboard:
                log.info("Dask dashboard: %s", sweep.dashboard)
            place = _place(client, out_dir, todo, options, cores)
            _Walker(client, place, todo, options.retries, sweep, spec.until).walk()
    sweep.wall_s = time.perf_counter() - start
    return sweep


def _reached(result: dict[str, Any], until: str) -> bool:
    """Whether a finished run ran as far as ``until`` (a planner-only sweep's runs are not a
    whole sweep's)."""
    done = result.get("until", STAGES[-1])
    return done in STAGES and STAGES.index(done) >= STAGES.index(until)


# -- the cluster -----------------------------------------------------------------------------

@contextlib.contextmanager
def _client(options: SweepOptions) -> Iterator[tuple[Any, dict[str, list[int]] | None]]:
    """A Dask client: on a new LocalCluster (and the cores each of its workers' runs use) or
    on the cluster at ``options.scheduler`` (no pinning)."""
    import dask
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.WARNING)  # its workers' comings, goings
    if options.scheduler is not None:
        try:
            client = Client(options.scheduler, timeout=SCHEDULER_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot reach the Dask scheduler at {options.scheduler} "
                             f"({exc})") from exc
        with client:
            yield client, None
        return
    workers = options.workers or default_workers(options.threads_per_run)
    cores = local_cores()
    pinned = {str(i): [cores[(i * options.threads_per_run + k) % len(cores)]
                       for k in range(options.threads_per_run)] for i in range(workers)}
    # a dead worker's job comes back to the client at once, which resubmits it (--retries)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.worker.daemon": False,
                          "distributed.admin.system-monitor.gil.enabled": False}), \
            LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                         host="127.0.0.1", dashboard_address=_dashboard_address(),
                         memory_limit=0, silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        yield client, pinned


def _dashboard_address() -> str | None:
    """A local dashboard on a free port where its dependency (bokeh) is installed."""
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return None
    return "127.0.0.1:0"


def _dashboard(client: Any) -> str | None:
    try:
        return client.dashboard_link if client.scheduler_info().get("services", {}).get(
            "dashboard") else None
    except (AttributeError, KeyError, OSError):
        return None


def _place(client: Any, out_dir: Path, todo: list[Run], options: SweepOptions,
           cores: dict[str, list[int]] | None) -> Place:
    """Where the workers work: the sweep folder when they all see it, else their own."""
    token_path = out_dir / TOKEN_FILE
    if not token_path.is_file():
        artifacts.write_bytes(token_path, secrets.token_hex(8).encode("ascii"))
    token = token_path.read_text(encoding="utf-8")
    shared = options.shared_fs
    if shared is None:
        seen = client.run(sees_sweep_folder, str(out_dir), token)
        shared = bool(seen) and all(seen.values())
        log.info("sweep: the workers %s the sweep folder", "share" if shared else "do not see")
    inputs = None if shared else _mesh_files(todo[0].mesh)
    return Place(str(out_dir), token, secrets.token_hex(6), shared, inputs, options.keep_images,
                 options.keep_depth_maps, cores)


def _mesh_files(mesh: Path) -> dict[str, bytes]:
    """The mesh and the files it refers to, by their path relative to the mesh's folder (the
    mesh first), for workers that share no filesystem."""
    base = mesh.parent
    files = {mesh.name: mesh.read_bytes()}
    for path in referenced_files(mesh).found:
        files[os.path.relpath(path, base)] = path.read_bytes()
    if any(name.startswith("..") for name in files):
        raise InputError("a mesh whose files lie outside its folder needs a filesystem the "
                         "workers share", mesh)
    return files


# -- the graph of jobs -----------------------------------------------------------------------

class _Walker:
    """Submits the jobs of ``runs`` as what they reuse is done, retries the ones whose worker
    died, and records every run's result."""

    def __init__(self, client: Any, place: Place, runs: list[Run], retries: int,
                 sweep: SweepResult, until: str) -> None:
        self.client, self.place, self.retries, self.sweep = client, place, retries, sweep
        self.until = until
        last = STAGES.index(until)
        self.root = Path(place.root)
        self.runs = {run.key: run for run in runs}
        plans_of_scene: dict[str, set[str]] = defaultdict(set)
        runs_of_plan: dict[str, list[Run]] = defaultdict(list)
        for run in runs:
            plans_of_scene[run.scene_key].add(run.plan_key)
            runs_of_plan[run.plan_key].append(run)
        # an upstream job only where several jobs share it: a lone one costs a process start
        # (and only for a stage before the runs' last one)
        self.scene_jobs = {k for k, plans in plans_of_scene.items()
                           if len(plans) > 1 and last > STAGES.index("scene")}
        self.plan_jobs = {k for k, rs in runs_of_plan.items()
                          if len(rs) > 1 and last > STAGES.index("plan")}
        self.runs_of_plan = runs_of_plan
        self.plans_of_scene = plans_of_scene
        self.attempts: Counter = Counter()
        self.jobs: dict[Any, tuple[Job, tuple[Any, ...]]] = {}
        # the mesh's bytes go to each worker once, not with every job
        self.place_arg = (client.scatter(place, broadcast=True, hash=False) if place.inputs
                          else place)

    def walk(self) -> None:
        from distributed import as_completed

        self.pending = as_completed()
        for scene_key, plans in self.plans_of_scene.items():
            if scene_key in self.scene_jobs:
                first = self.runs_of_plan[next(iter(plans))][0]
                self._submit(self._job("scene", scene_key, first), ())
            else:
                for plan_key in plans:
                    self._plan_ready(plan_key, ())
        bar_total = len(self.runs) + self.sweep.already_done
        with progress(bar_total, "sweep", "run") as bar:
            bar.update(self.sweep.already_done)
            self.bar = bar
            try:
                for future in self.pending:
                    self._finished(future)
            except KeyboardInterrupt:
                log.warning("sweep interrupted: %d of %d runs done; the same command resumes",
                            len(self.sweep.results), bar_total)
                for future in list(self.jobs):
                    future.cancel()
                raise

    # jobs

    def _job(self, kind: str, key: str, run: Run) -> Job:
        if kind == "scene":
            return Job("scene", key, run.config, "scene", f"shared/scene-{key}")
        if kind == "plan":
            reuse = ("scene",) if run.scene_key in self.scene_jobs else ()
            return Job("plan", key, run.config, "plan", f"shared/plan-{key}", reuse)
        reuse = (("scene", "plan") if run.plan_key in self.plan_jobs
                 else ("scene",) if run.scene_key in self.scene_jobs else ())
        return Job("run", run.key, run.config, self.until, f"runs/{run.key}", reuse)

    def _submit(self, job: Job, upstream: tuple[Any, ...]) -> None:
        self.attempts[(job.kind, job.key)] += 1
        future = self.client.submit(
            execute, job, self.place_arg, *upstream, pure=False,
            key=f"{job.kind}-{job.key}-{self.attempts[(job.kind, job.key)]}")
        self.jobs[future] = (job, upstream)
        self.pending.add(future)

    def _plan_ready(self, plan_key: str, upstream: tuple[Any, ...]) -> None:
        """Submit the plan job (or, unshared, its runs) once its scene is done."""
        runs = self.runs_of_plan[plan_key]
        if plan_key in self.plan_jobs:
            self._submit(self._job("plan", plan_key, runs[0]), upstream)
        else:
            for run in runs:
                self._submit(self._job("run", run.key, run), upstream)

    def _finished(self, future: Any) -> None:
        job, upstream = self.jobs.pop(future)
        if future.status == "cancelled":
            return
        exc = future.exception() if future.status == "error" else None
        if exc is not None:
            if self.attempts[(job.kind, job.key)] <= self.retries:
                log.warning("%s %s: %s; trying again (%d of %d retries)", job.kind, job.key,
                            _describe(exc), self.attempts[(job.kind, job.key)], self.retries)
                self._submit(job, upstream)
                return
            outcome = _gave_up(job, exc, self.attempts[(job.kind, job.key)])
        else:
            outcome = future.result()
        # a job's starts: the client's submissions, or more where a scheduler reran it
        outcome.starts = max(outcome.starts, self.attempts[(job.kind, job.key)])
        self.sweep.retried += outcome.starts - 1
        if job.kind == "run":
            self._record(self.runs[job.key], outcome)
            return
        self.sweep.shared[job.folder] = outcome
        if not self.place.shared and outcome.files:
            _write_files(self.root / job.folder, outcome.files)
        if outcome.status != "ok":  # every run downstream fails with its reason
            for run in self._downstream(job):
                self._record(run, dataclasses.replace(
                    outcome, kind="run", key=run.key, folder=f"runs/{run.key}",
                    reason=f"the shared {job.kind} stage failed: {outcome.reason}",
                    wall_s=0.0, cpu_s=0.0, starts=0, files={}))
            return
        scattered = (self.client.scatter(outcome, direct=False, hash=False)
                     if outcome.files else outcome)
        if job.kind == "scene":
            for plan_key in self.plans_of_scene[job.key]:
                self._plan_ready(plan_key, (scattered,))
        else:
            for run in self.runs_of_plan[job.key]:
                self._submit(self._job("run", run.key, run), (scattered,))

    def _downstream(self, job: Job) -> list[Run]:
        plans = self.plans_of_scene[job.key] if job.kind == "scene" else {job.key}
        return [run for plan in plans for run in self.runs_of_plan[plan]]

    def _record(self, run: Run, outcome: Outcome) -> None:
        folder = self.root / "runs" / run.key
        if not self.place.shared and outcome.files:
            _write_files(folder, outcome.files)
        result = {"schema": RESULT_SCHEMA, "key": run.key, "values": run.values,
                  "until": self.until, "status": outcome.status, "exit_code": outcome.exit_code,
                  "reason": outcome.reason, "attempts": outcome.starts,
                  "worker": outcome.worker, "wall_s": round(outcome.wall_s, 3),
                  "cpu_s": round(outcome.cpu_s, 3), "peak_mb": round(outcome.peak_mb, 1),
                  "engine_s": round(outcome.engine_s, 3), "scene_key": run.scene_key,
                  "plan_key": run.plan_key}
        artifacts.write_json(folder / RESULT_FILE, result)
        self.sweep.results[run.key] = result
        self.sweep.ran += 1
        self.bar.update(1)
        counts = self.sweep.counts
        self.bar.set_postfix(ok=counts["ok"], failed=counts["failed"] + counts["error"],
                             running=sum(1 for j, _ in self.jobs.values() if j.kind == "run"))
        log.info("run %s (%s): %s%s in %.0f s", run.key, _values_text(run.values),
                 outcome.status, f" ({outcome.reason})" if outcome.reason else "",
                 outcome.wall_s)


def _gave_up(job: Job, exc: BaseException, attempts: int) -> Outcome:
    return Outcome(job.kind, job.key, job.folder, "error", -1,
                   f"gave up after {attempts} attempts: {_describe(exc)}", 0.0, 0.0, 0.0, "")


def _describe(exc: BaseException) -> str:
    name = type(exc).__name__
    if name == "KilledWorker":
        return "its worker died"
    return f"{name}: {exc}"


def _values_text(values: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in values.items()) or "base"


def _write_files(folder: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        if name == "stages.tar":
            unpack(data, folder)
        else:
            artifacts.write_bytes(folder / name, data)
