"""Wind at the drone: a steady horizontal wind plus first-order Gauss-Markov gusts (pure numpy).

The steady wind grows with height by the power law of the atmospheric surface layer,

    u(z) = u_ref (max(z, MIN_HEIGHT_M) / z_ref)^alpha,

u_ref the mean wind at the reference height z_ref (10 m, the standard anemometer height of the
WMO Guide to Meteorological Instruments, No. 8) and alpha = 1/7 ~ 0.14 over open, flat terrain
(the classic "one-seventh law"; Peterson and Hennessey 1978, J. Appl. Meteor. 17, 390-394;
alpha = 0 gives a wind the same at every height). The law does not hold down in the roughness
layer: below MIN_HEIGHT_M the wind is held at its value there (finite, not zero). The gusts
do not grow with height: in the surface layer the turbulence's standard deviation is about
constant (sigma_u ~ 2.5 u*), so the turbulence intensity falls as the mean wind grows.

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
REFERENCE_HEIGHT_M = 10.0
SHEAR_EXPONENT = 0.14
MIN_HEIGHT_M = 1.0


def profile_factor(height_m: float, reference_height_m: float = REFERENCE_HEIGHT_M,
                   exponent: float = SHEAR_EXPONENT) -> float:
    """u(z) / u(z_ref) of the power-law profile at ``height_m`` (m), held below MIN_HEIGHT_M."""
    return (max(float(height_m), MIN_HEIGHT_M) / reference_height_m) ** exponent


class Wind:
    """Wind velocity (m/s, world frame) at times ``t_s`` queried in non-decreasing order.

    ``direction_deg`` is where the wind blows towards, from +X counter-clockwise (as in
    :class:`vpsim.core.settings.FlySettings`); ``mean_mps`` is the mean wind at
    ``reference_height_m``, scaled to other heights by the power law of ``shear_exponent``.
    """

    def __init__(self, mean_mps: float = 0.0, direction_deg: float = 0.0, gust_mps: float = 0.0,
                 gust_time_s: float = 2.0, seed: int = 0,
                 reference_height_m: float = REFERENCE_HEIGHT_M,
                 shear_exponent: float = SHEAR_EXPONENT) -> None:
        if mean_mps < 0 or gust_mps < 0 or gust_time_s <= 0:
            raise ValueError("wind speed and gust size must be >= 0 and the gust time > 0")
        if reference_height_m <= 0 or shear_exponent < 0:
            raise ValueError("the reference height must be > 0 and the shear exponent >= 0")
        self.reference_height_m = float(reference_height_m)
        self.shear_exponent = float(shear_exponent)
        a = math.radians(direction_deg)
        self.mean = np.array([mean_mps * math.cos(a), mean_mps * math.sin(a), 0.0])
        self.gust_mps = float(gust_mps)
        self.gust_time_s = float(gust_time_s)
        self.sigma = self.gust_mps * np.array([1.0, 1.0, VERTICAL_GUST_RATIO])
        self._rng = np.random.default_rng(seed)
        self._t: float | None = None
        self._gust = self.sigma * self._rng.standard_normal(3)

    def velocity(self, t_s: float, height_m: float | None = None) -> np.ndarray:
        """Wind (3,) m/s at ``t_s`` and ``height_m`` above the ground (None: the reference
        height); ``t_s`` must not decrease from one call to the next."""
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
        if height_m is None:
            return self.mean + self._gust
        factor = profile_factor(height_m, self.reference_height_m, self.shear_exponent)
        return factor * self.mean + self._gust
