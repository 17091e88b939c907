"""`vpsim run` end to end on a small statue (600 x 400 images): all five stages, the resolved
config, the log, resuming after a SIGKILL in each stage (and a SIGINT) with the same result,
a repeated run doing nothing, --force, --config, and bad settings."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fault_injection import ARTIFACTS, DAMAGES, damage_trial, run_trial, stage_seconds

from vpsim.cli import main
from vpsim.pipeline import STAGES

SMALL = Path(__file__).parent / "data" / "small_statue.toml"
STAGE_DIRS = ("scene", "plan", "flight", "recon", "eval")
NO_DENSE = ("--dense", "off")
RECORDS = ("scene/scene.json", "plan/plan.json", "flight/captures.json", "recon/summary.json",
           "eval/metrics.json")


def vpsim_process(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vpsim.cli", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_to_end(*argv: str, timeout: float = 400) -> tuple[int, str, str]:
    proc = vpsim_process(*argv)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One uninterrupted run: (folder, stdout)."""
    out = tmp_path_factory.mktemp("run") / "A"
    code, stdout, err = run_to_end("run", str(SMALL), "-o", str(out))
    assert code == 0, err
    return out, stdout


def _metrics(folder: Path) -> dict:
    return json.loads((folder / "eval" / "metrics.json").read_text())


def test_a_run_writes_every_stage_config_log_and_summary(finished):
    out, stdout = finished
    for name in STAGE_DIRS:
        assert (out / name).is_dir()
    for record in RECORDS:
        assert (out / record).is_file(), record
    assert (out / "eval" / "report.html").stat().st_size > 10_000
    assert "Flown in 1 sortie (one battery: 28 min" in (out / "eval" / "report.html").read_text()
    m = _metrics(out)
    assert m["registered_images"] >= 0.9 * m["n_images"]
    assert m["claimed_coverage"] > 0.9 and m["completeness"] > 0.6
    # the surface the claim is over reaches the metrics and the report
    assert m["surface"]["path"] == "direct" and m["surface"]["hidden_faces"] == 0
    assert 'id="surface"' in (out / "eval" / "report.html").read_text()
    # the summary says what a user needs first
    assert f"registered images: {m['registered_images']} of {m['n_images']}" in stdout
    assert f"claimed coverage {100 * m['claimed_coverage']:.1f} %" in stdout
    assert "report: " in stdout and "report.html" in stdout
    # the resolved settings of every stage, with the scene file's values
    config = json.loads((out / "config.json").read_text())
    assert config["schema"] == "vpsim.config/1"
    assert config["scene"]["patches"] == 400 and config["fly"]["image_scale"] == 0.5
    assert config["reconstruct"]["dense_max_image_size"] == 400
    assert config["evaluate"]["samples"] == 60000
    assert (out / config["mesh"]).resolve() == (SMALL.parent / "../../scenes/statue.ply").resolve()
    # the log has every stage, DEBUG detail, and COLMAP's own log folded in
    log = (out / "vpsim.log").read_text()
    for stage in ("scene", "plan", "fly", "reconstruct", "evaluate"):
        assert f"stage {stage}: done" in log
    assert "colmap | " in log and "feature_extraction" in log


def test_a_repeated_run_does_nothing_and_force_reruns_a_stage(finished):
    out, _ = finished
    stamps = {r: (out / r).stat().st_mtime_ns for r in RECORDS}
    code, stdout, err = run_to_end("run", str(SMALL), "-o", str(out))
    assert code == 0, err
    assert "ran nothing" in stdout
    assert {r: (out / r).stat().st_mtime_ns for r in RECORDS} == stamps
    # the saved config reproduces the run: nothing to do either
    code, stdout, err = run_to_end("run", "--config", str(out / "config.json"), "-o", str(out))
    assert code == 0 and "ran nothing" in stdout, err
    before = _metrics(out)
    code, stdout, err = run_to_end("run", str(SMALL), "-o", str(out), "--force", "evaluate")
    assert code == 0, err
    assert "ran evaluate;" in stdout
    assert (out / "eval/metrics.json").stat().st_mtime_ns != stamps["eval/metrics.json"]
    assert all((out / r).stat().st_mtime_ns == stamps[r] for r in RECORDS[:-1])
    assert _metrics(out)["completeness"] == before["completeness"]
    # a plan made again is the same plan (its timings aside): nothing after it reruns
    stamps = {r: (out / r).stat().st_mtime_ns for r in RECORDS}
    code, stdout, err = run_to_end("run", str(SMALL), "-o", str(out), "--force", "plan")
    assert code == 0, err
    assert "ran plan;" in stdout
    assert (out / "plan/plan.json").stat().st_mtime_ns != stamps["plan/plan.json"]
    assert all((out / r).stat().st_mtime_ns == stamps[r] for r in RECORDS if r != "plan/plan.json")


@pytest.fixture(scope="module")
def no_dense(tmp_path_factory):
    """An uninterrupted run without dense stereo (the reference of the fault tests)."""
    reference = tmp_path_factory.mktemp("nodense") / "reference"
    code, _, err = run_to_end("run", str(SMALL), "-o", str(reference), *NO_DENSE)
    assert code == 0, err
    return reference


def test_runs_killed_in_every_stage_resume_to_the_same_result(no_dense, tmp_path):
    """SIGKILL at a seeded instant of each stage (and SIGINT in one), then a resume:
    it completes, does only what was left, no final file is partial, and plan, captures and
    images are those of an uninterrupted run, the same images register and completeness is
    within half a point (tests/fault_injection.py; scripts/bench_faults.py does 30 kills).
    Dense stereo off keeps it short: the kills still land in every step of the stage."""
    reference = no_dense
    seconds = stage_seconds(reference)
    rng = np.random.default_rng(12)
    plan = [(stage, signal.SIGKILL) for stage in STAGES] + [("evaluate", signal.SIGINT)]
    for number, (stage, sig) in enumerate(plan):
        delay = float(rng.uniform(0.1, 0.9)) * seconds[stage]
        trial = run_trial(SMALL, reference, tmp_path / f"k{number}", stage, delay, sig,
                          NO_DENSE)
        what = f"{signal.Signals(sig).name} {delay:.2f} s into {stage}: {trial}"
        assert trial.exit_code == (130 if sig == signal.SIGINT else -signal.SIGKILL), what
        assert not trial.partial, what
        assert trial.resume_code == 0 and trial.identical, what
        assert not list((tmp_path / f"k{number}").rglob("*.part")), what


def test_unknown_settings_keys_name_the_key_and_the_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.read_text().replace("[fly]\n", "[fly]\nwindd_mps = 3.0\n").replace(
        "../../scenes/statue.ply", str((SMALL.parent / "../../scenes/statue.ply").resolve())))
    assert main(["run", str(bad), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "windd_mps" in err and "bad.toml" in err
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"schema": "vpsim.config/1", "mesh": "x.ply",
                                  "reconstruct": {"dense": "cpu", "bogus": 1}}))
    assert main(["run", "--config", str(config), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "bogus" in err and "config.json" in err
    assert main(["run", str(SMALL), "--config", str(config), "-o", str(tmp_path / "o")]) == 2
    assert "not both" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert main(["run", "--config", str(broken), "-o", str(tmp_path / "out")]) == 2
    assert "broken.json" in capsys.readouterr().err


def test_command_line_overrides_the_scene_file(tmp_path, capsys):
    from vpsim.cli import build_parser, run_config_from_args

    args = build_parser().parse_args(["run", str(SMALL), "-o", str(tmp_path), "--wind", "5",
                                      "--dense", "off", "--tau", "0.02", "--seed", "4",
                                      "--patches", "300"])
    config = run_config_from_args(args)
    assert config.fly.wind_mps == 5.0 and config.fly.image_scale == 0.5
    assert config.reconstruct.dense == "off" and config.reconstruct.dense_max_image_size == 400
    assert config.evaluate.tau_m == 0.02 and config.evaluate.samples == 60000
    assert config.plan.seed == config.fly.seed == config.reconstruct.seed == 4
    assert config.scene.patches == 300
    default = run_config_from_args(build_parser().parse_args(["run", "-o", str(tmp_path)]))
    assert default.name == "statue" and default.plan.max_incidence_deg == 80.0
    assert os.path.basename(default.mesh) == "statue.ply"


def test_an_inspection_task_skips_dense_stereo_unless_asked(tmp_path):
    """gamma = 1 (the tower's inspection task): dense "auto" means off; an explicit --dense
    is kept; gamma = 2 keeps "auto"."""
    from vpsim.cli import build_parser, run_config_from_args
    from vpsim.pipeline import reconstruction_settings

    def dense(*argv: str) -> str:
        args = build_parser().parse_args(["run", str(SMALL), "-o", str(tmp_path), *argv])
        return reconstruction_settings(run_config_from_args(args)).dense

    assert dense("--gamma", "1") == "off"
    assert dense("--gamma", "1", "--dense", "cpu") == "cpu"
    assert dense("--gamma", "2") == "auto"
    assert dense("--gamma", "3", "--dense", "off") == "off"


def test_stale_temporaries_files_and_folders_are_cleaned_before_a_run(tmp_path):
    """A run killed while writing leaves .NAME.XXXX.part files and folders (the reconstruction
    writes recon/.sparse.part/ whole); the next run removes them all and nothing else."""
    from vpsim.pipeline import _exclusive

    (tmp_path / "recon" / ".sparse.part" / "0").mkdir(parents=True)
    (tmp_path / "recon" / ".sparse.part" / "0" / "images.bin").write_bytes(b"half")
    (tmp_path / "recon" / ".sparse.part" / ".cameras.bin.ab12.part").write_bytes(b"half")
    (tmp_path / "flight").mkdir()
    (tmp_path / "flight" / ".captures.json.x1y2.part").write_text("{")
    (tmp_path / "flight" / "captures.json").write_text("{}")
    (tmp_path / "recon" / "sparse").mkdir()
    with _exclusive(tmp_path):
        pass
    assert not list(tmp_path.rglob(".*.part"))
    assert (tmp_path / "flight" / "captures.json").read_text() == "{}"
    assert (tmp_path / "recon" / "sparse").is_dir()


def test_every_damaged_artifact_is_made_again_or_named(no_dense, tmp_path):
    """Each artifact a later stage reads, truncated, filled with garbage or deleted (in turn):
    the next `vpsim run` has the stage that owns it make it again and ends as the
    uninterrupted run did, or exits 2 with one line naming the file; never a traceback, never
    a different result."""
    rng = np.random.default_rng(5)
    for number, artifact in enumerate(ARTIFACTS):
        how = DAMAGES[number % len(DAMAGES)]
        result = damage_trial(SMALL, no_dense, tmp_path / f"d{number}", artifact, how, rng,
                              NO_DENSE)
        assert result.ok, result
        # the owner makes its artifacts again; config.json is refused (or rewritten)
        assert result.outcome == ("refused" if artifact == "config.json" else "recomputed"), \
            result
