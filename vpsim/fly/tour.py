"""The tour ``vpsim fly`` flies: plan.json read for flying, the flight limits, the obstacle map
over the target and the viewpoints, and the route (flyable views in visiting order).

``load_plan`` reads plan.json and its scene; ``plan_tour`` splits the viewpoints into flyable
and skipped ones and plans the route over the flyable ones (``route.plan_route`` from the
take-off spot of ``vpsim.scene.airspace.takeoff_point``), split into battery sorties
(``FlySettings.battery_budget_s``). ``vpsim mission export`` writes the same tour.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from vpsim.core.camera import Intrinsics
from vpsim.core.errors import InputError
from vpsim.core.records import PlanRecord
from vpsim.core.settings import FlySettings
from vpsim.fly.control import QuadParams
from vpsim.fly.route import Route, plan_route
from vpsim.scene.airspace import ObstacleMap, airspace_box, takeoff_point
from vpsim.scene.stage import Scene, load_scene

log = logging.getLogger(__name__)

STOP_TIME_S = 3.0  # the route's time at a viewpoint: a mission's 2 s hold, settling, the shot


@dataclass(frozen=True)
class PlannedView:
    """One viewpoint of plan.json: its id, position (3,) m and unit direction (3,)."""

    id: int
    position: np.ndarray
    direction: np.ndarray


@dataclass(frozen=True)
class LoadedPlan:
    """plan.json as read for flying: its path, its ``record``, its scene, the camera (scaled
    to the flight's images) and its viewpoints."""

    path: Path
    record: PlanRecord
    scene: Scene
    intrinsics: Intrinsics
    views: list[PlannedView]


def scaled_intrinsics(camera: dict, scale: float) -> Intrinsics:
    """The plan's K for images scaled by ``scale`` (pixel-centre convention kept: a pixel
    centre at c maps to (c + 0.5) s' - 0.5 where s' is the exact size ratio)."""
    width = max(1, int(round(camera["width"] * scale)))
    height = max(1, int(round(camera["height"] * scale)))
    sx, sy = width / camera["width"], height / camera["height"]
    return Intrinsics(width, height, camera["fx"] * sx, camera["fy"] * sy,
                      (camera["cx"] + 0.5) * sx - 0.5, (camera["cy"] + 0.5) * sy - 0.5)


def load_plan(path: Path, image_scale: float = 1.0) -> LoadedPlan:
    """Read and check plan.json and the scene it names; bad files raise InputError."""
    record = PlanRecord.read(path)
    path = record.path
    record.require("camera", "constraints")
    if record.scene.scene_json is None:
        raise InputError("plan.json lacks the field scene.scene_json", path)
    try:
        camera = record.camera
        views = [PlannedView(v.id, np.asarray(v.position, float),
                             np.asarray(v.direction, float)) for v in record.viewpoints]
        scene_json = path.parent / record.scene.scene_json
        constraints = record.constraints
        limits = {key: float(constraints[key]) for key in ("fod_min_m", "min_altitude_m")}
        intrinsics = scaled_intrinsics(camera, image_scale)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"plan.json lacks or mangles a field ({exc!r})", path) from exc
    for key, value in limits.items():
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f"constraints.{key} must be a non-negative number of metres, "
                             f"not {value}", path)
    for view in views:
        if view.position.shape != (3,) or view.direction.shape != (3,) or not (
                np.all(np.isfinite(view.position)) and np.linalg.norm(view.direction) > 0):
            raise InputError(f"viewpoint {view.id} has a bad position or direction", path)
    views = [dataclasses.replace(v, direction=v.direction / np.linalg.norm(v.direction))
             for v in views]
    return LoadedPlan(path, record, load_scene(scene_json), intrinsics, views)


@dataclass(frozen=True)
class FlightLimits:
    """How close to the target (``margin_m``) and how low (``min_altitude_m``) the camera
    may fly, metres."""

    margin_m: float
    min_altitude_m: float


def flight_limits(plan: LoadedPlan, settings: FlySettings, params: QuadParams) -> FlightLimits:
    """The safety margin (the settings', by default the plan's, or 0.8 x its FOD min for a
    plan.json that records none) and the lowest camera height (the plan's minimum altitude,
    or the lowest the vehicle holds its camera)."""
    constraints = plan.record.constraints
    margin = settings.safety_margin_m
    if margin is None:
        recorded = constraints.get("safety_margin_m")
        margin = (float(recorded) if recorded is not None
                  else 0.8 * float(constraints["fod_min_m"]))
    return FlightLimits(margin, max(float(constraints["min_altitude_m"]),
                                    params.min_camera_height_m))


def obstacle_map(plan: LoadedPlan, limits: FlightLimits, positions: np.ndarray
                 ) -> tuple[ObstacleMap, np.ndarray]:
    """The clearance map over the target's and ``positions``' (K, 3) bounding box, padded
    (``airspace_box``); and that box (2, 3) m."""
    box = airspace_box(plan.scene.target.bounds, positions, limits.margin_m)
    return ObstacleMap(plan.scene.target, box, limits.margin_m, limits.min_altitude_m), box


@dataclass(frozen=True)
class Airspace:
    """The obstacle map over a plan's target and viewpoints: ``obstacle``, its box (2, 3) m,
    the viewpoints' ``positions`` (V, 3) m and which are ``free`` (V,) bool."""

    obstacle: ObstacleMap
    box: np.ndarray
    positions: np.ndarray
    free: np.ndarray

    def takeoff(self, plan: LoadedPlan) -> np.ndarray:
        """The take-off spot (3,) m beside the target, towards the free viewpoints (towards
        the box when none is free); ValueError when there is none."""
        return takeoff_point(plan.scene.target, self.obstacle,
                             self.positions[self.free] if self.free.any() else self.box)


def airspace(plan: LoadedPlan, limits: FlightLimits) -> Airspace:
    """The :class:`Airspace` of the plan's viewpoints (ValueError on bad limits)."""
    positions = np.array([v.position for v in plan.views]).reshape(-1, 3)
    obstacle, box = obstacle_map(plan, limits, positions)
    free = obstacle.is_free(positions) if len(positions) else np.zeros(0, bool)
    return Airspace(obstacle, box, positions, free)


class Tour(NamedTuple):
    """The tour ``vpsim fly`` flies: the ``flyable`` views, the ``route`` over them (its order
    indexes ``flyable``) and the ``skipped`` views ({"viewpoint_id", "reason"})."""

    flyable: list[PlannedView]
    route: Route
    skipped: list[dict]


def plan_tour(plan: LoadedPlan, settings: FlySettings, params: QuadParams) -> Tour:
    """The tour ``vpsim fly`` flies (``vpsim mission export`` writes the same). A plan no
    route can be planned for raises InputError naming plan.json."""
    limits = flight_limits(plan, settings, params)
    try:
        return _tour(plan, settings, limits)
    except ValueError as exc:
        raise InputError(f"no route: {exc}", plan.path) from exc


def _tour(plan: LoadedPlan, settings: FlySettings, limits: FlightLimits) -> Tour:
    space = airspace(plan, limits)
    skipped = []
    for view, ok in zip(plan.views, space.free, strict=True):
        if not ok:
            inside = space.obstacle.clearance(view.position[None])[0] < limits.margin_m
            reason = ("inside the target or within the safety margin of it" if inside
                      else f"below the minimum flying height ({limits.min_altitude_m:g} m: "
                           f"the plan's, or the lowest the vehicle can hold its camera)")
            log.warning("viewpoint %d skipped: %s", view.id, reason)
            skipped.append({"viewpoint_id": view.id, "reason": reason})
    flyable = [v for v, ok in zip(plan.views, space.free, strict=True) if ok]
    route = plan_route(np.array([v.position for v in flyable]).reshape(-1, 3), space.obstacle,
                       space.takeoff(plan), settings.cruise_speed_mps,
                       stop_time_s=STOP_TIME_S if settings.conditions.capture_mode == "stop"
                       else 0.0, seed=settings.seed, budget_s=settings.battery_budget_s)
    return Tour(flyable, route, skipped)
