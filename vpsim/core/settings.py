"""Settings of every stage, and the scene file (TOML) and run config (JSON) that carry them.

A scene file looks like::

    [scene]
    mesh = "statue.ply"        # relative to the scene file
    up = "z"                   # up axis of the mesh file: x, y or z
    height = 1.68              # rescale so the target is this tall (m); or: scale = 0.001
    patches = 2500

    [camera]
    focal_35mm = 30.0          # or fx, fy, cx, cy (pixels)
    pixels = [3000, 2000]

    [plan]
    method = "sampling"
    gamma = 2
    fod = [0.5, 5.0]
    max_incidence_deg = 80.0
    min_altitude_m = 0.0
    gsd_mm = 2.0               # desired GSD (mm/px): caps FOD max at GSD x focal px

    [fly]                      # any FlySettings field
    wind_mps = 2.0

    [reconstruct]              # any ReconSettings field
    dense = "cpu"

    [evaluate]                 # any EvalSettings field
    tau_m = 0.01

    [variants."5m-70deg"]      # named overrides of [plan]/[camera] (e.g. the paper's tables)
    max_incidence_deg = 70.0

Unknown tables and keys are errors naming the key and the file. ``vpsim run`` writes the resolved
settings of all stages as config.json (`RunConfig.to_json`), which `load_run_config` reads back.

Angles are degrees in files; the dataclasses below hold what the file says (degrees), and the code
converts to radians where it computes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from vpsim.core.errors import InputError

UP_AXES = ("x", "y", "z")
MATERIAL_NAMES = ("noise", "stone", "concrete", "painted")  # vpsim.scene.materials.MATERIALS
METHODS = ("sampling", "offset", "sphere")
CONFIG_SCHEMA = "vpsim.config/1"
STAGE_SECTIONS = ("scene", "camera", "plan", "fly", "reconstruct", "evaluate")  # config tables
CONDITIONS_SECTION = "conditions"  # a table of its own, FlySettings.conditions inside


@dataclass(frozen=True)
class SceneSettings:
    """How a mesh file becomes the world-frame target and its patches."""

    up: str = "z"
    scale: float | None = None  # source units -> metres
    height: float | None = None  # or: rescale so the target is this tall (m)
    patches: int = 2500
    texture_seed: int = 0
    texture_size: int = 2048  # pixels per side of a generated texture atlas
    keep_position: bool = False  # True: keep the file's coordinates (after units/up) as they are
    # the procedural surface of a mesh without its own texture (vpsim.scene.materials):
    # "noise" (rich, many-coloured), "stone", "concrete" or "painted" (least contrast), its
    # contrast and feature-size multipliers
    texture_material: str = "noise"
    texture_contrast: float = 1.0
    texture_feature_scale: float = 1.0

    def validate(self, source: Path | None = None) -> None:
        if self.up not in UP_AXES:
            raise InputError(f"up axis must be one of x, y, z, not {self.up!r}", source)
        if self.scale is not None and self.height is not None:
            raise InputError("give either a scale or a height, not both", source)
        if self.scale is not None and not (self.scale > 0 and _finite(self.scale)):
            raise InputError(f"scale must be a positive number, not {self.scale}", source)
        if self.height is not None and not (self.height > 0 and _finite(self.height)):
            raise InputError(f"height must be a positive number of metres, not {self.height}",
                             source)
        if self.patches < 4:
            raise InputError(f"the patch count must be at least 4, not {self.patches}", source)
        if not 64 <= self.texture_size <= 16384:
            raise InputError(f"texture size must be within [64, 16384], not {self.texture_size}",
                             source)
        if self.texture_material not in MATERIAL_NAMES:
            raise InputError(f"texture_material must be one of {', '.join(MATERIAL_NAMES)}, "
                             f"not {self.texture_material!r}", source)
        if not (_finite(self.texture_contrast) and self.texture_contrast >= 0):
            raise InputError(f"texture_contrast must be a non-negative number, not "
                             f"{self.texture_contrast}", source)
        if not (_finite(self.texture_feature_scale) and self.texture_feature_scale > 0):
            raise InputError(f"texture_feature_scale must be a positive number, not "
                             f"{self.texture_feature_scale}", source)


@dataclass(frozen=True)
class CameraSettings:
    """Pinhole camera: a 35 mm-equivalent focal length, or explicit fx, fy, cx, cy (pixels)."""

    width: int = 3000
    height: int = 2000
    focal_35mm: float | None = 30.0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None

    def validate(self, source: Path | None = None) -> None:
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"pixels must be positive, not {self.width}x{self.height}", source)
        explicit = [self.fx, self.fy]
        if any(v is not None for v in explicit):
            if any(v is None for v in explicit):
                raise InputError("give both fx and fy", source)
            if not (self.fx > 0 and self.fy > 0 and _finite(self.fx) and _finite(self.fy)):
                raise InputError(f"focal length must be positive, not fx={self.fx} fy={self.fy}",
                                 source)
        elif self.focal_35mm is None or not (self.focal_35mm > 0 and _finite(self.focal_35mm)):
            raise InputError(f"focal length must be positive, not {self.focal_35mm} mm", source)


@dataclass(frozen=True)
class PlanSettings:
    """The planner's constraints and effort (Section III; Tables I, II, V)."""

    method: str = "sampling"
    gamma: int = 2
    seed: int = 0
    fod_min_m: float = 0.5
    fod_max_m: float = 5.0
    max_incidence_deg: float = 80.0
    gsd_mm: float | None = None  # desired GSD (mm/px): FOD max becomes
    #                                min(FOD max, GSD x focal px) (vpsim.plan.gsd)
    min_altitude_m: float = 0.3  # the lowest a camera drone holds its camera (Phantom-class)
    safety_margin_m: float | None = None  # clearance a flight keeps from the target; None:
    #                                       0.8 x FOD min (candidates closer are moved/dropped)
    # the camera's tilt from the horizontal (deg, up positive) the gimbal can hold: a
    # Phantom-class gimbal pitches -90..+30 deg against the body; the upper end kept 5 deg
    # inside, for the body leaning into the wind (candidates beyond are tilted into range)
    camera_pitch_deg: tuple[float, float] = (-90.0, 25.0)
    iterations: int = 3
    candidates_per_iteration: int = 1500
    direction_noise: float = 0.1  # std dev of the Gaussian added to the unit direction (Eq. 4)
    attraction_radius_m: float | None = None  # d_max of Eq. 3; None: fod_max_m
    undercovered_below: int | None = None  # later iterations attract patches seen < this
    #                                          by the candidates so far; None: 2 gamma
    later_positions: str = "cones"  # iterations > 1 sample in the attracting patches' view
    #                                 cones ("cones") or anywhere they may be seen ("space")
    voxel_m: float | None = None  # sampling-space voxel size; None: automatic
    offset_distance_m: float | None = None  # offset baseline; None: middle of the FOD
    sphere_radius_m: float | None = None  # view-sphere baseline; None: automatic
    sphere_count: int | None = None  # view-sphere baseline; None: same as patches
    # -- the set multi-cover (vpsim.plan.cover) --
    solver: str = "greedy"  # "greedy" (Algorithm 3) or "ilp" (exact, HiGHS) at the final
    #                         selection; the iterations' covers are always greedy
    improve: bool = True  # local search after the greedy: drop redundant views, swaps
    improve_rounds: int = 100  # destroy-and-repair rounds of the local search
    improve_time_limit_s: float = 60.0  # safety cap (a cap that bites breaks determinism)
    ilp_time_limit_s: float = 60.0  # the whole ILP step, LP relaxations included
    ilp_pool_size: int | None = None  # with the triangulation rule: candidates in the ILP;
    #                                   None: as many as keep the model small (see cover.py)
    # Triangulation angle (gamma >= 2): a view counts for a patch only when another selected
    # view sees it along a ray (patch centroid -> camera) at an angle within [lo, hi] degrees
    # of its own. 5 deg: depth error grows like 1 / sin(angle), ~11x the lateral error at
    # 5 deg (COLMAP drops points under 1.5 deg and wants 16 deg to initialise); 40 deg: SIFT
    # matching falls apart beyond ~40 deg of viewpoint change (Mikolajczyk et al. 2005,
    # Morel & Yu 2009: repeatability and matching score collapse at 50-60 deg), so wider
    # pairs give no matches to triangulate from. None: off (the paper's plain count).
    triangulation_angle_deg: tuple[float, float] | None = (5.0, 40.0)
    # View graph (gamma >= 2): selected views sharing >= k patches at a usable angle are
    # joined; views are added until the graph is connected. 10: COLMAP verifies an image
    # pair with >= 15 inlier matches; at the default resolution (4096 SIFT features per image
    # over the ~400-600 patches a view sees) a patch holds ~7 features per view, about half
    # of which match and survive verification within 40 deg, so ~5 shared patches reach 15
    # inliers; 10 leaves a factor of 2 for texture-poor patches. None: no view graph.
    view_graph_min_shared: int | None = 10

    def __post_init__(self) -> None:
        # TOML and JSON give lists (and TOML has no null: false switches these off)
        angle = self.triangulation_angle_deg
        if angle is False:
            object.__setattr__(self, "triangulation_angle_deg", None)
        elif isinstance(angle, list):
            object.__setattr__(self, "triangulation_angle_deg", tuple(angle))
        if self.view_graph_min_shared is False:
            object.__setattr__(self, "view_graph_min_shared", None)
        if isinstance(self.camera_pitch_deg, list):
            object.__setattr__(self, "camera_pitch_deg", tuple(self.camera_pitch_deg))

    def validate(self, source: Path | None = None) -> None:
        if self.method not in METHODS:
            raise InputError(f"method must be one of {', '.join(METHODS)}, not {self.method!r}",
                             source)
        if self.gamma < 1:
            raise InputError(f"coverage frequency gamma must be at least 1, not {self.gamma}",
                             source)
        if not (_finite(self.fod_min_m) and _finite(self.fod_max_m)) or self.fod_min_m < 0:
            raise InputError(f"FOD must be finite and non-negative, not "
                             f"({self.fod_min_m}, {self.fod_max_m})", source)
        if self.fod_min_m >= self.fod_max_m:
            raise InputError(f"FOD min ({self.fod_min_m} m) must be less than FOD max "
                             f"({self.fod_max_m} m)", source)
        if self.gsd_mm is not None and not (_finite(self.gsd_mm) and self.gsd_mm > 0):
            raise InputError(f"GSD must be a positive number of mm per pixel, not "
                             f"{self.gsd_mm}", source)
        if self.safety_margin_m is not None and not (_finite(self.safety_margin_m)
                                                     and self.safety_margin_m >= 0):
            raise InputError(f"safety margin must be a non-negative number of metres, not "
                             f"{self.safety_margin_m}", source)
        if not (0 < self.max_incidence_deg <= 90):
            raise InputError(f"viewing angle must be in (0, 90] degrees, not "
                             f"{self.max_incidence_deg}", source)
        if self.iterations < 1:
            raise InputError(f"iterations must be at least 1, not {self.iterations}", source)
        if self.candidates_per_iteration < 1:
            raise InputError("candidates per iteration must be at least 1", source)
        if self.later_positions not in ("cones", "space"):
            raise InputError(f"later_positions must be 'cones' or 'space', not "
                             f"{self.later_positions!r}", source)
        if self.direction_noise < 0:
            raise InputError("direction noise must be non-negative", source)
        self._validate_camera(source)
        self._validate_cover(source)

    def _validate_camera(self, source: Path | None) -> None:
        pitch = self.camera_pitch_deg
        if not (isinstance(pitch, tuple) and len(pitch) == 2
                and all(isinstance(a, (int, float)) and _finite(a) for a in pitch)
                and -90 <= pitch[0] < pitch[1] <= 90):
            raise InputError(f"camera pitch range must be LO,HI degrees with -90 <= LO < HI "
                             f"<= 90, not {pitch!r}", source)

    def _validate_cover(self, source: Path | None) -> None:
        if self.solver not in ("greedy", "ilp"):
            raise InputError(f"solver must be greedy or ilp, not {self.solver!r}", source)
        for name in ("improve_time_limit_s", "ilp_time_limit_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and _finite(value) and value > 0):
                raise InputError(f"{name} must be a positive number of seconds, not {value}",
                                 source)
        if not isinstance(self.improve_rounds, int) or self.improve_rounds < 0:
            raise InputError(f"improve_rounds must be a non-negative integer, not "
                             f"{self.improve_rounds}", source)
        if self.ilp_pool_size is not None and not (isinstance(self.ilp_pool_size, int)
                                                   and self.ilp_pool_size >= 1):
            raise InputError(f"ilp_pool_size must be a positive integer, not "
                             f"{self.ilp_pool_size}", source)
        angle = self.triangulation_angle_deg
        if angle is not None:
            if not (isinstance(angle, tuple) and len(angle) == 2
                    and all(isinstance(a, (int, float)) and _finite(a) for a in angle)):
                raise InputError(f"triangulation angle must be MIN,MAX in degrees, not "
                                 f"{angle!r}", source)
            if not 0 <= angle[0] < angle[1] <= 180:
                raise InputError(f"triangulation angle must satisfy 0 <= MIN < MAX <= 180 "
                                 f"degrees, not {angle[0]:g},{angle[1]:g}", source)
        k = self.view_graph_min_shared
        if k is not None and not (isinstance(k, int) and not isinstance(k, bool) and k >= 1):
            raise InputError(f"view graph k (shared patches) must be a positive integer, not "
                             f"{k!r}", source)


#: The photometric presets (``ConditionsSettings.preset``): each sets every condition (a sun
#: azimuth and elevation of None: the renderer's fixed light direction, 142 deg, 55 deg up).
#: ``ideal`` is the rendering of before (fixed light, no shadows, no camera effects, PNG);
#: ``overcast`` (the default) soft diffuse light, mild noise, 1/500 s, JPEG 92; ``sunny`` a
#: high sun with cast shadows, auto exposure; ``harsh`` a low sun, hard shadows, a
#: low-contrast surface, 1/100 s with a rolling shutter, ISO 800, JPEG 85.
CONDITION_PRESETS: dict[str, dict[str, Any]] = {
    "ideal": {"sun_azimuth_deg": None, "sun_elevation_deg": None, "ambient": 0.6,
              "diffuse": 0.4, "shadows": False, "surface_contrast": 1.0, "exposure": "fixed",
              "ev": 0.0, "shutter_s": 0.0, "rolling_row_time_s": 0.0, "iso": 0.0,
              "vignetting": 0.0, "image_format": "png", "jpeg_quality": 95},
    "overcast": {"sun_azimuth_deg": None, "sun_elevation_deg": None, "ambient": 0.8,
                 "diffuse": 0.2, "shadows": False, "surface_contrast": 1.0,
                 "exposure": "auto", "ev": 0.0, "shutter_s": 1 / 500, "rolling_row_time_s": 0.0,
                 "iso": 200.0, "vignetting": 0.2, "image_format": "jpeg", "jpeg_quality": 92},
    "sunny": {"sun_azimuth_deg": 160.0, "sun_elevation_deg": 50.0, "ambient": 0.35,
              "diffuse": 0.65, "shadows": True, "surface_contrast": 1.0, "exposure": "auto",
              "ev": 0.0, "shutter_s": 1 / 1000, "rolling_row_time_s": 0.0, "iso": 100.0,
              "vignetting": 0.2, "image_format": "jpeg", "jpeg_quality": 92},
    "harsh": {"sun_azimuth_deg": 250.0, "sun_elevation_deg": 12.0, "ambient": 0.2,
              "diffuse": 0.8, "shadows": True, "surface_contrast": 0.35, "exposure": "auto",
              "ev": 0.0, "shutter_s": 1 / 100, "rolling_row_time_s": 30e-6, "iso": 800.0,
              "vignetting": 0.4, "image_format": "jpeg", "jpeg_quality": 85},
}
EXPOSURES = ("fixed", "auto")
IMAGE_FORMATS = ("png", "jpeg")
CAPTURE_MODES = ("stop", "fly-through")


@dataclass(frozen=True)
class ConditionsSettings:
    """The light, the surface and the camera a flight's images are taken in (the
    ``[conditions]`` table): a ``preset`` (CONDITION_PRESETS) and any of its settings
    overridden (None: the preset's). The sun from azimuth (deg clockwise from north) and
    elevation (deg), or, when ``time_utc`` (ISO 8601) is given, from ``latitude_deg``,
    ``longitude_deg`` and that time; ``ambient`` and ``diffuse`` light shares; cast
    ``shadows``; ``surface_contrast`` multiplies the target texture's luminance contrast;
    ``exposure`` "fixed" (at ``ev``) or "auto" (metering the frame, then ``ev``);
    ``shutter_s`` (0: no motion blur); ``rolling_row_time_s`` (0: global shutter); ``iso``
    (0: no sensor noise); ``vignetting`` (0..1); ``image_format`` "png" or "jpeg" at
    ``jpeg_quality`` (1..100; masks stay lossless); ``capture_mode`` "stop" (settle at each
    viewpoint) or "fly-through" (shoot while passing it at the cruise speed)."""

    preset: str = "overcast"
    sun_azimuth_deg: float | None = None
    sun_elevation_deg: float | None = None
    latitude_deg: float | None = None
    longitude_deg: float | None = None
    time_utc: str | None = None
    ambient: float | None = None
    diffuse: float | None = None
    shadows: bool | None = None
    surface_contrast: float | None = None
    exposure: str | None = None
    ev: float | None = None
    shutter_s: float | None = None
    rolling_row_time_s: float | None = None
    iso: float | None = None
    vignetting: float | None = None
    image_format: str | None = None
    jpeg_quality: int | None = None
    capture_mode: str = "stop"

    def resolved(self) -> dict[str, Any]:
        """Every setting: the preset's, overridden by those given."""
        values = dataclasses.asdict(self)
        for key, value in CONDITION_PRESETS[self.preset].items():
            if values[key] is None:
                values[key] = value
        return values

    def validate(self, source: Path | None = None) -> None:
        if self.preset not in CONDITION_PRESETS:
            raise InputError(f"conditions preset must be one of "
                             f"{', '.join(CONDITION_PRESETS)}, not {self.preset!r}", source)
        v = self.resolved()
        choices = {"exposure": EXPOSURES, "image_format": IMAGE_FORMATS,
                   "capture_mode": CAPTURE_MODES}
        for name, allowed in choices.items():
            if v[name] not in allowed:
                raise InputError(f"conditions {name} must be one of {', '.join(allowed)}, "
                                 f"not {v[name]!r}", source)
        for name in ("shutter_s", "rolling_row_time_s", "iso", "ambient", "diffuse",
                     "surface_contrast", "vignetting"):
            if not (isinstance(v[name], (int, float)) and _finite(v[name]) and v[name] >= 0):
                raise InputError(f"conditions {name} must be a non-negative number, not "
                                 f"{v[name]!r}", source)
        if v["vignetting"] > 1:
            raise InputError(f"conditions vignetting must be in [0, 1], not {v['vignetting']}",
                             source)
        quality = v["jpeg_quality"]
        if not (isinstance(quality, int) and not isinstance(quality, bool)
                and 1 <= quality <= 100):
            raise InputError(f"conditions jpeg_quality must be a whole number in 1..100, not "
                             f"{quality!r}", source)
        if not (isinstance(v["ev"], (int, float)) and _finite(v["ev"])):
            raise InputError(f"conditions ev must be a number, not {v['ev']!r}", source)
        elevation = v["sun_elevation_deg"]
        if elevation is not None and not (isinstance(elevation, (int, float))
                                          and -90 <= elevation <= 90):
            raise InputError(f"conditions sun_elevation_deg must be in [-90, 90], not "
                             f"{elevation!r}", source)
        if (v["sun_azimuth_deg"] is None) != (elevation is None):
            raise InputError("conditions: give sun_azimuth_deg and sun_elevation_deg together",
                             source)
        if v["time_utc"] is not None and (v["latitude_deg"] is None
                                          or v["longitude_deg"] is None):
            raise InputError("conditions time_utc needs latitude_deg and longitude_deg", source)


@dataclass(frozen=True)
class FlySettings:
    """How the simulated drone flies a plan and captures its images (`vpsim fly`)."""

    seed: int = 0
    image_scale: float = 1.0 / 3.0  # rendered size = plan pixels x scale (K scaled alike)
    wind_mps: float = 2.0  # mean wind speed (m/s), horizontal, at the reference height
    wind_reference_height_m: float = 10.0  # the height wind_mps is at (standard anemometer)
    wind_shear_exponent: float = 0.14  # power-law profile u ~ z^alpha (open terrain; 0:
    #                                     the same wind at every height); see vpsim.fly.wind
    wind_direction_deg: float = 45.0  # direction the wind blows towards, from +X, counter-cw
    gust_mps: float = 0.5  # std dev of the gusts (m/s), first-order filtered noise
    gust_time_s: float = 2.0  # correlation time of the gusts
    # std dev of the telemetry position, per horizontal axis and vertically: an RTK camera
    # drone (DJI Phantom 4 RTK spec: 1 cm + 1 ppm horizontal, 1.5 cm + 1 ppm vertical)
    gnss_noise_m: float = 0.01
    gnss_vertical_noise_m: float = 0.015
    attitude_noise_deg: float = 0.1  # std dev of the telemetry camera attitude per axis
    distortion_k1: float = 0.0  # OpenCV radial distortion applied to the images
    distortion_k2: float = 0.0
    safety_margin_m: float | None = None  # clearance from the target; None: 0.8 x FOD min
    cruise_speed_mps: float = 3.0
    # capture when the camera is within max(settle_position_m, the error that shifts the
    # image of the target by settle_pixels of the plan's camera at the target's distance) of
    # the viewpoint, and slower than settle_velocity_mps times the same factor (see
    # vpsim.fly.session.settle_tolerance) ...
    settle_position_m: float = 0.03
    settle_pixels: float = 15.0  # 15 px x 5 m / 2500 px = 3 cm: the statue keeps 3 cm
    settle_velocity_mps: float = 0.05
    settle_gimbal_deg: float = 0.2  # ... and the gimbal within this of its target
    capture_timeout_s: float = 30.0  # per viewpoint: give up and record a missed capture
    # one battery's flight time (min; DJI Phantom 4: about 28 min), None: no limit; the route
    # is split into sorties that each fit it less the reserve, with a battery swap between
    endurance_min: float | None = 28.0
    battery_reserve: float = 0.2  # the share of the endurance kept in reserve
    battery_swap_s: float = 120.0  # on the ground between sorties: landing, swap, checks
    physics_hz: int = 240
    control_hz: int = 48
    conditions: ConditionsSettings = field(default_factory=ConditionsSettings)

    @property
    def battery_budget_s(self) -> float | None:
        """The flight time (s) a sortie may take: the endurance less the reserve."""
        if self.endurance_min is None:
            return None
        return 60.0 * self.endurance_min * (1.0 - self.battery_reserve)

    def validate(self, source: Path | None = None) -> None:
        if not 0 < self.image_scale <= 4:
            raise InputError(f"image scale must be in (0, 4], not {self.image_scale}", source)
        for name in ("wind_mps", "gust_mps", "gnss_noise_m", "gnss_vertical_noise_m",
                     "attitude_noise_deg", "wind_shear_exponent", "settle_pixels"):
            value = getattr(self, name)
            if not (_finite(value) and value >= 0):
                raise InputError(f"{name} must be a non-negative number, not {value}", source)
        if not (_finite(self.wind_reference_height_m) and self.wind_reference_height_m > 0):
            raise InputError(f"wind_reference_height_m must be a positive number of metres, "
                             f"not {self.wind_reference_height_m}", source)
        if self.gust_time_s <= 0 or self.cruise_speed_mps <= 0 or self.capture_timeout_s <= 0:
            raise InputError("gust time, cruise speed and capture timeout must be positive",
                             source)
        if self.endurance_min is not None and not (_finite(self.endurance_min)
                                                   and self.endurance_min > 0):
            raise InputError(f"endurance_min must be a positive number of minutes, not "
                             f"{self.endurance_min}", source)
        if not (_finite(self.battery_reserve) and 0 <= self.battery_reserve < 1):
            raise InputError(f"battery_reserve must be a share in [0, 1), not "
                             f"{self.battery_reserve}", source)
        if not (_finite(self.battery_swap_s) and self.battery_swap_s >= 0):
            raise InputError(f"battery_swap_s must be a non-negative number of seconds, not "
                             f"{self.battery_swap_s}", source)
        self.conditions.validate(source)
        if self.physics_hz < 240 or self.control_hz < 48 or self.physics_hz % self.control_hz:
            raise InputError("physics must run at >= 240 Hz and control at >= 48 Hz, physics "
                             "a multiple of control", source)


@dataclass(frozen=True)
class ReconSettings:
    """How `vpsim reconstruct` rebuilds the target from a flight folder."""

    mode: str = "sfm"  # "sfm": incremental SfM; "known-poses": triangulate telemetry poses
    dense: str = "auto"  # "auto" (CUDA if available, else CPU), "cpu", "cuda", "off"
    matching: str = "auto"  # "auto" (up to exhaustive_max images "overlap" where the target
    #                         is known, else "exhaustive"; beyond, "spatial"), "overlap" (the
    #                         pairs that can overlap, vpsim.recon.overlap), "exhaustive",
    #                         "spatial" (pairs from telemetry positions)
    exhaustive_max: int = 60
    max_features: int = 4096  # SIFT features per image (matching grows with their square)
    sift_upsampling: bool = True  # SIFT from an image upsampled 2x first (COLMAP's default)
    min_registered: int = 3  # fewer registered images is a failure
    dense_max_image_size: int = 1000  # CPU MVS works on images at most this wide
    stereo_lr_check: bool = False  # CPU MVS: each pair matched both ways, kept where they agree
    use_masks: bool = True  # dense stereo only where the flight's masks say the target is
    seed: int = 0

    def validate(self, source: Path | None = None) -> None:
        choices = {"mode": ("sfm", "known-poses"), "dense": ("auto", "cpu", "cuda", "off"),
                   "matching": ("auto", "overlap", "exhaustive", "spatial")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise InputError(f"{name} must be one of {', '.join(allowed)}, not "
                                 f"{getattr(self, name)!r}", source)
        if self.exhaustive_max < 2 or self.max_features < 100 or self.min_registered < 2:
            raise InputError("exhaustive_max >= 2, max_features >= 100, min_registered >= 2",
                             source)


@dataclass(frozen=True)
class EvalSettings:
    """How `vpsim evaluate` scores a reconstruction."""

    tau_m: float | None = None  # distance threshold; None: 0.5 % of the bounding diagonal
    samples: int = 200_000  # area-uniform samples of the ground-truth surface
    seed: int = 0

    def validate(self, source: Path | None = None) -> None:
        if self.tau_m is not None and not (_finite(self.tau_m) and self.tau_m > 0):
            raise InputError(f"tau must be a positive number of metres, not {self.tau_m}",
                             source)
        if self.samples < 1000:
            raise InputError(f"samples must be at least 1000, not {self.samples}", source)


@dataclass(frozen=True)
class SceneFile:
    """A parsed scene file (or run config): the mesh it names and every stage's settings."""

    path: Path
    mesh: Path
    name: str
    scene: SceneSettings
    camera: CameraSettings
    plan: PlanSettings
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    fly: FlySettings = field(default_factory=FlySettings)
    reconstruct: ReconSettings = field(default_factory=ReconSettings)
    evaluate: EvalSettings = field(default_factory=EvalSettings)
    description: str = ""  # the scene file's one-line description (``vpsim scenes``)

    def to_json(self, relative_to: Path) -> dict[str, Any]:
        """The resolved settings of every stage (config.json); the mesh path is relative to
        the folder ``relative_to`` (where the file goes)."""
        mesh = Path(os.path.relpath(self.mesh.resolve(), Path(relative_to).resolve()))
        tables = {section: dataclasses.asdict(getattr(self, section))
                  for section in STAGE_SECTIONS}
        tables[CONDITIONS_SECTION] = tables["fly"].pop("conditions")
        return {"schema": CONFIG_SCHEMA, "name": self.name, "mesh": mesh.as_posix(), **tables}



def _finite(value: float) -> bool:
    return value == value and abs(value) != float("inf")


def _build(cls: type, table: dict[str, Any], section: str, source: Path) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r} in [{section}]", source)
    try:
        obj = cls(**table)
    except TypeError as exc:
        raise InputError(f"bad [{section}] table: {exc}", source) from exc
    obj.validate(source)
    return obj


def camera_from_table(table: dict[str, Any], source: Path) -> CameraSettings:
    table = dict(table)
    if "pixels" in table:
        pixels = table.pop("pixels")
        if not (isinstance(pixels, list) and len(pixels) == 2):
            raise InputError("[camera] pixels must be [width, height]", source)
        table["width"], table["height"] = int(pixels[0]), int(pixels[1])
    if "fx" in table and "focal_35mm" not in table:
        table["focal_35mm"] = None
    return _build(CameraSettings, table, "camera", source)


def plan_from_table(table: dict[str, Any], source: Path) -> PlanSettings:
    table = dict(table)
    if "fod" in table:
        fod = table.pop("fod")
        if not (isinstance(fod, list) and len(fod) == 2):
            raise InputError("[plan] fod must be [min, max] in metres", source)
        table["fod_min_m"], table["fod_max_m"] = float(fod[0]), float(fod[1])
    return _build(PlanSettings, table, "plan", source)


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """The tables of a TOML file; an InputError naming the file when it is missing or not
    TOML (``what`` it should have been: "scene file")."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise InputError("no such file", path) from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not a valid TOML {what} ({exc})", path) from exc


def load_scene_file(path: Path) -> SceneFile:
    """Parse a scene TOML file; errors name the file and the key."""
    path = Path(path)
    data = read_toml(path, "scene file")
    unknown = sorted(set(data) - set(STAGE_SECTIONS)
                     - {"variants", "name", "description", CONDITIONS_SECTION})
    if unknown:
        raise InputError(f"unknown table or key {unknown[0]!r}", path)
    scene_table = dict(data.get("scene", {}))
    mesh = scene_table.pop("mesh", None)
    if not mesh:
        raise InputError("[scene] has no mesh = \"...\" entry", path)
    description = data.get("description", "")
    if not isinstance(description, str) or "\n" in description.strip():
        raise InputError("description must be one line of text", path)
    variants = data.get("variants", {})
    for name, table in variants.items():
        bad = sorted(set(table) - {f.name for f in dataclasses.fields(PlanSettings)}
                     - {f.name for f in dataclasses.fields(CameraSettings)} - {"fod", "pixels"})
        if bad:
            raise InputError(f"unknown key {bad[0]!r} in [variants.{name}]", path)
    return SceneFile(
        path=path,
        mesh=(path.parent / mesh).resolve(),
        name=str(data.get("name", path.stem)),
        scene=_build(SceneSettings, scene_table, "scene", path),
        camera=camera_from_table(data.get("camera", {}), path),
        plan=plan_from_table(data.get("plan", {}), path),
        variants=dict(variants),
        description=description.strip(),
        **_stage_tables(data, path),
    )


def _stage_tables(data: dict[str, Any], path: Path) -> dict[str, Any]:
    """The fly, reconstruct and evaluate settings of a parsed scene file or config."""
    classes = {"fly": FlySettings, "reconstruct": ReconSettings, "evaluate": EvalSettings}
    out = {}
    for section, cls in classes.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise InputError(f"{section} must be a table of settings", path)
        if section == "fly" and "conditions" in table:
            raise InputError("conditions go in a [conditions] table of their own, not in [fly]",
                             path)
        out[section] = _build(cls, table, section, path)
    conditions = data.get(CONDITIONS_SECTION, {})
    if not isinstance(conditions, dict):
        raise InputError(f"{CONDITIONS_SECTION} must be a table of settings", path)
    out["fly"] = dataclasses.replace(
        out["fly"], conditions=_build(ConditionsSettings, conditions, CONDITIONS_SECTION, path))
    return out


def load_run_config(path: Path) -> SceneFile:
    """A run config: config.json as `vpsim run` writes it, or a scene TOML file."""
    path = Path(path)
    if path.suffix.lower() == ".toml":
        return load_scene_file(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise InputError("no such file", path) from exc
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not a valid JSON run config ({exc})", path) from exc
    return run_config_from_json(data, path)


def run_config_from_json(data: Any, path: Path) -> SceneFile:
    """The settings of a parsed config.json (as :meth:`SceneFile.to_json` writes it); the
    mesh path is relative to ``path``'s folder, which errors name."""
    path = Path(path)
    if not isinstance(data, dict) or data.get("schema") != CONFIG_SCHEMA:
        raise InputError(f"not a vpsim run config (schema must be {CONFIG_SCHEMA!r})", path)
    unknown = sorted(set(data) - set(STAGE_SECTIONS)
                     - {"schema", "name", "mesh", CONDITIONS_SECTION})
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r}", path)
    if not isinstance(data.get("mesh"), str) or not data["mesh"]:
        raise InputError("no mesh path", path)
    for section in ("scene", "camera", "plan"):
        if not isinstance(data.get(section, {}), dict):
            raise InputError(f"{section} must be a table of settings", path)
    camera = {k: v for k, v in data.get("camera", {}).items()}
    camera.setdefault("focal_35mm", None if camera.get("fx") is not None else 30.0)
    return SceneFile(
        path=path,
        mesh=(path.parent / data["mesh"]).resolve(),
        name=str(data.get("name", path.stem)),
        scene=_build(SceneSettings, data.get("scene", {}), "scene", path),
        camera=_build(CameraSettings, camera, "camera", path),
        plan=_build(PlanSettings, data.get("plan", {}), "plan", path),
        **_stage_tables(data, path),
    )


def apply_variant(scene_file: SceneFile, variant: str) -> tuple[CameraSettings, PlanSettings]:
    """Camera and plan settings of the scene file with one named variant applied."""
    if variant not in scene_file.variants:
        raise InputError(f"no variant {variant!r} (has: {', '.join(scene_file.variants)})",
                         scene_file.path)
    table = dict(scene_file.variants[variant])
    cam_keys = {f.name for f in dataclasses.fields(CameraSettings)} | {"pixels"}
    cam = {k: v for k, v in table.items() if k in cam_keys}
    plan = {k: v for k, v in table.items() if k not in cam_keys}
    camera = camera_from_table({**_asdict_set(scene_file.camera), **cam}, scene_file.path)
    plan_settings = plan_from_table({**dataclasses.asdict(scene_file.plan), **plan},
                                    scene_file.path)
    return camera, plan_settings


def _asdict_set(obj: Any) -> dict[str, Any]:
    return {k: v for k, v in dataclasses.asdict(obj).items() if v is not None}
