"""The SITL vehicle's body in the simulation: a :class:`vpsim.fly.session.FlightSession` kept
alive from start-up on, flying the legs the autopilot commands.

The drone rests on the launch point (the take-off spot ``vpsim fly`` would use for the plan,
which is also where ``vpsim mission export`` puts the NAV_TAKEOFF) until it takes off. Each
leg is checked against the obstacle map (``clearance``: the target has no collision shape,
so the drone flies through it); the way home is vpsim's collision-free path back over the
launch point, then straight down to the landing height.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vpsim.core import artifacts
from vpsim.core.records import Capture
from vpsim.core.settings import FlySettings
from vpsim.fly.control import QuadParams, QuadState
from vpsim.fly.route import Route, polyline_length
from vpsim.fly.route_figure import route_figure
from vpsim.fly.session import LANDING_HEIGHT_M, FlightOutcome, FlightSession
from vpsim.fly.tour import LoadedPlan, PlannedView, airspace, obstacle_map

log = logging.getLogger(__name__)


class SitlFlight:
    """A :class:`vpsim.fly.session.FlightSession` kept alive for a vehicle: one PyBullet world
    from start-up on, legs flown on command, the drone resting on the launch point until it
    takes off; the obstacle map the legs are checked against, the legs flown and the point
    the camera holds."""

    def __init__(self, plan: LoadedPlan, out_dir: Path, settings: FlySettings,
                 params: QuadParams, on_step: Callable[[float, QuadState], bool]) -> None:
        self.session = FlightSession(plan, out_dir, settings, params, on_step=on_step)
        self.plan = plan
        self.margin = self.session.limits.margin_m
        space = airspace(plan, self.session.limits)
        self.obstacle = space.obstacle
        self.launch = space.takeoff(plan)
        # where the climb from the launch point ends (airspace.climb_point for z = 0)
        self.climb = np.array([self.launch[0], self.launch[1],
                               max(self.session.limits.min_altitude_m, self.margin)])
        self.look = np.array([1.0, 0.0, 0.0])
        self.stop: np.ndarray | None = None  # the point the camera holds (None: on the ground)
        self.legs: list[np.ndarray] = []
        self.leg_index = 0
        self.battery_start_s = 0.0  # the simulated time the battery in it was put in
        self.session.start(self.launch)  # last: what it acquires, it releases on failure

    def battery_remaining(self) -> float | None:
        """The share of the battery left (0..1; the endurance less the time flown on it),
        None without an endurance."""
        minutes = self.session.settings.endurance_min
        if minutes is None:
            return None
        used = (self.session.time_s - self.battery_start_s) / (60.0 * minutes)
        return float(min(1.0, max(0.0, 1.0 - used)))

    def swap_battery(self) -> None:
        """Land where the drone hovers (over the ground) and swap the battery
        (:meth:`vpsim.fly.session.FlightSession.swap_battery`)."""
        here = self.session.state().position
        self.session.swap_battery(np.array([here[0], here[1], self.launch[2]]),
                                  self.leg_index)
        self.battery_start_s = self.session.time_s

    def camera_position(self) -> np.ndarray:
        """The camera's optical centre (3,) m now."""
        return self.session.camera_position()

    def cover(self, points: np.ndarray) -> None:
        """Make the obstacle map cover ``points`` (K, 3) with room for detours (rebuilt over
        the target, the launch point and them when it does not)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lo = self.obstacle.origin + self.margin
        hi = self.obstacle.origin + np.array(self.obstacle.shape) * self.obstacle.pitch \
            - self.margin
        if np.all((points >= lo) & (points <= hi)):
            return
        self.obstacle, _ = obstacle_map(self.plan, self.session.limits,
                                        np.vstack([points, self.launch[None]]))

    def fly_path(self, path: np.ndarray, look: np.ndarray | None, hold: bool,
                 timeout_extra: float) -> bool:
        """Fly the camera along ``path`` (K, 3) looking along ``look`` (level ahead when
        None); with ``hold`` wait until settled. True when it got there (settled)."""
        path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
        if look is None:
            state = self.session.state()
            look = np.array([state.rotation[0, 0], state.rotation[1, 0], 0.0])
            look = look / np.linalg.norm(look) if np.linalg.norm(look) > 1e-9 \
                else np.array([1.0, 0.0, 0.0])
        self.legs.append(path)
        self.look = np.asarray(look, dtype=np.float64)
        self.stop = path[-1].copy()
        ok = self.session.fly_leg(path, self.look, self.leg_index, hold, timeout_extra)
        self.leg_index += 1
        return ok

    def settled_at(self, point: np.ndarray, direction: np.ndarray) -> bool:
        """Whether the camera is settled on ``point`` looking along ``direction``."""
        return self.session.settled(np.asarray(point, float), np.asarray(direction, float))

    def hover(self) -> None:
        """One control step holding the camera on ``stop``, looking along ``look``."""
        point = self.stop if self.stop is not None else self.camera_position()
        self.session.fly_leg(np.array([point, point]), self.look, self.leg_index, hold=False,
                             timeout_extra=0.0)

    def clearance(self, path: np.ndarray) -> float:
        """The least clearance (m, a lower bound; 0 inside) from the target along ``path``."""
        path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
        if len(path) < 2:
            return float(self.obstacle.clearance(path)[0])
        samples = []
        step = 0.5 * self.obstacle.pitch
        for a, b in zip(path[:-1], path[1:], strict=True):
            n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
            samples.append(a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a))
        points = np.vstack(samples)
        return float(self.obstacle.clearance(points, self.margin).min())

    def _anchor(self) -> list[np.ndarray]:
        """The start of a planned path: the camera, then the free point it holds, if any."""
        here = self.camera_position()
        if self.stop is not None and self.obstacle.is_free(self.stop)[0]:
            return [here, self.stop]
        return [here]

    def path_home(self) -> np.ndarray:
        """A collision-free path (K, 3) from the camera back over the launch point, down to
        the landing height: back to the free point it holds (the start of the leg flown),
        vpsim's free path from there to the climb point, then straight down."""
        anchor = self._anchor()
        landing = np.array([self.launch[0], self.launch[1], LANDING_HEIGHT_M])
        if len(anchor) == 1:  # on the ground or low over the launch point
            return np.array([anchor[0], landing])
        middle = self.obstacle.free_path(anchor[-1], self.climb)
        if middle is None:
            log.warning("no free path back to the launch point: flying straight")
            middle = np.array([anchor[-1], self.climb])
        return np.vstack([anchor[:1], middle, landing[None]])

    def finish(self, captures: list[Capture], missed: list[dict], skipped: list[dict],
               views: list[PlannedView], flight_wall_s: float, sorties: list[dict]
               ) -> FlightOutcome:
        """Write telemetry.csv, route.json (the legs flown) and route.png; the flight's
        outcome for the captures.json record (``views``: the missions' captures,
        ``sorties``: the missions flown, ``vpsim.fly.session.sortie_record``'s)."""
        session = self.session
        session.write_telemetry()
        legs = self.legs or [np.array([self.launch, self.launch])]
        captured = {c.viewpoint_id for c in captures}
        sim_time = session.time_s
        route = Route(takeoff=self.launch,
                      order=np.array([k for k, v in enumerate(views) if v.id in captured],
                                     dtype=np.int64),
                      legs=legs, length_m=float(sum(polyline_length(leg) for leg in legs)),
                      est_time_s=float(sim_time), straight=[len(leg) <= 2 for leg in legs],
                      cruise_speed_mps=session.settings.cruise_speed_mps, stop_time_s=0.0)
        artifacts.write_json(session.out_dir / "route.json", route.to_json())
        route_figure(route, self.plan.scene.target,
                     np.array([v.position for v in views]).reshape(-1, 3),
                     np.array([v.direction for v in views]).reshape(-1, 3),
                     session.out_dir / "route.png")
        return FlightOutcome(captures, missed, skipped, route, len(views), sim_time,
                             flight_wall_s, sorties)

    def close(self) -> None:
        """Release the simulation (idempotent)."""
        self.session.close()
