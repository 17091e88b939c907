"""Photometric conditions as settings: presets, overrides from a scene file's [conditions]
table and the command line, config.json's round trip, and bad values named."""

import json
import re

import pytest

from vpsim.cli import build_parser, main, run_config_from_args
from vpsim.core.errors import InputError
from vpsim.core.settings import (
    CONDITION_PRESETS,
    ConditionsSettings,
    FlySettings,
    load_run_config,
    load_scene_file,
)


def test_presets_resolve_every_setting_and_overrides_win():
    keys = set(CONDITION_PRESETS["ideal"])
    assert all(set(values) == keys for values in CONDITION_PRESETS.values())
    default = FlySettings().conditions
    assert default.preset == "overcast"
    resolved = default.resolved()
    assert resolved["image_format"] == "jpeg" and resolved["jpeg_quality"] == 92
    assert resolved["shutter_s"] == pytest.approx(1 / 500)
    ideal = ConditionsSettings(preset="ideal").resolved()
    assert (ideal["shutter_s"], ideal["iso"], ideal["shadows"], ideal["image_format"]) == \
        (0.0, 0.0, False, "png")
    harsh = ConditionsSettings(preset="harsh", iso=100.0).resolved()
    assert harsh["iso"] == 100.0 and harsh["shadows"] and harsh["surface_contrast"] < 0.5


def test_scene_file_table_command_line_and_config_json(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text('[scene]\nmesh = "m.ply"\n[conditions]\npreset = "sunny"\nshutter_s = 0.004\n')
    config = load_scene_file(scene)
    assert config.fly.conditions == ConditionsSettings(preset="sunny", shutter_s=0.004)
    written = config.to_json(tmp_path)
    assert written["conditions"]["preset"] == "sunny" and "conditions" not in written["fly"]
    (tmp_path / "config.json").write_text(json.dumps(written))
    assert load_run_config(tmp_path / "config.json").fly.conditions == config.fly.conditions
    args = build_parser().parse_args(["run", str(scene), "-o", str(tmp_path / "o"),
                                      "--iso", "1600", "--png", "--capture-mode",
                                      "fly-through", "--sun", "90,20"])
    overridden = run_config_from_args(args).fly.conditions.resolved()
    assert (overridden["preset"], overridden["shutter_s"], overridden["iso"]) == \
        ("sunny", 0.004, 1600.0)
    assert overridden["image_format"] == "png" and overridden["capture_mode"] == "fly-through"
    assert (overridden["sun_azimuth_deg"], overridden["sun_elevation_deg"]) == (90.0, 20.0)
    # a preset on the command line replaces the scene file's, overrides and all
    args = build_parser().parse_args(["run", str(scene), "-o", str(tmp_path / "o"),
                                      "--conditions", "harsh"])
    assert run_config_from_args(args).fly.conditions == ConditionsSettings(preset="harsh")


@pytest.mark.parametrize(("table", "needle"), [
    ('preset = "foggy"', "preset must be one of ideal, overcast, sunny, harsh"),
    ("shutter_s = -0.01", "shutter_s must be a non-negative number"),
    ("iso = -100", "iso must be a non-negative number"),
    ("jpeg_quality = 0", "jpeg_quality must be a whole number in 1..100"),
    ("jpeg_quality = 101", "jpeg_quality must be a whole number in 1..100"),
    ('exposure = "manual"', "exposure must be one of fixed, auto"),
    ('time_utc = "2026-06-21T10:00:00"', "time_utc needs latitude_deg and longitude_deg"),
    ("sun_azimuth_deg = 90", "give sun_azimuth_deg and sun_elevation_deg together"),
    ("colour = 3", "unknown key 'colour' in [conditions]"),
])
def test_bad_conditions_name_the_setting(tmp_path, capsys, table, needle):
    scene = tmp_path / "bad.toml"
    scene.write_text(f'[scene]\nmesh = "m.ply"\n[conditions]\n{table}\n')
    with pytest.raises(InputError, match=re.escape(needle)):
        load_scene_file(scene)
    assert main(["run", str(scene), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "bad.toml" in err and err.count("\n") == 1
