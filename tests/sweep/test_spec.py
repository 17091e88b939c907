"""`vpsim sweep`'s spec (vpsim.sweep.spec): the grid times the seeds, drawn values, the keys
that name runs and the stages they share, and bad specs refused before anything runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vpsim.cli import main, resolve_target
from vpsim.core.errors import InputError
from vpsim.sweep.spec import expand, load_spec

SMALL = Path(__file__).parents[1] / "data" / "small_statue.toml"


def write_spec(folder: Path, text: str) -> Path:
    path = folder / "spec.toml"
    path.write_text(f'base = "{SMALL.as_posix()}"\n' + text)
    return path


def runs_of(folder: Path, text: str):
    spec = load_spec(write_spec(folder, text), resolve_target)
    return spec, expand(spec)


def test_the_grid_times_the_seeds_with_stable_keys_and_shared_stages(tmp_path):
    text = ('seeds = 3\nseed_keys = ["fly.seed"]\n[axes]\n"plan.gamma" = [2, 3]\n'
            '"fly.wind_mps" = [0.0, 4.0]\n')
    spec, runs = runs_of(tmp_path, text)
    assert spec.columns == ["plan.gamma", "fly.wind_mps", "seed"]
    assert len(runs) == 2 * 2 * 3 == len({r.key for r in runs})
    assert {(r.values["plan.gamma"], r.values["fly.wind_mps"], r.values["seed"])
            for r in runs} == {(g, w, s) for g in (2, 3) for w in (0.0, 4.0) for s in range(3)}
    for run in runs:
        assert run.config["plan"]["gamma"] == run.values["plan.gamma"]
        assert run.config["fly"]["wind_mps"] == run.values["fly.wind_mps"]
        assert run.config["fly"]["seed"] == run.values["seed"]
        assert run.config["plan"]["seed"] == 0  # only fly.seed follows the seed
        assert Path(run.config["mesh"]).is_absolute() and run.mesh.is_file()
    # one scene, one plan per gamma: 6 wind-and-seed runs of each plan plan once
    assert len({r.scene_key for r in runs}) == 1
    plans = {r.plan_key: r.values["plan.gamma"] for r in runs}
    assert sorted(plans.values()) == [2, 3]
    # the same spec names the same runs; another value, other keys
    assert [r.key for r in runs_of(tmp_path, text)[1]] == [r.key for r in runs]
    _, other = runs_of(tmp_path, text.replace("4.0]", "5.0]"))
    assert len({r.key for r in other} & {r.key for r in runs}) == 6


def test_seeds_set_the_plan_flight_and_mapping_by_default(tmp_path):
    _, runs = runs_of(tmp_path, "seeds = 2\n")
    assert [r.values for r in runs] == [{"seed": 0}, {"seed": 1}]
    for run in runs:
        for section in ("plan", "fly", "reconstruct"):
            assert run.config[section]["seed"] == run.values["seed"]
    assert runs[0].plan_key != runs[1].plan_key  # a plan seed is another plan


def test_draws_are_seeded_per_run_within_their_bounds(tmp_path):
    text = ('seeds = 40\nseed_keys = ["fly.seed"]\n[draws]\n'
            '"fly.wind_mps" = {uniform = [2.0, 6.0]}\n'
            '"fly.gnss_noise_m" = {normal = [0.02, 0.02], min = 0.0}\n'
            '"conditions.preset" = {choice = ["ideal", "overcast"]}\n')
    spec, runs = runs_of(tmp_path, text)
    assert spec.columns == ["seed", "fly.wind_mps", "fly.gnss_noise_m", "conditions.preset"]
    wind = [r.values["fly.wind_mps"] for r in runs]
    noise = [r.values["fly.gnss_noise_m"] for r in runs]
    assert all(2.0 <= w <= 6.0 for w in wind) and len(set(wind)) == 40
    assert min(noise) == 0.0 < max(noise)  # clipped at min, and some above
    assert {r.values["conditions.preset"] for r in runs} == {"ideal", "overcast"}
    assert all(r.config["conditions"]["preset"] == r.values["conditions.preset"] for r in runs)
    # a run's draw depends on its seed alone: fewer seeds, the same first values
    _, fewer = runs_of(tmp_path, text.replace("seeds = 40", "seeds = 5"))
    assert [r.values for r in fewer] == [r.values for r in runs[:5]]


def test_a_config_json_base_and_a_builtin_scene_base(tmp_path):
    config = resolve_target(str(SMALL)).to_json(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(config))
    (tmp_path / "spec.toml").write_text('base = "config.json"\n[axes]\n"plan.gamma" = [2]\n')
    runs = expand(load_spec(tmp_path / "spec.toml", resolve_target))
    assert runs[0].config["scene"]["patches"] == 400
    (tmp_path / "builtin.toml").write_text('base = "statue"\n')
    runs = expand(load_spec(tmp_path / "builtin.toml", resolve_target))
    assert len(runs) == 1 and runs[0].mesh.name == "statue.ply"


@pytest.mark.parametrize(("text", "message"), [
    ('[axes]\n"plan.gama" = [2, 3]\n', "unknown key 'plan.gama'"),
    ('[axes]\n"flight.wind_mps" = [1.0]\n', "'flight.wind_mps' is not \"section.key\""),
    ('[axes]\n"plan.gamma" = []\n', "axis 'plan.gamma' must be a non-empty list"),
    ('[axes]\n"plan.gamma" = [2, 2]\n', "axis 'plan.gamma' lists a value twice"),
    ('[axes]\n"plan.gamma" = [2, 0]\n', "axis 'plan.gamma' = 0:"),
    ('[axes]\n"plan.method" = ["sampling", "magic"]\n', "axis 'plan.method' = 'magic':"),
    ('[axes]\n"fly.wind_mps" = [1.0, -3.0]\n', "axis 'fly.wind_mps' = -3.0:"),
    ('seeds = 0\n', "seeds must be a whole number >= 1"),
    ('seeds = 2\nseed_keys = ["fly.sed"]\n', "unknown key 'fly.sed'"),
    ('[draws]\n"fly.wind_mps" = {uniform = [0.0, 2.0]}\n', "[draws] needs seeds = N"),
    ('seeds = 2\n[draws]\n"fly.wind_mps" = {gauss = [0.0, 2.0]}\n', "draw 'fly.wind_mps' must"),
    ('seeds = 2\n[draws]\n"fly.wind_mps" = {uniform = [-5.0, -1.0]}\n',
     "draw 'fly.wind_mps' (seed 0):"),
    ('speed = 2\n', "unknown key 'speed'"),
    ('[axes\n', "not a valid TOML sweep spec"),
])
def test_bad_specs_exit_2_naming_the_key_before_anything_runs(tmp_path, capsys, text, message):
    spec = write_spec(tmp_path, text)
    with pytest.raises(InputError, match=None) as caught:
        expand(load_spec(spec, resolve_target))
    assert message in str(caught.value) and str(spec) in str(caught.value)
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(spec) in err[0]
    assert not out.exists()


def test_a_spec_without_a_base_or_with_a_missing_one(tmp_path, capsys):
    (tmp_path / "spec.toml").write_text('[axes]\n"plan.gamma" = [2]\n')
    assert main(["sweep", str(tmp_path / "spec.toml"), "-o", str(tmp_path / "o")]) == 2
    assert "base = " in capsys.readouterr().err
    (tmp_path / "spec.toml").write_text('base = "nowhere.toml"\n')
    assert main(["sweep", str(tmp_path / "spec.toml"), "-o", str(tmp_path / "o")]) == 2
    assert "nowhere.toml" in capsys.readouterr().err


def test_dry_run_lists_the_runs_and_what_they_share(tmp_path, capsys):
    spec = write_spec(tmp_path, 'seeds = 2\nseed_keys = ["fly.seed"]\n[axes]\n'
                                '"plan.gamma" = [2, 3]\n')
    assert main(["sweep", str(spec), "-o", str(tmp_path / "o"), "--dry-run"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split() == ["run", "scene", "plan", "plan.gamma", "seed"]
    assert len(lines) == 1 + 4 + 1
    assert lines[-1] == "4 runs; 2 plans, 1 scenes"
    assert not (tmp_path / "o").exists()
