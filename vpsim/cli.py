"""The ``vpsim`` command line. Only this module prints; bad input exits 2 with one line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from vpsim import __version__
from vpsim.errors import InputError
from vpsim.settings import (
    METHODS,
    UP_AXES,
    CameraSettings,
    FlySettings,
    PlanSettings,
    ReconSettings,
    SceneFile,
    SceneSettings,
    apply_variant,
    load_scene_file,
)

log = logging.getLogger("vpsim")

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
DEFAULT_SCENE = "statue"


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


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vpsim", description=__doc__)
    parser.add_argument("--version", action="version", version=f"vpsim {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    plan = sub.add_parser("plan", help="plan viewpoints for a target (scene .toml or mesh)")
    plan.add_argument("target", help="scene file (.toml), mesh file, or built-in scene name")
    plan.add_argument("-o", "--output", required=True, type=Path, help="output folder")
    plan.add_argument("--variant", help="named settings variant of the scene file")
    plan.add_argument("--method", choices=METHODS)
    plan.add_argument("--gamma", type=int, help="coverage frequency (views per patch)")
    plan.add_argument("--seed", type=int)
    plan.add_argument("--fod", type=_float_pair, metavar="MIN,MAX", help="field of depth (m)")
    plan.add_argument("--max-incidence", type=float, metavar="DEG",
                      help="viewing-angle limit beta (degrees, in (0, 90])")
    plan.add_argument("--min-altitude", type=float, metavar="M", help="minimum flying height")
    plan.add_argument("--focal-35mm", type=float, metavar="MM")
    plan.add_argument("--pixels", type=_pixels, metavar="WxH")
    plan.add_argument("--up", choices=UP_AXES, help="up axis of the mesh file")
    units = plan.add_mutually_exclusive_group()
    units.add_argument("--scale", type=float, metavar="S", help="mesh units -> metres")
    units.add_argument("--height", type=float, metavar="M", help="rescale to this height")
    plan.add_argument("--keep-position", action="store_true", default=None,
                      help="keep the mesh's coordinates (no centring, no placing on z = 0)")
    plan.add_argument("--patches", type=int, metavar="N", help="number of surface patches")
    plan.add_argument("--iterations", type=int, metavar="N")
    plan.add_argument("--candidates", type=int, metavar="N", help="candidates per iteration")
    fly = sub.add_parser("fly", help="fly a plan with the simulated drone and capture images")
    fly.add_argument("plan", type=Path, help="plan.json (or the folder holding it)")
    fly.add_argument("-o", "--output", required=True, type=Path, help="flight folder")
    fly.add_argument("--seed", type=int, help="seed of wind gusts and telemetry noise")
    fly.add_argument("--wind", type=float, metavar="M/S", help="mean wind speed")
    fly.add_argument("--wind-direction", type=float, metavar="DEG",
                     help="direction the wind blows towards (from +X, counter-clockwise)")
    fly.add_argument("--gusts", type=float, metavar="M/S", help="gust standard deviation")
    fly.add_argument("--gnss-noise", type=float, metavar="M",
                     help="telemetry position noise (std dev per horizontal axis)")
    fly.add_argument("--gnss-vertical-noise", type=float, metavar="M",
                     help="telemetry altitude noise (std dev)")
    fly.add_argument("--attitude-noise", type=float, metavar="DEG",
                     help="telemetry attitude noise (std dev per axis)")
    fly.add_argument("--calm", action="store_true",
                     help="no wind, no gusts, no telemetry noise")
    fly.add_argument("--image-scale", type=float, metavar="F",
                     help="rendered size / plan's pixel count (default 1/3)")
    fly.add_argument("--distortion", type=_float_pair, metavar="K1,K2",
                     help="OpenCV radial distortion of the rendered images")
    fly.add_argument("--safety-margin", type=float, metavar="M",
                     help="clearance kept from the target (default 0.8 x FOD min)")
    fly.add_argument("--speed", type=float, metavar="M/S", help="cruise speed")
    recon = sub.add_parser("reconstruct", help="rebuild the target from a flight's images")
    recon.add_argument("flight", type=Path, help="flight folder (holding captures.json)")
    recon.add_argument("-o", "--output", required=True, type=Path, help="reconstruction folder")
    recon.add_argument("--mode", choices=("sfm", "known-poses"))
    recon.add_argument("--dense", choices=("auto", "cpu", "cuda", "off"))
    recon.add_argument("--matching", choices=("auto", "exhaustive", "spatial"))
    recon.add_argument("--no-masks", action="store_true",
                       help="dense stereo over whole images, not only the target's masks")

    evaluate = sub.add_parser("evaluate", help="claimed coverage vs the reconstruction")
    evaluate.add_argument("plan", type=Path, help="plan.json (or the folder holding it)")
    evaluate.add_argument("recon", type=Path, help="reconstruction folder")
    evaluate.add_argument("-o", "--output", required=True, type=Path, help="evaluation folder")
    evaluate.add_argument("--tau", type=float, metavar="M",
                          help="distance threshold (default 0.5 %% of the bounding diagonal)")
    return parser


def recon_settings_from_args(args: argparse.Namespace) -> ReconSettings:
    settings = _override(ReconSettings(), {"mode": args.mode, "dense": args.dense,
                                           "matching": args.matching})
    if args.no_masks:
        settings = dataclasses.replace(settings, use_masks=False)
    settings.validate()
    return settings


def dense_backend(settings: ReconSettings) -> tuple[ReconSettings, object]:
    """Resolve ``--dense``: the settings with the method actually used, and the dense stereo
    function (CPU multi-view stereo on OpenCV) or None for off."""
    import pycolmap

    choice = settings.dense
    if choice == "off":
        return settings, None
    if choice == "cuda" and not pycolmap.has_cuda:
        raise InputError("--dense cuda: this pycolmap was built without CUDA (install "
                         "pycolmap-cuda12 on a machine with an NVIDIA GPU), use --dense cpu")
    if choice == "cuda" or (choice == "auto" and pycolmap.has_cuda):
        log.warning("CUDA patch-match stereo is not wired in yet; using the CPU stereo")
    from vpsim.mvs import dense_cpu

    return dataclasses.replace(settings, dense="cpu"), dense_cpu


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from vpsim.reconstruct import ReconstructionFailed, run_reconstruction

    settings, dense = dense_backend(recon_settings_from_args(args))
    try:
        summary_path = run_reconstruction(args.flight, args.output, settings, dense=dense)
    except ReconstructionFailed as exc:
        print(f"vpsim: reconstruction failed: {exc} (see {args.output / 'summary.json'})",
              file=sys.stderr)
        return 1
    summary = json.loads(summary_path.read_text())
    dense = summary.get("dense") or {}
    print(f"reconstruction: {summary['registered']} of {summary['n_images']} images "
          f"registered, {summary['n_points']} sparse points, mean reprojection error "
          f"{summary['mean_reprojection_error_px']:.2f} px; dense: {dense.get('method')} "
          f"({dense.get('n_points', 0)} points)")
    for name in summary.get("unregistered_names", []):
        print(f"warning: image {name} not registered", file=sys.stderr)
    for name in summary.get("missing_images", []):
        print(f"warning: image {name} is missing from the flight folder", file=sys.stderr)
    print(f"wrote {summary_path}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from vpsim.evaluate import run_evaluation

    plan = args.plan / "plan.json" if args.plan.is_dir() else args.plan
    metrics_path = run_evaluation(plan, args.recon, args.output, args.tau)
    m = json.loads(metrics_path.read_text())
    patches = m["patches"]
    print(f"claimed coverage {100 * m['claimed_coverage']:.1f} %, realised "
          f"{100 * m['realised_coverage']:.1f} % of patches; completeness "
          f"{100 * m['completeness']:.1f} %, precision {100 * m['precision']:.1f} % at tau = "
          f"{1000 * m['tau_m']:.1f} mm; {patches['claimed_not_realised']} patches claimed "
          f"but not realised")
    if m.get("failure"):
        print(f"warning: the reconstruction failed: {m['failure']}", file=sys.stderr)
    print(f"wrote {metrics_path.parent / 'report.html'}")
    return 0


def fly_settings_from_args(args: argparse.Namespace) -> FlySettings:
    settings = FlySettings()
    if args.calm:
        settings = dataclasses.replace(settings, wind_mps=0.0, gust_mps=0.0, gnss_noise_m=0.0,
                                       gnss_vertical_noise_m=0.0, attitude_noise_deg=0.0)
    settings = _override(settings, {
        "seed": args.seed, "wind_mps": args.wind, "wind_direction_deg": args.wind_direction,
        "gust_mps": args.gusts, "gnss_noise_m": args.gnss_noise,
        "gnss_vertical_noise_m": args.gnss_vertical_noise,
        "attitude_noise_deg": args.attitude_noise, "image_scale": args.image_scale,
        "safety_margin_m": args.safety_margin, "cruise_speed_mps": args.speed})
    if args.distortion is not None:
        settings = _override(settings, {"distortion_k1": args.distortion[0],
                                        "distortion_k2": args.distortion[1]})
    settings.validate()
    return settings


def cmd_fly(args: argparse.Namespace) -> int:
    from vpsim.fly import run_flight

    captures = run_flight(args.plan, args.output, fly_settings_from_args(args))
    record = json.loads(captures.read_text())
    summary = record["summary"]
    pos, ang = summary["position_error_m"], summary["direction_error_deg"]
    print(f"flight: {summary['n_captured']} of {summary['n_planned']} viewpoints captured "
          f"({summary['n_missed']} missed, {summary['n_skipped']} skipped); route "
          f"{summary['route_length_m']:.1f} m, {summary['sim_time_s']:.0f} s simulated in "
          f"{summary['wall_time_s']:.0f} s")
    if pos["median"] is not None:
        print(f"pose error at capture: median {pos['median'] * 100:.1f} cm, "
              f"{ang['median']:.2f} deg (p90 {pos['p90'] * 100:.1f} cm, {ang['p90']:.2f} deg)")
    for item in record["skipped"] + record["missed"]:
        print(f"warning: viewpoint {item['viewpoint_id']}: {item['reason']}", file=sys.stderr)
    print(f"wrote {captures}")
    return 0


def resolve_target(target: str) -> SceneFile:
    """A scene file, a built-in scene name, or a bare mesh with default settings."""
    path = Path(target)
    if not path.exists() and (SCENES_DIR / f"{target}.toml").is_file():
        path = SCENES_DIR / f"{target}.toml"
    if path.suffix.lower() == ".toml":
        return load_scene_file(path)
    if not path.exists():
        raise InputError("no such file", path)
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
    plan = _override(plan, {"method": args.method, "gamma": args.gamma, "seed": args.seed,
                            "max_incidence_deg": args.max_incidence,
                            "min_altitude_m": args.min_altitude, "iterations": args.iterations,
                            "candidates_per_iteration": args.candidates})
    if args.fod is not None:
        plan = _override(plan, {"fod_min_m": args.fod[0], "fod_max_m": args.fod[1]})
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
    from vpsim.plan import run_plan
    from vpsim.scene import build_scene

    scene_file = resolve_target(args.target)
    scene_settings, camera, plan_settings = settings_from_args(args, scene_file)
    out = args.output
    scene_json = build_scene(scene_file.mesh, out / "scene", scene_settings, scene_file.name)
    plan_json = run_plan(scene_json.parent, out, camera, plan_settings)
    _summarise_plan(plan_json)
    return 0


def _summarise_plan(plan_json: Path) -> None:
    plan = json.loads(plan_json.read_text())
    t = plan["timings_s"]
    print(f"{plan['method']} plan: {plan['n_viewpoints']} viewpoints from "
          f"{plan['n_candidates']} candidates; coverage {100 * plan['coverage']:.1f} % of "
          f"{plan['scene']['n_patches']} patches seen >= {plan['gamma']} times "
          f"(coverable {100 * plan['coverable']:.1f} %); {t['total']:.1f} s")
    for warning in plan.get("warnings", []):
        print(f"warning: {warning}", file=sys.stderr)
    print(f"wrote {plan_json}")


COMMANDS = {"plan": cmd_plan, "fly": cmd_fly, "reconstruct": cmd_reconstruct,
            "evaluate": cmd_evaluate}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except InputError as exc:
        print(f"vpsim: error: {exc}", file=sys.stderr)
        return 2
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1
                                                else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return COMMANDS[args.command](args)
    except InputError as exc:
        print(f"vpsim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vpsim: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal failure: one line, the traceback with -v
        log.debug("internal error", exc_info=True)
        print(f"vpsim: internal error: {type(exc).__name__}: {exc} (run with -vv for the "
              f"traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
