"""The fly stage: a simulated gimballed quadrotor flies plan.json and captures calibrated images.

Route (TSP order, collision-free legs; ``vpsim.fly.tour``) -> PyBullet flight leg by leg
(``vpsim.fly.session``) -> at each viewpoint the body turns and the gimbal points the camera
along the planned direction with zero roll; once settled, the camera pose is read from the
simulation and the view is rendered with exactly the plan's intrinsics (scaled by
``image_scale``). A route longer than one battery is flown in sorties, each from the take-off
point and back, with a landing and a battery swap between them. Writes images/, masks/,
captures.json, telemetry.csv, route.json and route.png.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from vpsim.core import artifacts
from vpsim.core.progress import progress
from vpsim.core.records import Capture, CapturesRecord
from vpsim.core.settings import FlySettings
from vpsim.fly.control import QuadParams
from vpsim.fly.route import Sortie
from vpsim.fly.route_figure import route_figure
from vpsim.fly.session import LANDING_HEIGHT_M, FlightOutcome, FlightSession, sortie_record
from vpsim.fly.tour import PlannedView, Tour, load_plan

log = logging.getLogger(__name__)

FLY_ALGORITHM_VERSION = 4


def run_flight(plan_path: Path, out_dir: Path, settings: FlySettings,
               params: QuadParams | None = None) -> Path:
    """Fly the plan; write the flight folder into ``out_dir``; return captures.json's path.

    Skipped when captures.json exists for the same plan and settings and the files it lists
    are as they were written (``session.flight_outputs``). Images are written one by one
    (atomically), captures.json last, so a killed flight leaves no captures.json.
    """
    settings.validate()
    params = params or QuadParams()
    plan = load_plan(plan_path, settings.image_scale)
    out_dir = Path(out_dir)
    captures_path = out_dir / CapturesRecord.FILE
    input_hash = artifacts.settings_hash(plan.path, dataclasses.asdict(settings),
                                         dataclasses.asdict(params), FLY_ALGORITHM_VERSION)
    if CapturesRecord.current(captures_path, input_hash, "flight") is not None:
        return captures_path
    wall_start = time.perf_counter()
    session = FlightSession(plan, out_dir, settings, params)
    outcome = fly_tour(session, session.plan_tour())
    record = session.captures_record(outcome, input_hash, time.perf_counter() - wall_start)
    return record.write(captures_path)


def fly_tour(session: FlightSession, tour: Tour) -> FlightOutcome:
    """Write the tour's route.json and route.png, fly it sortie by sortie (a settled capture
    at each flyable view, in the route's order, or with ``capture_mode = "fly-through"``
    one shot at the closest approach to each, passing it at the cruise speed; then back down
    over the take-off point, landing and a battery swap before the next sortie) and write
    telemetry.csv. Closes the session."""
    s = session.settings
    flyable, route, skipped = tour
    artifacts.write_json(session.out_dir / "route.json", route.to_json())
    route_figure(route, session.plan.scene.target,
                 np.array([v.position for v in flyable]).reshape(-1, 3),
                 np.array([v.direction for v in flyable]).reshape(-1, 3),
                 session.out_dir / "route.png")
    missed = [{"viewpoint_id": flyable[int(i)].id, "reason": "unreachable: no free path"}
              for i in route.unreachable]
    session.start(route.takeoff)
    captures, flown = [], []
    flight_start = time.perf_counter()
    try:
        leg_index = 0
        with progress(len(route.order), "flight", "view") as bar:
            for number, sortie in enumerate(route.sorties()):
                if number:
                    session.swap_battery(route.takeoff, leg_index)
                takeoff_s, before = session.time_s, len(captures)
                views = [flyable[int(i)] for i in sortie.order]
                if s.conditions.capture_mode == "fly-through":
                    path, at = sortie.path()
                    path[-1, 2] = max(path[-1, 2], LANDING_HEIGHT_M)
                    captures += session.fly_through(
                        path, list(zip(at.tolist(), views, strict=True)), leg_index,
                        s.capture_timeout_s)
                    leg_index += 1
                    bar.update(len(views))
                else:
                    leg_index = _stop_and_shoot(session, sortie, views, leg_index, captures,
                                                missed, bar)
                flown.append(sortie_record(len(sortie.order), len(captures) - before,
                                           sortie.length_m, sortie.est_time_s,
                                           session.time_s - takeoff_s, s))
        sim_time = session.time_s
        flight_wall_s = time.perf_counter() - flight_start
    finally:
        session.close()
    session.write_telemetry()
    return FlightOutcome(captures, missed, skipped, route, len(session.plan.views), sim_time,
                         flight_wall_s, flown)


def _stop_and_shoot(session: FlightSession, sortie: Sortie, views: list[PlannedView],
                    leg_index: int, captures: list[Capture], missed: list[dict], bar) -> int:
    """Fly one sortie stopping at each viewpoint: a settled capture there (or a missed one,
    appended to ``captures`` / ``missed``), then the leg home down to the landing height.
    Returns the next leg number."""
    s = session.settings
    for leg, view in zip(sortie.legs[:-1], views, strict=True):
        if session.fly_leg(leg, view.direction, leg_index, hold=True,
                           timeout_extra=s.capture_timeout_s):
            captures.append(session.capture(view))
        else:
            log.warning("viewpoint %d missed: did not settle within the timeout", view.id)
            missed.append({"viewpoint_id": view.id,
                           "reason": f"did not settle within {s.capture_timeout_s} s"})
        leg_index += 1
        bar.update(1)
    home = np.array(sortie.legs[-1], dtype=float)
    home[-1, 2] = max(home[-1, 2], LANDING_HEIGHT_M)
    session.fly_leg(home, None, leg_index, hold=False, timeout_extra=s.capture_timeout_s)
    return leg_index + 1
