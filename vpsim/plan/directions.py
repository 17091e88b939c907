"""Viewing directions by the probabilistic potential field (Section III-B.2, Eqs. 3-4)."""

from __future__ import annotations

import numpy as np


def potential_directions(positions: np.ndarray, attractors: np.ndarray, radius_m: float,
                         noise_std: float, rng: np.random.Generator,
                         weights: np.ndarray | None = None) -> np.ndarray:
    """Unit viewing directions (M, 3) for viewpoints at ``positions`` (M, 3).

    Eq. 3: each attracting patch centroid (K, 3) within ``radius_m`` pulls with a force of
    magnitude 1/d^2 towards itself; the sum is normalised. (The paper writes d_i = p_vp - p_patch,
    which points away from the patches, and compares d^T d with d_max; we use the attraction the
    text describes, towards the patches, and the distance d < d_max.) ``weights`` (K,) scale the
    forces (the constant K of Eq. 3; default 1).

    Eq. 4: isotropic Gaussian noise N(0, noise_std^2 I) is added and the result renormalised.
    A viewpoint with no attractor in range looks at its nearest attractor.
    """
    positions = np.asarray(positions, dtype=np.float64)
    attractors = np.asarray(attractors, dtype=np.float64)
    weights = np.ones(len(attractors)) if weights is None else np.asarray(weights, float)
    force = np.zeros_like(positions)
    nearest = np.zeros(len(positions), dtype=np.int64)
    attractor_sq = np.einsum("ki,ki->k", attractors, attractors)
    step = max(1, 4_000_000 // max(1, len(attractors)))
    for lo in range(0, len(positions), step):
        p = positions[lo:lo + step]
        # |a - p|^2 by expansion, in place: (C, K) without forming (C, K, 3) differences
        sq = p @ attractors.T
        sq *= -2.0
        sq += attractor_sq[None, :]
        sq += np.einsum("ci,ci->c", p, p)[:, None]
        np.maximum(sq, 0.0, out=sq)
        nearest[lo:lo + step] = np.argmin(sq, axis=1)
        dist = np.sqrt(sq)
        pull = np.divide(weights, dist * sq, out=np.zeros_like(sq),
                         where=(dist < radius_m) & (dist > 0))  # |F| / d = w / d^3, (C, K)
        force[lo:lo + step] = pull @ attractors - pull.sum(axis=1, keepdims=True) * p
    length = np.linalg.norm(force, axis=1)
    empty = length <= 1e-300
    if empty.any():
        force[empty] = attractors[nearest[empty]] - positions[empty]
        length[empty] = np.linalg.norm(force[empty], axis=1)
    direction = force / np.maximum(length, 1e-300)[:, None]
    noisy = direction + rng.normal(0.0, noise_std, size=direction.shape)
    return noisy / np.linalg.norm(noisy, axis=1, keepdims=True)


def tilt_limited(directions: np.ndarray, pitch_range_deg: tuple[float, float]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (M, 3) with their tilt from the horizontal (degrees, up positive)
    clamped into ``pitch_range_deg`` (lo, hi), their heading kept (+x for a vertical one), and
    which were clamped (M,) bool: what a gimbal of that range can look along."""
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    pitch = np.degrees(np.arcsin(np.clip(unit[:, 2], -1.0, 1.0)))
    lo, hi = pitch_range_deg
    clamped = (pitch < lo) | (pitch > hi)
    if not clamped.any():
        return unit, clamped
    heading = unit[clamped, :2]
    length = np.linalg.norm(heading, axis=1, keepdims=True)
    heading = np.where(length > 1e-12, heading / np.maximum(length, 1e-300), [1.0, 0.0])
    tilt = np.radians(np.clip(pitch[clamped], lo, hi))[:, None]
    out = unit.copy()
    out[clamped] = np.hstack([heading * np.cos(tilt), np.sin(tilt)])
    return out, clamped
