"""Dense reconstruction (multi-view stereo) with COLMAP's own CUDA PatchMatch stereo, where
pycolmap is built with CUDA (the CPU path: :mod:`vpsim.recon.mvs`)."""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from vpsim.core.settings import ReconSettings
from vpsim.core.timing import StepTimes
from vpsim.recon.model import model_points
from vpsim.recon.mvs import camera_intrinsics

log = logging.getLogger(__name__)


def dense_cuda(reconstruction: pycolmap.Reconstruction, image_dir: Path,
               mask_paths: dict[str, Path] | None, out_dir: Path,
               settings: ReconSettings, times: StepTimes | None = None
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """COLMAP's own multi-view stereo (pycolmap built with CUDA): undistortion, PatchMatch
    stereo with the geometric consistency pass, then stereo fusion; fused points outside every
    view's target mask are dropped when masks are given.

    Same contract as :func:`vpsim.recon.mvs.dense_cpu`. Without CUDA pycolmap raises
    ValueError ("requires CUDA or HIP"); the reconstruct stage records that under summary.json's
    dense error and keeps the sparse points. The undistorted images, depth and normal maps live
    in a temporary folder ``out_dir/.mvs.XXXX.part``, removed however this ends (a killed run's
    by the next ``vpsim run``). ``times`` gets the sub-steps "dense.views" (undistortion),
    "dense.depth_maps" (PatchMatch) and "dense.fusion".
    """
    times = times or StepTimes()
    rec = reconstruction
    if rec.num_reg_images() < 2:
        return None
    work = Path(tempfile.mkdtemp(prefix=".mvs.", suffix=".part", dir=out_dir))
    try:
        sparse = work / "sparse-input"
        sparse.mkdir()
        rec.write(str(sparse))
        dense_dir = work / "dense"
        names = [rec.image(i).name for i in sorted(rec.reg_image_ids())]
        with times.step("dense.views"):
            pycolmap.undistort_images(dense_dir, sparse, Path(image_dir), image_names=names)
        log.debug("dense (CUDA): %d views undistorted", len(list((dense_dir / "images")
                                                                .glob("*"))))
        options = pycolmap.PatchMatchOptions()
        options.max_image_size = settings.dense_max_image_size
        options.geom_consistency = True
        with times.step("dense.depth_maps"):
            pycolmap.patch_match_stereo(dense_dir, options=options)
        fusion = pycolmap.StereoFusionOptions()
        fusion.max_image_size = settings.dense_max_image_size
        with times.step("dense.fusion"):
            fused = pycolmap.stereo_fusion(dense_dir / "fused.ply", dense_dir,
                                           options=fusion)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    xyz, rgb = model_points(fused)
    if not len(xyz):
        return None
    if mask_paths and settings.use_masks:
        keep = points_in_masks(rec, xyz, mask_paths)
        xyz, rgb = xyz[keep], rgb[keep]
    log.info("dense (CUDA PatchMatch): %d points from %d views", len(xyz), len(names))
    return xyz, rgb


def points_in_masks(rec: pycolmap.Reconstruction, xyz: np.ndarray,
                    mask_paths: dict[str, Path]) -> np.ndarray:
    """(N,) bool: world points (N, 3) that project inside the target mask of at least one
    registered view that sees them in front of it."""
    keep = np.zeros(len(xyz), dtype=bool)
    for image_id in rec.reg_image_ids():
        im = rec.image(image_id)
        path = mask_paths.get(im.name)
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path is not None else None
        if mask is None:
            continue
        K, dist = camera_intrinsics(rec.camera(im.camera_id))
        pose = im.cam_from_world()
        R = np.asarray(pose.rotation.matrix())
        t = np.asarray(pose.translation).reshape(3)
        Xc = xyz @ R.T + t
        front = Xc[:, 2] > 1e-6
        uv, _ = cv2.projectPoints(Xc[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                  dist if dist is not None else np.zeros(4))
        uv = np.round(uv.reshape(-1, 2)).astype(np.int64)
        h, w = mask.shape
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        hit = np.zeros(int(front.sum()), dtype=bool)
        hit[inside] = mask[uv[inside, 1], uv[inside, 0]] > 0
        keep[np.flatnonzero(front)[hit]] = True
    return keep
