"""Alignment of an SfM model to the world frame: a robust Sim3 from its camera centres to the
TELEMETRY positions (never the true poses), its rotation refined with the telemetry attitudes
when the flight records their noise; and the similarity fits it uses (pure numpy). The inlier
threshold is three standard deviations of the expected centre error, the GNSS noise and the
SfM's own (its reprojection error at the scene's depth, :func:`inlier_threshold`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from vpsim.recon.model import median_depth
from vpsim.recon.run import Run

log = logging.getLogger(__name__)

MIN_ALIGNMENT_ERROR_M = 0.05  # the Sim3 inlier threshold's floor (see inlier_threshold)

Sim3 = tuple[float, np.ndarray, np.ndarray]  # (scale s, rotation R (3, 3), translation t (3,))


@dataclass(frozen=True)
class _Centres:
    """The registered images' camera centres in the model and their telemetry positions."""

    names: list[str]  # N image names
    model: np.ndarray  # (N, 3), model frame
    telemetry: np.ndarray  # (N, 3) m, world frame


def align(run: Run, rec: Any) -> bool:
    """Robust Sim3 from the model's camera centres to the telemetry positions, its rotation
    refined with the telemetry attitudes when the flight records their noise; applied to
    ``rec`` (pycolmap.Reconstruction) and recorded as the summary's "alignment". False when
    there is none."""
    import pycolmap

    with run.times.step("alignment"):
        images = [rec.image(i) for i in sorted(rec.reg_image_ids())]
        names = [image.name for image in images]
        centres = _Centres(names, np.array([image.projection_center() for image in images]),
                           np.array([run.by_name[n].position for n in names]))
        focal = float(np.mean([rec.camera(i).mean_focal_length() for i in rec.cameras]))
        max_error = inlier_threshold(
            run.flight.gnss_noise_m, float(rec.compute_mean_reprojection_error()),
            median_depth(rec) * robust_scale(centres.model, centres.telemetry), focal)
        fit, method = _robust_fit(run, rec, centres, max_error)
        if fit is None:
            run.summary.alignment = {"method": method, "target": "telemetry",
                                        "max_error_m": max_error, "failed": True}
            return False
        inliers = _residuals(fit, centres) <= max_error
        if np.isfinite(run.flight.attitude_noise_deg) and inliers.sum() >= 3:
            method += " refined with the telemetry attitudes"
            model_rotations = np.array([image.cam_from_world().rotation.matrix() for image, ok
                                        in zip(images, inliers, strict=True) if ok])
            fit = _refined(run, fit, centres, inliers, model_rotations)
        scale, rotation, translation = fit
        rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(rotation), translation[:, None]))
    run.summary.alignment = _alignment_record(run, fit, method, centres, max_error)
    return True


def _robust_fit(run: Run, rec: Any, centres: _Centres,
                max_error: float) -> tuple[Sim3 | None, str]:
    """pycolmap's LO-RANSAC alignment of the model's centres to the telemetry positions, else
    RANSAC over Umeyama fits; and the method's name."""
    import pycolmap

    ransac = pycolmap.RANSACOptions()
    ransac.max_error = max_error
    ransac.random_seed = run.settings.seed
    sim = pycolmap.align_reconstruction_to_locations(rec, centres.names, centres.telemetry, 3,
                                                     ransac)
    if sim is not None:
        return ((float(sim.scale), np.asarray(sim.rotation.matrix()),
                 np.asarray(sim.translation).reshape(3)),
                "pycolmap.align_reconstruction_to_locations (LO-RANSAC)")
    log.warning("pycolmap found no Sim3 alignment; trying RANSAC over Umeyama fits")
    return (ransac_sim3(centres.model, centres.telemetry, max_error, seed=run.settings.seed),
            "RANSAC over Umeyama fits")


def _residuals(fit: Sim3, centres: _Centres) -> np.ndarray:
    """(N,) m: how far ``fit`` takes each model centre from its telemetry position."""
    scale, rotation, translation = fit
    return np.linalg.norm(centres.model @ rotation.T * scale + translation - centres.telemetry,
                          axis=1)


def _refined(run: Run, fit: Sim3, centres: _Centres, inliers: np.ndarray,
             model_rotations: np.ndarray) -> Sim3:
    """``fit`` refined with the attitudes of the ``inliers`` (N,) bool: their model
    cam_from_world rotations (I, 3, 3) against the telemetry's."""
    return refine_sim3_with_attitudes(
        centres.model[inliers], centres.telemetry[inliers], model_rotations,
        np.array([run.by_name[n].rotation for n, ok
                  in zip(centres.names, inliers, strict=True) if ok]),
        fit[1], run.flight.gnss_noise_m, run.flight.attitude_noise_deg)


def _alignment_record(run: Run, fit: Sim3, method: str, centres: _Centres,
                      max_error: float) -> dict:
    """summary.json's "alignment": the Sim3, its inliers and residuals (logged too)."""
    scale, rotation, translation = fit
    names = centres.names
    residuals = _residuals(fit, centres)
    inliers = residuals <= max_error
    log.info("alignment: scale %.4g, %d of %d inliers, residual median %.3f m, max %.3f m",
             scale, inliers.sum(), len(names), np.median(residuals), residuals.max())
    return {
        "method": method,
        "target": "telemetry",
        "max_error_m": max_error,
        "gnss_noise_m": run.flight.gnss_noise_m,
        "attitude_noise_deg": (run.flight.attitude_noise_deg
                               if np.isfinite(run.flight.attitude_noise_deg) else None),
        "scale": scale,
        "rotation": rotation,
        "translation": translation,
        "n_inliers": int(inliers.sum()),
        "n_images": len(names),
        "outliers": [n for n, ok in zip(names, inliers, strict=True) if not ok],
        "residuals_m": {"median": float(np.median(residuals)),
                        "max": float(residuals.max()),
                        "per_image": dict(zip(names, residuals.tolist(), strict=True))},
    }


# -- similarity fits (pure) -------------------------------------------------------------------

def inlier_threshold(gnss_noise_m: float, reprojection_px: float, depth_m: float,
                     focal_px: float) -> float:
    """The Sim3 inlier threshold (m): three standard deviations of a camera centre's error
    against its telemetry position, the GNSS noise (m) and the SfM centre's own error (a
    ``reprojection_px`` error at the scene's median depth ``depth_m`` with a ``focal_px``
    camera: a statue's sub-millimetre, a tower's seen from 40 m a few centimetres), at least
    MIN_ALIGNMENT_ERROR_M."""
    sfm = depth_m * reprojection_px / focal_px if np.isfinite(depth_m) and focal_px > 0 else 0.0
    return max(MIN_ALIGNMENT_ERROR_M, 3.0 * float(np.hypot(gnss_noise_m, sfm)))


def robust_scale(src: np.ndarray, dst: np.ndarray) -> float:
    """The scale from ``src`` (N, 3) to ``dst`` (N, 3) that no outlier moves: the median
    ratio of the distances of each point to the next (in order); 1 with fewer than 2."""
    if len(src) < 2:
        return 1.0
    a = np.linalg.norm(np.diff(src, axis=0), axis=1)
    b = np.linalg.norm(np.diff(dst, axis=0), axis=1)
    ok = a > 1e-12
    return float(np.median(b[ok] / a[ok])) if ok.any() else 1.0


def umeyama(src: np.ndarray, dst: np.ndarray) -> Sim3:
    """Least-squares similarity dst ~ s R src + t of point sets (N, 3): (s, R (3, 3), t (3,))."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sigma, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    var = (a ** 2).sum() / len(src)
    scale = float(np.trace(np.diag(sigma) @ sign) / var) if var > 0 else 1.0
    return scale, rotation, mu_d - scale * rotation @ mu_s


def ransac_sim3(src: np.ndarray, dst: np.ndarray, max_error: float, seed: int = 0,
                trials: int = 2000) -> Sim3 | None:
    """Robust similarity dst ~ s R src + t of point sets (N, 3) (RANSAC over 3-point Umeyama
    fits, refit on the inliers); None when fewer than 3 points agree within ``max_error``."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    n = len(src)
    if n < 3:
        return None
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(trials):
        sample = rng.choice(n, 3, replace=False)
        scale, rotation, t = umeyama(src[sample], dst[sample])
        if not np.isfinite(scale) or scale <= 0:
            continue
        inliers = np.linalg.norm(src @ rotation.T * scale + t - dst, axis=1) <= max_error
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None or best.sum() < 3:
        return None
    for _ in range(3):
        scale, rotation, t = umeyama(src[best], dst[best])
        inliers = np.linalg.norm(src @ rotation.T * scale + t - dst, axis=1) <= max_error
        if inliers.sum() < 3 or np.array_equal(inliers, best):
            break
        best = inliers
    return scale, rotation, t


def refine_sim3_with_attitudes(src: np.ndarray, dst: np.ndarray, src_rotations: np.ndarray,
                               dst_rotations: np.ndarray, rotation: np.ndarray,
                               position_noise_m: float, attitude_noise_deg: float) -> Sim3:
    """Similarity dst ~ s R src + t from camera centres (N, 3) AND orientations.

    ``src_rotations`` (N, 3, 3) are the model's cam_from_world rotations, ``dst_rotations`` the
    telemetry's (gimbal attitude); after the transform a camera's rotation is R_src R^T, so each
    pair gives R ~ R_dst^T R_src. The rotation is the weighted chordal mean of those N
    estimates (weight 1 / attitude variance each) and of ``rotation``, the centres-only fit
    (weight N x spread^2 / position variance, its information); scale and translation are then
    the least-squares fit of the centres with that rotation fixed. With 32 views, 1 cm GNSS
    noise and 0.1 degree attitude noise this cuts the rotation error about four-fold.
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    sigma_p = max(float(position_noise_m), 1e-3)
    sigma_r = np.radians(max(float(attitude_noise_deg), 1e-3))
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    spread2 = float(np.mean(np.sum((dst - mu_d) ** 2, axis=1))) * 2.0 / 3.0
    per_view = np.einsum("nji,njk->ik", dst_rotations, src_rotations)  # sum of R_dst^T R_src
    m = per_view / sigma_r ** 2 + len(src) * spread2 / sigma_p ** 2 * np.asarray(rotation)
    u, _, vt = np.linalg.svd(m)
    refined = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    a = (src - mu_s) @ refined.T
    b = dst - mu_d
    denominator = float(np.sum(a * a))
    scale = float(np.sum(a * b) / denominator) if denominator > 0 else 1.0
    return scale, refined, mu_d - scale * refined @ mu_s
