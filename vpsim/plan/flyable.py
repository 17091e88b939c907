"""Flyable candidates: the planner keeps only viewpoints the flight can reach, in the airspace
the flight uses (:mod:`vpsim.scene.airspace`: the same clearance map, safety margin and
minimum height, and the open air the take-off point's climb reaches), so that ``vpsim fly``
neither skips nor fails to reach a planned viewpoint. The flight builds its own map over its
viewpoints' box (another voxel grid, as conservative), so in a passage within a voxel or two
of the node clearance the two could still disagree.

A candidate inside the safety margin or below the minimum height is *moved* when a short push
frees it: back along its viewing direction (away from what it looks at; for the offset
baseline that is outward along the patch normal) by the margin it lacks plus a tenth of the
margin, and up to the minimum height, each push at most one safety margin long; the moved
position is checked again (exactly: ``ObstacleMap.is_free``). The others, and every
candidate the take-off point's free space does not reach (``airspace.reachable``: a courtyard
under a roof, a pocket behind a gap narrower than twice the margin), are *dropped*, before the
visibility matrix and the cover.

A candidate looking up or down beyond what the gimbal holds (``PlanSettings.camera_pitch_deg``)
is *tilted* into that range, its heading kept (``plan.directions.tilt_limited``): the flight
could not settle on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from vpsim.core.settings import PlanSettings
from vpsim.plan.directions import tilt_limited
from vpsim.scene.airspace import ObstacleMap, airspace_box, reachable

PUSH_EXTRA = 0.1  # a push clears the margin by this share of it
PUSH_RULE = ("back along the viewing direction by the margin lacking plus a tenth of it, and "
             "up to the minimum height, at most one safety margin each; checked again")
REASONS = ("within_margin", "below_min_altitude", "unreachable")


def safety_margin(settings: PlanSettings) -> float:
    """The clearance (m) kept from the target: the settings', by default 0.8 x FOD min (what
    ``vpsim fly`` keeps)."""
    return (settings.safety_margin_m if settings.safety_margin_m is not None
            else 0.8 * settings.fod_min_m)


@dataclass
class FlightSpace:
    """The airspace a plan's candidates are checked in: its ``obstacle`` map and the camera's
    tilt range ``pitch_range_deg`` (lo, hi); ``moved`` and ``dropped`` count candidates by
    reason (``REASONS``), ``tilted`` those kept with their direction tilted into range,
    ``checked`` all of them."""

    obstacle: ObstacleMap
    pitch_range_deg: tuple[float, float] = (-90.0, 90.0)
    checked: int = 0
    tilted: int = 0
    moved: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS[:2], 0))
    dropped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS, 0))

    @classmethod
    def around(cls, target: trimesh.Trimesh, points: np.ndarray, settings: PlanSettings
               ) -> FlightSpace:
        """The airspace of a flight among ``points`` (K, 3) m: the map over their box (every
        candidate lies in it)."""
        margin = safety_margin(settings)
        box = airspace_box(target.bounds, points, margin)
        return cls(ObstacleMap(target, box, margin, settings.min_altitude_m),
                   settings.camera_pitch_deg)

    def keep(self, positions: np.ndarray, directions: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """The flyable candidates of ``positions`` (M, 3) m looking along ``directions``
        (M, 3): (M', 3) positions (moved where pushed) and their directions (tilted into the
        camera's range), in order."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        directions, tilted = tilt_limited(directions, self.pitch_range_deg)
        obstacle = self.obstacle
        push = ~obstacle.is_free(positions)
        low = positions[:, 2] < obstacle.min_altitude_m
        moved = positions.copy()
        moved[push] = self._pushed(positions[push], directions[push])
        free = ~push
        free[push] = obstacle.is_free(moved[push])
        ok = reachable(obstacle, moved)
        self.checked += len(positions)
        for reason, where in (("within_margin", ~low), ("below_min_altitude", low)):
            self.moved[reason] += int((push & ok & where).sum())
            self.dropped[reason] += int((~free & where).sum())
        self.dropped["unreachable"] += int((free & ~ok).sum())
        self.tilted += int((tilted & ok).sum())
        return moved[ok], directions[ok]

    def unflyable(self, positions: np.ndarray) -> dict[str, np.ndarray]:
        """The indices of ``positions`` (M, 3) m a flight would skip or not reach, by reason
        (``REASONS``); nothing is moved or dropped (a mission import only warns)."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        free = self.obstacle.is_free(positions)
        low = positions[:, 2] < self.obstacle.min_altitude_m
        ok = reachable(self.obstacle, positions)
        return {"within_margin": np.flatnonzero(~free & ~low),
                "below_min_altitude": np.flatnonzero(~free & low),
                "unreachable": np.flatnonzero(free & ~ok)}

    def _pushed(self, points: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """``points`` (K, 3) pushed by the rule of the module docstring (unchanged where the
        push would be longer than a safety margin, or the point is inside the target)."""
        obstacle = self.obstacle
        margin, floor = obstacle.safety_margin_m, obstacle.min_altitude_m
        clearance = obstacle.clearance(points, margin)
        back = np.where(clearance < margin, (1.0 + PUSH_EXTRA) * margin - clearance, 0.0)
        short = (clearance > 0) & (back <= margin) & (floor - points[:, 2] <= margin)
        out = points.copy()
        out[short] -= back[short, None] * directions[short]
        out[short, 2] = np.maximum(out[short, 2], floor)
        return out

    def record(self) -> dict:
        """plan.json's details.flyability: the limits, the voxel size and the counts."""
        return {"safety_margin_m": self.obstacle.safety_margin_m,
                "min_altitude_m": self.obstacle.min_altitude_m, "voxel_m": self.obstacle.pitch,
                "checked": self.checked, "moved": dict(self.moved),
                "dropped": dict(self.dropped), "push": PUSH_RULE,
                "camera_pitch_deg": list(self.pitch_range_deg), "tilted": self.tilted}

    def warnings(self) -> list[str]:
        """A warning when candidates were dropped as unreachable (part of the space around
        the target cannot be flown to)."""
        n = self.dropped["unreachable"]
        if not n:
            return []
        return [f"{n} of {self.checked} candidate viewpoints dropped: not reachable from the "
                f"take-off point (enclosed, or behind gaps narrower than the safety margin "
                f"of {self.obstacle.safety_margin_m:g} m)"]
