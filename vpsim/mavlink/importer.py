"""Import: a mission file back into a plan.

``import_mission`` reads a mission file (``vpsim.mavlink.files``), replays it item by item
(``vpsim.mavlink.replay.items_to_captures``), rebuilds the capture viewpoints and writes a
plan.json (schema ``vpsim.plan/1``, method ``"imported"``) scored with the planner's own
visibility model, so that ``vpsim fly`` and ``vpsim evaluate`` take a hand-made or
ground-station-made mission like any plan.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.records import PlanRecord
from vpsim.core.settings import CameraSettings, PlanSettings, SceneFile
from vpsim.mavlink.constants import QGC_FIRMWARE_ARDUPILOT
from vpsim.mavlink.files import MissionFile, read_mission_file
from vpsim.mavlink.geodesy import Home
from vpsim.mavlink.replay import CaptureView, items_to_captures

log = logging.getLogger(__name__)

IMPORT_ALGORITHM_VERSION = 1


@dataclass
class _Replayed:
    """A mission file replayed: the file, the home used ("given" or "file"), the yaw reading,
    the shots, and the notes of the reader and the replay."""

    mission: MissionFile
    home: Home
    home_source: str
    waypoint_yaw: bool
    captures: list[CaptureView]
    notes: list[str]


def _replay_file(mission_path: Path, home: Home | None, waypoint_yaw: bool | None
                 ) -> _Replayed:
    """Read and replay the mission file; InputError without a home or without a shot."""
    mission = read_mission_file(mission_path)
    home_source = "given" if home is not None else "file"
    home = home.check() if home is not None else mission.home
    if home is None:
        raise InputError("the mission has no home position (plannedHomePosition or WPL line "
                         "0): give one as LAT,LON,ALT", mission_path)
    if waypoint_yaw is None:
        waypoint_yaw = not (mission.format == "wpl"
                            or mission.firmware_type == QGC_FIRMWARE_ARDUPILOT)
    captures, replay_notes = items_to_captures(mission.items, home, waypoint_yaw)
    if not captures:
        raise InputError("the mission takes no pictures (no IMAGE_START_CAPTURE of one image, "
                         "DO_DIGICAM_CONTROL shoot or DO_SET_CAM_TRIGG_DIST trigger-once)",
                         mission_path)
    return _Replayed(mission, home, home_source, waypoint_yaw, captures,
                     mission.notes + replay_notes)


def import_mission(mission_path: Path, scene_dir: Path, out_dir: Path, home: Home | None = None,
                   camera: CameraSettings | None = None, settings: PlanSettings | None = None,
                   waypoint_yaw: bool | None = None) -> Path:
    """Replay a mission file (.plan or WPL) and write its capture viewpoints as
    ``out_dir/plan.json`` (with candidates.npz and visibility.npz, as ``vpsim plan`` writes
    them; method "imported"), scored with the planner's visibility model on the built scene in
    ``scene_dir`` with ``camera`` and ``settings`` (defaults: CameraSettings(),
    PlanSettings()). Home: ``home`` if given, else the file's; neither, or no capture in the
    mission, raises InputError. ``waypoint_yaw`` (see ``replay.items_to_captures``) None: False
    for WPL files and ArduPilot .plan files (firmwareType 3), True otherwise (PX4). Skipped
    when plan.json is current. Returns plan.json's path."""
    from vpsim.plan.stage import write_plan
    from vpsim.scene.stage import load_scene

    mission_path = Path(mission_path)
    replayed = _replay_file(mission_path, home, waypoint_yaw)
    home = replayed.home
    camera = camera or CameraSettings()
    settings = settings or PlanSettings()
    camera.validate()
    dataclasses.replace(settings, method="sampling").validate()  # all but the method
    scene = load_scene(Path(scene_dir))
    out_dir = Path(out_dir)
    plan_path = out_dir / "plan.json"
    settings = dataclasses.replace(settings, method="imported")
    input_hash = artifacts.settings_hash(mission_path, [home.lat_deg, home.lon_deg, home.alt_m],
                                         replayed.waypoint_yaw,
                                         scene.record.input_hash,
                                         dataclasses.asdict(camera), dataclasses.asdict(settings),
                                         IMPORT_ALGORITHM_VERSION)
    if PlanRecord.current(plan_path, input_hash, "imported plan") is not None:
        return plan_path
    result, intrinsics = _scored_plan(replayed, scene, camera, settings, out_dir)
    write_plan(out_dir, scene, intrinsics, settings, result, input_hash)
    log.info("imported %d viewpoints from %s: coverage %.4f", len(replayed.captures),
             mission_path, result.cover.coverage)
    return plan_path


def _scored_plan(replayed: _Replayed, scene, camera: CameraSettings, settings: PlanSettings,
                 out_dir: Path):
    """(plan.stage.PlanResult, core.camera.Intrinsics): the replayed shots as the selected
    viewpoints, scored with the planner's visibility model on ``scene``."""
    from vpsim.core.camera import Intrinsics
    from vpsim.core.timing import StepTimes
    from vpsim.plan.cover import CoverResult, patch_counts
    from vpsim.plan.flyable import FlightSpace
    from vpsim.plan.stage import Candidates, PlanResult, plan_constraints
    from vpsim.plan.visibility import PatchArrays, VisibilityModel

    captures = replayed.captures
    times = StepTimes(("candidates", "visibility", "cover"))
    positions = np.array([c.position for c in captures], dtype=np.float64)
    directions = np.array([c.direction for c in captures], dtype=np.float64)
    intrinsics = Intrinsics.from_settings(camera)
    patches = PatchArrays.from_corners(scene.patch_corners)
    model = VisibilityModel(scene.target, patches, intrinsics, plan_constraints(settings))
    with times.step("visibility"):
        matrix = model.matrix(positions, directions)
    counts = patch_counts(matrix)
    cover = CoverResult(selected=np.arange(len(captures)), counts=counts,
                        coverable=counts >= settings.gamma, gamma=settings.gamma)
    candidates = Candidates.empty()
    candidates.extend(positions, directions, 0)
    unflyable = FlightSpace.around(scene.target, positions, settings).unflyable(positions)
    warnings = _import_warnings(replayed, settings, cover, len(patches), unflyable)
    times.total()
    history = [{"iteration": 1, "n_candidates": len(captures), "n_selected": len(captures),
                "coverable": float(cover.coverable.mean()) if len(counts) else 0.0,
                "coverage": cover.coverage}]
    result = PlanResult(candidates, matrix, cover, times, history, warnings,
                        _details(replayed, out_dir))
    return result, intrinsics


def _import_warnings(replayed: _Replayed, settings: PlanSettings, cover, n_patches: int,
                     unflyable: dict[str, np.ndarray]) -> list[str]:
    """The notes, then (logged) captures a flight would skip or not reach (``unflyable``:
    capture indices by reason, ``plan.flyable.FlightSpace.unflyable``; all are kept) and
    patches seen by fewer than gamma viewpoints (``cover``: plan.cover.CoverResult)."""
    notes = replayed.notes
    warnings = list(notes)
    what = {"below_min_altitude": f"lie below the minimum altitude "
                                  f"({settings.min_altitude_m:g} m)",
            "within_margin": "lie inside the target or within the safety margin of it",
            "unreachable": "cannot be reached from the take-off point"}
    for reason, text in what.items():
        seqs = [replayed.captures[i].seq for i in unflyable[reason]]
        if seqs:
            warnings.append(f"{len(seqs)} captures {text} (kept): items {seqs[:20]}")
    if cover.coverage < 1.0:
        missing = int((cover.counts < settings.gamma).sum())
        warnings.append(f"{missing} of {n_patches} patches are seen by fewer than gamma = "
                        f"{settings.gamma} of the mission's viewpoints")
    for text in warnings[len(notes):]:
        log.warning(text)
    return warnings


def _details(replayed: _Replayed, out_dir: Path) -> dict:
    """plan.json's "details" of an imported mission."""
    mission, home = replayed.mission, replayed.home
    return {"imported_from": artifacts.relative_path(mission.path, out_dir),
            "format": mission.format, "firmware_type": mission.firmware_type,
            "home": [home.lat_deg, home.lon_deg, home.alt_m],
            "home_source": replayed.home_source,
            "waypoint_yaw": "param4 (PX4)" if replayed.waypoint_yaw else "direction of travel "
            "(ArduCopter)",
            "n_items": len(mission.items), "capture_items": [c.seq for c in replayed.captures],
            "skipped": replayed.notes}


def import_mission_for_target(mission_path: Path, target_scene_file: SceneFile, out_dir: Path,
                              home: Home | None = None) -> Path:
    """For ``vpsim mission import FILE --scene TARGET -o DIR [--home ...]``: build the scene
    of a resolved TARGET (``cli.resolve_target``) into DIR/scene, as ``vpsim plan`` does, then
    :func:`import_mission` into DIR with the scene file's camera and plan settings."""
    from vpsim.scene.stage import build_scene

    out_dir = Path(out_dir)
    read_mission_file(mission_path)  # a bad mission file fails before the scene is built
    scene_json = build_scene(target_scene_file.mesh, out_dir / "scene", target_scene_file.scene,
                             target_scene_file.name)
    return import_mission(mission_path, scene_json.parent, out_dir, home,
                          target_scene_file.camera, target_scene_file.plan)
