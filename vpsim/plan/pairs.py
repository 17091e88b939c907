"""The triangulation pair rule of the multi-cover (:mod:`vpsim.plan.cover`): two views of a
patch form a valid pair when their rays (patch centroid -> camera centre) make an angle within
[lo, hi]. Entries: A's nonzeros in CSC order, as in :mod:`vpsim.plan.cover`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class PairRule:
    """The triangulation-angle rule for one visibility matrix A (M, N).

    ``rays`` (nnz, 3) float32: unit ray from the patch centroid to the camera centre for every
    entry of A (CSC order); two views of a patch form a valid pair when their rays make an
    angle within [``lo_rad``, ``hi_rad``].
    """

    rays: np.ndarray
    lo_rad: float
    hi_rad: float

    @classmethod
    def from_geometry(cls, visibility: sp.spmatrix, positions: np.ndarray,
                      centroids: np.ndarray, angle_deg: tuple[float, float]) -> PairRule:
        """The rule for camera ``positions`` (M, 3) m, patch ``centroids`` (N, 3) m and the
        angle range ``angle_deg`` (lo, hi) in degrees."""
        csc = sp.csc_matrix(visibility, dtype=bool)
        csc.sort_indices()
        patch = np.repeat(np.arange(csc.shape[1]), np.diff(csc.indptr))
        rays = (np.asarray(positions, dtype=np.float64).take(csc.indices, axis=0)
                - np.asarray(centroids, dtype=np.float64).take(patch, axis=0))
        length = np.sqrt(np.einsum("ij,ij->i", rays, rays))[:, None]
        rays = (rays / np.where(length > 0, length, 1.0)).astype(np.float32)
        lo, hi = (float(np.radians(a)) for a in angle_deg)
        return cls(rays, lo, hi)

    @property
    def cos_range(self) -> tuple[float, float]:
        """(cos hi, cos lo): a pair is valid when the rays' dot product lies within."""
        return float(np.cos(self.hi_rad)), float(np.cos(self.lo_rad))

    def valid(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether entries ``a`` (K,) and ``b`` (K,) (same patch) form a valid pair, (K,)."""
        return self.accepts(self.rays.take(a, axis=0), self.rays.take(b, axis=0))

    def accepts(self, ray_a: np.ndarray, ray_b: np.ndarray) -> np.ndarray:
        """Whether rays ``ray_a`` (K, 3) and ``ray_b`` (K, 3) (rows of ``rays``) make a valid
        angle, (K,). Symmetric to the last bit (products commute; the sum runs over x, y, z
        in order), so a pair tested from either side gets the same answer."""
        lo, hi = self.cos_range
        dot = np.einsum("ij,ij->i", ray_a, ray_b)
        return (dot >= lo) & (dot <= hi)
