"""A flight session: one simulated camera drone flying legs over a plan's scene.

``FlightSession`` holds the PyBullet world (started over a take-off point by ``start``), the
renderer, the cascaded controller and the wind. ``fly_leg`` flies the camera along a polyline
with a smooth speed profile and, with ``hold``, waits until it has settled on the leg's end
(``settled``); ``capture`` renders the view with exactly the plan's intrinsics and writes the
image, the mask and the patches it shows; every control step is a telemetry row
(``write_telemetry``); and ``captures_record`` assembles captures.json. ``vpsim fly``
(``vpsim.fly.stage``) flies a whole tour with it, the SITL vehicle (``vpsim.mavlink``) flies
the legs a ground station commands.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from vpsim.core import artifacts
from vpsim.core.camera import camera_centre
from vpsim.core.records import Capture, CapturesRecord
from vpsim.core.settings import FlySettings
from vpsim.core.timing import StepTimes
from vpsim.fly.conditions import Photometry, png_bytes
from vpsim.fly.control import (
    CascadedController,
    QuadParams,
    QuadState,
    body_position_for_camera,
    gimbal_angles,
    yaw_for_direction,
    yaw_of,
)
from vpsim.fly.patch_pixels import PatchPixels, write_patch_pixels
from vpsim.fly.route import ACCELERATION_MPS2, Route, segment_time_s
from vpsim.fly.sim.sensor import CameraMotion
from vpsim.fly.tour import LoadedPlan, PlannedView, Tour, flight_limits, plan_tour
from vpsim.fly.wind import Wind

if TYPE_CHECKING:
    from vpsim.fly.sim.render import Frame

log = logging.getLogger(__name__)

LANDING_HEIGHT_M = 0.15  # a flight ends hovering this low over the take-off point
REST_HEIGHT_M = 0.05  # the body's centre over the ground, resting on its feet

#: the steps timed in captures.json's summary "timings_s" and "cpu_s" (with "total")
#: ("patches", "camera" and "write" run on the capture thread, beside the flight; each step's
#: CPU seconds are its own thread's)
CAPTURE_STEPS = ("tour", "render", "patches", "camera", "write")
MAX_DEVELOPING = 2  # rendered frames waiting for or in the capture thread
TELEMETRY_COLUMNS = ["time_s", "x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg", "vx", "vy",
                     "vz", "gimbal_yaw_deg", "gimbal_roll_deg", "gimbal_pitch_deg",
                     "rotor1_rad_s", "rotor2_rad_s", "rotor3_rad_s", "rotor4_rad_s", "leg"]


@dataclass(frozen=True)
class FlightOutcome:
    """What a flight did, for captures.json: its ``captures`` (``FlightSession.capture``'s),
    ``missed`` and ``skipped`` views ({"viewpoint_id", "reason"}), the ``route``
    written to route.json, the number of views planned, the simulated time (s), the wall
    time (s) of the flight loop, rendering included, and the ``sorties`` flown
    (:func:`sortie_record`'s records)."""

    captures: list[Capture]
    missed: list[dict]
    skipped: list[dict]
    route: Route
    n_planned: int
    sim_time_s: float
    flight_wall_s: float
    sorties: list[dict] = dataclasses.field(default_factory=list)


class FlightSession:
    """One simulated flight over ``plan``'s scene with its camera, writing into ``out_dir``.

    ``settings`` and ``params`` are fixed for the session; only the cruise speed may change
    (``set_cruise_speed``, a mission's DO_CHANGE_SPEED). ``on_step(sim_time_s, state)``, when
    given, is called at every control step of a leg (after the telemetry row is logged,
    before the physics steps); returning True ends the leg at once, as not settled (the SITL
    vehicle serves MAVLink there). Call ``start`` before flying and ``close`` at the end.
    """

    def __init__(self, plan: LoadedPlan, out_dir: Path, settings: FlySettings,
                 params: QuadParams,
                 on_step: Callable[[float, QuadState], bool] | None = None) -> None:
        self.plan = plan
        self.out_dir = Path(out_dir)
        self.settings = settings
        self.params = params
        self.on_step = on_step
        self.limits = flight_limits(plan, settings, params)
        self.centroids = plan.scene.patch_centroids  # (N, 3) m: the settle tolerance's target
        self._settle_key: tuple[float, ...] | None = None  # the stop _settle is for
        self._settle = (0.0, 0.0)  # its settle_tolerance (m, m/s)
        self.cruise_speed_mps = settings.cruise_speed_mps
        self.rng = np.random.default_rng(settings.seed)
        self.sensor_rng = np.random.default_rng([settings.seed, 15])  # the sensor's noise
        self.photometry = Photometry.of(settings.conditions)
        self.telemetry: list[list[float]] = []
        #: the captures' steps (wall and CPU s); "total": since the session began
        self.times = StepTimes(CAPTURE_STEPS, cpu_clock=time.thread_time)
        self._developer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="capture")
        self._developing: list[Future] = []  # the captures being developed, oldest first
        self.world = self.renderer = None
        self.rotors = np.zeros(4)

    def plan_tour(self) -> Tour:
        """The tour ``vpsim fly`` flies over this session's plan
        (:func:`vpsim.fly.tour.plan_tour`)."""
        with self.times.step("tour"):
            return plan_tour(self.plan, self.settings, self.params)

    def start(self, takeoff: np.ndarray) -> None:
        """Start the PyBullet world with the drone at rest over ``takeoff`` (3,) m, the
        renderer, the controller and the wind (what it started, it releases on failure)."""
        from vpsim.fly.sim.render import Renderer, pixel_rays
        from vpsim.fly.sim.world import SimWorld

        s = self.settings
        world = SimWorld(self.params, s.physics_hz,
                         start_position=takeoff + [0, 0, REST_HEIGHT_M])
        try:
            renderer = Renderer(world.client, self.plan.scene, seed=s.seed,
                                light=self.photometry.light,
                                surface_contrast=self.photometry.surface_contrast)
        except BaseException:
            world.close()
            raise
        self.world, self.renderer = world, renderer
        self.patch_pixels = PatchPixels(self.plan.scene.patch_corners)
        self.pixel_rays = pixel_rays(self.plan.intrinsics, self._distortion())
        self.controller = CascadedController(self.params, 1.0 / s.control_hz)
        self.wind = Wind(s.wind_mps, s.wind_direction_deg, s.gust_mps, s.gust_time_s, s.seed,
                         s.wind_reference_height_m, s.wind_shear_exponent)
        self.steps_per_control = s.physics_hz // s.control_hz

    def swap_battery(self, spot: np.ndarray, leg: int) -> None:
        """Land on ``spot`` (3,) m on the ground (from hovering at the landing height over
        it) and swap the battery: the drone rests there for ``battery_swap_s`` of the clock,
        and the controller starts afresh (telemetry rows numbered ``leg``)."""
        self.world.rest_at(spot + [0, 0, REST_HEIGHT_M], self.settings.battery_swap_s)
        self.controller = CascadedController(self.params, 1.0 / self.settings.control_hz)
        self.rotors = np.zeros(4)
        self._log_row(self.world.state(), leg)

    def close(self) -> None:
        """Finish the captures under way, release the renderer and the world (idempotent)."""
        self._developer.shutdown(wait=True)
        if self.world is not None:
            self.renderer.close()
            self.world.close()

    @property
    def time_s(self) -> float:
        """Simulated time since the start (s)."""
        return self.world.time_s

    def state(self) -> QuadState:
        """The drone's rigid-body state now."""
        return self.world.state()

    def camera_position(self) -> np.ndarray:
        """The camera's optical centre (3,) m now."""
        rotation, translation = self.world.camera_pose()
        return camera_centre(rotation, translation)

    def set_cruise_speed(self, speed_mps: float) -> None:
        """The speed (m/s) the following legs are flown at."""
        self.cruise_speed_mps = float(speed_mps)

    def fly_leg(self, polyline: np.ndarray, direction: np.ndarray | None, leg: int,
                hold: bool, timeout_extra: float) -> bool:
        """Fly the camera along ``polyline`` (K, 3) m, segment by segment with a smooth speed
        profile (the controller gets the setpoint's velocity and acceleration), turning to
        look along ``direction`` (3,) (level ahead when None); telemetry rows are numbered
        ``leg``. With ``hold``, then wait at the end until settled (True) or until the
        profile's duration plus ``timeout_extra`` s has passed (False)."""
        profile = PathProfile(polyline, self.cruise_speed_mps, ACCELERATION_MPS2)
        look = direction
        if look is None:
            look = _level(self.world.state().rotation[:, 0])
        start = self.world.time_s
        deadline = start + profile.duration_s + timeout_extra
        end = profile.points[-1]
        while True:
            t = self.world.time_s - start
            if self._control_step(profile, t, look, leg):
                return False
            if t >= profile.duration_s:
                if not hold:
                    return True
                if self.settled(end, look):
                    return True
            if self.world.time_s > deadline:
                return False

    def fly_through(self, polyline: np.ndarray, stops: list[tuple[int, PlannedView]],
                    leg: int, timeout_extra: float) -> list[Capture]:
        """Fly the camera along ``polyline`` (K, 3) m without stopping at the ``stops``
        (vertex index, view: the views to shoot, in order along it) and shoot each at its
        closest approach (the camera's distance to it growing again once the setpoint has
        passed it), the gimbal pointing along the view to shoot next; every other corner is
        taken at rest. Returns the captures, in order (a view not passed by the end of the
        leg plus ``timeout_extra`` s is shot where the camera is then)."""
        through = np.zeros(len(polyline), bool)
        through[[k for k, _ in stops]] = True
        profile = PathProfile(polyline, self.cruise_speed_mps, ACCELERATION_MPS2, through)
        arcs = [float(np.linalg.norm(np.diff(np.asarray(polyline)[:k + 1], axis=0),
                                     axis=1).sum()) for k, _ in stops]
        start = self.world.time_s
        deadline = start + profile.duration_s + timeout_extra
        captures: list[Capture] = []
        nearest, look = np.inf, stops[0][1].direction if stops else None
        while True:
            t = self.world.time_s - start
            pending = stops[len(captures)][1] if len(captures) < len(stops) else None
            if pending is not None:
                look = pending.direction
            elif t >= profile.duration_s:
                return captures
            if look is None:
                look = _level(self.world.state().rotation[:, 0])
            if self._control_step(profile, t, look, leg):
                return captures
            if pending is None:
                continue
            distance = float(np.linalg.norm(self.camera_position() - pending.position))
            passed = profile.arc_at(t) >= arcs[len(captures)] - 1e-9
            if (passed and distance > nearest) or self.world.time_s > deadline:
                captures.append(self.capture(pending))
                nearest = np.inf
            else:
                nearest = min(nearest, distance)

    def _control_step(self, profile: PathProfile, t: float, look: np.ndarray,
                      leg: int) -> bool:
        """One control step following ``profile`` at its time ``t`` (s), the camera turned to
        look along ``look`` (3,): the controller's rotor speeds, a telemetry row, the physics
        steps. True when ``on_step`` asked to end the leg."""
        camera_target, velocity, acceleration = profile.at(t)
        state = self.world.state()
        gimbal_target = gimbal_angles(state.rotation, look, self.params)
        body_target = body_position_for_camera(self.params, camera_target, state.rotation,
                                               gimbal_target)
        self.rotors = self.controller.update(state, body_target, yaw_for_direction(look),
                                             self.cruise_speed_mps, velocity, acceleration)
        self._log_row(state, leg)
        if self.on_step is not None and self.on_step(self.world.time_s, state):
            return True
        for _ in range(self.steps_per_control):
            self.world.step(self.rotors, gimbal_target,
                            self.wind.velocity(self.world.time_s, state.position[2]))
        return False

    def settled(self, camera_position: np.ndarray, direction: np.ndarray) -> bool:
        """Whether the camera is within the position threshold of ``camera_position`` (3,) m,
        slow (both thresholds: :func:`settle_tolerance` at the target's distance from there),
        and its optical axis within the angle threshold of ``direction`` (3,)."""
        s = self.settings
        tolerance_m, speed_mps = self._tolerance(camera_position, direction)
        state = self.world.state()
        rotation, translation = self.world.camera_pose()
        position = camera_centre(rotation, translation)
        axis_error = np.degrees(np.arccos(np.clip(rotation[2] @ direction, -1.0, 1.0)))
        return (np.linalg.norm(position - camera_position) <= tolerance_m
                and np.linalg.norm(state.velocity) <= speed_mps
                and axis_error <= s.settle_gimbal_deg)

    def _tolerance(self, camera_position: np.ndarray, direction: np.ndarray
                   ) -> tuple[float, float]:
        """:func:`settle_tolerance` at a stop, computed once per stop (a hold asks at every
        control step)."""
        key = (*camera_position.tolist(), *direction.tolist())
        if self._settle_key != key:
            camera = self.plan.record.camera
            self._settle_key = key
            self._settle = settle_tolerance(
                target_distance(camera_position, direction, self.centroids),
                min(float(camera["fx"]), float(camera["fy"])), self.settings)
        return self._settle

    def capture(self, view: PlannedView) -> Capture:
        """Render the camera's view now as ``view``'s image and return its captures.json
        entry: planned, actual and noisy telemetry poses. What follows the rendering (the
        patches it shows, vpsim.fly.patch_pixels; the camera's effects; images/, masks/,
        patches/) runs on the session's capture thread while the flight goes on, fills the
        entry's ``camera`` and is done by ``finish_captures``."""
        s = self.settings
        rotation, translation = self.world.camera_pose()
        velocity, angular = self.world.camera_twist()
        with self.times.step("render"):
            frame = self.renderer.render(self.plan.intrinsics, rotation, translation,
                                         self._distortion())
        stem = f"vp_{view.id:04d}"
        name = stem + self.photometry.suffix
        position = camera_centre(rotation, translation)
        tel_position = position + self.rng.normal(
            0.0, [s.gnss_noise_m, s.gnss_noise_m, s.gnss_vertical_noise_m])
        tel_rotation = _perturb(rotation, np.radians(s.attitude_noise_deg), self.rng)
        axis_error = np.degrees(np.arccos(np.clip(rotation[2] @ view.direction, -1.0, 1.0)))
        capture = Capture(
            viewpoint_id=view.id,
            image=f"images/{name}",
            mask=f"masks/{stem}.png",
            patches=f"patches/{stem}.npy",
            planned={"position": view.position, "direction": view.direction},
            actual={"position": position, "cam_from_world": {"R": rotation, "t": translation}},
            telemetry={"position": tel_position,
                       "cam_from_world": {"R": tel_rotation, "t": -tel_rotation @ tel_position}},
            time_s=self.world.time_s,
            error={"position_m": float(np.linalg.norm(position - view.position)),
                   "direction_deg": float(axis_error)},
            camera={},
        )
        while len(self._developing) >= MAX_DEVELOPING:  # bound the frames held in memory
            self._developing.pop(0).result()
        self._developing.append(self._developer.submit(
            self._develop, frame, capture, rotation, translation,
            CameraMotion(velocity, angular)))
        return capture

    def _develop(self, frame: Frame, capture: Capture, rotation: np.ndarray,
                 translation: np.ndarray, motion: CameraMotion) -> None:
        """A rendered ``frame``'s patch pixels, camera effects and files (on the capture
        thread, one frame after another: the sensor's noise draws stay in capture order)."""
        with self.times.step("patches"):
            seen = self.patch_pixels.count(frame.depth_m, frame.mask, self.pixel_rays,
                                           rotation, translation)
        with self.times.step("camera"):
            image, camera = self.photometry.develop(
                frame.rgb, frame.depth_m, self.plan.intrinsics.matrix, motion, self.sensor_rng)
        with self.times.step("write"):
            artifacts.write_bytes(self.out_dir / capture.image, image)
            artifacts.write_bytes(self.out_dir / capture.mask,
                                  png_bytes(frame.mask.astype(np.uint8) * 255))
            write_patch_pixels(self.out_dir / capture.patches, seen)
        capture.camera.update({key: float(value) for key, value in camera.items()})

    def finish_captures(self) -> None:
        """Wait until every capture's files are written (raising what writing one raised)."""
        while self._developing:
            self._developing.pop(0).result()

    def _distortion(self) -> tuple[float, float] | None:
        """The lens's (k1, k2), None without distortion."""
        s = self.settings
        return ((s.distortion_k1, s.distortion_k2)
                if (s.distortion_k1 or s.distortion_k2) else None)

    def _log_row(self, state: QuadState, leg: int) -> None:
        r = state.rotation
        roll = np.degrees(np.arctan2(r[2, 1], r[2, 2]))
        pitch = np.degrees(-np.arcsin(np.clip(r[2, 0], -1.0, 1.0)))
        yaw = np.degrees(yaw_of(r))
        self.telemetry.append([self.world.time_s, *state.position, roll, pitch, yaw,
                               *state.velocity, *np.degrees(self.world.gimbal()), *self.rotors,
                               leg])

    def write_telemetry(self) -> None:
        """Write telemetry.csv: a row (``TELEMETRY_COLUMNS``) per control step flown."""
        buffer = io.StringIO()
        writer = csv.writer(buffer)
        writer.writerow(TELEMETRY_COLUMNS)
        for row in self.telemetry:
            writer.writerow([f"{v:.6g}" for v in row[:-1]] + [int(row[-1])])
        artifacts.write_bytes(self.out_dir / "telemetry.csv", buffer.getvalue().encode())

    def captures_record(self, outcome: FlightOutcome, input_hash: str, wall_time_s: float,
                        mission: str | None = None, sitl: dict | None = None
                        ) -> CapturesRecord:
        """captures.json of this flight: the plan, camera and settings, ``outcome``'s lists
        and summary, the SITL vehicle's ``mission`` file and ``sitl`` block (None for
        ``vpsim fly``), ``input_hash``, the whole command's ``wall_time_s`` and the digests of
        the files it lists (``flight_outputs``; written last, so every file is written
        before)."""
        s = self.settings
        self.finish_captures()
        pos_err = [c.error["position_m"] for c in outcome.captures]
        dir_err = [c.error["direction_deg"] for c in outcome.captures]
        self.times.total()
        # the flight loop waits only for the rendering (the rest runs beside it)
        render_wall_s = self.times.wall_s["render"]
        loop_wall_s = outcome.flight_wall_s - render_wall_s
        record = CapturesRecord(
            plan=artifacts.relative_path(self.plan.path, self.out_dir),
            camera=self.plan.intrinsics.to_json(),
            distortion=({"model": "opencv_radial", "k1": s.distortion_k1,
                         "k2": s.distortion_k2} if (s.distortion_k1 or s.distortion_k2)
                        else None),
            image_scale=s.image_scale,
            captures=outcome.captures,
            missed=outcome.missed,
            skipped=outcome.skipped,
            route="route.json",
            route_figure="route.png",
            telemetry="telemetry.csv",
            summary={
                "n_planned": outcome.n_planned,
                "n_captured": len(outcome.captures),
                "n_missed": len(outcome.missed),
                "n_skipped": len(outcome.skipped),
                "route_length_m": outcome.route.length_m,
                "sim_time_s": outcome.sim_time_s,
                "n_sorties": len(outcome.sorties),
                "sorties": outcome.sorties,
                "flight_time_s": float(sum(x["flight_time_s"] for x in outcome.sorties)),
                # the flight loop's wall time without the rendering, and the rendering's
                "simulation_wall_s": loop_wall_s,
                "render_wall_s": render_wall_s,
                "simulation_realtime_factor": outcome.sim_time_s / max(1e-9, loop_wall_s),
                "position_error_m": artifacts.summary_stats(pos_err),
                "direction_error_deg": artifacts.summary_stats(dir_err),
                "wall_time_s": wall_time_s,
                "realtime_factor": outcome.sim_time_s / wall_time_s,
                "timings_s": self.times.wall_s,
                "cpu_s": self.times.cpu_s,
            },
            settings=dataclasses.asdict(s),
            vehicle=dataclasses.asdict(self.params),
            conditions=self.photometry.settings,
            mission=mission,
            sitl=sitl,
            input_hash=input_hash,
        )
        record.outputs = flight_outputs(self.out_dir, record)
        return record


def sortie_record(n_viewpoints: int, n_captured: int, length_m: float,
                  est_time_s: float | None, flight_s: float, settings: FlySettings) -> dict:
    """captures.json's record of one sortie flown: its viewpoints and captures, path length
    (m), estimated (None: no estimate) and simulated flight time (s) and the battery it used
    (share of the endurance, None without one; a warning when it ate into the reserve)."""
    endurance_s = None if settings.endurance_min is None else 60.0 * settings.endurance_min
    used = None if endurance_s is None else flight_s / endurance_s
    if used is not None and used > 1.0 - settings.battery_reserve:
        log.warning("a sortie flew %.0f s: %.0f %% of the battery, into the %.0f %% reserve",
                    flight_s, 100 * used, 100 * settings.battery_reserve)
    return {"n_viewpoints": n_viewpoints, "n_captured": n_captured, "length_m": length_m,
            "est_time_s": est_time_s, "flight_time_s": flight_s, "battery_used": used}


def flight_outputs(out_dir: Path, record: CapturesRecord) -> dict[str, str]:
    """captures.json's "outputs" (see vpsim.core.artifacts): the digests of the files it
    lists (``record.output_files()``) that were written."""
    return artifacts.output_digests(out_dir, [out_dir / n for n in record.output_files()
                                              if (out_dir / n).is_file()])


def target_distance(position: np.ndarray, direction: np.ndarray, centroids: np.ndarray
                    ) -> float:
    """The distance (m) from a camera at ``position`` (3,) looking along ``direction`` (3,)
    to the nearest patch centroid (N, 3) in front of it: the nearest surface it images, where
    a camera displacement shifts the image most. Infinite when none is in front."""
    ray = np.asarray(centroids, float) - position
    ahead = ray[ray @ direction > 0]
    return float(np.sqrt((ahead * ahead).sum(axis=1).min())) if len(ahead) else float("inf")


def settle_tolerance(distance_m: float, focal_px: float, settings: FlySettings
                     ) -> tuple[float, float]:
    """The position (m) and speed (m/s) thresholds of settling at ``distance_m`` from the
    target with a camera of focal length ``focal_px`` (the plan's camera).

    A sideways camera error e shifts the image of a point at distance d by f e / d pixels, so
    the error allowed is ``settle_pixels`` d / f, at least ``settle_position_m`` (the floor,
    for small targets; 15 px keeps 3 cm up to 5 m with f = 2500 px). Motion blur during an
    exposure t is v t f / d pixels, the same 1/d law: the speed threshold is
    ``settle_velocity_mps`` scaled by the same factor as the position's over its floor. (The
    gimbal's threshold stays an angle: a rotation shifts the image alike at every distance.)
    """
    floor = settings.settle_position_m
    tolerance = max(floor, settings.settle_pixels * distance_m / focal_px)
    if not np.isfinite(tolerance):
        tolerance = floor
    return tolerance, settings.settle_velocity_mps * tolerance / max(floor, 1e-12)


class PathProfile:
    """A setpoint moving along a polyline (K, 3): each run between stopping vertices is flown
    with a trapezoidal speed profile (accelerate at ``accel``, cruise at ``speed``,
    decelerate to a stop at its end), the run following the polyline exactly; ``through``
    (K,) bool marks the vertices passed at speed (None: none, so every corner is taken at
    rest). The ends always stop."""

    def __init__(self, points: np.ndarray, speed: float, accel: float,
                 through: np.ndarray | None = None) -> None:
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
        self.points = points[keep]
        passing = np.zeros(len(points), bool) if through is None else np.asarray(through, bool)
        passing = passing[keep]
        passing[[0, -1]] = False
        self.speed, self.accel = speed, accel
        self.lengths = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(self.lengths)])  # at each vertex, m
        stops = np.flatnonzero(~passing)
        self.run_arc = self.arc[stops]  # where each run starts (and the last ends), m
        durations = [segment_time_s(x, speed, accel) for x in np.diff(self.run_arc)]
        self.starts = np.concatenate([[0.0], np.cumsum(durations)])
        self.duration_s = float(self.starts[-1])

    def _along(self, length: float, t: float) -> tuple[float, float, float]:
        """Distance, speed and acceleration at time t of a run of this length."""
        a = self.accel
        v = min(self.speed, np.sqrt(length * a))  # peak speed
        ramp = v / a
        total = segment_time_s(length, self.speed, a)
        if t <= ramp:
            return 0.5 * a * t * t, a * t, a
        if t <= total - ramp:
            return 0.5 * a * ramp * ramp + v * (t - ramp), v, 0.0
        r = max(0.0, total - t)
        return length - 0.5 * a * r * r, a * r, -a

    def arc_at(self, t: float) -> float:
        """The setpoint's distance along the polyline at time t (m)."""
        if len(self.lengths) == 0 or t >= self.duration_s:
            return float(self.arc[-1])
        run = min(max(int(np.searchsorted(self.starts, t, side="right")) - 1, 0),
                  len(self.run_arc) - 2)
        distance, _, _ = self._along(self.run_arc[run + 1] - self.run_arc[run],
                                     t - self.starts[run])
        return float(self.run_arc[run] + distance)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (3,), velocity (3,) and acceleration (3,) of the setpoint at time t."""
        zero = np.zeros(3)
        if len(self.lengths) == 0 or t >= self.duration_s:
            return self.points[-1], zero, zero
        run = min(max(int(np.searchsorted(self.starts, t, side="right")) - 1, 0),
                  len(self.run_arc) - 2)
        distance, speed, accel = self._along(self.run_arc[run + 1] - self.run_arc[run],
                                             t - self.starts[run])
        s = self.run_arc[run] + distance
        i = min(max(int(np.searchsorted(self.arc, s, side="right")) - 1, 0),
                len(self.lengths) - 1)
        unit = (self.points[i + 1] - self.points[i]) / self.lengths[i]
        return self.points[i] + (s - self.arc[i]) * unit, speed * unit, accel * unit


def _level(forward: np.ndarray) -> np.ndarray:
    """A horizontal unit direction along ``forward``'s heading."""
    d = np.array([forward[0], forward[1], 0.0])
    n = np.linalg.norm(d)
    return d / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


def _perturb(rotation: np.ndarray, std_rad: float, rng: np.random.Generator) -> np.ndarray:
    """``rotation`` (3, 3) composed with a small random rotation (per-axis std ``std_rad``)."""
    w = rng.normal(0.0, std_rad, 3)
    angle = float(np.linalg.norm(w))
    if angle < 1e-15:
        return rotation.copy()
    noise, _ = cv2.Rodrigues(w)
    return noise @ rotation
