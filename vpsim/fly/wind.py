"""Wind at the drone: a steady horizontal wind plus first-order Gauss-Markov gusts (pure numpy).

Each gust component is an Ornstein-Uhlenbeck process with correlation time ``gust_time_s`` and
stationary standard deviation ``gust_mps`` (horizontal x, y) or ``VERTICAL_GUST_RATIO *
gust_mps`` (vertical: near the ground the vertical turbulence intensity is about half the
horizontal one, MIL-F-8785C low-altitude model, sigma_w / sigma_u = (0.177 + 0.000823 h)^0.4 ~ 0.5
at a few metres). It is advanced with its exact discretisation,

    g(t + dt) = g(t) exp(-dt / T) + sigma sqrt(1 - exp(-2 dt / T)) n,   n ~ N(0, I),

so its statistics do not depend on the step size, and a seed plus the sequence of query times
fixes the values. The process starts from its stationary distribution.
"""

from __future__ import annotations

import math

import numpy as np

VERTICAL_GUST_RATIO = 0.5


class Wind:
    """Wind velocity (m/s, world frame) at times ``t_s`` queried in non-decreasing order.

    ``direction_deg`` is where the wind blows towards, from +X counter-clockwise (as in
    :class:`vpsim.core.settings.FlySettings`).
    """

    def __init__(self, mean_mps: float = 0.0, direction_deg: float = 0.0, gust_mps: float = 0.0,
                 gust_time_s: float = 2.0, seed: int = 0) -> None:
        if mean_mps < 0 or gust_mps < 0 or gust_time_s <= 0:
            raise ValueError("wind speed and gust size must be >= 0 and the gust time > 0")
        a = math.radians(direction_deg)
        self.mean = np.array([mean_mps * math.cos(a), mean_mps * math.sin(a), 0.0])
        self.gust_mps = float(gust_mps)
        self.gust_time_s = float(gust_time_s)
        self.sigma = self.gust_mps * np.array([1.0, 1.0, VERTICAL_GUST_RATIO])
        self._rng = np.random.default_rng(seed)
        self._t: float | None = None
        self._gust = self.sigma * self._rng.standard_normal(3)

    def velocity(self, t_s: float) -> np.ndarray:
        """Wind (3,) m/s at ``t_s``; ``t_s`` must not decrease from one call to the next."""
        t = float(t_s)
        if self._t is None:
            self._t = t
        elif t < self._t:
            raise ValueError(f"wind queried backwards in time ({t} s after {self._t} s)")
        elif t > self._t and self.gust_mps > 0.0:
            decay = math.exp(-(t - self._t) / self.gust_time_s)
            self._gust = (self._gust * decay + self.sigma * math.sqrt(1.0 - decay * decay)
                          * self._rng.standard_normal(3))
            self._t = t
        else:
            self._t = t
        return self.mean + self._gust
