"""Where the sun is: its direction in the scene's world frame, from angles or from a place and a
time.

World frame: local ENU (x east, y north, z up), like every vpsim scene. Angles are in degrees;
the azimuth is clockwise from north (0 north, 90 east, 180 south, 270 west), the elevation is
above the horizon. :func:`sun_at` takes the apparent (refraction-corrected) position from
pvlib's solar position (``pvlib.solarposition.get_solarposition``, NREL's SPA), for a
latitude, longitude, UTC time and optional altitude; vpsim has no solar equations of its own.

A sun at or below the horizon lights nothing directly: :attr:`Sun.below_horizon` says so (and
a warning is logged when such a sun is made), and ``render.Light.from_sun`` then lights the
scene by the sky alone (ambient, no direct light, no shadows).
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector (3,) towards the sun, world frame (x east, y north, z up), from its azimuth
    (degrees clockwise from north) and elevation (degrees above the horizon)."""
    az, el = math.radians(float(azimuth_deg)), math.radians(float(elevation_deg))
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


@dataclass(frozen=True)
class Sun:
    """The sun seen from the scene: azimuth (degrees clockwise from north) and elevation
    (degrees above the horizon)."""

    azimuth_deg: float
    elevation_deg: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.azimuth_deg) and math.isfinite(self.elevation_deg)):
            raise ValueError(f"the sun's azimuth and elevation must be finite, not "
                             f"{self.azimuth_deg}, {self.elevation_deg}")
        if not -90.0 <= self.elevation_deg <= 90.0:
            raise ValueError(f"the sun's elevation must be within [-90, 90] deg, not "
                             f"{self.elevation_deg}")

    @property
    def direction(self) -> np.ndarray:
        """Unit vector (3,) towards the sun, world frame (ENU)."""
        return sun_direction(self.azimuth_deg, self.elevation_deg)

    @property
    def below_horizon(self) -> bool:
        """True when the sun is at or below the horizon: no direct light, no shadows."""
        return self.elevation_deg <= 0.0


def _checked(sun: Sun, where: str) -> Sun:
    if sun.below_horizon:
        log.warning("the sun is below the horizon (elevation %.2f deg%s): the scene is lit by "
                    "the sky alone (ambient light, no direct light, no shadows)",
                    sun.elevation_deg, where)
    return sun


def sun_from_angles(azimuth_deg: float, elevation_deg: float) -> Sun:
    """The sun at this azimuth (degrees clockwise from north) and elevation (degrees); warns
    when it is below the horizon."""
    return _checked(Sun(float(azimuth_deg) % 360.0, float(elevation_deg)), "")


def sun_at(latitude_deg: float, longitude_deg: float, when: dt.datetime,
           altitude_m: float = 0.0) -> Sun:
    """The sun seen from this place (WGS84 degrees, east positive; altitude in metres above
    sea level) at this time, by pvlib's solar position (apparent elevation: refraction
    included, at the standard pressure of the altitude and 12 deg C).

    ``when``: a UTC time; a naive datetime is taken as UTC, an aware one is converted. Warns
    when the sun is below the horizon.
    """
    import pandas as pd  # pvlib's dependency; both are slow to import, so only here
    import pvlib

    if not (-90.0 <= float(latitude_deg) <= 90.0):
        raise ValueError(f"latitude must be within [-90, 90] deg, not {latitude_deg}")
    if not math.isfinite(float(longitude_deg)):
        raise ValueError(f"longitude must be finite, not {longitude_deg}")
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.timezone.utc)
    times = pd.DatetimeIndex([pd.Timestamp(when).tz_convert("UTC")])
    position = pvlib.solarposition.get_solarposition(
        times, float(latitude_deg), float(longitude_deg), altitude=float(altitude_m))
    azimuth = float(position["azimuth"].iloc[0])
    elevation = float(position["apparent_elevation"].iloc[0])
    sun = Sun(azimuth % 360.0, elevation)
    log.debug("sun at %.5f, %.5f, %s UTC: azimuth %.3f deg, elevation %.3f deg", latitude_deg,
              longitude_deg, times[0].isoformat(), sun.azimuth_deg, sun.elevation_deg)
    return _checked(sun, f" at {times[0].isoformat()}")
