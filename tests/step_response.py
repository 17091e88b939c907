"""Step-response figures shared by the controller tests (in numpy and in PyBullet)."""

import numpy as np


def step_metrics(log: np.ndarray, start, target, rate_hz: float) -> tuple[float, float]:
    """(time after which the error stays < 0.1 m, overshoot fraction along the step) of a
    position log (K, 3) sampled at ``rate_hz``."""
    start, target = np.asarray(start, float), np.asarray(target, float)
    err = np.linalg.norm(log - target, axis=1)
    outside = np.nonzero(err >= 0.1)[0]
    settle = (outside[-1] + 1) / rate_hz if outside.size else 0.0
    length = np.linalg.norm(target - start)
    progress = (log - start) @ ((target - start) / length)
    return settle, (progress.max() - length) / length
