"""The reconstruct stage's input: a flight folder (captures.json, images, masks), read and
checked. Only the telemetry poses are read (never the true ones)."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpsim.core.camera import camera_centre
from vpsim.core.errors import InputError
from vpsim.core.records import Capture, CapturesRecord

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FlightImage:
    """One capture of the flight: its name (relative to the image folder), files and the
    telemetry pose (cam_from_world R (3, 3), t (3,); position (3,))."""

    name: str
    image: Path
    mask: Path | None
    position: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray


@dataclass(frozen=True)
class Flight:
    """A flight folder as the reconstruction sees it."""

    path: Path  # captures.json
    image_dir: Path
    images: list[FlightImage]  # the ones present on disk
    missing: list[str]  # names listed in captures.json but not on disk
    n_listed: int
    camera: dict  # fx, fy, cx, cy (px, OpenCV convention), width, height
    distortion: dict | None  # k1, k2
    gnss_noise_m: float
    attitude_noise_deg: float  # inf when the flight does not record it


@dataclass(frozen=True)
class _Listed:
    """One capture as captures.json lists it (the files may be missing)."""

    image: Path
    mask: Path | None
    position: np.ndarray  # (3,) m
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)


def load_flight(flight_dir: Path) -> Flight:
    """Read and check a flight folder (or its captures.json); bad input raises InputError."""
    flight_dir = Path(flight_dir)
    path = flight_dir if flight_dir.name == "captures.json" else flight_dir / "captures.json"
    if not path.is_file():
        raise InputError("not a flight folder (no captures.json)", flight_dir)
    record = CapturesRecord.read(path)
    record.check_outputs(missing_ok=True)  # missing images are named below
    record.require("camera")
    try:
        camera, distortion = _camera(record)
        listed = [_listed(capture, path.parent) for capture in record.captures]
        gnss, attitude = _noise(record.settings or {})
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"captures.json lacks or mangles a field ({exc!r})", path) from exc
    if not listed:
        raise InputError("the flight has no captures (no images at all)", path)
    image_dir = Path(os.path.commonpath([str(e.image.parent) for e in listed]))
    images, missing = _present(listed, image_dir, path)
    return Flight(path, image_dir, images, missing, len(listed), camera, distortion, gnss,
                  attitude)


def _camera(record: CapturesRecord) -> tuple[dict, dict | None]:
    """The recorded intrinsics (fx, fy, cx, cy, width, height) and lens distortion (k1, k2)."""
    camera = {k: float(record.camera[k]) for k in ("fx", "fy", "cx", "cy")}
    camera["width"], camera["height"] = (int(record.camera["width"]),
                                         int(record.camera["height"]))
    distortion = record.distortion or None
    if distortion is not None:
        distortion = {"k1": float(distortion.get("k1", 0.0)),
                      "k2": float(distortion.get("k2", 0.0))}
    return camera, distortion


def _listed(capture: Capture, root: Path) -> _Listed:
    """A capture's files (relative to ``root``) and telemetry pose."""
    tel = capture.telemetry
    rotation = np.asarray(tel["cam_from_world"]["R"], float).reshape(3, 3)
    translation = np.asarray(tel["cam_from_world"]["t"], float).reshape(3)
    position = np.asarray(tel.get("position", camera_centre(rotation, translation)), float)
    mask = capture.mask
    return _Listed(root / capture.image, root / mask if mask else None, position.reshape(3),
                   rotation, translation)


def _noise(recorded: dict) -> tuple[float, float]:
    """The telemetry's position noise (m, the larger of horizontal and vertical) and attitude
    noise (deg, inf when not recorded), from the flight's recorded settings."""
    gnss = max(float(recorded.get(key, 0.0) or 0.0)
               for key in ("gnss_noise_m", "gnss_vertical_noise_m"))
    attitude = recorded.get("attitude_noise_deg")
    return gnss, float("inf") if attitude is None else float(attitude)


def _present(listed: list[_Listed], image_dir: Path,
             path: Path) -> tuple[list[FlightImage], list[str]]:
    """The listed images present on disk and the names of the missing ones (warned about);
    none present, or one listed twice, raises InputError."""
    images, missing = [], []
    for entry in listed:
        name = entry.image.relative_to(image_dir).as_posix()
        if not entry.image.is_file():
            missing.append(name)
            continue
        mask = entry.mask if entry.mask and entry.mask.is_file() else None
        images.append(FlightImage(name, entry.image, mask, entry.position, entry.rotation,
                                  entry.translation))
    if missing:
        log.warning("%d image(s) listed in %s are missing: %s", len(missing), path,
                    ", ".join(missing))
    if not images:
        raise InputError(f"none of the {len(listed)} listed images exists (no images at "
                         f"all)", path)
    names = [im.name for im in images]
    if len(set(names)) != len(names):
        raise InputError("captures.json lists an image twice", path)
    return images, missing
