"""A sweep's specification (a TOML file) and the runs it expands to (:func:`load_spec`,
:func:`expand`).

    base = "scenes/statue.toml"  # a scene file, a run's config.json, a mesh or a built-in scene
    until = "evaluate"           # the last stage each run runs ("plan": a planner-only sweep)
    seeds = 20                   # Monte Carlo: each grid point with seeds 0 .. 19
    seed_keys = ["plan.seed", "fly.seed", "reconstruct.seed"]  # what a seed sets (the default)
    [axes]                       # a grid: every combination of the values listed
    "plan.gamma" = [2, 3]
    "fly.wind_mps" = [0.0, 2.0, 4.0]
    [draws]                      # Monte Carlo: a value per run, drawn from its seed
    "fly.gnss_noise_m" = {uniform = [0.005, 0.03]}
    "fly.gust_mps" = {normal = [1.0, 0.5], min = 0.0}

Keys are config.json's ``section.key`` (``vpsim run`` writes config.json: every setting of
every stage). A base path is relative to the spec file. Each run's settings are checked by
the same code as a config.json (:func:`vpsim.core.settings.run_config_from_json`) before
anything runs: a bad spec is an InputError naming the spec file and the key.

A run is named by the hash of its resolved settings and its mesh's bytes (:attr:`Run.key`),
and so are the upstream stages it shares with other runs (:attr:`Run.scene_key`,
:attr:`Run.plan_key`): 50 wind seeds of one plan (``seed_keys = ["fly.seed"]``) plan once.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vpsim.core.artifacts import settings_hash
from vpsim.core.errors import InputError
from vpsim.core.settings import (
    CONDITIONS_SECTION,
    STAGE_SECTIONS,
    SceneFile,
    load_run_config,
    read_toml,
    run_config_from_json,
)
from vpsim.pipeline import STAGES
from vpsim.scene.loading import referenced_files

SPEC_KEYS = {"base", "until", "seeds", "seed_keys", "axes", "draws"}
DEFAULT_SEED_KEYS = ("plan.seed", "fly.seed", "reconstruct.seed")  # as `vpsim run --seed`
DISTRIBUTIONS = {"uniform": "[low, high]", "normal": "[mean, standard deviation]",
                 "choice": "[value, value, ...]"}
SCENE_SECTIONS = ("scene",)  # the sections each shared stage depends on (with the mesh)
PLAN_SECTIONS = ("scene", "camera", "plan")


@dataclass(frozen=True)
class Run:
    """One run of a sweep: its settings (a config.json dict, ``mesh`` absolute), the axis
    values that made it (``values``: key -> value, the seed as "seed"), and its keys."""

    config: dict[str, Any]
    values: dict[str, Any]
    key: str
    scene_key: str
    plan_key: str

    @property
    def mesh(self) -> Path:
        return Path(self.config["mesh"])


@dataclass(frozen=True)
class Spec:
    """A parsed sweep specification."""

    path: Path
    base: SceneFile
    axes: dict[str, list[Any]]
    seeds: int | None = None
    seed_keys: tuple[str, ...] = DEFAULT_SEED_KEYS
    draws: dict[str, dict[str, Any]] = field(default_factory=dict)
    until: str = STAGES[-1]  # the last stage of every run

    @property
    def columns(self) -> list[str]:
        """The names of what varies between runs: the axes, "seed", the drawn keys."""
        return [*self.axes, *(["seed"] if self.seeds else []),
                *(k for k in self.draws if k not in self.axes)]


def load_spec(path: Path, resolve_target: Callable[[str], SceneFile]) -> Spec:
    """Parse and check a sweep spec; ``resolve_target`` turns a base that is no file beside
    the spec (a built-in scene name) into its settings. Raises InputError naming the spec
    file and the key."""
    path = Path(path)
    data = read_toml(path, "sweep spec")
    unknown = sorted(set(data) - SPEC_KEYS)
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r} (a spec has {', '.join(sorted(SPEC_KEYS))})",
                         path)
    base = _base(data.get("base"), path, resolve_target)
    template = base.to_json(path.parent)
    axes = _axes(data.get("axes", {}), template, path)
    seeds = _seeds(data.get("seeds"), path)
    seed_keys = tuple(data.get("seed_keys", DEFAULT_SEED_KEYS))
    for key in seed_keys:
        _check_key(key, template, path, "seed_keys")
    draws = _draws(data.get("draws", {}), template, path, seeds)
    until = data.get("until", STAGES[-1])
    if until not in STAGES:
        raise InputError(f"until must be one of {', '.join(STAGES)}, not {until!r}", path)
    spec = Spec(path, base, axes, seeds, seed_keys, draws, until)
    for key, values in axes.items():  # each value alone, so that the error names its key
        for value in values:
            _checked(_with(template, {key: value}), path, f"axis {key!r} = {value!r}")
    return spec


def expand(spec: Spec) -> list[Run]:
    """Every run of the spec, in a stable order (the grid, each point with its seeds); each
    run's settings checked. Runs that resolve to the same settings are one run."""
    template = spec.base.to_json(spec.path.parent)
    template["mesh"] = str(spec.base.mesh.resolve())
    mesh = mesh_digest(spec.base.mesh)
    grid = [dict(zip(spec.axes, point, strict=True))
            for point in itertools.product(*spec.axes.values())]
    runs: dict[str, Run] = {}
    for point in grid or [{}]:
        for seed in range(spec.seeds) if spec.seeds else [None]:
            values = dict(point)
            overrides = dict(point)
            if seed is not None:
                values["seed"] = seed
                overrides.update({key: seed for key in spec.seed_keys})
                drawn = _drawn(spec.draws, point, seed)
                values.update(drawn)
                overrides.update(drawn)
            config = _with(template, overrides)
            what = ", ".join(f"{k} = {v!r}" for k, v in values.items()) or "the base"
            _checked(config, spec.path, what)
            run = _run(config, values, mesh)
            runs.setdefault(run.key, run)
    return list(runs.values())


# -- the parts of a spec -------------------------------------------------------------------

def _base(base: Any, path: Path, resolve_target: Callable[[str], SceneFile]) -> SceneFile:
    if not isinstance(base, str) or not base:
        raise InputError("base = \"...\" (a scene file, config.json, mesh or built-in scene) "
                         "is missing", path)
    local = path.parent / base
    if local.is_file() and local.suffix.lower() in (".toml", ".json"):
        return load_run_config(local)
    return resolve_target(str(local) if local.is_file() else base)


def _axes(table: Any, template: dict[str, Any], path: Path) -> dict[str, list[Any]]:
    if not isinstance(table, dict):
        raise InputError("[axes] must be a table of \"section.key\" = [values]", path)
    axes = {}
    for key, values in table.items():
        _check_key(key, template, path, "axes")
        if not isinstance(values, list) or not values:
            raise InputError(f"axis {key!r} must be a non-empty list of values", path)
        if len({repr(v) for v in values}) != len(values):
            raise InputError(f"axis {key!r} lists a value twice", path)
        axes[key] = values
    return axes


def _seeds(seeds: Any, path: Path) -> int | None:
    if seeds is None:
        return None
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise InputError(f"seeds must be a whole number >= 1, not {seeds!r}", path)
    return seeds


def _draws(table: Any, template: dict[str, Any], path: Path,
           seeds: int | None) -> dict[str, dict[str, Any]]:
    if not isinstance(table, dict):
        raise InputError("[draws] must be a table of \"section.key\" = {distribution = ...}",
                         path)
    if table and not seeds:
        raise InputError("[draws] needs seeds = N: a value is drawn for each seed", path)
    draws = {}
    for key, spec in table.items():
        _check_key(key, template, path, "draws")
        kinds = sorted(set(spec) & set(DISTRIBUTIONS)) if isinstance(spec, dict) else []
        extra = sorted(set(spec) - set(DISTRIBUTIONS) - {"min", "max"}) \
            if isinstance(spec, dict) else []
        if len(kinds) != 1 or extra:
            raise InputError(f"draw {key!r} must be one of " + ", ".join(
                f"{{{k} = {v}}}" for k, v in DISTRIBUTIONS.items()) + " (and min, max)", path)
        params = spec[kinds[0]]
        if not isinstance(params, list) or not params or (
                kinds[0] != "choice" and (len(params) != 2 or not all(
                    isinstance(p, int | float) and math.isfinite(p) for p in params))):
            raise InputError(f"draw {key!r}: {kinds[0]} takes {DISTRIBUTIONS[kinds[0]]}", path)
        draws[key] = dict(spec)
        for seed in range(seeds or 0):  # every drawn value is one a stage accepts
            _checked(_with(template, {key: _draw(key, spec, seed)}), path,
                     f"draw {key!r} (seed {seed})")
    return draws


def _check_key(key: Any, template: dict[str, Any], path: Path, where: str) -> None:
    """A ``section.key`` that config.json has."""
    sections = (*STAGE_SECTIONS, CONDITIONS_SECTION)
    section, _, name = str(key).partition(".")
    if section not in sections or not name:
        raise InputError(f"{where}: {key!r} is not \"section.key\" (sections: "
                         f"{', '.join(sections)})", path)
    if name not in template[section]:
        raise InputError(f"{where}: unknown key {key!r} (config.json's [{section}] has: "
                         f"{', '.join(sorted(template[section]))})", path)


# -- runs ----------------------------------------------------------------------------------

def _with(template: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    config = copy.deepcopy(template)
    for key, value in overrides.items():
        section, _, name = key.partition(".")
        config[section][name] = value
    return config


def _checked(config: dict[str, Any], path: Path, what: str) -> SceneFile:
    """The settings of ``config`` (a stage rejects a bad value: an InputError naming
    ``what``)."""
    try:
        return run_config_from_json(config, path)
    except InputError as exc:
        raise InputError(f"{what}: {exc.problem}", path) from exc


def _draw(key: str, spec: dict[str, Any], seed: int) -> Any:
    """The value of draw ``key`` for ``seed``: a generator seeded by both, so adding a draw
    or a seed does not change the others' values."""
    rng = np.random.default_rng([seed, int(settings_hash(key), 16) % 2**32])
    if "choice" in spec:
        return spec["choice"][int(rng.integers(len(spec["choice"])))]
    if "uniform" in spec:
        value = float(rng.uniform(*spec["uniform"]))
    else:
        value = float(rng.normal(*spec["normal"]))
    value = max(value, spec.get("min", -math.inf))
    return round(min(value, spec.get("max", math.inf)), 6)


def _drawn(draws: dict[str, dict[str, Any]], point: dict[str, Any], seed: int) -> dict:
    """The drawn values of a run (an axis of the grid point wins over a draw of its key)."""
    return {key: _draw(key, spec, seed) for key, spec in draws.items() if key not in point}


def mesh_digest(mesh: Path) -> str:
    """The content hash of a mesh and the files it refers to (read once per sweep: every run
    of a spec has the same mesh)."""
    references = referenced_files(mesh)
    return settings_hash(mesh, *references.found, [name for _, name in references.missing])


def _run(config: dict[str, Any], values: dict[str, Any], mesh: str) -> Run:
    """A run of ``config``, named by its settings and ``mesh`` (:func:`mesh_digest`)."""
    settings = {k: v for k, v in config.items() if k != "mesh"}
    scene_key = settings_hash(mesh, config["name"], *(config[s] for s in SCENE_SECTIONS))
    plan_key = settings_hash(scene_key, *(config[s] for s in PLAN_SECTIONS))
    return Run(config, values, settings_hash(mesh, settings), scene_key, plan_key)
