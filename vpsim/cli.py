"""The ``vpsim`` command line. Only this module prints; bad input exits 2 with one line."""

from __future__ import annotations

import argparse
import atexit
import contextlib
import dataclasses
import functools
import logging
import signal
import sys
import threading
from importlib import resources
from pathlib import Path

from vpsim import __version__
from vpsim.core.errors import InputError
from vpsim.core.records import CapturesRecord, MetricsRecord, PlanRecord, ReconSummary
from vpsim.core.settings import (
    CAPTURE_MODES,
    CONDITION_PRESETS,
    EXPOSURES,
    METHODS,
    UP_AXES,
    CameraSettings,
    ConditionsSettings,
    FlySettings,
    PlanSettings,
    ReconSettings,
    SceneFile,
    SceneSettings,
    apply_variant,
    load_run_config,
    load_scene_file,
)
from vpsim.pipeline import STAGES

log = logging.getLogger("vpsim")

DEFAULT_SCENE = "statue"
_RESOURCES = contextlib.ExitStack()  # keeps extracted package data alive until exit
atexit.register(_RESOURCES.close)


@functools.cache
def builtin_scenes_dir() -> Path:
    """The folder of the built-in scenes (the package ``vpsim.scenes``, installed from the
    checkout's scenes/ folder) as a real path: a scene file names its mesh beside it."""
    try:
        root = resources.files("vpsim.scenes")
    except ModuleNotFoundError:
        # a source tree on sys.path without an install, or an editable install made before
        # scenes/ became the package vpsim.scenes (pip install -e . again)
        root = Path(__file__).resolve().parent.parent / "scenes"
        if not (root / "__init__.py").is_file():
            raise
    return _RESOURCES.enter_context(resources.as_file(root))


def builtin_scenes() -> dict[str, Path]:
    """The built-in scene files by name (the file name without .toml), sorted by name."""
    return dict(sorted((path.stem, path) for path in builtin_scenes_dir().glob("*.toml")))


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        raise InputError(f"bad arguments: {message}")


def _pair(text: str, sep: str, kind: type = float) -> tuple:
    parts = text.lower().split(sep)
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected two values separated by {sep!r}: {text!r}")
    try:
        return kind(parts[0]), kind(parts[1])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not numbers: {text!r}") from exc


def _float_pair(text: str) -> tuple[float, float]:
    return _pair(text, ",")


def _pixels(text: str) -> tuple[int, int]:
    return _pair(text, "x", int)


def _add_plan_options(parser: argparse.ArgumentParser) -> None:
    """Scene, camera and planner options (``vpsim plan`` and ``vpsim run``)."""
    group = parser.add_argument_group("scene and plan")
    group.add_argument("--variant", help="named settings variant of the scene file")
    group.add_argument("--method", choices=METHODS)
    group.add_argument("--gamma", type=int, help="coverage frequency (views per patch)")
    group.add_argument("--fod", type=_float_pair, metavar="MIN,MAX", help="field of depth (m)")
    group.add_argument("--gsd", type=float, metavar="MM_PER_PX",
                       help="desired ground sampling distance (mm/px): caps the stand-off "
                            "(FOD max) at GSD x focal length in pixels")
    group.add_argument("--max-incidence", type=float, metavar="DEG",
                       help="viewing-angle limit beta (degrees, in (0, 90])")
    group.add_argument("--min-altitude", type=float, metavar="M", help="minimum flying height")
    group.add_argument("--focal-35mm", type=float, metavar="MM")
    group.add_argument("--pixels", type=_pixels, metavar="WxH")
    group.add_argument("--up", choices=UP_AXES, help="up axis of the mesh file")
    units = group.add_mutually_exclusive_group()
    units.add_argument("--scale", type=float, metavar="S", help="mesh units -> metres")
    units.add_argument("--height", type=float, metavar="M", help="rescale to this height")
    group.add_argument("--keep-position", action="store_true", default=None,
                       help="keep the mesh's coordinates (no centring, no placing on z = 0)")
    group.add_argument("--patches", type=int, metavar="N", help="number of surface patches")
    group.add_argument("--iterations", type=int, metavar="N")
    group.add_argument("--candidates", type=int, metavar="N", help="candidates per iteration")

    def angle_range(text: str) -> tuple[float, float] | bool:  # False: off
        return False if text.lower() in ("off", "none") else _float_pair(text)

    def shared_k(text: str) -> int | bool:  # False: off
        if text.lower() in ("off", "none"):
            return False
        try:
            return int(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"not an integer or 'off': {text!r}") from exc

    group.add_argument("--solver", choices=("greedy", "ilp"),
                       help="set multi-cover at the final selection: greedy (default) or an "
                            "exact integer program (HiGHS), warm-started with the greedy")
    group.add_argument("--ilp-time-limit", type=float, metavar="S",
                       help="time limit of the ILP (default 60 s)")
    group.add_argument("--no-improve", action="store_false", dest="improve", default=None,
                       help="no local search after the greedy")
    group.add_argument("--triangulation-angle", type=angle_range, metavar="MIN,MAX",
                       help="gamma >= 2: a view counts only paired with another whose ray "
                            "to the patch differs by MIN..MAX degrees (default 5,40; 'off')")
    group.add_argument("--view-graph-k", type=shared_k, metavar="K",
                       help="gamma >= 2: add views until views sharing >= K patches form one "
                            "connected graph (default 10; 'off')")


def _add_fly_options(parser: argparse.ArgumentParser) -> None:
    """Flight options (``vpsim fly`` and ``vpsim run``)."""
    group = parser.add_argument_group("flight")
    group.add_argument("--wind", type=float, metavar="M/S", help="mean wind speed")
    group.add_argument("--wind-direction", type=float, metavar="DEG",
                       help="direction the wind blows towards (from +X, counter-clockwise)")
    group.add_argument("--gusts", type=float, metavar="M/S", help="gust standard deviation")
    group.add_argument("--gnss-noise", type=float, metavar="M",
                       help="telemetry position noise (std dev per horizontal axis)")
    group.add_argument("--gnss-vertical-noise", type=float, metavar="M",
                       help="telemetry altitude noise (std dev)")
    group.add_argument("--attitude-noise", type=float, metavar="DEG",
                       help="telemetry attitude noise (std dev per axis)")
    group.add_argument("--calm", action="store_true",
                       help="no wind, no gusts, no telemetry noise")
    group.add_argument("--image-scale", type=float, metavar="F",
                       help="rendered size / plan's pixel count (default 1/3)")
    group.add_argument("--distortion", type=_float_pair, metavar="K1,K2",
                       help="OpenCV radial distortion of the rendered images")
    group.add_argument("--safety-margin", type=float, metavar="M",
                       help="clearance kept from the target (default: the plan's)")
    group.add_argument("--speed", type=float, metavar="M/S", help="cruise speed")
    _add_endurance_option(group)
    _add_conditions_options(parser)


def _add_conditions_options(parser: argparse.ArgumentParser) -> None:
    """Photometric conditions (``vpsim fly``, ``run`` and ``sitl``): a preset and overrides."""
    group = parser.add_argument_group("conditions (light, surface, camera)")
    group.add_argument("--conditions", choices=tuple(CONDITION_PRESETS), metavar="PRESET",
                       help="ideal, overcast (default), sunny or harsh")
    group.add_argument("--sun", type=_float_pair, metavar="AZ,EL",
                       help="sun azimuth (deg clockwise from north) and elevation (deg)")
    group.add_argument("--sun-time", metavar="LAT,LON,ISO_UTC",
                       help="the sun from a place and a UTC time, e.g. "
                            "47.4,8.5,2026-06-21T10:00:00")
    group.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=None,
                       help="cast shadows")
    group.add_argument("--surface-contrast", type=float, metavar="F",
                       help="multiply the target texture's contrast")
    group.add_argument("--exposure", choices=EXPOSURES, help="fixed or auto exposure")
    group.add_argument("--ev", type=float, help="exposure compensation (EV)")
    group.add_argument("--shutter", type=float, metavar="S",
                       help="shutter time (0: no motion blur)")
    group.add_argument("--rolling-shutter", type=float, metavar="S",
                       help="row read-out time (0: global shutter)")
    group.add_argument("--iso", type=float, help="sensor ISO (0: no noise)")
    group.add_argument("--jpeg-quality", type=int, metavar="Q", help="JPEG images at Q")
    group.add_argument("--png", action="store_true", help="lossless PNG images")
    group.add_argument("--capture-mode", choices=CAPTURE_MODES,
                       help="stop at each viewpoint (default) or shoot while flying through")


def conditions_from_args(args: argparse.Namespace, base: ConditionsSettings
                         ) -> ConditionsSettings:
    """The conditions of ``base`` (a preset given resets what the scene file overrode)
    with the command line's overrides."""
    conditions = base if args.conditions is None else ConditionsSettings(
        preset=args.conditions, capture_mode=base.capture_mode)
    given = {"shadows": args.shadows, "surface_contrast": args.surface_contrast,
             "exposure": args.exposure, "ev": args.ev, "shutter_s": args.shutter,
             "rolling_row_time_s": args.rolling_shutter, "iso": args.iso,
             "jpeg_quality": args.jpeg_quality, "capture_mode": args.capture_mode}
    if args.jpeg_quality is not None:
        given["image_format"] = "jpeg"
    if args.png:
        given["image_format"] = "png"
    if args.sun is not None:
        given["sun_azimuth_deg"], given["sun_elevation_deg"] = args.sun
    if args.sun_time is not None:
        parts = args.sun_time.split(",")
        if len(parts) != 3:
            raise InputError(f"--sun-time takes LAT,LON,ISO_UTC, not {args.sun_time!r}")
        try:
            given["latitude_deg"], given["longitude_deg"] = float(parts[0]), float(parts[1])
        except ValueError:
            raise InputError(f"--sun-time: bad latitude or longitude in {args.sun_time!r}") \
                from None
        given["time_utc"] = parts[2]
    return _override(conditions, given)


def _add_endurance_option(parser) -> None:
    """``--endurance-min`` (``vpsim fly``, ``run``, ``sitl`` and ``mission export``)."""
    parser.add_argument("--endurance-min", type=_endurance, metavar="MIN|off",
                        help="one battery's flight time: the route is split into sorties "
                             "that each fit it less a 20 %% reserve (default 28: a Phantom 4 "
                             "class battery); 'off': one flight however long")


def _endurance(text: str) -> float | str:
    if text.strip().lower() == "off":
        return "off"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of minutes or 'off': {text!r}") \
            from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"endurance must be positive, not {text}")
    return value


def _add_recon_options(parser: argparse.ArgumentParser) -> None:
    """Reconstruction options (``vpsim reconstruct`` and ``vpsim run``)."""
    group = parser.add_argument_group("reconstruction")
    group.add_argument("--mode", choices=("sfm", "known-poses"))
    group.add_argument("--dense", choices=("auto", "cpu", "cuda", "off"))
    group.add_argument("--matching", choices=("auto", "overlap", "exhaustive", "spatial"))
    group.add_argument("--sift-upsampling", action=argparse.BooleanOptionalAction,
                       help="extract SIFT features from each image upsampled 2x first (more, "
                            "finer features; slower)")
    group.add_argument("--max-features", type=int, metavar="N",
                       help="SIFT features kept per image (matching costs grow with their "
                            "square)")
    group.add_argument("--stereo-lr-check", action=argparse.BooleanOptionalAction,
                       help="CPU dense stereo: match each pair both ways and keep the depths "
                            "where they agree (the other views check them anyway)")
    group.add_argument("--no-masks", action="store_true",
                       help="dense stereo over whole images, not only the target's masks")


def _add_eval_options(parser: argparse.ArgumentParser) -> None:
    """Evaluation options (``vpsim evaluate`` and ``vpsim run``)."""
    group = parser.add_argument_group("evaluation")
    group.add_argument("--tau", type=float, metavar="M",
                       help="distance threshold (default 0.5 %% of the bounding diagonal)")


def _add_sweep_parser(sub) -> None:
    sweep = sub.add_parser("sweep", help="many runs over a grid of settings and seeds, on "
                                         "Dask (resumable)")
    sweep.add_argument("spec", type=Path, help="sweep spec (.toml): base, axes, seeds, draws")
    sweep.add_argument("-o", "--output", required=True, type=Path, help="sweep folder")
    sweep.add_argument("--workers", type=int, metavar="N",
                       help="local workers (default: cores / --threads-per-run)")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="a running Dask scheduler (tcp://HOST:8786 or tls://...) instead "
                            "of a local cluster")
    sweep.add_argument("--retries", type=int, default=2, metavar="K",
                       help="times a run whose worker died is tried again (default 2)")
    sweep.add_argument("--threads-per-run", type=int, default=2, metavar="T",
                       help="cores each local run is pinned to (default 2)")
    sweep.add_argument("--keep-images", action="store_true",
                       help="bring the flights' images back from workers that share no "
                            "filesystem with this machine")
    sweep.add_argument("--keep-depth-maps", action="store_true",
                       help="keep each run's dense depth maps (recon/depth/, most of a run's "
                            "disk; nothing downstream reads them)")
    sweep.add_argument("--no-shared-fs", action="store_true",
                       help="workers do not write the sweep folder: they send their records "
                            "back (default: found out)")
    sweep.add_argument("--dry-run", action="store_true", help="list the runs; run nothing")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vpsim", description=__doc__)
    parser.add_argument("--version", action="version", version=f"vpsim {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="the whole mission: scene, plan, fly, reconstruct, "
                                     "evaluate (resumable)")
    run.add_argument("target", nargs="?", help=f"scene file (.toml), mesh file, or built-in "
                                               f"scene name (default: {DEFAULT_SCENE})")
    run.add_argument("-o", "--output", required=True, type=Path, help="run folder")
    run.add_argument("--config", type=Path, metavar="FILE",
                     help="settings of every stage: a config.json written by vpsim run, or a "
                          "scene .toml")
    run.add_argument("--force", choices=STAGES, metavar="STAGE",
                     help=f"rerun this stage and all after it ({', '.join(STAGES)})")
    run.add_argument("--until", choices=STAGES, metavar="STAGE", default=STAGES[-1],
                     help="stop after this stage (default: evaluate, the whole run)")
    run.add_argument("--seed", type=int, help="seed of the plan, the flight and the mapping")
    for add in (_add_plan_options, _add_fly_options, _add_recon_options, _add_eval_options):
        add(run)

    plan = sub.add_parser("plan", help="plan viewpoints for a target (scene .toml or mesh)")
    plan.add_argument("target", help="scene file (.toml), mesh file, or built-in scene name")
    plan.add_argument("-o", "--output", required=True, type=Path, help="output folder")
    plan.add_argument("--seed", type=int)
    plan.add_argument("--safety-margin", type=float, metavar="M",  # vpsim run: the fly option
                      help="clearance a flight keeps from the target (default 0.8 x FOD min): "
                           "closer candidates are moved or dropped")
    _add_plan_options(plan)

    fly = sub.add_parser("fly", help="fly a plan with the simulated drone and capture images")
    fly.add_argument("plan", type=Path, help="plan.json (or the folder holding it)")
    fly.add_argument("-o", "--output", required=True, type=Path, help="flight folder")
    fly.add_argument("--seed", type=int, help="seed of wind gusts and telemetry noise")
    _add_fly_options(fly)

    recon = sub.add_parser("reconstruct", help="rebuild the target from a flight's images")
    recon.add_argument("flight", type=Path, help="flight folder (holding captures.json)")
    recon.add_argument("-o", "--output", required=True, type=Path, help="reconstruction folder")
    _add_recon_options(recon)

    evaluate = sub.add_parser("evaluate", help="claimed coverage vs the reconstruction")
    evaluate.add_argument("plan", type=Path, help="plan.json (or the folder holding it)")
    evaluate.add_argument("recon", type=Path, help="reconstruction folder")
    evaluate.add_argument("-o", "--output", required=True, type=Path, help="evaluation folder")
    _add_eval_options(evaluate)

    mission = sub.add_parser("mission", help="MAVLink missions: export a plan, import a "
                                             "ground station's mission")
    mission_sub = mission.add_subparsers(dest="mission_command", required=True,
                                         parser_class=_Parser)
    export = mission_sub.add_parser("export", help="the plan's flown route as a MAVLink "
                                                   "mission (.plan or QGC WPL 110)")
    export.add_argument("plan", type=Path, help="plan.json (or the folder holding it)")
    export.add_argument("-o", "--output", required=True, type=Path, help="mission file")
    export.add_argument("--home", required=True, metavar="LAT,LON,ALT",
                        help="WGS84 position of the local origin (degrees, metres AMSL)")
    export.add_argument("--format", choices=("plan", "wpl"),
                        help="QGroundControl .plan JSON or QGC WPL 110 text (default: from the "
                             "file name: .plan -> plan, else wpl)")
    export.add_argument("--gimbal", choices=("manager", "mount"), default="manager",
                        help="MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (default) or "
                             "MAV_CMD_DO_MOUNT_CONTROL for older autopilots")
    export.add_argument("--hold", type=float, default=2.0, metavar="S",
                        help="hold time at each viewpoint (s)")
    _add_endurance_option(export)
    export.add_argument("--capture-mode", choices=CAPTURE_MODES, default="stop",
                        help="stop: hold at each viewpoint (default); fly-through: no hold, "
                             "the shot taken passing it")
    imp = mission_sub.add_parser("import", help="a mission from vpsim, QGroundControl or "
                                                "Mission Planner as a plan.json")
    imp.add_argument("mission", type=Path, help=".plan or WPL (.waypoints, .txt) file")
    imp.add_argument("--scene", required=True, metavar="TARGET",
                     help="scene file (.toml), mesh file, or built-in scene name")
    imp.add_argument("-o", "--output", required=True, type=Path, help="plan folder")
    imp.add_argument("--home", metavar="LAT,LON,ALT",
                     help="local origin (default: the file's home position)")

    sub.add_parser("scenes", help="list the built-in scenes (a TARGET can name one)")


    _add_sweep_parser(sub)

    _add_sitl_parser(sub)
    return parser


def _add_sitl_parser(sub) -> None:
    """``vpsim sitl``'s arguments."""
    sitl = sub.add_parser("sitl", help="a simulated MAVLink 2 vehicle that ground-control "
                                       "software can fly (a dry run)")
    sitl.add_argument("target", help="plan.json, a plan folder or a vpsim run folder (its "
                                     "scene and camera are used)")
    sitl.add_argument("-o", "--output", required=True, type=Path, help="flight folder")
    sitl.add_argument("--listen", default="udpin:127.0.0.1:14550", metavar="ADDRESS",
                      help="udpin:HOST:PORT to bind (default, loopback), or udpout:HOST:PORT "
                           "to send to a listening ground station (QGroundControl)")
    sitl.add_argument("--home", metavar="LAT,LON,ALT",
                      help="WGS84 position of the local origin (default: PX4 SITL's Zurich)")
    sitl.add_argument("--realtime", action="store_true", help="pace the flight to the clock")
    sitl.add_argument("--signing-key", type=Path, metavar="FILE",
                      help="require MAVLink 2 signing with this key (64 hex digits, 32 raw "
                           "bytes, or a passphrase hashed with SHA-256)")
    sitl.add_argument("--timeout", type=float, metavar="S",
                      help="give up after this many seconds (default: wait for a mission)")
    sitl.add_argument("--seed", type=int, help="seed of wind gusts and telemetry noise")
    sitl.add_argument("--link-loss-timeout", type=float, metavar="S",
                      help="data-link-loss failsafe: seconds (wall clock) without a HEARTBEAT "
                           "from the ground station that commands the flight (default 5)")
    sitl.add_argument("--link-loss-action", choices=("rtl", "land", "continue"),
                      help="what the failsafe does: return to launch (default), land where "
                           "it is, or continue")
    sitl.add_argument("--sorties", type=int, default=1, metavar="N",
                      help="missions the flight takes (one per battery, as `vpsim mission "
                           "export` writes them), a battery swap after each landing "
                           "(default 1)")
    _add_fly_options(sitl)


def recon_settings_from_args(args: argparse.Namespace,
                             base: ReconSettings | None = None) -> ReconSettings:
    settings = _override(base or ReconSettings(), {"mode": args.mode, "dense": args.dense,
                                                   "matching": args.matching,
                                                   "sift_upsampling": args.sift_upsampling,
                                                   "max_features": args.max_features,
                                                   "stereo_lr_check": args.stereo_lr_check})
    if args.no_masks:
        settings = dataclasses.replace(settings, use_masks=False)
    settings.validate()
    return settings


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from vpsim.recon.stage import ReconstructionFailed, dense_backend, run_reconstruction

    settings, dense = dense_backend(recon_settings_from_args(args))
    try:
        summary_path = run_reconstruction(args.flight, args.output, settings, dense=dense)
    except ReconstructionFailed as exc:
        print(f"vpsim: reconstruction failed: {exc} (see {args.output / 'summary.json'})",
              file=sys.stderr)
        return 1
    summary = ReconSummary.read(summary_path)
    dense = summary.dense or {}
    print(f"reconstruction: {summary.registered} of {summary.n_images} images "
          f"registered, {summary.n_points} sparse points, mean reprojection error "
          f"{summary.mean_reprojection_error_px:.2f} px; dense: {dense.get('method')} "
          f"({dense.get('n_points', 0)} points)")
    for name in summary.unregistered_names:
        print(f"warning: image {name} not registered", file=sys.stderr)
    for name in summary.missing_images:
        print(f"warning: image {name} is missing from the flight folder", file=sys.stderr)
    print(f"wrote {summary_path}")
    return 0


def _print_inspection(m: MetricsRecord) -> None:
    """The inspection chain's line, when the evaluation measured it."""
    if m.inspected_coverage is None:
        return
    links = ("claimed", "flown", "inspected", "realised")
    counts = " -> ".join(str(m.inspection["chain"][k]) for k in links)
    print(f"inspection: flown claim {100 * m.flown_claimed_coverage:.1f} %, inspected "
          f"{100 * m.inspected_coverage:.1f} % of patches; {' -> '.join(links)}: {counts}")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from vpsim.eval.stage import run_evaluation

    metrics_path = run_evaluation(args.plan, args.recon, args.output, args.tau)
    m = MetricsRecord.read(metrics_path)
    print(f"claimed coverage {100 * m.claimed_coverage:.1f} %, realised "
          f"{100 * m.realised_coverage:.1f} % of patches; completeness "
          f"{100 * m.completeness:.1f} %, precision {100 * m.precision:.1f} % at tau = "
          f"{1000 * m.tau_m:.1f} mm; {m.patches['claimed_not_realised']} patches claimed "
          f"but not realised")
    _print_inspection(m)
    if m.failure:
        print(f"warning: the reconstruction failed: {m.failure}", file=sys.stderr)
    print(f"wrote {metrics_path.parent / 'report.html'}")
    return 0


def fly_settings_from_args(args: argparse.Namespace,
                           base: FlySettings | None = None) -> FlySettings:
    settings = base or FlySettings()
    if args.calm:
        settings = dataclasses.replace(settings, wind_mps=0.0, gust_mps=0.0, gnss_noise_m=0.0,
                                       gnss_vertical_noise_m=0.0, attitude_noise_deg=0.0)
    settings = _override(settings, {
        "wind_mps": args.wind, "wind_direction_deg": args.wind_direction,
        "gust_mps": args.gusts, "gnss_noise_m": args.gnss_noise,
        "gnss_vertical_noise_m": args.gnss_vertical_noise,
        "attitude_noise_deg": args.attitude_noise, "image_scale": args.image_scale,
        "safety_margin_m": args.safety_margin, "cruise_speed_mps": args.speed})
    settings = dataclasses.replace(settings,
                                   conditions=conditions_from_args(args, settings.conditions))
    if args.endurance_min is not None:
        settings = dataclasses.replace(settings, endurance_min=None
                                       if args.endurance_min == "off" else args.endurance_min)
    if args.distortion is not None:
        settings = _override(settings, {"distortion_k1": args.distortion[0],
                                        "distortion_k2": args.distortion[1]})
    settings.validate()
    return settings


def cmd_fly(args: argparse.Namespace) -> int:
    from vpsim.fly.stage import run_flight

    settings = _override(fly_settings_from_args(args), {"seed": args.seed})
    captures = run_flight(args.plan, args.output, settings)
    record = CapturesRecord.read(captures)
    summary = record.summary
    pos, ang = summary["position_error_m"], summary["direction_error_deg"]
    print(f"flight: {summary['n_captured']} of {summary['n_planned']} viewpoints captured "
          f"({summary['n_missed']} missed, {summary['n_skipped']} skipped); route "
          f"{summary['route_length_m']:.1f} m, {summary['sim_time_s']:.0f} s simulated in "
          f"{summary['wall_time_s']:.0f} s")
    if summary.get("n_sorties", 0) > 1:
        print(f"{summary['n_sorties']} sorties (battery {settings.endurance_min:g} min, "
              f"{100 * settings.battery_reserve:.0f} % reserve): "
              + ", ".join(f"{x['flight_time_s'] / 60:.1f}" for x in summary["sorties"])
              + " min in the air")
    if pos["median"] is not None:
        print(f"pose error at capture: median {pos['median'] * 100:.1f} cm, "
              f"{ang['median']:.2f} deg (p90 {pos['p90'] * 100:.1f} cm, {ang['p90']:.2f} deg)")
    for item in record.skipped + record.missed:
        print(f"warning: viewpoint {item['viewpoint_id']}: {item['reason']}", file=sys.stderr)
    print(f"wrote {captures}")
    return 0


def resolve_target(target: str) -> SceneFile:
    """A scene file or a bare mesh (with default settings) when ``target`` is an existing
    file, else a built-in scene of that name."""
    path = Path(target)
    if not path.is_file():
        builtin = builtin_scenes()
        if target in builtin:
            path = builtin[target]
        elif path.is_dir():
            raise InputError("a folder, not a scene file or a mesh", path)
        else:
            raise InputError(f"no such file, nor a built-in scene (built-in: "
                             f"{', '.join(builtin) or 'none'}; vpsim scenes lists them)", path)
    if path.suffix.lower() == ".toml":
        return load_scene_file(path)
    return SceneFile(path=path, mesh=path.resolve(), name=path.stem, scene=SceneSettings(),
                     camera=CameraSettings(), plan=PlanSettings())


def settings_from_args(args: argparse.Namespace, scene_file: SceneFile
                       ) -> tuple[SceneSettings, CameraSettings, PlanSettings]:
    """The scene file's settings (and variant) with the command line's overrides applied."""
    camera, plan = scene_file.camera, scene_file.plan
    if args.variant:
        camera, plan = apply_variant(scene_file, args.variant)
    scene = _override(scene_file.scene, {"up": args.up, "patches": args.patches,
                                         "keep_position": args.keep_position})
    scene = _override(scene, {"scale": args.scale}, reset=("height",))
    scene = _override(scene, {"height": args.height}, reset=("scale",))
    camera = _override(camera, {"focal_35mm": args.focal_35mm}, reset=("fx", "fy", "cx", "cy"))
    if args.pixels is not None:
        camera = _override(camera, {"width": args.pixels[0], "height": args.pixels[1]})
    plan = _override(plan, {"method": args.method, "gamma": args.gamma,
                            "max_incidence_deg": args.max_incidence, "gsd_mm": args.gsd,
                            "min_altitude_m": args.min_altitude, "iterations": args.iterations,
                            "candidates_per_iteration": args.candidates})
    if args.fod is not None:
        plan = _override(plan, {"fod_min_m": args.fod[0], "fod_max_m": args.fod[1]})
    plan = _override(plan, {  # False (given as 'off') becomes None in PlanSettings
        "solver": getattr(args, "solver", None),
        "ilp_time_limit_s": getattr(args, "ilp_time_limit", None),
        "improve": getattr(args, "improve", None),
        "triangulation_angle_deg": getattr(args, "triangulation_angle", None),
        "view_graph_min_shared": getattr(args, "view_graph_k", None),
        "safety_margin_m": getattr(args, "safety_margin", None)})
    for obj in (scene, camera, plan):
        obj.validate()
    return scene, camera, plan


def _override(obj, given: dict, reset: tuple[str, ...] = ()):
    """``obj`` with the given (non-None) values replaced; when any is given, ``reset`` -> None."""
    changes = {k: v for k, v in given.items() if v is not None}
    if changes:
        changes.update({k: None for k in reset if k not in changes})
    return dataclasses.replace(obj, **changes)


def cmd_plan(args: argparse.Namespace) -> int:
    from vpsim.plan.stage import run_plan
    from vpsim.scene.stage import build_scene

    scene_file = resolve_target(args.target)
    scene_settings, camera, plan_settings = settings_from_args(args, scene_file)
    plan_settings = _override(plan_settings, {"seed": args.seed})
    out = args.output
    scene_json = build_scene(scene_file.mesh, out / "scene", scene_settings, scene_file.name)
    plan_json = run_plan(scene_json.parent, out, camera, plan_settings)
    _summarise_plan(plan_json)
    return 0


def _summarise_plan(plan_json: Path) -> None:
    plan = PlanRecord.read(plan_json)
    angle = ((plan.details or {}).get("cover") or {}).get("triangulation_angle_deg")
    rule = f" (pairs at {angle[0]:g}-{angle[1]:g} deg)" if angle else ""
    print(f"{plan.method} plan: {plan.n_viewpoints} viewpoints from "
          f"{plan.n_candidates} candidates; coverage {100 * plan.coverage:.1f} % of "
          f"{plan.scene.n_patches} patches seen >= {plan.gamma} times{rule} "
          f"(coverable {100 * plan.coverable:.1f} %); {plan.timings_s['total']:.1f} s")
    achieved = (plan.gsd or {}).get("achieved_mm") or {}
    if achieved.get("median") is not None:
        asked = plan.gsd.get("asked_mm")
        meeting = (f"; {100 * plan.gsd['share_meeting_asked']:.1f} % of the patches reach the "
                   f"{asked:g} mm/px asked" if asked is not None else "")
        print(f"achieved GSD per patch: median {achieved['median']:.3g} mm/px, p90 "
              f"{achieved['p90']:.3g} mm/px{meeting}")
    for warning in plan.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    print(f"wrote {plan_json}")


def cmd_mission(args: argparse.Namespace) -> int:
    from vpsim.mavlink.export import ExportOptions, export_mission
    from vpsim.mavlink.geodesy import parse_home
    from vpsim.mavlink.importer import import_mission_for_target

    home = parse_home(args.home) if args.home else None
    if args.mission_command == "export":
        fmt = args.format or ("plan" if args.output.suffix.lower() == ".plan" else "wpl")
        endurance = {} if args.endurance_min is None else {
            "endurance_min": None if args.endurance_min == "off" else args.endurance_min}
        hold = 0.0 if args.capture_mode == "fly-through" else args.hold
        paths = export_mission(args.plan, args.output, home, fmt,
                               ExportOptions(gimbal=args.gimbal, hold_s=hold,
                                             capture_mode=args.capture_mode, **endurance))
        for path in paths:
            print(f"wrote {path}")
        if len(paths) > 1:
            print(f"{len(paths)} sorties: fly them in this order, a fresh battery each")
        return 0
    plan_json = import_mission_for_target(args.mission, resolve_target(args.scene),
                                          args.output, home)
    _summarise_plan(plan_json)
    return 0


def cmd_sitl(args: argparse.Namespace) -> int:
    from vpsim.mavlink.sitl import run_sitl
    from vpsim.mavlink.sitl.failsafe import LinkLoss
    from vpsim.mavlink.sitl.link import read_signing_key
    from vpsim.mavlink.sitl.vehicle import SitlOptions

    key = read_signing_key(args.signing_key) if args.signing_key is not None else None
    settings = _override(fly_settings_from_args(args), {"seed": args.seed})
    link_loss = _override(LinkLoss(), {"timeout_s": args.link_loss_timeout,
                                       "action": args.link_loss_action}).validate()
    options = SitlOptions(args.listen, args.home, args.realtime, key, settings,
                          link_loss=link_loss, sorties=args.sorties)
    try:
        captures = run_sitl(args.target, args.output, options, args.timeout)
    except TimeoutError as exc:
        print(f"vpsim: sitl: {exc}", file=sys.stderr)
        return 1
    summary = CapturesRecord.read(captures).summary
    print(f"sitl flight: {summary['n_captured']} of {summary['n_planned']} captures in "
          f"{summary['n_sorties']} sortie(s); wrote {captures}")
    return 0


def run_config_from_args(args: argparse.Namespace) -> SceneFile:
    """The settings of every stage for ``vpsim run``: the scene file (or --config) with the
    command line's overrides applied."""
    if args.config is not None and args.target is not None:
        raise InputError("give a TARGET or --config FILE, not both")
    base = (load_run_config(args.config) if args.config is not None
            else resolve_target(args.target or DEFAULT_SCENE))
    scene, camera, plan = settings_from_args(args, base)
    fly = fly_settings_from_args(args, base.fly)
    recon = recon_settings_from_args(args, base.reconstruct)
    evaluate = _override(base.evaluate, {"tau_m": args.tau})
    evaluate.validate()
    if args.seed is not None:
        plan, fly, recon = (dataclasses.replace(obj, seed=args.seed) for obj in (plan, fly, recon))
    return dataclasses.replace(base, scene=scene, camera=camera, plan=plan, fly=fly,
                               reconstruct=recon, evaluate=evaluate, variants={})


@contextlib.contextmanager
def _logged_to(path: Path):
    """vpsim's log at DEBUG into ``path`` (the console keeps its level) for the block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    vpsim_log = logging.getLogger("vpsim")
    vpsim_log.addHandler(handler)
    vpsim_log.setLevel(logging.DEBUG)
    try:
        yield
    finally:
        vpsim_log.removeHandler(handler)
        handler.close()


def cmd_run(args: argparse.Namespace) -> int:
    from vpsim.pipeline import run_pipeline

    config = run_config_from_args(args)
    out = args.output
    with _logged_to(out / "vpsim.log"):
        log.info("vpsim run %s -> %s (log: %s)", config.name, out, out / "vpsim.log")
        result = run_pipeline(config, out, force=args.force, until=args.until)
    ran = ", ".join(result.ran) or "nothing"
    skipped = ", ".join(result.skipped) or "none"
    until = f"until {args.until}, " if args.until != STAGES[-1] else ""
    print(f"run {config.name}: ran {ran}; up to date: {skipped} "
          f"({until}{sum(result.seconds.values()):.0f} s)")
    if until:
        return 0
    m = MetricsRecord.read(result.records["evaluate"])
    print(f"claimed coverage {100 * m.claimed_coverage:.1f} % of patches; realised "
          f"{100 * m.realised_coverage:.1f} %; completeness {100 * m.completeness:.1f} % "
          f"at tau = {1000 * m.tau_m:.1f} mm")
    _print_inspection(m)
    print(f"registered images: {m.registered_images} of {m.n_images}")
    if result.failure:
        print(f"vpsim: reconstruction failed: {result.failure}", file=sys.stderr)
    print(f"report: {result.report}")
    return 1 if result.failure else 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from vpsim.sweep.engine import SweepOptions
    from vpsim.sweep.spec import expand, load_spec
    from vpsim.sweep.stage import run_sweep_stage

    options = SweepOptions(workers=args.workers, scheduler=args.scheduler,
                           retries=args.retries, threads_per_run=args.threads_per_run,
                           keep_images=args.keep_images,
                           keep_depth_maps=args.keep_depth_maps,
                           shared_fs=False if args.no_shared_fs else None)
    options.validate()
    spec = load_spec(args.spec, resolve_target)
    runs = expand(spec)
    if args.dry_run:
        columns = spec.columns
        print(f"{'run':<16}  {'scene':<16}  {'plan':<16}  " + "  ".join(columns))
        for run in runs:
            print(f"{run.key:<16}  {run.scene_key:<16}  {run.plan_key:<16}  "
                  + "  ".join(repr(run.values.get(c)) for c in columns))
        print(f"{len(runs)} runs; {len({r.plan_key for r in runs})} plans, "
              f"{len({r.scene_key for r in runs})} scenes")
        return 0
    with _logged_to(args.output / "sweep.log"):
        log.info("vpsim sweep %s -> %s (log: %s)", args.spec, args.output,
                 args.output / "sweep.log")
        result = run_sweep_stage(spec, runs, args.output, options)
    counts = result.counts
    print(f"sweep: {len(runs)} runs: {counts['ok']} ok, {counts['failed']} failed, "
          f"{counts['error']} refused or given up; {result.ran} ran now, "
          f"{result.already_done} already done, {result.retried} retried "
          f"({result.wall_s:.0f} s)")
    for what, name in (("runs", "sweep.csv"), ("patches", "patches.csv"),
                       ("report", "sweep.html")):
        print(f"{what}: {args.output / name}")
    return 1 if counts["error"] else 0


def cmd_scenes(args: argparse.Namespace) -> int:
    scenes = {name: load_scene_file(path).description for name, path in builtin_scenes().items()}
    width = max(map(len, scenes), default=0)
    for name, description in scenes.items():
        print(f"{name:<{width}}  {description}".rstrip())
    return 0


COMMANDS = {"run": cmd_run, "plan": cmd_plan, "fly": cmd_fly, "reconstruct": cmd_reconstruct,
            "evaluate": cmd_evaluate, "mission": cmd_mission, "sitl": cmd_sitl,
            "scenes": cmd_scenes, "sweep": cmd_sweep}


@contextlib.contextmanager
def _interrupts_held():
    """Hold Ctrl-C (SIGINT) until the block ends, then raise KeyboardInterrupt. trimesh
    imports its optional dependencies under ``except BaseException``: an interrupt landing in
    one was swallowed, the run went on with half-imported modules (SciPy) and could crash
    later (SIGSEGV). Off the main thread (no signal handlers there), or where Ctrl-C is
    ignored (a background job of a shell script), the block runs as is."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is signal.SIG_IGN):
        yield
        return
    held: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if held:
        raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except InputError as exc:
        print(f"vpsim: error: {exc}", file=sys.stderr)
        return 2
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1
                                                else logging.INFO)
    console = logging.StreamHandler()
    console.setLevel(level)
    console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=level, handlers=[console], force=True)
    logging.getLogger("vpsim").setLevel(level)
    logging.getLogger("vpsim.core.progress").setLevel(logging.WARNING if args.quiet
                                                 else logging.NOTSET)
    try:
        if args.command != "scenes":
            with _interrupts_held():
                import trimesh  # noqa: F401  (see _interrupts_held)
        return COMMANDS[args.command](args)
    except InputError as exc:
        print(f"vpsim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vpsim: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # a file that cannot be read or written: full disk, permissions
        where = f"cannot use {exc.filename}: " if exc.filename else ""
        print(f"vpsim: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # an internal failure: one line, the traceback with -v
        log.debug("internal error", exc_info=True)
        print(f"vpsim: internal error: {type(exc).__name__}: {exc} (run with -vv for the "
              f"traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
