"""The ray-casting engine (Embree through embreex): first hits against a triangle soup, for
visibility, the hidden-face test and the scene preview's occlusion."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh


class RayCaster:
    """First-hit ray casting against a triangle soup (F, 3, 3) with Embree."""

    def __init__(self, triangles: np.ndarray, threads: int = 2) -> None:
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self._scene, np.ascontiguousarray(triangles, dtype=np.float32))
        self._threads = max(1, threads)

    def first_hit(self, origins: np.ndarray, directions: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Distance (R,) to the first hit along unit ``directions`` (R, 3) and the face hit (R,).

        Rays that hit nothing get distance inf and face -1.
        """
        origins = np.ascontiguousarray(origins, dtype=np.float32)
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        n = len(origins)
        distance = np.empty(n, dtype=np.float32)
        face = np.empty(n, dtype=np.int32)

        def cast(lo: int, hi: int) -> None:
            out = self._scene.run(origins[lo:hi], directions[lo:hi], output=1)
            face[lo:hi] = out["primID"]
            hit = out["geomID"] >= 0
            distance[lo:hi] = np.where(hit, out["tfar"], np.inf)
            face[lo:hi][~hit] = -1

        bounds = np.linspace(0, n, self._threads * 4 + 1).astype(int)
        spans = [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True) if hi > lo]
        if self._threads == 1 or n < 20000:
            for lo, hi in spans:
                cast(lo, hi)
        else:
            with ThreadPoolExecutor(self._threads) as pool:
                list(pool.map(lambda span: cast(*span), spans))
        return distance, face
