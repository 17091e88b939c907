"""`vpsim sweep` on Dask over loopback, with real runs of a tiny statue (tests/data/
tiny_statue.toml, ~30 s a run): a 4-run Monte Carlo sweep on a running cluster (a real `dask
scheduler` and two `dask worker` processes) with one worker killed during a run (retried,
nothing lost, no orphan; one plan for every run, hard-linked into each; sweep.csv,
patches.csv, sweep.html in a browser; the same sweep again runs nothing), a LocalCluster
without a shared folder (the records come back), a run that fails by itself (a result, not
retried) with Ctrl-C and resume, and a planner-only sweep."""

from __future__ import annotations

import base64
import csv
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from browser import PNG_MAGIC, browser

from vpsim.sweep.tasks import scratch_root, sees_sweep_folder

TINY = Path(__file__).parents[1] / "data" / "tiny_statue.toml"
LOCAL = ["--workers", "2", "--threads-per-run", "1"]


def write_spec(folder: Path, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "spec.toml"
    path.write_text(f'base = "{TINY.as_posix()}"\n' + text)
    return path


def sweep_process(spec: Path, out: Path, *options: str) -> subprocess.Popen:
    """`vpsim sweep` in a subprocess that takes Ctrl-C as a user's shell would (SIGINT's
    default handler, also where the test run itself was started with SIGINT ignored, as a
    background job is)."""
    return subprocess.Popen([sys.executable, "-m", "vpsim.cli", "sweep", str(spec), "-o",
                             str(out), *options], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def sweep(spec: Path, out: Path, *options: str, timeout: float = 600) -> tuple[int, str, str]:
    proc = sweep_process(spec, out, *options)
    stdout, stderr = proc.communicate(timeout=timeout)
    return proc.returncode, stdout, stderr


def results(out: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in out.glob("runs/*/result.json")}


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def wait_for(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = condition()
        if found:
            return found
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def vpsim_runs_in(out: Path) -> list[int]:
    """The pids of `vpsim run` subprocesses working in ``out``'s run folders."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"run" in argv and any(str(out / "runs").encode() in a for a in argv):
            pids.append(int(entry.name))
    return pids


def parent_of(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[1])


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    """A running Dask cluster on 127.0.0.1: `dask scheduler` and two `dask worker` processes
    (one single-threaded worker each, under its nanny); its address."""
    dask = Path(sys.executable).parent / "dask"
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    processes = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port",
                                   str(port), "--no-dashboard"], **quiet)]
    processes += [subprocess.Popen([str(dask), "worker", address, "--nthreads", "1",
                                    "--nworkers", "1", "--no-dashboard", "--host", "127.0.0.1",
                                    "--name", f"w{i}"], **quiet) for i in range(2)]
    yield address
    for proc in reversed(processes):
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def monte_carlo(tmp_path_factory, cluster):
    """4 runs (2 wind speeds x 2 flight seeds of one plan) through the running cluster, one
    of its two workers killed (SIGKILL) while it flies a run."""
    root = tmp_path_factory.mktemp("sweep")
    spec = write_spec(root, 'seeds = 2\nseed_keys = ["fly.seed"]\n[axes]\n'
                            '"fly.wind_mps" = [0.0, 3.0]\n')
    out = root / "out"
    start = time.perf_counter()
    proc = sweep_process(spec, out, "--scheduler", cluster)
    try:
        victim = wait_for(lambda: [pid for pid in vpsim_runs_in(out)
                                   if "stage fly" in _log_of(pid)], 300, "a run in flight")[0]
        environ = Path(f"/proc/{victim}/environ").read_bytes().split(b"\0")
        os.kill(parent_of(victim), signal.SIGKILL)  # the worker process running it
        wait_for(lambda: not alive(victim), 10, "the run to die with its worker")
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    # a Dask worker sets OMP_NUM_THREADS=1 for what it starts: a run gets its cores back
    cores = len(os.sched_getaffinity(0))
    assert f"OMP_NUM_THREADS={cores}".encode() in environ
    return out, stdout, time.perf_counter() - start, cluster


def test_a_monte_carlo_sweep_survives_a_killed_worker_and_plans_once(monte_carlo):
    out, stdout, _, _ = monte_carlo
    assert "4 runs: 4 ok, 0 failed, 0 refused or given up; 4 ran now, 0 already done, " \
           "1 retried" in stdout
    found = results(out)
    assert len(found) == 4 and {r["status"] for r in found.values()} == {"ok"}
    assert {(r["values"]["fly.wind_mps"], r["values"]["seed"]) for r in found.values()} == {
        (0.0, 0), (0.0, 1), (3.0, 0), (3.0, 1)}
    assert {r["worker"] for r in found.values()} == {"w0", "w1"}  # both workers ran runs
    # the killed run started twice (its second worker finished it), the others once
    assert sorted(r["attempts"] for r in found.values()) == [1, 1, 1, 2]
    for result in found.values():
        assert result["exit_code"] == 0
        assert 0 < result["wall_s"] and 0 < result["cpu_s"] and 0 < result["peak_mb"] < 3000
    # the plan was made once, in shared/, and every run holds it as hard links
    shared = list(out.glob("shared/plan-*/plan/plan.json"))
    assert len(shared) == 1
    for key in found:
        mine = out / "runs" / key / "plan" / "plan.json"
        assert os.stat(mine).st_ino == os.stat(shared[0]).st_ino
        assert os.stat(out / "runs" / key / "scene" / "scene.json").st_nlink >= 5
        log = (out / "runs" / key / "vpsim.log").read_text()
        assert "stage plan: up to date, skipped" in log and "stage fly: done" in log
    # the flights differ where the settings do
    telemetry = {key: (out / "runs" / key / "flight" / "telemetry.csv").read_bytes()
                 for key in found}
    assert len(set(telemetry.values())) == 4
    assert (out / "sweep.log").is_file() and "sweep: 4 runs" in (out / "sweep.log").read_text()


def test_sweep_csv_has_every_run_axis_and_metric(monte_carlo):
    out, _, _, _ = monte_carlo
    rows = read_csv(out / "sweep.csv")
    assert len(rows) == 4
    found = results(out)
    for row in rows:
        metrics = json.loads((out / "runs" / row["run"] / "eval" / "metrics.json").read_text())
        assert row["status"] == "ok"
        assert float(row["fly.wind_mps"]) == found[row["run"]]["values"]["fly.wind_mps"]
        assert int(row["seed"]) == found[row["run"]]["values"]["seed"]
        assert float(row["realised_coverage"]) == pytest.approx(metrics["realised_coverage"])
        assert float(row["accuracy_m.median"]) == pytest.approx(metrics["accuracy_m"]["median"])
        assert int(row["registered_images"]) == metrics["registered_images"]
        plan = json.loads((out / "runs" / row["run"] / "plan" / "plan.json").read_text())
        assert int(row["n_views"]) == len(plan["viewpoints"])
        assert row["plan.method"] == "sampling" and float(row["wall_s"]) > 0


def test_patches_csv_counts_each_patch_over_the_runs(monte_carlo):
    out, _, _, _ = monte_carlo
    rows = read_csv(out / "patches.csv")
    keys = sorted(results(out))
    per_run = [read_csv(out / "runs" / key / "eval" / "patches.csv") for key in keys]
    assert len(rows) == len(per_run[0]) > 100
    claimed = np.sum([[r["claimed"] == "1" for r in run] for run in per_run], axis=0)
    realised = np.sum([[r["realised"] == "1" for r in run] for run in per_run], axis=0)
    assert [int(r["runs"]) for r in rows] == [4] * len(rows)
    assert [int(r["claimed"]) for r in rows] == claimed.tolist()
    assert [int(r["realised"]) for r in rows] == realised.tolist()
    assert [float(r["realisation_probability"]) for r in rows] == pytest.approx(realised / 4)
    assert realised.sum() > 0


def test_sweep_html_opens_in_a_browser_with_its_figures(monte_carlo, tmp_path):
    out, _, _, _ = monte_carlo
    page = out / "sweep.html"
    dom = browser(tmp_path / "profile", "--dump-dom", page.as_uri()).stdout
    for heading in ("Realised against claimed coverage", "Completeness by axis",
                    "Views against realised coverage", "Best settings per method",
                    "Realisation probability per patch", "Runs"):
        assert heading in dom
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', dom)
    assert len(images) == 4
    assert all(base64.b64decode(image)[:8] == PNG_MAGIC for image in images)
    assert dom.count("<tr") >= 4 + 1 + 1  # the runs, their header, the best settings
    assert "fly.wind_mps = " in dom  # the best settings name their values
    shot = tmp_path / "sweep.png"
    browser(tmp_path / "profile2", f"--screenshot={shot}", "--window-size=1280,3000",
            page.as_uri())
    assert shot.read_bytes()[:8] == PNG_MAGIC and shot.stat().st_size > 50_000


def test_the_same_sweep_again_runs_nothing(monte_carlo):
    out, _, first_s, cluster = monte_carlo
    before = {key: (out / "runs" / key / "eval" / "metrics.json").stat().st_mtime_ns
              for key in results(out)}
    start = time.perf_counter()
    code, stdout, stderr = sweep(out.parent / "spec.toml", out, "--scheduler", cluster)
    assert code == 0, stderr
    assert "0 ran now, 4 already done" in stdout
    assert time.perf_counter() - start < 0.5 * first_s
    assert before == {key: (out / "runs" / key / "eval" / "metrics.json").stat().st_mtime_ns
                      for key in results(out)}


def _log_of(pid: int) -> str:
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    folder = Path(argv[argv.index(b"-o") + 1].decode())
    try:
        return (folder / "vpsim.log").read_text()
    except OSError:
        return ""


def test_a_failed_run_is_a_result_and_ctrl_c_resumes(tmp_path):
    # min_registered = 400: the reconstruction fails by itself (exit 1), every time
    spec = write_spec(tmp_path, '[axes]\n"reconstruct.min_registered" = [400, 3]\n')
    out = tmp_path / "out"
    proc = sweep_process(spec, out, "--workers", "1", "--threads-per-run", "2")
    try:
        wait_for(lambda: len(results(out)) >= 1, 400, "a first finished run")
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    done = results(out)
    assert len(done) == 1
    assert (out / "sweep.csv").is_file()  # the tables of what finished are written
    wait_for(lambda: not vpsim_runs_in(out), 30, "nothing left running")
    code, stdout, stderr = sweep(spec, out, "--workers", "1", "--threads-per-run", "2")
    assert code == 0, stderr
    found = results(out)
    assert len(found) == 2
    failed = [r for r in found.values() if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["values"]["reconstruct.min_registered"] == 400
    assert failed[0]["attempts"] == 1 and failed[0]["exit_code"] == 1  # not retried
    assert "min_registered = 400" in failed[0]["reason"]
    assert "2 runs: 1 ok, 1 failed" in stdout
    rows = {r["run"]: r for r in read_csv(out / "sweep.csv")}
    assert all(rows[k]["status"] == found[k]["status"] for k in found)


def test_a_local_cluster_without_the_sweep_folder_sends_records_back(tmp_path):
    spec = write_spec(tmp_path, '[axes]\n"fly.wind_mps" = [0.0, 3.0]\n')
    out = tmp_path / "out"
    code, stdout, stderr = sweep(spec, out, *LOCAL, "--no-shared-fs")
    assert code == 0, stderr
    assert "2 runs: 2 ok" in stdout
    found = results(out)
    token = (out / ".sweep-token").read_text()
    scratch = scratch_root(token, "any").parent
    try:
        for key in found:
            run = out / "runs" / key
            for record in ("eval/metrics.json", "eval/patches.csv", "eval/report.html",
                           "plan/plan.json", "recon/summary.json", "config.json"):
                assert (run / record).is_file(), record
            metrics = json.loads((run / "eval" / "metrics.json").read_text())
            assert metrics["registered_images"] > 0
            assert not (run / "flight" / "images").exists()  # images stay on the worker
            assert list(scratch.glob(f"*/runs/{key}/flight/images/*"))
        assert list(out.glob("shared/plan-*/plan/plan.json"))  # the shared plan came back
        assert len(read_csv(out / "sweep.csv")) == 2
        assert "Realisation probability per patch" in (out / "sweep.html").read_text()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    assert sees_sweep_folder(str(out), token) and not sees_sweep_folder(str(out), "other")


def test_a_planner_only_sweep_compares_plans(tmp_path):
    spec = write_spec(tmp_path, 'until = "plan"\n[axes]\n'
                                '"plan.method" = ["sampling", "offset", "sphere"]\n')
    out = tmp_path / "out"
    code, stdout, stderr = sweep(spec, out, *LOCAL)
    assert code == 0, stderr
    assert "3 runs: 3 ok" in stdout
    # one scene for the three plans, made once; no plan job (a plan is each run's last stage)
    assert len(list(out.glob("shared/scene-*/scene/scene.json"))) == 1
    assert not list(out.glob("shared/plan-*"))
    rows = {r["plan.method"]: r for r in read_csv(out / "sweep.csv")}
    assert set(rows) == {"sampling", "offset", "sphere"}
    for method, row in rows.items():
        plan = json.loads((out / "runs" / row["run"] / "plan" / "plan.json").read_text())
        assert plan["method"] == method
        assert int(row["n_views"]) == plan["n_viewpoints"] == len(plan["viewpoints"])
        assert float(row["plan_coverage"]) == pytest.approx(plan["coverage"])
        assert not (out / "runs" / row["run"] / "flight").exists()
        assert "realised_coverage" not in row  # nothing was evaluated
    page = (out / "sweep.html").read_text()
    assert "Views against planned coverage" in page and "Best settings per method" in page
    assert page.count("<td>offset</td>") == 2  # in the best settings and among the runs


def test_an_unreachable_scheduler_is_one_line_naming_it(tmp_path):
    spec = write_spec(tmp_path, '[axes]\n"fly.wind_mps" = [0.0]\n')
    address = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    code, stdout, stderr = sweep(spec, tmp_path / "out", "--scheduler", address, timeout=120)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert address in lines[-1] and lines[-1].startswith("vpsim: error: cannot reach")
    assert "Traceback" not in stderr
