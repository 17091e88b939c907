"""The fly stage: a simulated gimballed quadrotor flies plan.json and captures calibrated images.

Route (TSP order, collision-free legs; ``vpsim.fly.tour``) -> PyBullet flight leg by leg
(``vpsim.fly.session``) -> at each viewpoint the body turns and the gimbal points the camera
along the planned direction with zero roll; once settled, the camera pose is read from the
simulation and the view is rendered with exactly the plan's intrinsics (scaled by
``image_scale``). Writes images/, masks/, captures.json, telemetry.csv, route.json and
route.png.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from vpsim.core import artifacts
from vpsim.core.progress import progress
from vpsim.core.records import CapturesRecord
from vpsim.core.settings import FlySettings
from vpsim.fly.control import QuadParams
from vpsim.fly.route_figure import route_figure
from vpsim.fly.session import LANDING_HEIGHT_M, FlightOutcome, FlightSession
from vpsim.fly.tour import Tour, load_plan

log = logging.getLogger(__name__)

FLY_ALGORITHM_VERSION = 3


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
    """Write the tour's route.json and route.png, fly it (a settled capture at each flyable
    view, in the route's order, then back over the take-off point) and write telemetry.csv.
    Closes the session."""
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
    captures = []
    flight_start = time.perf_counter()
    try:
        order = [int(i) for i in route.order]
        with progress(len(order), "flight", "view") as bar:
            for leg_index, leg in enumerate(route.legs[:-1]):
                view = flyable[order[leg_index]]
                ok = session.fly_leg(leg, view.direction, leg_index,
                                     hold=True, timeout_extra=s.capture_timeout_s)
                if ok:
                    captures.append(session.capture(view))
                else:
                    log.warning("viewpoint %d missed: did not settle within the timeout",
                                view.id)
                    missed.append({"viewpoint_id": view.id, "reason":
                                   f"did not settle within {s.capture_timeout_s} s"})
                bar.update(1)
        home = np.array(route.legs[-1], dtype=float)
        home[-1, 2] = max(home[-1, 2], LANDING_HEIGHT_M)
        session.fly_leg(home, None, len(route.legs) - 1, hold=False,
                        timeout_extra=s.capture_timeout_s)
        sim_time = session.time_s
        flight_wall_s = time.perf_counter() - flight_start
    finally:
        session.close()
    session.write_telemetry()
    return FlightOutcome(captures, missed, skipped, route, len(session.plan.views), sim_time,
                         flight_wall_s)
