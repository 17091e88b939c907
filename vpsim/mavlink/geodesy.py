"""Home, the world frame as local ENU at home, and view directions as gimbal angles.

``Home`` is the WGS84 point of the world frame's origin (x = y = z = 0: the ground under the
target's centre), *not* the take-off spot (the take-off item says where that is; it lies on the
same ground, z = 0). Its ``alt_m`` is taken as given by the file (QGC's ``plannedHomePosition``
and WPL line 0 hold AMSL) and used as the ellipsoidal height of the topocentric origin: the
geoid undulation (|N| < 110 m) only rescales horizontal distances by N / R < 2e-5 (< 2 mm per
100 m). The world frame is the exact local ENU (topocentric) frame at home: ``+proj=cart`` then
``+proj=topocentric`` on the WGS84 ellipsoid (pyproj). Item altitudes are *relative to home*
(MAV_FRAME_GLOBAL_RELATIVE_ALT, frame 3, as QGC writes .plan files; frame 6 is its _INT twin,
and frames 0 / 5 (AMSL) are read as AMSL - home altitude): relative altitude = ellipsoidal
height - home height, which is the ENU z up to the curvature drop d^2 / 2R (0.8 mm at 100 m);
both directions use the exact topocentric coordinates, so a round trip is exact to well under
a millimetre.

Direction <-> angles: pitch = asin(d_z) (deg, negative down), yaw = atan2(d_east, d_north)
(deg, clockwise from north, [0, 360)); a vertical view gets yaw 0 (image up = north), as
``vpsim.fly.control.yaw_for_direction`` has it. Zero roll throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from vpsim.core.errors import InputError


@dataclass(frozen=True)
class Home:
    """The WGS84 point of the world frame's origin: latitude and longitude (degrees) and the
    altitude (m) the mission file gives (AMSL in QGC's plannedHomePosition and WPL line 0),
    used as the ellipsoidal height of the topocentric origin. Item altitudes are relative to
    it."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def check(self, source: str | Path | None = None) -> Home:
        """This home, or InputError (naming ``source``) when it is not finite or off the
        globe (|lat| > 90, |lon| > 180)."""
        try:
            finite = all(math.isfinite(float(v)) for v in (self.lat_deg, self.lon_deg,
                                                            self.alt_m))
        except (TypeError, ValueError):
            finite = False
        if not finite:
            raise InputError(f"home {self.text()} is not three finite numbers", source)
        if abs(self.lat_deg) > 90.0 or abs(self.lon_deg) > 180.0:
            raise InputError(f"home {self.text()} is off the globe (latitude within +-90, "
                             f"longitude within +-180 degrees)", source)
        if abs(self.alt_m) > 100_000.0:
            raise InputError(f"home altitude {self.alt_m} m is not a place to fly from", source)
        return self

    def text(self) -> str:
        return f"{self.lat_deg!r},{self.lon_deg!r},{self.alt_m!r}"


def parse_home(text: str, source: str | Path | None = None) -> Home:
    """``"LAT,LON,ALT"`` (degrees, degrees, metres) -> Home; bad text or a point off the globe
    raises InputError (naming ``source`` when given)."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        if len(parts) != 3:
            raise ValueError
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise InputError(f"home must be LAT,LON,ALT (degrees, degrees, metres), not {text!r}",
                         source) from None
    return Home(lat, lon, alt).check(source)


@lru_cache(maxsize=32)
def _transformer(home: Home):
    """The pyproj pipeline geodetic (lon, lat deg, h m) -> topocentric ENU (m) at ``home``."""
    from pyproj import Transformer

    home.check()
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        "+step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={home.lat_deg!r} "
        f"+lon_0={home.lon_deg!r} +h_0={home.alt_m!r}")


def enu_to_geodetic(enu: np.ndarray, home: Home) -> np.ndarray:
    """World-frame points (N, 3) or (3,) (ENU metres, origin at ``home``) -> (N, 3) or (3,)
    [lat_deg, lon_deg, alt_m], alt_m relative to home (ellipsoidal height - home's); exact."""
    enu = np.asarray(enu, dtype=np.float64)
    points = enu.reshape(-1, 3)
    lon, lat, h = _transformer(home).transform(points[:, 0], points[:, 1], points[:, 2],
                                               direction="INVERSE")
    out = np.column_stack([lat, lon, np.asarray(h) - home.alt_m])
    return out.reshape(enu.shape)


def geodetic_to_enu(lla: np.ndarray, home: Home) -> np.ndarray:
    """[lat_deg, lon_deg, alt_m relative to home] (N, 3) or (3,) -> world-frame ENU metres
    of the same shape; the exact inverse of :func:`enu_to_geodetic`."""
    lla = np.asarray(lla, dtype=np.float64)
    points = lla.reshape(-1, 3)
    e, n, u = _transformer(home).transform(points[:, 1], points[:, 0],
                                           points[:, 2] + home.alt_m)
    return np.column_stack([e, n, u]).reshape(lla.shape)


def direction_to_pitch_yaw(direction: np.ndarray) -> tuple[float, float]:
    """Unit direction (3,) ENU -> (pitch deg, negative down; yaw deg clockwise from north in
    [0, 360)); a vertical direction gets yaw 0 (``control.yaw_for_direction``'s +Y)."""
    from vpsim.fly.control import yaw_for_direction

    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, float(d[2])))))
    yaw = (90.0 - math.degrees(yaw_for_direction(d))) % 360.0
    return pitch, yaw


def pitch_yaw_to_direction(pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """(pitch deg, yaw deg from north, clockwise) -> unit direction (3,) ENU."""
    p, y = math.radians(pitch_deg), math.radians(yaw_deg)
    return np.array([math.cos(p) * math.sin(y), math.cos(p) * math.cos(y), math.sin(p)])
