"""Dense reconstruction (multi-view stereo) on the CPU with OpenCV.

pycolmap's PatchMatch stereo needs CUDA (:func:`vpsim.recon.mvs_cuda.dense_cuda` runs it where
pycolmap has CUDA), so the CPU path (:func:`dense_cpu`) is pairwise rectified stereo:

1. neighbours: for every reference view, the (up to 4) views that share the most sparse points
   at a usable triangulation angle (5-55 degrees at the scene) with a baseline across both
   optical axes;
2. pairwise stereo: rectify the pair (``cv2.initUndistortRectifyMap`` + ``cv2.remap``, with the
   camera's distortion where it has some), semi-global matching (``cv2.StereoSGBM``) over the
   disparity range that the sparse points on the target imply, then disparity -> depth along
   the reference camera's rays (each view matches its own partners: matching a pair once for
   both of its views measured 0.8 points less realised coverage on the statue). A left-right
   check (``stereo_lr_check``: the pair matched again, right to left) is off by default: the
   multi-view checks of step 4 at 0.5 % keep the accuracy it gave at 1 %, in half the time
   (docs/benchmarks.md);
3. masks: only depths inside the target mask of the reference view (grown by a pixel for the
   working scale's resampling: a wider margin keeps background at the silhouette);
4. fusion: per reference view the median of the neighbours' consistent depths; a pixel survives
   only if its 3D point re-projects into >= 1 other view whose depth map agrees within 0.5 %;
   the survivors, averaged with the agreeing views' points, are subsampled to a voxel grid.

The images are matched at a working scale no finer than the fused cloud keeps (a pixel at the
scene's median depth a quarter of the fusion voxel, :func:`footprint_focal`), at most
``dense_max_image_size`` wide: a small target's images stay whole, a building's seen from tens
of metres shrink, and the matching time with them. Steps 2 and 4 run a view per worker thread
on every usable core (OpenCV and numpy release the GIL), the results taken in the views' order,
so the cloud is the same however many threads there are.

Conventions: OpenCV pixels (centre of the top-left pixel at (0, 0)) inside this module; COLMAP's
principal point is 0.5 px larger and is converted on the way in. Poses are COLMAP's
``cam_from_world``; world units are metres.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from vpsim.core.camera import camera_centre
from vpsim.core.progress import progress
from vpsim.core.settings import ReconSettings
from vpsim.core.timing import StepTimes
from vpsim.recon.model import median_depth

log = logging.getLogger(__name__)

# Neighbour selection.
MAX_NEIGHBOURS = 4  # stereo partners per reference view (6: 25 % more time, +0.1 point)
MIN_ANGLE = np.radians(5.0)  # triangulation angle at the scene, lower and upper bound
MAX_ANGLE = np.radians(55.0)
BEST_ANGLE = np.radians(20.0)  # preferred angle (accuracy against matching difficulty)
MIN_ACROSS = 0.3  # sine of the angle between the baseline and either optical axis
MIN_SHARED = 10  # shared sparse points for a view to count as overlapping
MAX_CHECK_VIEWS = 20  # views used for the multi-view geometric consistency check

# Semi-global matching.
BLOCK_SIZE = 5
UNIQUENESS = 10
SPECKLE_WINDOW = 100
SPECKLE_RANGE = 2  # disparity units (OpenCV multiplies by 16)
LR_MAX_DIFF = 1.0  # px, left-right consistency
DISPARITY_MARGIN = 0.15  # relative widening of the sparse points' disparity range
MAX_DISPARITIES = 256
MIN_RANGE_POINTS = 10  # sparse points a disparity range is taken from (fewer: all points)

# Working scale: no finer than the fused cloud keeps (a pixel at the median depth a quarter of
# its voxel: the statue's images stay whole, a tower's seen from 40 m shrink to about half)
SAMPLES_PER_VOXEL = 4.0
MIN_WORKING_SIZE = 480  # px, the longer side: semi-global matching's blocks stay small

# Fusion.
MASK_DILATION = 1  # px (4: background at the silhouettes, statue 1.31 mm against 1.24 mm)
# relative depth agreement between the pairs of one reference view, and between views: 0.5 %
# keeps the accuracy the left-right check gave at 1 % (statue: 1.43 mm against 1.42 mm, +1.0
# points of completeness), at half the stereo time
MERGE_TOLERANCE = 0.005
CHECK_TOLERANCE = 0.005
MIN_CONSISTENT = 1  # other views that must agree (2 loses ~10 % completeness on gamma=2 plans)
VOXEL_FRACTION = 1e-3  # voxel edge as a fraction of the sparse scene's diagonal


@dataclass
class _View:
    image_id: int
    name: str
    K: np.ndarray  # (3, 3) OpenCV convention, at the working scale
    dist: np.ndarray | None  # OpenCV distortion coefficients, None when undistorted
    R: np.ndarray  # cam_from_world rotation
    t: np.ndarray
    centre: np.ndarray  # camera centre in the world
    image: np.ndarray  # (H, W, 3) uint8 BGR at the working scale
    mask: np.ndarray | None  # (H, W) bool, dilated target mask, or None
    point_ids: np.ndarray  # indices into the sparse point array of points it observes
    rays: np.ndarray | None = None  # (H, W, 2) float32 undistorted normalised coordinates
    range_cache: tuple[int, np.ndarray | None] | None = None  # (id of xyz, range_point_ids)

    @property
    def size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]

    def to_cam(self, X: np.ndarray) -> np.ndarray:
        return X @ self.R.T + self.t

    def project(self, Xc: np.ndarray) -> np.ndarray:
        """Pixel coordinates of camera-frame points (N, 3) (z > 0 assumed)."""
        if self.dist is None:
            uv = Xc[:, :2] / Xc[:, 2:3]
            return uv * (self.K[0, 0], self.K[1, 1]) + (self.K[0, 2], self.K[1, 2])
        uv, _ = cv2.projectPoints(Xc.reshape(-1, 1, 3).astype(np.float64), np.zeros(3),
                                  np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def range_point_ids(self, xyz: np.ndarray) -> np.ndarray | None:
        """The sparse points (indices into ``xyz``) whose disparities bound this view's stereo
        (:func:`_target_point_ids`), None when it sees none in front of it; worked out once
        for all of its pairs."""
        if self.range_cache is None or self.range_cache[0] != id(xyz):
            ids = _target_point_ids(self, xyz) if len(_scene_depths(self, xyz)) else None
            self.range_cache = (id(xyz), ids)
        return self.range_cache[1]

    def ray_grid(self) -> np.ndarray:
        if self.rays is None:
            w, h = self.size
            u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
            if self.dist is None:
                xn = (u - self.K[0, 2]) / self.K[0, 0]
                yn = (v - self.K[1, 2]) / self.K[1, 1]
                self.rays = np.stack([xn, yn], axis=-1).astype(np.float32)
            else:
                pix = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
                und = cv2.undistortPoints(pix.astype(np.float64), self.K, self.dist)
                self.rays = und.reshape(h, w, 2).astype(np.float32)
        return self.rays


def camera_intrinsics(camera: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray | None]:
    """OpenCV K (pixel centres at integers) and distortion coefficients of a COLMAP camera."""
    name = camera.model.name
    p = np.asarray(camera.params, dtype=np.float64)
    if name in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        k = {"SIMPLE_PINHOLE": [], "SIMPLE_RADIAL": [p[3]], "RADIAL": [p[3], p[4]]}[name]
        dist = np.array((list(k) + [0.0, 0.0, 0.0, 0.0])[:4]) if k else None
        if name == "RADIAL":
            dist = np.array([p[3], p[4], 0.0, 0.0])
    elif name in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        dist = np.array(p[4:], dtype=np.float64) if name != "PINHOLE" else None
    else:
        raise ValueError(f"dense_cpu does not support the {name} camera model")
    if dist is not None and not np.any(dist):
        dist = None
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    return K, dist


def footprint_focal(rec: pycolmap.Reconstruction, voxel: float) -> float:
    """The working focal length (px) at which a pixel at the scene's median depth
    (``model.median_depth``, m) is ``voxel`` / SAMPLES_PER_VOXEL wide: finer depth maps only
    add points the fusion's voxel grid averages away. Infinite without points."""
    depth = median_depth(rec)
    if not np.isfinite(depth) or voxel <= 0:
        return float("inf")
    return SAMPLES_PER_VOXEL * depth / voxel


def _load_views(rec: pycolmap.Reconstruction, image_dir: Path,
                mask_paths: dict[str, Path] | None, settings: ReconSettings,
                point_index: dict[int, int], focal: float = float("inf")) -> list[_View]:
    """The registered images as stereo views at the working scale: at most
    ``settings.dense_max_image_size`` wide and no finer than the working focal length
    ``focal`` (px) asks (but at least MIN_WORKING_SIZE px wide)."""
    views = []
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                       (2 * MASK_DILATION + 1, 2 * MASK_DILATION + 1))
    for image_id in sorted(rec.reg_image_ids()):
        im = rec.image(image_id)
        path = Path(image_dir) / im.name
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            log.warning("dense: cannot read %s, skipping it", path)
            continue
        cam = rec.camera(im.camera_id)
        K, dist = camera_intrinsics(cam)
        h0, w0 = img.shape[:2]
        if (w0, h0) != (cam.width, cam.height):
            K[:2] *= np.array([[w0 / cam.width], [h0 / cam.height]])
        f0 = float(max(K[0, 0], K[1, 1]))
        scale = min(1.0, settings.dense_max_image_size / max(w0, h0),
                    max(focal / f0, MIN_WORKING_SIZE / max(w0, h0)))
        if scale < 1.0:
            w, h = max(1, round(w0 * scale)), max(1, round(h0 * scale))
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            sx, sy = w / w0, h / h0
            K = K.copy()
            K[0, 0] *= sx
            K[1, 1] *= sy
            K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
            K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        mask = None
        if mask_paths is not None and settings.use_masks:
            mpath = mask_paths.get(im.name)
            m = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE) if mpath is not None else None
            if m is None:
                log.warning("dense: no mask for %s, using the whole image", im.name)
            else:
                m = cv2.resize((m > 0).astype(np.uint8), img.shape[1::-1],
                               interpolation=cv2.INTER_NEAREST)
                mask = cv2.dilate(m, kernel) > 0
        pose = im.cam_from_world()
        R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
        t = np.asarray(pose.translation, dtype=np.float64)
        ids = [point_index[p.point3D_id] for p in im.points2D
               if p.has_point3D() and p.point3D_id in point_index]
        views.append(_View(image_id, im.name, K, dist, R, t, camera_centre(R, t), img, mask,
                           np.unique(np.asarray(ids, dtype=np.int64))))
    return views


def _scene_depths(view: _View, xyz: np.ndarray) -> np.ndarray:
    """Depths of the sparse points the view observes (all points in front of it if none)."""
    ids = view.point_ids
    pts = xyz[ids] if len(ids) >= 10 else xyz
    z = view.to_cam(pts)[:, 2]
    if len(ids) < 10:
        Xc = view.to_cam(pts)
        ok = Xc[:, 2] > 0
        if ok.any():
            uv = view.project(Xc[ok])
            w, h = view.size
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            z = Xc[ok][inside, 2]
        else:
            z = z[:0]
    return z[z > 0]


def _select_neighbours(views: list[_View], xyz: np.ndarray, max_angle: float = MAX_ANGLE,
                       min_across: float = MIN_ACROSS) -> list[list[int]]:
    """Indices of the best stereo partners of each view."""
    n = len(views)
    shared = np.zeros((n, n), dtype=np.int64)
    sets = [set(v.point_ids.tolist()) for v in views]
    for i in range(n):
        for j in range(i + 1, n):
            shared[i, j] = shared[j, i] = len(sets[i] & sets[j])
    out = []
    for i, ref in enumerate(views):
        ids = ref.point_ids
        depths = _scene_depths(ref, xyz)
        axis = ref.R[2]
        if len(depths) == 0:
            out.append([])
            continue
        scores = []
        for j, other in enumerate(views):
            if j == i:
                continue
            common = np.fromiter(sets[i] & sets[j], dtype=np.int64) if shared[i, j] else ids[:0]
            if len(common) >= MIN_SHARED:
                to_ref = ref.centre - xyz[common]
                to_other = other.centre - xyz[common]
                cosang = np.sum(to_ref * to_other, axis=1) / (
                    np.linalg.norm(to_ref, axis=1) * np.linalg.norm(to_other, axis=1))
                angle = float(np.median(np.arccos(np.clip(cosang, -1.0, 1.0))))
            else:
                # no shared tracks: judge by the point at the median depth on the optical axis
                scene = ref.centre + float(np.median(depths)) * axis
                a, b = ref.centre - scene, other.centre - scene
                angle = float(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)),
                                                -1.0, 1.0)))
                if other.R[2] @ axis < np.cos(np.radians(60.0)):
                    continue
            if not MIN_ANGLE <= angle <= max_angle:
                continue
            # rectification needs a baseline across both optical axes, not along them
            b = (other.centre - ref.centre) / max(np.linalg.norm(other.centre - ref.centre), 1e-12)
            along = max(abs(b @ axis), abs(b @ other.R[2]))
            across = np.sqrt(max(0.0, 1.0 - along ** 2))
            if across < min_across:
                continue
            weight = across * np.exp(-0.5 * ((angle - BEST_ANGLE) / np.radians(15.0)) ** 2)
            overlap = shared[i, j] if len(ids) >= 10 else 1.0
            scores.append((overlap * weight, j))
        scores.sort(reverse=True)
        out.append([j for _, j in scores[:MAX_NEIGHBOURS]])
    return out


def _sgbm(num_disp: int) -> cv2.StereoSGBM:
    return cv2.StereoSGBM.create(
        minDisparity=0, numDisparities=num_disp, blockSize=BLOCK_SIZE,
        P1=8 * 3 * BLOCK_SIZE ** 2, P2=32 * 3 * BLOCK_SIZE ** 2, disp12MaxDiff=-1,
        preFilterCap=63, uniquenessRatio=UNIQUENESS, speckleWindowSize=SPECKLE_WINDOW,
        speckleRange=SPECKLE_RANGE, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


@dataclass(frozen=True)
class _Rectification:
    """The rectified frame of a stereo pair: x along the baseline, z between the two optical
    axes."""

    R_rect: np.ndarray  # (3, 3) world -> rectified frame
    R_ref: np.ndarray  # (3, 3) reference camera frame -> rectified frame
    R_oth: np.ndarray  # (3, 3) other camera frame -> rectified frame
    f: float  # px, the focal length of both rectified images
    B: float  # m, the baseline


def _pair_depth(ref: _View, other: _View, xyz: np.ndarray,
                lr_check: bool) -> np.ndarray | None:
    """Depth map (H, W) float32 of ``ref`` from stereo with ``other`` (matched both ways with
    ``lr_check``); NaN where unknown. None when the pair cannot be rectified or gives no
    disparity range or region."""
    rect = _rectification(ref, other)
    if rect is None:
        return None
    disparities = _disparity_range(ref, xyz, rect)
    if disparities is None:
        return None
    d0, num_disp = disparities
    extent = _rectified_extent(ref, rect.R_ref, rect.f)
    if extent is None:
        return None
    u_lo, v_lo, u_hi, v_hi = extent
    width, height = int(np.ceil(u_hi - u_lo)) + 2, int(np.ceil(v_hi - v_lo)) + 2
    w, h = ref.size
    if width * height > 6 * w * h:
        log.debug("dense: pair %s-%s rectifies too obliquely, skipped", ref.name, other.name)
        return None
    cx_l = -u_lo + num_disp + 1
    cy = -v_lo + 1
    canvas = (width + 2 * num_disp, height)
    left, right = _rectify(ref, other, rect, (cx_l, cy, d0), canvas)
    disp_l, valid = _disparity(left, right, num_disp, d0, canvas, lr_check)
    return _reference_depth(ref, rect.R_ref, rect, disp_l, valid, cx_l, cy)


def _rectification(ref: _View, other: _View) -> _Rectification | None:
    """The pair's rectified frame; None for a zero baseline or one along both optical axes."""
    baseline = other.centre - ref.centre
    B = float(np.linalg.norm(baseline))
    if B <= 0:
        return None
    x = baseline / B
    z = ref.R[2] + other.R[2]
    z = z - (z @ x) * x
    if np.linalg.norm(z) < 1e-6:
        return None
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    R_rect = np.stack([x, y, z])  # world -> rectified frame
    f = float(np.mean([ref.K[0, 0], ref.K[1, 1], other.K[0, 0], other.K[1, 1]]))
    return _Rectification(R_rect, R_rect @ ref.R.T, R_rect @ other.R.T, f, B)


def _disparity_range(ref: _View, xyz: np.ndarray,
                     rect: _Rectification) -> tuple[int, int] | None:
    """(d0, number of disparities): the range (px, widened by DISPARITY_MARGIN, a multiple of
    16 up to MAX_DISPARITIES) that the sparse points (K, 3) on the view's target
    (:func:`_target_point_ids`) in front of both rectified cameras imply; None when there are
    none."""
    ids = ref.range_point_ids(xyz)
    if ids is None:
        return None
    P = (xyz[ids] - ref.centre) @ rect.R_rect.T
    P = P[P[:, 2] > 0]
    if len(P) == 0:
        return None
    disp = rect.f * rect.B / P[:, 2]
    d_lo, d_hi = np.percentile(disp, [1, 99])
    d_lo *= 1.0 - DISPARITY_MARGIN
    d_hi *= 1.0 + DISPARITY_MARGIN
    d0 = int(np.floor(d_lo))
    num_disp = int(np.ceil((d_hi - d0) / 16.0)) * 16
    return d0, min(max(num_disp, 16), MAX_DISPARITIES)


def _target_point_ids(view: _View, xyz: np.ndarray) -> np.ndarray:
    """The sparse points (indices into ``xyz`` (K, 3)) whose disparities bound the view's
    stereo: those it observes inside its target mask (only those pixels' depths are kept),
    else all it observes, else every point. At least MIN_RANGE_POINTS of them."""
    ids = view.point_ids
    if len(ids) < MIN_RANGE_POINTS:
        return np.arange(len(xyz))
    if view.mask is None:
        return ids
    Xc = view.to_cam(xyz[ids])
    front = Xc[:, 2] > 0
    uv = np.rint(view.project(Xc[front])).astype(np.int64)
    w, h = view.size
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    on_target = np.zeros(len(uv), bool)
    on_target[inside] = view.mask[uv[inside, 1], uv[inside, 0]]
    target = ids[front][on_target]
    return target if len(target) >= MIN_RANGE_POINTS else ids


def _rectified_extent(view: _View, R_view: np.ndarray, f: float
                      ) -> tuple[float, float, float, float] | None:
    """The region of interest, the (masked) image of ``view``, in rectified pixel
    coordinates of its own rectified camera (``R_view``: its frame -> the rectified frame,
    focal length ``f``, principal point 0): (u_lo, v_lo, u_hi, v_hi); None when the mask is
    empty."""
    w, h = view.size
    if view.mask is not None:
        ys, xs = np.nonzero(view.mask)
        if len(xs) == 0:
            return None
        x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    else:
        x0, x1, y0, y1 = 0, w, 0, h
    s = np.linspace(0.0, 1.0, 17)
    border = np.concatenate([
        np.stack([x0 + s * (x1 - x0), np.full_like(s, y0)], 1),
        np.stack([x0 + s * (x1 - x0), np.full_like(s, y1)], 1),
        np.stack([np.full_like(s, x0), y0 + s * (y1 - y0)], 1),
        np.stack([np.full_like(s, x1), y0 + s * (y1 - y0)], 1)])
    norm = cv2.undistortPoints(border.reshape(-1, 1, 2), view.K, view.dist,
                               R=R_view).reshape(-1, 2)
    u_lo, v_lo = norm.min(0) * f
    u_hi, v_hi = norm.max(0) * f
    return float(u_lo), float(v_lo), float(u_hi), float(v_hi)


def _rectify(ref: _View, other: _View, rect: _Rectification,
             principal: tuple[float, float, int],
             canvas: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The pair's images (H', W', 3) rectified onto ``canvas`` (W', H'); ``principal`` is
    (cx, cy) of the left image and the disparity offset d0 of the right one (px)."""
    cx_l, cy, d0 = principal
    f = rect.f
    P_l = np.array([[f, 0, cx_l, 0], [0, f, cy, 0], [0, 0, 1, 0]])
    P_r = np.array([[f, 0, cx_l + d0, 0], [0, f, cy, 0], [0, 0, 1, 0]])
    map_l = cv2.initUndistortRectifyMap(ref.K, ref.dist, rect.R_ref, P_l, canvas, cv2.CV_32FC1)
    map_r = cv2.initUndistortRectifyMap(other.K, other.dist, rect.R_oth, P_r, canvas,
                                        cv2.CV_32FC1)
    left = cv2.remap(ref.image, *map_l, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    right = cv2.remap(other.image, *map_r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return left, right


def _disparity(left: np.ndarray, right: np.ndarray, num_disp: int, d0: int,
               canvas: tuple[int, int], lr_check: bool) -> tuple[np.ndarray, np.ndarray]:
    """Semi-global matching of a rectified pair, with ``lr_check`` a left-right check (the
    pair matched a second time, right to left): the left image's disparity (H', W') float32
    px (d0 added; 0 where invalid) and where it is valid (bool)."""
    matcher = _sgbm(num_disp)
    disp_l = matcher.compute(left, right).astype(np.float32) / 16.0
    valid = disp_l >= 0
    if lr_check:  # the right view's disparity at the matched pixel must agree
        disp_r = matcher.compute(right[:, ::-1].copy(), left[:, ::-1].copy())
        disp_r = (disp_r.astype(np.float32) / 16.0)[:, ::-1]
        cols = np.arange(canvas[0], dtype=np.float32)[None, :] - disp_l
        rows = np.broadcast_to(np.arange(canvas[1], dtype=np.float32)[:, None], disp_l.shape)
        back = cv2.remap(disp_r, np.ascontiguousarray(cols), np.ascontiguousarray(rows),
                         cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        valid &= (back >= 0) & (np.abs(back - disp_l) <= LR_MAX_DIFF)
    valid[:, :num_disp] = False
    return np.where(valid, disp_l + d0, 0.0).astype(np.float32), valid


def _reference_depth(ref: _View, R_view: np.ndarray, rect: _Rectification,
                     disp_l: np.ndarray, valid: np.ndarray, cx_l: float, cy: float
                     ) -> np.ndarray:
    """The rectified disparity (of the view's own rectified image: ``R_view`` its frame ->
    the rectified frame, principal point (cx_l, cy)) sampled back at each of its pixels:
    depth (H, W) float32 m along its z axis, NaN where unknown or outside its mask."""
    w, h = ref.size
    f = rect.f
    rays = ref.ray_grid()  # undistorted normalised coordinates
    ray3 = np.concatenate([rays, np.ones((h, w, 1), np.float32)], axis=-1)
    rr = ray3 @ R_view.T.astype(np.float32)  # rays in the rectified frame
    qz = rr[..., 2]
    behind = qz <= 1e-6  # rays parallel to or behind the rectified image plane: no disparity
    qz_safe = np.where(behind, 1.0, qz)
    qu = np.where(behind, -1.0, f * rr[..., 0] / qz_safe + cx_l).astype(np.float32)
    qv = np.where(behind, -1.0, f * rr[..., 1] / qz_safe + cy).astype(np.float32)
    d_lin = cv2.remap(disp_l, qu, qv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    ok = cv2.remap(valid.astype(np.float32), qu, qv, cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT) > 0.999
    d_near = cv2.remap(disp_l, qu, qv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    ok &= (qz > 0) & (d_lin > 0) & (np.abs(d_lin - d_near) < 1.0)
    if ref.mask is not None:
        ok &= ref.mask
    # rectified depth Z = f B / d along the ray; reference depth = Z * (ray z / rectified z)
    depth = np.full((h, w), np.nan, np.float32)
    depth[ok] = (f * rect.B / d_lin[ok]) / qz[ok]
    return depth


def _merge(stack: list[np.ndarray]) -> np.ndarray:
    """Median of the consistent pairwise depths of one reference view."""
    D = np.stack(stack)
    med = _nan_median(D)
    with np.errstate(invalid="ignore"):  # NaN compares False: not agreeing
        agree = np.abs(D - med) <= MERGE_TOLERANCE * med
    n_valid = np.sum(np.isfinite(D), axis=0)
    n_agree = np.sum(agree, axis=0)
    out = np.where(agree, D, 0.0).sum(0) / np.maximum(n_agree, 1)
    keep = (n_agree >= 1) & ((n_valid == 1) | (n_agree >= 2))
    return np.where(keep, out, np.nan).astype(np.float32)


def _nan_median(D: np.ndarray) -> np.ndarray:
    """The median over axis 0 of ``D`` (K, H, W) ignoring NaN (NaN where all are): numpy's
    nanmedian without its warnings (which are not thread-safe to silence) and its masked
    arrays."""
    n = np.sum(np.isfinite(D), axis=0)
    ordered = np.sort(D, axis=0)  # NaN last
    lo = np.take_along_axis(ordered, np.maximum(n - 1, 0)[None] // 2, axis=0)[0]
    hi = np.take_along_axis(ordered, (n // 2)[None], axis=0)[0] if len(D) > 1 else lo
    return np.where(n > 0, 0.5 * (lo + hi), np.nan).astype(D.dtype)


def _sample(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear depth at pixel positions (N, 2); NaN unless all four neighbours are known."""
    h, w = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    out = np.full(len(uv), np.nan, np.float32)
    inside = (u >= 0) & (v >= 0) & (u <= w - 1.001) & (v <= h - 1.001)
    u, v = u[inside], v[inside]
    i0, j0 = np.floor(v).astype(np.int64), np.floor(u).astype(np.int64)
    a, b = (v - i0).astype(np.float32), (u - j0).astype(np.float32)
    d00, d01 = depth[i0, j0], depth[i0, j0 + 1]
    d10, d11 = depth[i0 + 1, j0], depth[i0 + 1, j0 + 1]
    val = (1 - a) * ((1 - b) * d00 + b * d01) + a * ((1 - b) * d10 + b * d11)
    out[inside] = val  # NaN propagates from any unknown neighbour
    return out


def _save_depth(path: Path, depth: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp.npy")
    np.save(tmp, np.nan_to_num(depth, nan=0.0).astype(np.float32))
    os.replace(tmp, path)


def dense_cpu(reconstruction: pycolmap.Reconstruction, image_dir: Path,
              mask_paths: dict[str, Path] | None, out_dir: Path, settings: ReconSettings,
              times: StepTimes | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Multi-view stereo on the CPU.

    Returns (points (N, 3) float64 world metres, colours (N, 3) uint8 RGB), or None when nothing
    could be densified (fewer than two registered images, no overlap, no consistent depth).
    ``image_dir / image.name`` is each registered image's file; ``mask_paths`` maps image names
    to mask PNGs (non-zero = target) or is None. The fused depth map of every reference view
    is written to ``out_dir/depth/<image stem>.npy`` (float32 metres along the camera's z axis at
    the working resolution, 0 = unknown); the folder may be deleted afterwards. ``times``
    gets the sub-steps "dense.views", "dense.depth_maps" and "dense.fusion".
    """
    times = times or StepTimes()
    rec = reconstruction
    if rec.num_reg_images() < 2:
        log.warning("dense: %d registered image(s), nothing to densify", rec.num_reg_images())
        return None
    point_ids = sorted(rec.point3D_ids())
    point_index = {pid: k for k, pid in enumerate(point_ids)}
    xyz = (np.array([rec.point3D(p).xyz for p in point_ids], dtype=np.float64)
           if point_ids else np.zeros((0, 3)))
    if len(xyz) == 0:
        log.warning("dense: the sparse model has no points")
        return None
    lo, hi = np.percentile(xyz, [1, 99], axis=0)
    voxel = VOXEL_FRACTION * float(np.linalg.norm(hi - lo))
    with times.step("dense.views"):
        views = _load_views(rec, Path(image_dir), mask_paths, settings, point_index,
                            footprint_focal(rec, voxel))
        if len(views) < 2:
            return None
        log.info("dense: %d views at %d x %d px", len(views), *views[0].size)
        neighbours = _select_neighbours(views, xyz)
    depth_dir = Path(out_dir) / "depth"
    depth_dir.mkdir(parents=True, exist_ok=True)

    def work(i: int) -> np.ndarray | None:
        pairs = (_pair_depth(views[i], views[j], xyz, settings.stereo_lr_check)
                 for j in neighbours[i])
        stack = [d for d in pairs if d is not None]
        if not stack:
            return None
        merged = _merge(stack)
        _save_depth(depth_dir / (Path(views[i].name).stem + ".npy"), merged)
        return merged

    with times.step("dense.depth_maps"), ThreadPoolExecutor(worker_count()) as pool:
        depths = list(_ticking(pool.map(work, range(len(views))), len(views),
                               "dense stereo"))
    with times.step("dense.fusion"):
        grid = _VoxelGrid(voxel)
        _fuse(views, depths, grid)
        fused = grid.points()
    if fused is None:
        log.warning("dense: no depth survived the consistency checks")
        return None
    pts, rgb = fused
    log.info("dense: %d points from %d views", len(pts), len(views))
    return pts, rgb


def _fuse(views: list[_View], depths: list[np.ndarray | None], grid: _VoxelGrid,
          min_consistent: int = MIN_CONSISTENT) -> None:
    """Multi-view geometric consistency: the world points and RGB colours each reference
    view keeps, added to ``grid`` view by view, in the views' order (the views checked on
    worker threads; a view's ray grid released once fused)."""
    n = len(views)
    overlap = np.zeros((n, n))
    sets = [set(v.point_ids.tolist()) for v in views]
    for i in range(n):
        for j in range(n):
            if i != j:
                overlap[i, j] = len(sets[i] & sets[j])

    def fuse_view(i: int) -> tuple[np.ndarray, np.ndarray] | None:
        kept = _consistent_points(i, views, depths, overlap[i], min_consistent)
        views[i].rays = None  # (H, W, 2) float32 a view: not needed again
        return kept

    with ThreadPoolExecutor(max_workers=worker_count()) as pool:
        for kept in _ticking(pool.map(fuse_view, range(n)), n, "dense fusion"):
            if kept is not None:
                grid.add(*kept)


def _consistent_points(i: int, views: list[_View], depths: list[np.ndarray | None],
                       overlap: np.ndarray, min_consistent: int
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """View ``i``'s depth pixels that at least ``min_consistent`` other views' depths agree
    with (``overlap`` (V,): the sparse points it shares with each view, which picks them): the
    world points (K, 3) m, each averaged with the agreeing views' own, and their RGB colours
    (K, 3) uint8; None when there are none."""
    ref, D = views[i], depths[i]
    if D is None:
        return None
    rows, cols = np.nonzero(np.isfinite(D))
    if len(rows) == 0:
        return None
    z = D[rows, cols].astype(np.float64)
    ray = ref.ray_grid()[rows, cols].astype(np.float64)
    Xc = np.concatenate([ray * z[:, None], z[:, None]], axis=1)
    X = (Xc - ref.t) @ ref.R  # world
    order = np.argsort(-overlap)
    others = [j for j in order[:MAX_CHECK_VIEWS]
              if j != i and depths[j] is not None and overlap[j] >= MIN_SHARED]
    if len(others) < min_consistent:
        others = [j for j in order if j != i and depths[j] is not None][:MAX_CHECK_VIEWS]
    count = np.zeros(len(X), np.int32)
    acc = X.copy()
    for j in others:
        vj = views[j]
        Xj = vj.to_cam(X)
        front = Xj[:, 2] > 1e-6
        uv = np.full((len(X), 2), -1.0)
        uv[front] = vj.project(Xj[front])
        dj = _sample(depths[j], uv)
        agree = np.abs(dj - Xj[:, 2]) <= CHECK_TOLERANCE * Xj[:, 2]
        if not agree.any():
            continue
        # the agreeing view's own point: its depth along its ray through the projection
        scale = (dj[agree] / Xj[agree, 2])[:, None]
        acc[agree] += (Xj[agree] * scale - vj.t) @ vj.R
        count[agree] += 1
    keep = count >= min_consistent
    if not keep.any():
        return None
    return acc[keep] / (count[keep] + 1)[:, None], ref.image[rows[keep], cols[keep], ::-1]


def _ticking(items: Iterable, total: int, desc: str) -> Iterator:
    """``items`` (``total`` of them, one per view), ticking a progress bar."""
    with progress(total, desc, "view") as bar:
        for item in items:
            yield item
            bar.update(1)


def worker_count() -> int:
    """Threads for the per-view work: the cores this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else os.cpu_count() or 1)


class _VoxelGrid:
    """Points averaged per voxel of edge ``voxel`` (m; <= 0: kept as they are), added a view
    at a time and reduced as they come, so that the fused cloud's memory is its voxels', not
    every depth pixel's."""

    BITS = 21  # per axis of a packed voxel key: 2 million voxels along each

    def __init__(self, voxel: float) -> None:
        self.voxel = voxel
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, pts: np.ndarray, rgb: np.ndarray) -> None:
        """Add points (N, 3) m with their colours (N, 3) uint8."""
        if self.voxel <= 0:
            keys = np.arange(len(pts), dtype=np.int64) + sum(len(p[0]) for p in self.parts)
        else:
            cells = np.floor(pts / self.voxel).astype(np.int64) + (1 << (self.BITS - 1))
            if cells.min() < 0 or cells.max() >= 1 << self.BITS:
                raise ValueError("the dense cloud spans more voxels than a key holds")
            keys = (cells[:, 0] << (2 * self.BITS)) | (cells[:, 1] << self.BITS) | cells[:, 2]
        self.parts.append(_reduce(keys, pts.astype(np.float64),
                                  rgb.astype(np.float64), np.ones(len(pts))))

    def points(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The averaged points (M, 3) float64 and colours (M, 3) uint8; None when empty."""
        if not self.parts:
            return None
        keys, xyz, col, count = _reduce(*(np.concatenate(x) for x in zip(*self.parts,
                                                                        strict=True)))
        return xyz / count[:, None], np.clip(np.round(col / count[:, None]), 0,
                                             255).astype(np.uint8)


def _reduce(keys: np.ndarray, xyz: np.ndarray, col: np.ndarray, count: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sums of ``xyz`` (N, 3), ``col`` (N, 3) and ``count`` (N,) per distinct key (N,)."""
    unique, inverse = np.unique(keys, return_inverse=True)
    inverse = inverse.ravel()

    def sums(values: np.ndarray) -> np.ndarray:  # (N,) -> per key (K,)
        return np.bincount(inverse, weights=values, minlength=len(unique))

    return (unique, np.stack([sums(xyz[:, k]) for k in range(3)], axis=1),
            np.stack([sums(col[:, k]) for k in range(3)], axis=1), sums(count))
