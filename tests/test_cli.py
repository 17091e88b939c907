"""`vpsim plan` end to end through the CLI: a real plan on a small scene, and every bad input
exiting 2 with one line that names the file and the problem."""

import json
import os
import shutil
import signal

import numpy as np
import pytest
import trimesh

from vpsim.cli import _interrupts_held, main

FAST = ["--patches", "300", "--candidates", "150", "--iterations", "2"]


@pytest.fixture(scope="module")
def box_obj(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "box.obj"
    box = trimesh.creation.box((1.0, 0.8, 1.2))
    path.write_text(box.export(file_type="obj"))
    return path


def run(capsys, *argv):
    code = main([*argv])
    out, err = capsys.readouterr()
    return code, out, err


def expect_bad_input(capsys, argv, *needles):
    code, _, err = run(capsys, *argv)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle.lower() in lines[0].lower(), lines[0]
    return lines[0]


def test_plan_writes_the_documented_artifacts(tmp_path, capsys, box_obj):
    out = tmp_path / "run"
    code, stdout, err = run(capsys, "-q", "plan", str(box_obj), "-o", str(out), "--gamma", "2",
                            "--fod", "0.5,4", "--max-incidence", "80", *FAST)
    assert code == 0, err
    plan = json.loads((out / "plan.json").read_text())
    assert plan["schema"] == "vpsim.plan/1" and plan["method"] == "sampling"
    assert plan["gamma"] == 2 and plan["constraints"]["fod_max_m"] == 4.0
    assert {"width", "height", "fx", "fy", "cx", "cy"} <= set(plan["camera"])
    assert (out / plan["scene"]["patches"]).is_file() and (out / plan["scene"]["mesh"]).is_file()
    patches = trimesh.load(out / plan["scene"]["patches"], process=False)
    assert len(patches.faces) == plan["scene"]["n_patches"]
    assert plan["coverage"] > 0.95  # a box is easy
    # the second iteration runs only if some patch is seen by fewer than 2 gamma candidates
    assert plan["n_candidates"] in (150, 300)
    assert len(plan["viewpoints"]) == plan["n_viewpoints"]
    with np.load(out / "candidates.npz") as cands:
        assert cands["positions"].shape == (plan["n_candidates"], 3)
        assert cands["selected"].sum() == plan["n_viewpoints"]
    for vp in plan["viewpoints"]:
        r, t = np.array(vp["cam_from_world"]["R"]), np.array(vp["cam_from_world"]["t"])
        np.testing.assert_allclose(r @ np.array(vp["position"]) + t, 0, atol=1e-9)
        np.testing.assert_allclose(r[2], vp["direction"], atol=1e-9)
    assert "viewpoints" in stdout


def test_same_seed_same_plan_and_a_rerun_is_skipped(tmp_path, capsys, box_obj):
    plans = []
    for name in ("a", "b"):
        assert run(capsys, "-q", "plan", str(box_obj), "-o", str(tmp_path / name), "--seed",
                   "7", *FAST)[0] == 0
        plans.append(json.loads((tmp_path / name / "plan.json").read_text()))
    assert plans[0]["viewpoints"] == plans[1]["viewpoints"]
    before = (tmp_path / "a" / "plan.json").stat().st_mtime_ns
    assert run(capsys, "-q", "plan", str(box_obj), "-o", str(tmp_path / "a"), "--seed", "7",
               *FAST)[0] == 0
    assert (tmp_path / "a" / "plan.json").stat().st_mtime_ns == before
    assert run(capsys, "-q", "plan", str(box_obj), "-o", str(tmp_path / "c"), "--seed", "8",
               *FAST)[0] == 0
    other = json.loads((tmp_path / "c" / "plan.json").read_text())
    assert other["viewpoints"] != plans[0]["viewpoints"]


@pytest.mark.parametrize("method", ["offset", "sphere"])
def test_baselines_plan_with_the_same_model(tmp_path, capsys, box_obj, method):
    out = tmp_path / method
    assert run(capsys, "-q", "plan", str(box_obj), "-o", str(out), "--method", method,
               *FAST)[0] == 0
    plan = json.loads((out / "plan.json").read_text())
    assert plan["method"] == method and plan["n_viewpoints"] > 0 and plan["coverage"] > 0.5


def test_unseeable_target_gives_zero_coverage_and_a_warning(tmp_path, capsys, box_obj):
    # an extreme telephoto so close up that no patch fits in the image
    code, _, err = run(capsys, "-q", "plan", str(box_obj), "-o", str(tmp_path / "p"),
                       "--focal-35mm", "5000", "--fod", "0.3,0.4", *FAST)
    assert code == 0
    plan = json.loads((tmp_path / "p" / "plan.json").read_text())
    assert plan["coverage"] == 0.0 and plan["n_viewpoints"] == 0
    assert "warning" in err and "cannot be covered" in err


def write(path, text):
    path.write_text(text)
    return path


def test_missing_file(tmp_path, capsys):
    expect_bad_input(capsys, ["plan", str(tmp_path / "nope.obj"), "-o", str(tmp_path / "o")],
                     "nope.obj", "no such file")


def test_empty_file(tmp_path, capsys):
    path = write(tmp_path / "empty.stl", "")
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o")], "empty.stl",
                     "empty")


def test_file_that_is_not_a_mesh(tmp_path, capsys):
    path = tmp_path / "junk.ply"
    path.write_bytes(b"this is not a mesh at all\x00\x01\x02" * 10)
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o")], "junk.ply")


def test_nan_vertices(tmp_path, capsys):
    path = write(tmp_path / "nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\n"
                                       "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o")], "nan.obj",
                     "nan")


def test_zero_area_mesh(tmp_path, capsys):
    path = write(tmp_path / "flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o")], "flat.obj")


def test_target_wholly_below_the_ground(tmp_path, capsys):
    box = trimesh.creation.box((1, 1, 1))
    box.apply_translation([0, 0, -5])
    path = write(tmp_path / "sunk.obj", box.export(file_type="obj"))
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o"), "--keep-position"],
                     "sunk.obj", "below the ground")


@pytest.mark.parametrize("argv, needle", [
    (["--fod", "5,1"], "FOD min"),
    (["--fod", "2,2"], "FOD min"),
    (["--max-incidence", "0"], "viewing angle"),
    (["--max-incidence", "95"], "viewing angle"),
    (["--pixels", "0x100"], "pixels"),
    (["--pixels", "-3x100"], "pixels"),
    (["--focal-35mm", "0"], "focal length"),
    (["--focal-35mm", "-20"], "focal length"),
    (["--gamma", "0"], "gamma"),
    (["--fod", "banana"], "fod"),
])
def test_impossible_settings(tmp_path, capsys, box_obj, argv, needle):
    expect_bad_input(capsys, ["plan", str(box_obj), "-o", str(tmp_path / "o"), *argv], needle)


def test_broken_scene_file_names_the_file_and_key(tmp_path, capsys, box_obj):
    path = write(tmp_path / "s.toml", f'[scene]\nmesh = "{box_obj}"\ncolour = "red"\n')
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o")], "s.toml", "colour")
    path = write(tmp_path / "t.toml", "[scene\nmesh=")
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o")], "t.toml", "toml")


def test_reconstruct_a_folder_that_is_not_a_flight(tmp_path, capsys):
    (tmp_path / "notaflight").mkdir()
    expect_bad_input(capsys, ["reconstruct", str(tmp_path / "notaflight"), "-o",
                              str(tmp_path / "r")], "notaflight", "captures.json")


def test_evaluate_without_a_plan(tmp_path, capsys):
    (tmp_path / "recon").mkdir()
    expect_bad_input(capsys, ["evaluate", str(tmp_path / "missing.json"), str(tmp_path / "recon"),
                              "-o", str(tmp_path / "e")], "missing.json")


def test_scenes_lists_the_builtin_scenes_with_their_descriptions(capsys):
    from vpsim.cli import builtin_scenes
    from vpsim.core.settings import load_scene_file

    code, out, err = run(capsys, "scenes")
    assert code == 0, err
    listed = dict(line.split(None, 1) for line in out.splitlines())
    assert list(listed) == sorted(listed) and {"statue", "statue-field", "tower"} <= set(listed)
    for name, path in builtin_scenes().items():
        description = load_scene_file(path).description
        assert description and listed[name] == description


def test_a_target_is_an_existing_file_first_then_a_builtin_scene(tmp_path, monkeypatch,
                                                                 box_obj):
    from vpsim.cli import builtin_scenes, resolve_target

    monkeypatch.chdir(tmp_path)
    (tmp_path / "statue").mkdir()  # a folder (a run folder, say) is not a target
    assert resolve_target("statue").path == builtin_scenes()["statue"]
    assert resolve_target("statue").name == "statue"
    (tmp_path / "tower").write_bytes(box_obj.read_bytes())
    assert resolve_target("tower").mesh == (tmp_path / "tower").resolve()  # not the built-in


def test_unknown_target_names_the_builtin_scenes(tmp_path, capsys):
    expect_bad_input(capsys, ["plan", "no-such-scene", "-o", str(tmp_path / "o")],
                     "no-such-scene", "no such file", "statue", "vpsim scenes")
    (tmp_path / "folder").mkdir()
    expect_bad_input(capsys, ["plan", str(tmp_path / "folder"), "-o", str(tmp_path / "o")],
                     "folder", "not a scene file")


def test_a_scene_description_is_one_line_of_text(tmp_path, capsys, box_obj):
    path = write(tmp_path / "d.toml", f'description = 3\n[scene]\nmesh = "{box_obj}"\n')
    expect_bad_input(capsys, ["plan", str(path), "-o", str(tmp_path / "o")], "d.toml",
                     "description")


@pytest.mark.parametrize("command", [
    ["fly", "{target}", "-o", "{out}"],
    ["sitl", "{target}", "-o", "{out}", "--timeout", "1"],
    ["mission", "export", "{target}", "-o", "{out}.plan", "--home", "47,8,400"],
    ["evaluate", "{target}", "{out}", "-o", "{out}"],
])
@pytest.mark.parametrize("given, says", [
    ("scene.toml", "got a scene file (run vpsim plan"),
    ("statue.ply", "got a mesh file (run vpsim plan"),
])
def test_the_wrong_kind_of_input_says_what_was_expected_and_what_was_given(
        tmp_path, capsys, command, given, says):
    target = tmp_path / given
    target.write_text("[scene]\nmesh = 'statue.ply'\n" if given.endswith(".toml") else "ply\n")
    argv = [a.format(target=target, out=tmp_path / "out") for a in command]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "expected a plan.json" in err and says in err and given in err


@pytest.mark.parametrize("key, value", [("fod_min_m", -1.0), ("min_altitude_m", float("nan"))])
@pytest.mark.parametrize("command", [
    ["fly", "{plan}", "-o", "{out}"],
    ["sitl", "{plan}", "-o", "{out}", "--timeout", "1"],
    ["mission", "export", "{plan}", "-o", "{out}/m.plan", "--home", "47,8,400"],
])
def test_a_plan_with_impossible_constraints_names_plan_json(tmp_path, capsys, box_plan,
                                                            command, key, value):
    folder = tmp_path / "plan"
    shutil.copytree(box_plan, folder)
    plan = json.loads((folder / "plan.json").read_text())
    plan["constraints"][key] = value
    (folder / "plan.json").write_text(json.dumps(plan))
    argv = [a.format(plan=folder, out=tmp_path / "out") for a in command]
    line = expect_bad_input(capsys, ["-q", *argv], "plan.json", key)
    assert "must be a non-negative number" in line


def test_a_route_that_cannot_be_planned_is_an_input_error_naming_the_plan(box_plan):
    from vpsim.core.errors import InputError
    from vpsim.core.settings import FlySettings
    from vpsim.fly.control import QuadParams
    from vpsim.fly.tour import load_plan, plan_tour

    plan = load_plan(box_plan)
    with pytest.raises(InputError, match="no route: safety margin") as caught:
        plan_tour(plan, FlySettings(safety_margin_m=float("nan")), QuadParams())
    assert str(plan.path) in str(caught.value)


def test_a_damaged_image_is_flown_again_by_fly_and_named_by_reconstruct(tmp_path, capsys,
                                                                        box_plan):
    """The owner of an artifact makes it again; a command that only reads it names it."""
    flight = tmp_path / "flight"
    assert main(["-q", "fly", str(box_plan), "-o", str(flight), "--image-scale", "0.1"]) == 0
    image = sorted((flight / "images").glob("vp_*"))[0]
    good = image.read_bytes()
    image.write_bytes(good[: len(good) // 2])  # truncated
    line = expect_bad_input(capsys, ["-q", "reconstruct", str(flight), "-o",
                                     str(tmp_path / "recon")], image.name, "damaged")
    assert str(image) in line
    # vpsim fly flies again and the image is whole (the same bytes: the flight is seeded)
    assert main(["-q", "fly", str(box_plan), "-o", str(flight), "--image-scale", "0.1"]) == 0
    assert image.read_bytes() == good


def test_ctrl_c_during_the_guarded_imports_waits_for_them_then_interrupts():
    """A SIGINT inside cli._interrupts_held (the imports that swallow KeyboardInterrupt) is
    held until the block has run to its end, then raised; an ignored SIGINT stays ignored."""
    finished = False
    # as in a terminal (a CI job started in the background inherits SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with _interrupts_held():
                os.kill(os.getpid(), signal.SIGINT)
                finished = True
        assert finished
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with _interrupts_held():
            os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
