"""Ground sampling distance (GSD): the stand-off a desired GSD allows, the GSD a plan achieves.

A pinhole camera with focal length f (pixels) at distance d (m) from a fronto-parallel surface
samples it every d / f metres per pixel. A desired GSD g (m/px) therefore caps the stand-off at
d_max = g f; with fx != fy the coarser axis (the smaller focal length) decides. A surface
slanted by beta (the angle between its normal and the ray to the camera) is sampled coarser
along the slope, d / (f cos beta), and as finely across it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from vpsim.core.camera import Intrinsics
from vpsim.core.errors import InputError
from vpsim.core.settings import PlanSettings

MIN_COS_INCIDENCE = 1e-3  # along-slope GSD of a patch seen edge-on: capped at 1000 x


def focal_px(intrinsics: Intrinsics) -> float:
    """The focal length (pixels) a GSD is computed with: the coarser axis's."""
    return float(min(intrinsics.fx, intrinsics.fy))


def stand_off_settings(settings: PlanSettings, intrinsics: Intrinsics,
                       source: Path | None = None) -> PlanSettings:
    """``settings`` with FOD max lowered to the stand-off of its desired GSD (``gsd_mm``):
    min(FOD max, gsd f). Unchanged without a GSD; InputError when that stand-off is within
    FOD min (the camera cannot give the GSD outside the minimum distance)."""
    if settings.gsd_mm is None:
        return settings
    stand_off = settings.gsd_mm * 1e-3 * focal_px(intrinsics)
    if stand_off <= settings.fod_min_m:
        raise InputError(f"a GSD of {settings.gsd_mm:g} mm/px needs the camera within "
                         f"{stand_off:.3g} m of the surface (focal length "
                         f"{focal_px(intrinsics):.0f} px), not beyond FOD min "
                         f"({settings.fod_min_m:g} m): ask for a coarser GSD or a smaller "
                         f"FOD min", source)
    return dataclasses.replace(settings, fod_max_m=min(settings.fod_max_m, stand_off))


def achieved_gsd(visibility: sp.csr_matrix, selected: np.ndarray, positions: np.ndarray,
                 centroids: np.ndarray, normals: np.ndarray, focal: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per patch, the finest GSD (mm/px) among the ``selected`` rows of ``visibility`` (M, N)
    that see it: distance from the candidate's ``positions`` (M, 3) m to the patch's centroid
    (N, 3) over ``focal`` px (fronto-parallel, incidence not folded in), and the finest
    along-slope GSD (the same over cos beta, beta from the ``normals`` (N, 3)). Two (N,)
    arrays, NaN where no selected view sees the patch."""
    sub = visibility.tocsr()[np.asarray(selected, dtype=np.int64)].tocoo()
    n = visibility.shape[1]
    fronto = np.full(n, np.inf)
    along = np.full(n, np.inf)
    if sub.nnz:
        rows = np.asarray(selected, dtype=np.int64)[sub.row]
        ray = positions[rows] - centroids[sub.col]
        distance = np.linalg.norm(ray, axis=1)
        cos = np.einsum("ij,ij->i", ray, normals[sub.col]) / np.maximum(distance, 1e-12)
        gsd = distance / focal * 1e3
        np.minimum.at(fronto, sub.col, gsd)
        np.minimum.at(along, sub.col, gsd / np.maximum(cos, MIN_COS_INCIDENCE))
    fronto[np.isinf(fronto)] = np.nan
    along[np.isinf(along)] = np.nan
    return fronto, along


def gsd_record(fronto: np.ndarray, along: np.ndarray, focal: float, asked_mm: float | None,
               fod_max_m: float) -> dict:
    """plan.json's "gsd": the per-patch GSDs of :func:`achieved_gsd` (mm/px, None where
    unseen), their median and p90 over the seen patches and, with a desired GSD, the share of
    all patches achieving it (fronto-parallel)."""
    seen = np.isfinite(fronto)

    def stats(values: np.ndarray) -> dict:
        if not seen.any():
            return {"median": None, "p90": None}
        return {"median": float(np.median(values[seen])),
                "p90": float(np.percentile(values[seen], 90))}

    def listed(values: np.ndarray) -> list[float | None]:
        return [round(float(v), 4) if ok else None for v, ok in zip(values, seen, strict=True)]

    return {
        "definition": "per patch, the finest GSD among the selected viewpoints seeing it: "
                      "distance to the centroid / focal length (px), fronto-parallel; "
                      "along_slope_mm divides by cos(incidence)",
        "focal_px": focal,
        "asked_mm": asked_mm,
        "stand_off_m": fod_max_m,
        "achieved_mm": stats(fronto),
        "along_slope_mm": stats(along),
        "share_meeting_asked": float(np.mean(seen & (fronto <= asked_mm + 1e-9)))
        if asked_mm is not None and len(fronto) else None,
        "patch_gsd_mm": listed(fronto),
        "patch_along_slope_gsd_mm": listed(along),
    }
