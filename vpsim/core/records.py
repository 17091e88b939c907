"""The stage records of design.md, one owner each: scene.json (:class:`SceneRecord`), plan.json
(:class:`PlanRecord`), captures.json (:class:`CapturesRecord`), summary.json
(:class:`ReconSummary`) and metrics.json (:class:`MetricsRecord`) as typed dataclasses.

Each has one reader, ``read`` (the schema checked, every field it holds type-checked, unknown
fields kept in ``extra``; a bad file raises InputError naming it and the field), one writer,
``write`` (atomic, fields in their documented order) and the one skip-if-current check of the
stage entries, ``current`` (the record at a path when it was made from the same inputs and the
outputs it lists are intact). Fields a reader cannot do without are asked for with
``require``. Arrays are held as the JSON lists they are written as (positions in m, rotations
as nested 3 x 3 lists); ``numpy`` values given to a writer are converted on writing.
"""

from __future__ import annotations

import dataclasses
import logging
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from vpsim.core import artifacts
from vpsim.core.errors import InputError

log = logging.getLogger(__name__)

R = TypeVar("R", bound="Record")
B = TypeVar("B", bound="Block")

#: a field's metadata: never written when it is None (a field only some writers fill)
OPTIONAL = {"omit_none": True}


@dataclass(kw_only=True)
class Block:
    """A JSON object with typed fields; keys it does not declare are kept in ``extra`` and
    written back after the declared ones."""

    extra: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_json(cls: type[B], data: Any, where: str, path: Path | None) -> B:
        """The block of the JSON object ``data`` (``where``: its place in the file, for
        messages); a missing required field or one of the wrong type raises InputError."""
        if not isinstance(data, dict):
            raise InputError(f"{where} should be a JSON object, not {_kind(data)}", path)
        hints = typing.get_type_hints(cls)
        values: dict[str, Any] = {}
        declared = {f.name for f in _json_fields(cls)}
        for f in _json_fields(cls):
            if f.name in data:
                values[f.name] = _parse(data[f.name], hints[f.name], f"{where}.{f.name}", path)
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise InputError(f"lacks the field {where}.{f.name}", path)
        extra = {k: v for k, v in data.items() if k not in declared and k != "schema"}
        return cls(**values, extra=extra)

    def to_json(self) -> dict[str, Any]:
        """The JSON object: declared fields in order (OPTIONAL ones only when set), then
        ``extra``."""
        out: dict[str, Any] = {}
        for f in _json_fields(type(self)):
            value = getattr(self, f.name)
            if value is None and f.metadata.get("omit_none"):
                continue
            out[f.name] = _to_json(value)
        out.update(self.extra)
        return artifacts.to_jsonable(out)


@dataclass(kw_only=True)
class Record(Block):
    """A stage record: a JSON file of one schema (``SCHEMA``, written first) named ``FILE``.
    Each declares, last, its ``outputs`` ({file relative to the record: content digest})."""

    SCHEMA: ClassVar[str]
    FILE: ClassVar[str]
    #: where the record was read from or last written to (not part of the file)
    path: Path | None = field(default=None, compare=False, repr=False)

    @classmethod
    def locate(cls, target: str | Path) -> Path:
        """The file a command pointed at ``target`` (the file or its folder) reads."""
        target = Path(target)
        return target / cls.FILE if target.is_dir() else target

    @classmethod
    def read(cls: type[R], target: str | Path, missing: str = "no such file") -> R:
        """The record in ``target`` (see ``locate``); InputError naming the file when it is
        missing (``missing`` says what that means), not JSON, of another schema or mangled."""
        path = cls.locate(target)
        data = artifacts.read_record(path, cls.SCHEMA, missing=missing)
        record = cls.from_json(data, cls.FILE.removesuffix(".json"), path)
        record.path = path
        return record

    @classmethod
    def current(cls: type[R], path: Path, input_hash: str, what: str) -> R | None:
        """The record at ``path`` when it was made from inputs of this hash and the outputs
        it lists are intact (the stage can be skipped: logged as "``what`` is up to date"),
        else None."""
        data = artifacts.current_record(path, cls.SCHEMA, input_hash)
        if data is None:
            return None
        try:
            record = cls.from_json(data, cls.FILE.removesuffix(".json"), Path(path))
        except InputError as exc:
            log.warning("%s: %s; making it again", path, exc)
            return None
        record.path = Path(path)
        log.info("%s is up to date: %s", what, path)
        return record

    def write(self, path: Path) -> Path:
        """Write the record atomically to ``path``; return it."""
        self.path = artifacts.write_json(Path(path), self.to_json())
        return self.path

    def to_json(self) -> dict[str, Any]:
        """The JSON object, its "schema" first."""
        return {"schema": self.SCHEMA, **super().to_json()}

    def require(self, *names: str) -> None:
        """Raise InputError naming the file when any of these fields is missing (None)."""
        absent = [name for name in names if getattr(self, name) is None]
        if absent:
            raise InputError(f"{self.FILE} lacks the field(s) {', '.join(absent)}", self.path)

    def check_outputs(self, missing_ok: bool = False) -> None:
        """Raise InputError when an output the record lists changed since it was written (or
        is missing, unless ``missing_ok``); see ``artifacts.check_outputs``."""
        artifacts.check_outputs(self.path, {"outputs": self.outputs}, missing_ok=missing_ok)


# -- scene.json ---------------------------------------------------------------------------

@dataclass(kw_only=True)
class SceneRecord(Record):
    """scene.json of a scene folder, written by the scene stage: where the mesh came from,
    how it was brought to metres and Z up (``transform`` (4, 4), ``scale``), its ``bounds``
    (2, 3) m, and the meshes it made ("target", "patches", "render": each with its "mesh"
    file, relative to scene.json)."""

    SCHEMA: ClassVar[str] = artifacts.SCENE_SCHEMA
    FILE: ClassVar[str] = "scene.json"

    name: str | None = None
    source: str | None = None
    source_files: list[str] = field(default_factory=list)
    missing_files: list[str] = field(default_factory=list)
    input_hash: str | None = None
    settings: dict[str, Any] | None = None
    transform: list[list[float]] | None = None
    up: str | None = None
    scale: float | None = None
    repairs: list[str] = field(default_factory=list)
    repaired_faces: int | None = None
    bounds: list[list[float]] | None = None
    diagonal_m: float | None = None
    target: dict[str, Any]
    patches: dict[str, Any]
    hidden: dict[str, Any] = field(default_factory=dict)
    render: dict[str, Any] = field(default_factory=dict)
    preview: str | None = None
    timings_s: dict[str, float | None] | None = None
    cpu_s: dict[str, float | None] | None = field(default=None, metadata=OPTIONAL)
    outputs: dict[str, str] = field(default_factory=dict)


# -- plan.json ----------------------------------------------------------------------------

@dataclass(kw_only=True)
class PlanScene(Block):
    """plan.json's "scene": the scene it was planned on (paths relative to plan.json)."""

    name: str | None = None
    scene_json: str | None = None
    mesh: str | None = None
    patches: str | None = None
    n_patches: int | None = None
    diagonal_m: float | None = None
    surface: dict[str, Any] | None = None


@dataclass(kw_only=True)
class Viewpoint(Block):
    """A planned viewpoint: camera centre ``position`` (3,) m, unit optical axis ``direction``
    (3,), its ``cam_from_world`` {"R": (3, 3), "t": (3,)}."""

    id: int
    candidate: int | None = None
    iteration: int | None = None
    position: list[float]
    direction: list[float] | None = None
    cam_from_world: dict[str, Any] | None = None
    patches_seen: int | None = None


@dataclass(kw_only=True)
class PlanRecord(Record):
    """plan.json, written by ``vpsim plan`` and ``vpsim mission import``."""

    SCHEMA: ClassVar[str] = artifacts.PLAN_SCHEMA
    FILE: ClassVar[str] = "plan.json"

    method: str | None = None
    gamma: int | None = None
    seed: int | None = None
    input_hash: str | None = None
    scene: PlanScene = field(default_factory=PlanScene)
    camera: dict[str, Any] | None = None
    constraints: dict[str, Any] | None = None
    visibility_model: dict[str, str] | None = None
    n_candidates: int | None = None
    n_viewpoints: int | None = None
    coverage: float | None = None
    coverable: float | None = None
    coverable_definition: str | None = None
    requirement: dict[str, Any] | None = None
    patch_counts: list[int] | None = None
    patch_views: list[int] | None = None
    gsd: dict[str, Any] | None = None  # the achieved GSD per patch (vpsim.plan.gsd)
    iterations: list[dict[str, Any]] | None = None
    details: dict[str, Any] | None = None
    view_graph: dict[str, Any] | None = None
    timings_s: dict[str, float | None] | None = None
    cpu_s: dict[str, float | None] | None = field(default=None, metadata=OPTIONAL)
    visibility_pairs: int | None = None
    visibility_pairs_per_s: float | None = None
    warnings: list[str] = field(default_factory=list)
    settings: dict[str, Any] | None = None
    viewpoints: list[Viewpoint]
    outputs: dict[str, str] = field(default_factory=dict)

    @classmethod
    def locate(cls, target: str | Path) -> Path:
        """plan.json itself, ``TARGET/plan.json`` or ``TARGET/plan/plan.json`` (a ``vpsim run``
        folder); see ``artifacts.plan_json_path``."""
        return artifacts.plan_json_path(target)


# -- captures.json ------------------------------------------------------------------------

@dataclass(kw_only=True)
class Capture(Block):
    """One image taken: its files (relative to captures.json), the planned view, the true
    camera ("actual") and what the telemetry said ("telemetry"), each with ``position`` (3,)
    m and ``cam_from_world``; the simulated ``time_s`` and the pose ``error``. ``patches``:
    the patches the image shows and their pixels (vpsim.fly.patch_pixels), when recorded;
    ``camera``: what the camera did (exposure gain, motion blur), when recorded."""

    viewpoint_id: int
    image: str
    mask: str | None = None
    patches: str | None = field(default=None, metadata=OPTIONAL)
    planned: dict[str, Any] | None = None
    actual: dict[str, Any] | None = None
    telemetry: dict[str, Any] | None = None
    time_s: float | None = None
    error: dict[str, float | None] | None = None
    #: what the camera did (vpsim.fly.sim.sensor.apply_camera's info: gain, blur_px, ...)
    camera: dict[str, float] | None = field(default=None, metadata=OPTIONAL)


@dataclass(kw_only=True)
class CapturesRecord(Record):
    """captures.json of a flight folder, written by ``vpsim fly`` and (with ``mission`` and
    ``sitl``) by ``vpsim sitl``."""

    SCHEMA: ClassVar[str] = artifacts.CAPTURES_SCHEMA
    FILE: ClassVar[str] = "captures.json"

    plan: str | None = None
    camera: dict[str, Any] | None = None
    distortion: dict[str, Any] | None = None
    image_scale: float | None = None
    captures: list[Capture] = field(default_factory=list)
    missed: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[dict[str, Any]] = field(default_factory=list)
    route: str | None = None
    route_figure: str | None = None
    telemetry: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] | None = None
    vehicle: dict[str, Any] | None = None
    #: the photometric conditions flown in, resolved (ConditionsSettings.resolved)
    conditions: dict[str, Any] | None = field(default=None, metadata=OPTIONAL)
    #: the mission file a SITL vehicle flew, and its link's record (``vpsim sitl`` only)
    mission: str | None = field(default=None, metadata=OPTIONAL)
    sitl: dict[str, Any] | None = field(default=None, metadata=OPTIONAL)
    input_hash: str | None = None
    outputs: dict[str, str] = field(default_factory=dict)

    def output_files(self) -> list[str]:
        """The files the flight wrote that the record names (relative to captures.json):
        every image, mask and patch-pixel file, the telemetry, route and route figure."""
        names = [name for c in self.captures for name in (c.image, c.mask, c.patches) if name]
        return names + [name for name in (self.telemetry, self.route, self.route_figure)
                        if name]


# -- summary.json -------------------------------------------------------------------------

@dataclass(kw_only=True)
class ReconSummary(Record):
    """summary.json of a reconstruction folder, written by ``vpsim reconstruct`` (also when
    it failed: ``failure`` says why)."""

    SCHEMA: ClassVar[str] = artifacts.RECON_SCHEMA
    FILE: ClassVar[str] = "summary.json"

    flight: str | None = None
    mode: str | None = None
    n_images: int | None = None
    n_usable: int | None = None
    registered: int = 0
    registered_names: list[str] = field(default_factory=list)
    unregistered_names: list[str] = field(default_factory=list)
    missing_images: list[str] = field(default_factory=list)
    n_points: int | None = None
    mean_reprojection_error_px: float | None = None
    mean_track_length: float | None = None
    camera: dict[str, Any] | None = None
    matching: dict[str, Any] | None = None
    models: list[int] | None = None
    alignment: dict[str, Any] | None = None
    dense: dict[str, Any] | None = None
    timings_s: dict[str, float | None] | None = None
    #: CPU seconds of the same steps (all threads and waited-for children; vpsim.core.timing)
    cpu_s: dict[str, float | None] | None = field(default=None, metadata=OPTIONAL)
    failure: str | None = None
    settings: dict[str, Any] | None = None
    input_hash: str | None = None
    colmap_log: str | None = None
    n_keypoints: int | None = field(default=None, metadata=OPTIONAL)
    points: str | None = field(default=None, metadata=OPTIONAL)
    #: none after a failure (the model and the points are removed)
    outputs: dict[str, str] | None = field(default=None, metadata=OPTIONAL)


# -- metrics.json -------------------------------------------------------------------------

@dataclass(kw_only=True)
class MetricsRecord(Record):
    """metrics.json of an evaluation folder, written by ``vpsim evaluate`` (paths relative
    to it; coverages are shares of the patches, distances in m)."""

    SCHEMA: ClassVar[str] = artifacts.METRICS_SCHEMA
    FILE: ClassVar[str] = "metrics.json"

    input_hash: str | None = None
    plan: str | None = None
    recon: str | None = None
    flight: str | None = None
    scene: str | None = None
    surface: dict[str, Any] | None = None
    method: str | None = None
    gamma: int | None = None
    n_patches: int | None = None
    failure: str | None = None
    claimed_coverage: float | None = None
    plan_coverage: float | None = None
    #: the claim over the captured viewpoints at their true poses, and what the images showed
    flown_claimed_coverage: float | None = field(default=None, metadata=OPTIONAL)
    inspected_coverage: float | None = field(default=None, metadata=OPTIONAL)
    inspection: dict[str, Any] | None = field(default=None, metadata=OPTIONAL)
    realised_coverage: float | None = None
    realised_share_threshold: float | None = None
    n_images: int | None = None
    registered_images: int | None = None
    tau_m: float | None = None
    tau_definition: str | None = None
    diagonal_m: float | None = None
    accuracy_m: dict[str, Any] | None = None
    precision: float | None = None
    completeness: float | None = None
    f_score: float | None = None
    patches: dict[str, int] | None = None
    patch_table: dict[str, Any] | None = None
    claimed_not_realised_ids: list[int] | None = None
    curve: list[dict[str, Any]] | None = None
    pose_error: dict[str, Any] | None = None
    images: list[dict[str, Any]] | None = None
    points: dict[str, Any] | None = None
    surface_samples: dict[str, Any] | None = None
    distance_method: str | None = None
    observing_images_definition: str | None = None
    reconstruction: dict[str, Any] | None = None
    flight_summary: dict[str, Any] | None = None
    timings_s: dict[str, float | None] | None = None
    cpu_s: dict[str, float | None] | None = field(default=None, metadata=OPTIONAL)
    outputs: dict[str, str] = field(default_factory=dict)


# -- the typed fields ---------------------------------------------------------------------

def _json_fields(cls: type) -> list[dataclasses.Field]:
    """The fields of a block that are written to JSON, in order."""
    return [f for f in dataclasses.fields(cls) if f.name not in ("extra", "path")]


def _to_json(value: Any) -> Any:
    if isinstance(value, Block):
        return value.to_json()
    if isinstance(value, (list, tuple)):
        return [_to_json(v) for v in value]
    return value


def _parse(value: Any, hint: Any, where: str, path: Path | None) -> Any:
    """``value`` checked against the type ``hint`` (nested blocks made); InputError naming
    ``where`` when it does not fit."""
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        for option in options:
            if option is not type(None) and _fits(value, option):
                return _parse(value, option, where, path)
        raise InputError(f"{where} should be {_describe(hint)}, not {_kind(value)}", path)
    if isinstance(hint, type) and issubclass(hint, Block):
        return hint.from_json(value, where, path)
    if not _fits(value, hint):
        raise InputError(f"{where} should be {_describe(hint)}, not {_kind(value)}", path)
    if origin is list:
        (item,) = typing.get_args(hint)
        return [_parse(v, item, f"{where}[{i}]", path) for i, v in enumerate(value)]
    if origin is dict:
        _, item = typing.get_args(hint)
        return {k: _parse(v, item, f"{where}.{k}", path) for k, v in value.items()}
    return value


def _fits(value: Any, hint: Any) -> bool:
    """Whether ``value`` is of the outer JSON type of ``hint`` (an int is a float; a bool is
    neither)."""
    if hint is Any:
        return True
    origin = typing.get_origin(hint) or hint
    if isinstance(origin, type) and issubclass(origin, Block):
        return isinstance(value, dict)
    if origin is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if origin is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, origin)


def _describe(hint: Any) -> str:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    origin = typing.get_origin(hint) or hint
    if isinstance(origin, type) and issubclass(origin, Block):
        return "a JSON object"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false",
            list: "a list", dict: "a JSON object", type(None): "null"}.get(origin, str(hint))


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    return {bool: "true/false", int: "an integer", float: "a number", str: "a string",
            list: "a list", dict: "a JSON object"}.get(type(value), type(value).__name__)
