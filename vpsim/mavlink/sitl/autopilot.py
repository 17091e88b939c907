"""The SITL vehicle's autopilot: its flight state machine (take-off, hold, mission, return to
launch, land) over the legs :class:`vpsim.mavlink.sitl.flight.SitlFlight` flies.

The vehicle flies the stored mission's steps (``steps``) item by item: NAV_TAKEOFF
climbs straight up (a mission without one starts with that climb too), NAV_WAYPOINT (and the
LOITER kinds) flies the straight segment and holds for param1 s, a capture command settles
the camera on its viewpoint and direction (``vpsim fly``'s settle thresholds and timeout) and
renders the image, DO_CHANGE_SPEED sets the cruise speed, NAV_LAND lands there,
NAV_RETURN_TO_LAUNCH and the end of the mission return along vpsim's collision-free path and
land. Each leg is checked against the obstacle map: one that passes within the safety margin
of the target (the drone flies through it: the target has no collision shape) is logged,
reported by STATUSTEXT and listed in captures.json. A command may interrupt a leg (a jump to
another item, a return to launch). The flight runs in simulated time as fast as it can, or
paced to the wall clock with ``realtime``; holding after a take-off command is always paced
(the vehicle waits for a person) and ends after ``HOLD_TIMEOUT_S`` with a return to launch.
MAVLink is served at every control step of a leg (``on_step``).
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from vpsim.fly.control import QuadState
from vpsim.fly.session import LANDING_HEIGHT_M
from vpsim.mavlink.constants import (
    HOLD,
    HOLD_TIMEOUT_S,
    LAND,
    MISSION,
    RTL,
    STANDBY,
    TAKEOFF,
)
from vpsim.mavlink.sitl.steps import Step

if TYPE_CHECKING:
    from vpsim.mavlink.sitl.vehicle import SitlVehicle

log = logging.getLogger(__name__)


class Autopilot:
    """``vehicle``'s flight state: ``armed``, ``in_air``, the custom ``mode``, the flight
    action a command asked for (``pending``: ("takeoff", altitude), ("mission", first seq,
    snapshot), ("rtl",), ("land",); None), whether the leg being flown is to be
    ``interrupt``-ed for it, a ``jump_to`` item, and whether the simulation is ``stepping``
    (flying) or idle on the ground."""

    def __init__(self, vehicle: SitlVehicle) -> None:
        self.vehicle = vehicle
        self.radio = vehicle.radio
        self.armed = False
        self.in_air = False
        self.mode = STANDBY
        self.pending: tuple | None = None
        self.interrupt = False
        self.interruptible = False
        self.jump_to: int | None = None
        self.stepping = False
        self.pace = False
        self.pace_wall0 = self.pace_sim0 = 0.0

    # -- what commands ask -------------------------------------------------------------------

    def request(self, action: tuple, interrupt: bool) -> None:
        """Queue a commanded flight action; the commanding ground station controls it."""
        failsafe = self.vehicle.failsafe
        failsafe.controller = failsafe.commander
        self.pending = action
        if interrupt and self.stepping:
            self.interrupt = True

    def override(self, action: tuple) -> None:
        """Abandon what is flown for ``action`` (a failsafe's, or the end of serving)."""
        self.pending = action
        self.interrupt = True

    def jump(self, seq: int) -> None:
        """Item ``seq`` became current: a mission being flown goes there."""
        if self.mode == MISSION:
            self.jump_to = seq
            self.interrupt = True

    def fly_pending(self) -> None:
        """Fly a take-off or mission start commanded on the ground (armed), until landed."""
        if self.pending is not None and not self.stepping:
            action, self.pending = self.pending, None
            if self.armed:  # (a disarm may have come right after the command)
                self._fly(action)

    # -- serving while flying ----------------------------------------------------------------

    def on_step(self, sim_time_s: float, state: QuadState) -> bool:
        """FlightSession.on_step: serve MAVLink at every control step (paced to the wall clock
        when asked); True interrupts the leg (a command changed the plan)."""
        vehicle = self.vehicle
        if self.pace:
            target = self.pace_wall0 + (sim_time_s - self.pace_sim0)
            while True:
                remaining = target - time.perf_counter()
                if remaining <= 0.0005:
                    break
                vehicle.service(min(remaining, 0.05))
            if remaining < -1.0:  # fell behind: do not race to catch up
                self._set_pace(True)
        else:
            vehicle.service(0.0)
        if vehicle.deadline is not None and time.perf_counter() >= vehicle.deadline or \
                vehicle.stop_requested:
            if self.pending is None and self.mode in (TAKEOFF, HOLD, MISSION):
                log.warning("sitl: time is up: returning to launch")
                self.override(("rtl",))
        return self.interrupt and self.interruptible

    def _set_pace(self, on: bool) -> None:
        self.pace = on
        self.pace_wall0 = time.perf_counter()
        self.pace_sim0 = self.vehicle.flight.session.time_s

    def _set_mode(self, mode: int, paced: bool, interruptible: bool) -> None:
        self.mode = mode
        self._set_pace(paced)
        self.interruptible = interruptible
        self.vehicle.streams.due_now(mavlink.MAVLINK_MSG_ID_HEARTBEAT)  # announce it now

    def _take_interrupt(self) -> bool:
        if self.interrupt:
            self.interrupt = False
            return True
        return False

    # -- the flight --------------------------------------------------------------------------

    def _fly(self, action: tuple) -> None:
        """From a take-off or mission start on the ground until landed again."""
        vehicle = self.vehicle
        self.stepping = True
        self.in_air = True
        vehicle.recorder.flown = None
        vehicle.failsafe.start_flight()
        wall_start = time.perf_counter()
        try:
            while action is not None:
                action = self._act(action)
        finally:
            self.stepping = False
            self.interrupt = False
            self._set_mode(STANDBY, False, False)
            self.in_air = False
            self.pending = None
            vehicle.last_wall = time.perf_counter()
        self.armed = False
        self.radio.statustext(mavlink.MAV_SEVERITY_INFO, "landed and disarmed")
        if vehicle.recorder.flown is not None:
            vehicle.recorder.write(time.perf_counter() - wall_start)
            if vehicle.recorder.more_sorties:
                vehicle.flight.swap_battery()
                self.radio.statustext(mavlink.MAV_SEVERITY_INFO,
                                      "battery swapped: ready for the next sortie")

    def _act(self, action: tuple) -> tuple | None:
        """Fly one action; the next one (None: landed)."""
        if action[0] == "takeoff":
            return self._takeoff(action[1])
        if action[0] == "mission":
            return self._mission(*action[1:])
        if action[0] == "hold":
            return self._hold()
        if action[0] == "land":
            self._land_here()
        else:
            self._return_to_launch()
        return None

    def _takeoff(self, altitude: float) -> tuple:
        self._set_mode(TAKEOFF, self.vehicle.realtime, True)
        flight = self.vehicle.flight
        here = flight.camera_position()
        top = np.array([here[0], here[1], max(altitude, flight.climb[2])])
        self.radio.statustext(mavlink.MAV_SEVERITY_INFO, f"taking off to {top[2]:.1f} m")
        flight.fly_path(np.array([here, top]), None, True,
                        self.vehicle.settings.capture_timeout_s)
        if self._take_interrupt() and self.pending is not None:
            action, self.pending = self.pending, None
            return action
        return ("hold",)

    def _hold(self) -> tuple:
        self._set_mode(HOLD, True, True)
        flight = self.vehicle.flight
        start = flight.session.time_s
        while True:
            if self.pending is not None:
                action, self.pending = self.pending, None
                self.interrupt = False
                return action
            if flight.session.time_s - start > HOLD_TIMEOUT_S:
                self.radio.statustext(mavlink.MAV_SEVERITY_WARNING, "hold timed out: returning")
                return ("rtl",)
            flight.hover()

    def _return_to_launch(self) -> None:
        self._set_mode(RTL, self.vehicle.realtime, False)
        self.radio.statustext(mavlink.MAV_SEVERITY_INFO, "returning to launch")
        self._fly_and_check(self.vehicle.flight.path_home(), None, False, None)

    def _land_here(self) -> None:
        """Land straight below the camera (the link-loss failsafe's "land")."""
        self._set_mode(LAND, self.vehicle.realtime, False)
        here = self.vehicle.flight.camera_position()
        self._fly_and_check(np.array([here, [here[0], here[1], LANDING_HEIGHT_M]]), None,
                            False, None, "landing leg")

    def _fly_and_check(self, path: np.ndarray, look: np.ndarray | None, hold: bool,
                       seq: int | None, what: str | None = None) -> bool:
        """Fly a leg (``what``, for the warnings: by default the leg to item ``seq``, or the
        return leg), after checking it against the obstacle map (warnings recorded)."""
        flight = self.vehicle.flight
        clearance = flight.clearance(path)
        if clearance < flight.margin:
            what = what or (f"leg to item {seq}" if seq is not None else "return leg")
            text = (f"{what} passes through the target" if clearance <= 0 else
                    f"{what} passes {clearance:.2f} m from the target (safety margin "
                    f"{flight.margin:.2f} m)")
            log.warning(text)
            self.radio.statustext(mavlink.MAV_SEVERITY_WARNING, text)
            self.vehicle.recorder.warn(seq, clearance, text)
        return flight.fly_path(path, look, hold, self.vehicle.settings.capture_timeout_s)

    # -- the mission -------------------------------------------------------------------------

    def _mission(self, start_seq: int, snapshot: tuple | None = None) -> tuple | None:
        """Fly the mission (``snapshot``: items, steps, notes of
        :meth:`MissionProtocol.snapshot`; None: the one being flown) from item ``start_seq``;
        the next action (a return to launch at its end, or what a command asked for), None
        once landed."""
        vehicle = self.vehicle
        recorder, protocol = vehicle.recorder, vehicle.protocol
        if recorder.flown is None or snapshot is not None:
            flown = recorder.begin(snapshot, start_seq)
            vehicle.flight.cover(np.array([s.position for s in flown.steps
                                           if s.kind != "speed"]).reshape(-1, 3))
            self.radio.statustext(mavlink.MAV_SEVERITY_INFO,
                                  f"mission: {len(flown.items)} items, "
                                  f"{len(flown.views)} captures")
        steps = recorder.flown.steps
        self._set_mode(MISSION, vehicle.realtime, True)
        protocol.mission_state = mavlink.MISSION_STATE_ACTIVE
        index = next((k for k, s in enumerate(steps) if s.seq >= start_seq), len(steps))
        while index < len(steps):
            step = steps[index]
            index += 1
            if step.seq != protocol.current_seq:
                protocol.current_seq = step.seq
                protocol.send_current()
            if step.kind == "speed":
                vehicle.flight.session.set_cruise_speed(step.value)
                continue
            if step.kind == "rtl":
                protocol.reached(step.seq)
                return ("rtl",)
            if step.kind == "land":
                return self._land_step(step, steps, index)
            if not self._go(step, steps, index):
                return self._after_interrupt(steps, index)
        protocol.mission_state = mavlink.MISSION_STATE_COMPLETE
        self.radio.statustext(mavlink.MAV_SEVERITY_INFO, "mission complete")
        return ("rtl",)

    def _land_step(self, step: Step, steps: list[Step], index: int) -> tuple | None:
        """A NAV_LAND: over its point, then down; None once landed (the mission is
        complete), or what a command that interrupted it asked for."""
        protocol = self.vehicle.protocol
        here = self.vehicle.flight.camera_position()
        ground = np.array([step.position[0], step.position[1], LANDING_HEIGHT_M])
        self._fly_and_check(np.array([here, [*ground[:2], here[2]], ground]), None,
                            False, step.seq)
        if self._take_interrupt():
            return self._after_interrupt(steps, index)
        protocol.reached(step.seq)
        protocol.mission_state = mavlink.MISSION_STATE_COMPLETE
        self.radio.statustext(mavlink.MAV_SEVERITY_INFO, "mission complete: landed")
        return None

    def _go(self, step: Step, steps: list[Step], index: int) -> bool:
        """Fly a take-off, goto or capture step (with its capture, or its hold); False when
        a command interrupted it."""
        vehicle = self.vehicle
        flight = vehicle.flight
        here = flight.camera_position()
        if step.kind == "takeoff":
            if here[2] >= step.position[2] - 0.05:
                vehicle.protocol.reached(step.seq)  # already up there
                return True
            target = np.array([here[0], here[1], max(step.position[2], LANDING_HEIGHT_M)])
            path = np.array([here, target])
            hold = False
        else:
            target = step.position
            path = self._path_from_stop(here, target)
            hold = step.kind == "capture" or step.value > 0 or self._next_is_capture(
                steps, index, target)
        if step.kind == "capture" and flight.stop is not None and \
                np.linalg.norm(flight.stop - target) < 1e-6 and \
                flight.settled_at(target, step.direction):
            ok = True  # already settled there, looking that way
        else:
            ok = self._fly_and_check(path, step.direction, hold, step.seq)
            if self._take_interrupt():
                return False
        if step.kind == "capture":
            vehicle.recorder.capture(step, ok)
            return True
        return self._hold_at(step)

    def _hold_at(self, step: Step) -> bool:
        """Hold a goto step's ``value`` seconds, then report it reached; False when a
        command interrupted the hold."""
        flight = self.vehicle.flight
        if step.value > 0:
            end = flight.session.time_s + step.value
            while flight.session.time_s < end:
                flight.hover()
                if self._take_interrupt():
                    return False
        self.vehicle.protocol.reached(step.seq)
        return True

    def _after_interrupt(self, steps: list[Step], index: int) -> tuple | None:
        """What to do after a command interrupted the mission: a jump, or the pending one."""
        if self.jump_to is not None:
            seq, self.jump_to = self.jump_to, None
            log.info("mission: jumping to item %d", seq)
            return ("mission", seq)
        action, self.pending = self.pending, None
        if action is not None and action[0] == "mission":  # already flying it
            return ("mission", steps[index - 1].seq)
        return action or ("rtl",)

    def _next_is_capture(self, steps: list[Step], index: int, target: np.ndarray) -> bool:
        for step in steps[index:]:
            if step.kind == "speed":
                continue
            return step.kind == "capture" and np.linalg.norm(step.position - target) < 1e-6
        return False

    def _path_from_stop(self, here: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The mission's straight segment to ``target`` from where the camera holds (from the
        ground: straight up to the target's height first, as after a take-off)."""
        flight = self.vehicle.flight
        if flight.stop is None:
            top = np.array([here[0], here[1], max(target[2], flight.climb[2])])
            return np.array([here, top, target])
        return np.array([here, target])
