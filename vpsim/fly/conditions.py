"""A flight's photometric conditions (``ConditionsSettings``) as what the simulation uses: the
renderer's light (:class:`vpsim.fly.sim.render.Light`, the sun from angles or from a place and
a UTC time), the camera's effects (:class:`vpsim.fly.sim.sensor.CameraEffects`) and the image
file a capture is written as (PNG, or JPEG at a quality).

``Photometry.of(settings)`` resolves them once per flight; ``Photometry.develop`` turns a
rendered frame into the image the camera records, from its depth and the camera's true motion
during the exposure.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from vpsim.core.errors import InputError
from vpsim.core.settings import ConditionsSettings
from vpsim.fly.sim.sensor import CameraEffects, CameraMotion, apply_camera, jpeg_bytes
from vpsim.fly.sim.sun import sun_at, sun_from_angles

if TYPE_CHECKING:
    from vpsim.fly.sim.render import Light

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Photometry:
    """The ``light`` of the renders, the camera's ``effects``, the target's
    ``surface_contrast``, the image ``suffix`` (".png" or ".jpg") and JPEG ``quality``, and
    the resolved ``settings`` (for captures.json)."""

    light: Light
    effects: CameraEffects
    surface_contrast: float
    suffix: str
    quality: int
    settings: dict[str, Any]

    @classmethod
    def of(cls, conditions: ConditionsSettings) -> Photometry:
        """Resolve ``conditions`` (its preset and overrides); a bad time raises InputError."""
        from vpsim.fly.sim.render import Light  # (PyBullet: imported when a flight starts)

        v = conditions.resolved()
        light = Light(ambient=v["ambient"], diffuse=v["diffuse"], shadows=bool(v["shadows"]))
        sun = None
        if v["time_utc"] is not None:
            try:
                when = dt.datetime.fromisoformat(v["time_utc"])
            except ValueError as exc:
                raise InputError(f"conditions time_utc is not an ISO 8601 time: "
                                 f"{v['time_utc']!r}") from exc
            sun = sun_at(v["latitude_deg"], v["longitude_deg"], when)
        elif v["sun_azimuth_deg"] is not None:
            sun = sun_from_angles(v["sun_azimuth_deg"], v["sun_elevation_deg"])
        if sun is not None:
            light = Light.from_sun(sun, v["ambient"], v["diffuse"], bool(v["shadows"]))
            v["sun_azimuth_deg"], v["sun_elevation_deg"] = sun.azimuth_deg, sun.elevation_deg
        iso = float(v["iso"])
        effects = CameraEffects(exposure=v["exposure"], ev=float(v["ev"]),
                                shutter_s=float(v["shutter_s"]),
                                rolling_row_time_s=float(v["rolling_row_time_s"]),
                                vignetting=float(v["vignetting"]), noise=iso > 0,
                                iso=iso if iso > 0 else 100.0)
        jpeg = v["image_format"] == "jpeg"
        return cls(light, effects, float(v["surface_contrast"]), ".jpg" if jpeg else ".png",
                   int(v["jpeg_quality"]), v)

    def develop(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray,
                motion: CameraMotion, rng: np.random.Generator
                ) -> tuple[bytes, dict[str, float]]:
        """The image file's bytes of a rendered ``rgb`` (H, W, 3) uint8 with its ``depth``
        (H, W) m, the camera's ``K`` (3, 3) and its ``motion`` during the exposure; and what
        the camera did (gain, blur in px, clipped shares)."""
        image, info = apply_camera(rgb, depth, K, motion, self.effects, rng)
        if self.suffix == ".jpg":
            return jpeg_bytes(image, self.quality), info
        return png_bytes(image[:, :, ::-1]), info


def png_bytes(image: np.ndarray) -> bytes:
    """PNG file contents of an image (H, W) or (H, W, 3) uint8 in OpenCV's channel order."""
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()
