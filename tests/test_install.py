"""The wheel: built from this checkout and installed into a fresh virtual environment outside
it, vpsim plans the built-in statue from any folder (the built-in scenes ship as package data).

No network: the wheel is built with this environment's setuptools (the ``test`` extra asks for
one that builds wheels by itself), and the fresh environment takes vpsim from the wheel alone and
its dependencies from this environment's site-packages (a .pth file), so that nothing of the
checkout or of an editable install of it can be imported there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 600


def _working_tree(dest: Path) -> Path:
    """A copy of the checkout's working tree (what git tracks or would track, as it is now),
    so that the build leaves nothing in the checkout and sees no stale build/ folder."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT, capture_output=True, check=True, timeout=60).stdout.decode()
        names = [name for name in listed.split("\0") if name]
    except (OSError, subprocess.SubprocessError):
        names = []
    if not names:  # not a git checkout (an unpacked source archive)
        ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build", "runs", ".*")
        shutil.copytree(ROOT, dest, ignore=ignore)
        return dest
    for name in names:
        source = ROOT / name
        if source.is_file():  # a tracked file deleted in the work tree is not listed as one
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / name)
    return dest


def _builds_wheels_offline() -> bool:
    """Whether this environment's setuptools builds a wheel without downloading anything
    (setuptools >= 70.1 has bdist_wheel; older ones need the wheel package)."""
    try:
        version = tuple(int(part) for part in metadata.version("setuptools").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return False
    if version >= (70, 1):
        return True
    try:
        metadata.version("wheel")
    except metadata.PackageNotFoundError:
        return False
    return version >= (68, 0)


def _run(argv: list, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in argv], capture_output=True, text=True,
                          timeout=TIMEOUT_S, **kwargs)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    source = _working_tree(work / "src")
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    offline = ["--no-build-isolation", "--no-index"] if _builds_wheels_offline() else []
    done = _run([*pip, "wheel", "--no-deps", *offline, "-w", work / "dist", source])
    assert done.returncode == 0, done.stdout + done.stderr
    (path,) = (work / "dist").glob("vpsim-*.whl")
    return path


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> dict:
    """A fresh virtual environment with vpsim installed from the wheel, and a folder outside
    the checkout to work in."""
    work = tmp_path_factory.mktemp("venv")
    assert not work.resolve().is_relative_to(ROOT)
    prefix = work / "venv"
    done = _run([sys.executable, "-m", "venv", "--without-pip", prefix])
    assert done.returncode == 0, done.stderr
    bindir = prefix / ("Scripts" if os.name == "nt" else "bin")
    python = next(p for p in (bindir / "python", bindir / "python.exe") if p.exists())
    done = _run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
    purelib = Path(done.stdout.strip())
    assert purelib.resolve().is_relative_to(prefix.resolve()), done.stdout + done.stderr
    # the dependencies: this environment's site folders as plain sys.path entries (a .pth
    # line adds a folder to sys.path without running the .pth files in it, so the editable
    # install's import hook stays out)
    ours = {str(Path(p).resolve()) for p in (sysconfig.get_paths()["purelib"],
                                             sysconfig.get_paths()["platlib"])}
    ours |= {str(Path(p).resolve()) for p in sys.path
             if Path(p).name in ("site-packages", "dist-packages") and Path(p).is_dir()}
    (purelib / "_vpsim_test_dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")
    done = _run([sys.executable, "-m", "pip", "--disable-pip-version-check", "--python", python,
                 "install", "--no-deps", "--no-index", wheel])
    assert done.returncode == 0, done.stdout + done.stderr
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV")}
    env["PATH"] = os.pathsep.join([str(bindir), env.get("PATH", "")])
    elsewhere = work / "elsewhere"
    elsewhere.mkdir()
    return {"prefix": prefix.resolve(), "python": python, "vpsim": bindir / "vpsim", "env": env,
            "cwd": elsewhere}


def test_the_wheel_holds_every_module_and_every_builtin_scene(wheel):
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "vpsim").rglob("*.py")
               if "__pycache__" not in p.parts}
    assert modules - names == set()  # a new subpackage missing from pyproject's list
    scenes = {f"vpsim/scenes/{p.name}" for p in (ROOT / "scenes").iterdir() if p.is_file()}
    assert {"vpsim/scenes/statue.toml", "vpsim/scenes/statue.ply"} <= scenes
    assert scenes - names == set()  # a scene file pyproject's package-data does not name


def test_the_installed_vpsim_is_the_wheel(venv):
    code = ("import json, vpsim; from importlib import resources; "
            "print(json.dumps([vpsim.__file__, str(resources.files('vpsim.scenes'))]))")
    done = _run([venv["python"], "-c", code], cwd=venv["cwd"], env=venv["env"])
    assert done.returncode == 0, done.stderr
    for path in json.loads(done.stdout):
        assert Path(path).resolve().is_relative_to(venv["prefix"]), path


def test_scenes_lists_the_builtin_scenes(venv):
    done = _run([venv["vpsim"], "scenes"], cwd=venv["cwd"], env=venv["env"])
    assert done.returncode == 0, done.stderr
    listed = dict(line.split(None, 1) for line in done.stdout.splitlines())
    assert {"statue", "statue-field", "tower"} <= set(listed)
    assert all(description.strip() for description in listed.values())


def test_plan_statue_from_a_folder_outside_the_checkout(venv):
    done = _run([venv["vpsim"], "-q", "plan", "statue", "-o", "out"], cwd=venv["cwd"],
                env=venv["env"])
    assert done.returncode == 0, done.stdout + done.stderr
    plan = json.loads((venv["cwd"] / "out" / "plan.json").read_text())
    assert plan["schema"] == "vpsim.plan/1" and plan["viewpoints"]
    assert plan["n_viewpoints"] == len(plan["viewpoints"])
    scene = json.loads((venv["cwd"] / "out" / "scene" / "scene.json").read_text())
    assert scene["name"] == "statue", scene.get("name")
