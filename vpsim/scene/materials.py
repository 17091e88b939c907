"""Procedural surface materials for the texture atlas, and the contrast measure.

A material colours world points (N, 3) m with a *solid* texture: bands of multi-octave 3D value
noise (each octave a randomly rotated, shifted periodic lattice, interpolated trilinearly). A
band sums its octaves (equal weights, wavelengths geometrically spaced, given as fractions of
the object's bounding diagonal, so features scale with the object), normalises the sum to unit
std and passes it through ``tanh(gain * .)`` (a speckle band only its excess over a
threshold); the luminance is the material's mean colour plus
the bands' weighted sum, and two chroma channels come from the two coarsest octaves. The colour
of a point depends only on its position, the seed and the material, not on the other points.

Materials (``MATERIALS``), each with its own mean colour, bands and chroma:

* ``noise``: the original vpsim texture, bit for bit: all octaves diagonal/400 ... diagonal/15
  in one band, high contrast, saturated colour. Made for SfM to succeed.
* ``stone``: weathered stone: low-saturation grey-beige, medium contrast, blotchy multi-scale
  (coarse, sharp-edged blotches, a mid-scale cloud and a fine mottle).
* ``concrete``: low contrast, fine grain, slight large-scale stains; grey.
* ``painted``: a near-uniform painted wall: very low contrast, faint large-scale variation
  and a fine speckle (sparse dark specks); off-white.

Parameters (``Material``), 1 = the material as designed:

* ``contrast`` (>= 0) multiplies the deviation of the colour from the material's mean colour,
  luminance and chroma alike, so the luminance deviation (sRGB-encoded) scales by exactly this
  factor before clipping to [0, 255]; 0 gives the uniform mean colour.
* ``feature_scale`` (> 0) multiplies every octave wavelength: 2 = features twice as coarse.

Contrast measure (``contrast_stats`` of an sRGB image (H, W, 3) uint8):

* ``rms_contrast``: std(Y) / mean(Y), Y = 0.2126 R + 0.7152 G + 0.0722 B (Rec. 709) of the
  linearised sRGB values (IEC 61966-2-1) in [0, 1];
* ``sift_per_mp``: SIFT keypoints per megapixel, ``cv2.SIFT_create()`` at its defaults
  (contrastThreshold 0.04, edgeThreshold 10, sigma 1.6, 3 layers per octave) on the grey image
  (``cv2.COLOR_RGB2GRAY``).

``material_contrast`` measures a material on a flat patch baked at a fixed texel density,
``PATCH_TEXEL`` = diagonal/1200 per texel (about the atlas texel of the built-in scenes at the
default 2048^2 atlas), so the figures characterise a material independently of the object's
size. At the defaults (1024^2 patch, seed 0; contrast 0.5 and feature_scale 2 in brackets):

=========  ===================  ========================
material   rms_contrast         sift_per_mp
=========  ===================  ========================
noise      0.89 (0.57, 0.85)    28000 (23000, 8900)
stone      0.42 (0.22, 0.42)    5200 (22, 1100)
concrete   0.17 (0.087, 0.17)   1250 (0, 240)
painted    0.026 (0.013, 0.022) 210 (0, 140)
=========  ===================  ========================

RMS contrast follows ``contrast`` about linearly (noise less: it clips, and its mean luminance
falls with it); the keypoint density of a threshold detector falls steeply once the features'
contrast nears the SIFT threshold.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

log = logging.getLogger(__name__)

#: octave wavelengths of the noise material, as fractions of the bounding diagonal
WAVELENGTH_MIN = 1.0 / 400.0
WAVELENGTH_MAX = 1.0 / 15.0
LATTICE = 64  # period (lattice cells per side) of each octave's random lattice
#: std of a lattice of uniform values in [-0.5, 0.5] interpolated trilinearly
_LATTICE_STD = 0.19
#: chroma channels (a, b) -> (R, G, B) offsets, sRGB in [0, 1], at chroma 1
_CHROMA_MATRIX = ((0.20, 0.0), (-0.10, 0.17), (-0.10, -0.17))
_CHROMA_GAIN = 1.2
#: texel of the flat patch that material_contrast measures, as a fraction of the diagonal
PATCH_TEXEL = 1.0 / 1200.0
#: Rec. 709 luminance weights of linear R, G, B
REC709 = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True)
class Band:
    """Octaves from wavelength ``lo`` to ``hi`` (fractions of the diagonal) summed with equal
    weights, normalised to unit std, through ``tanh(gain * .)``, times ``weight`` (sRGB units).
    With a ``threshold`` (in stds) only the excess over it counts: sparse spots (a speckle)."""

    lo: float
    hi: float
    gain: float
    weight: float
    threshold: float | None = None


@dataclass(frozen=True)
class Recipe:
    """A material's design: mean colour (3,) sRGB in [0, 1], luminance bands (the chroma takes
    the two coarsest octaves of the last band) and chroma amplitude (1 = noise's)."""

    mean: tuple[float, float, float]
    bands: tuple[Band, ...]
    chroma: float


RECIPES: dict[str, Recipe] = {
    "noise": Recipe((0.5, 0.5, 0.5), (Band(WAVELENGTH_MIN, WAVELENGTH_MAX, 1.4, 0.42),), 1.0),
    "stone": Recipe(  # a fine mottle, a mid-scale cloud and coarse sharp-edged blotches
        (0.60, 0.57, 0.52),
        (
            Band(1.0 / 400.0, 1.0 / 100.0, 1.0, 0.09),
            Band(1.0 / 100.0, 1.0 / 25.0, 1.5, 0.06),
            Band(1.0 / 30.0, 1.0 / 6.0, 2.5, 0.12),
        ),
        0.06,
    ),
    "concrete": Recipe(  # a fine grain and faint large stains
        (0.62, 0.62, 0.60),
        (Band(1.0 / 400.0, 1.0 / 150.0, 1.0, 0.078), Band(1.0 / 12.0, 1.0 / 4.0, 1.5, 0.03)),
        0.04,
    ),
    "painted": Recipe(  # sparse dark specks and a faint variation at the object's scale
        (0.86, 0.85, 0.82),
        (
            Band(1.0 / 300.0, 1.0 / 150.0, 4.0, -0.10, threshold=2.0),
            Band(1.0 / 6.0, 1.0 / 2.0, 1.0, 0.02),
        ),
        0.02,
    ),
}
MATERIALS = tuple(RECIPES)


@dataclass(frozen=True)
class Material:
    """A named material (one of MATERIALS) with its contrast and feature-scale multipliers."""

    name: str = "noise"
    contrast: float = 1.0
    feature_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.name not in RECIPES:
            raise ValueError(f"unknown material {self.name!r}; known: {', '.join(MATERIALS)}")
        if not (math.isfinite(self.contrast) and self.contrast >= 0):
            raise ValueError(f"material contrast must be finite and >= 0, not {self.contrast}")
        if not (math.isfinite(self.feature_scale) and self.feature_scale > 0):
            raise ValueError(
                f"material feature_scale must be finite and > 0, not {self.feature_scale}"
            )


NOISE = Material()


# --------------------------------------------------------------------------------------------
# noise machinery


def lattice_noise(coords: np.ndarray, lattice: np.ndarray) -> np.ndarray:
    """Value noise (N,) float32 at points given as coordinates (3, N) in lattice units:
    trilinear interpolation of a periodic lattice (n, n, n) of random values (scipy's
    map_coordinates, wrapping)."""
    return ndimage.map_coordinates(
        lattice, coords, order=1, mode="grid-wrap", prefilter=False, output=np.float32
    )


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """A random rotation matrix (3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def octave_wavelengths(
    diagonal: float, lo: float = WAVELENGTH_MIN, hi: float = WAVELENGTH_MAX
) -> np.ndarray:
    """Octave wavelengths (m) from diagonal * lo to diagonal * hi, geometrically spaced:
    ceil(log2(hi / lo)) of them, at least 2 (the noise material's: 5, a factor 2.3 apart)."""
    lo_m, hi_m = diagonal * lo, diagonal * hi
    n = max(2, math.ceil(math.log2(hi_m / lo_m)))
    return np.geomspace(lo_m, hi_m, n)


def _band_noise(
    points: np.ndarray, bands: list[np.ndarray], rng: np.random.Generator
) -> tuple[list[np.ndarray], np.ndarray]:
    """Per band the sum (N,) float32 of its octaves' value noise at points (N, 3) m, the octave
    wavelengths (m) given per band; and the two chroma sums (2, N) float32 of the two coarsest
    octaves of the last band."""
    n_octaves = sum(len(w) for w in bands)
    n_chroma = min(2, len(bands[-1]))
    cols = [np.ascontiguousarray(points[:, d]) for d in range(3)]
    q = np.empty((3, len(points)), dtype=np.float64)
    sums = []
    chroma = np.zeros((2, len(points)), dtype=np.float32)
    k = 0
    for wavelengths in bands:
        total = np.zeros(len(points), dtype=np.float32)
        for wavelength in wavelengths:
            rot = _rotation(rng)
            shift = rng.uniform(0, LATTICE, size=3)
            # lattice coordinates (3, N): rotated, scaled, shifted (no (N,3)@(3,3): slow in BLAS)
            for d in range(3):
                row = q[d]
                np.multiply(cols[0], rot[0, d] / wavelength, out=row)
                row += cols[1] * (rot[1, d] / wavelength)
                row += cols[2] * (rot[2, d] / wavelength)
                row += shift[d]
            channels = 3 if k >= n_octaves - n_chroma else 1
            lattices = rng.random((channels, LATTICE, LATTICE, LATTICE), dtype=np.float32) - 0.5
            total += lattice_noise(q, lattices[0])
            for ch in range(1, channels):
                chroma[ch - 1] += lattice_noise(q, lattices[ch])
            k += 1
        sums.append(total)
    return sums, chroma


def material_texture(
    points: np.ndarray, diagonal: float, seed: int, material: Material = NOISE
) -> np.ndarray:
    """Colours (N, 3) uint8 sRGB of a material at world points (N, 3) m, its wavelengths scaled
    by the bounding ``diagonal`` (m) of the object. Deterministic in (points, seed, material)."""
    recipe = RECIPES[material.name]
    contrast = float(material.contrast)
    scale = diagonal * float(material.feature_scale)
    bands = [octave_wavelengths(scale, band.lo, band.hi) for band in recipe.bands]
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sums, chroma = _band_noise(p, bands, np.random.default_rng(seed))
    deviation = np.zeros(len(p), dtype=np.float32)  # luminance deviation, sRGB in [0, 1]
    for band, wavelengths, total in zip(recipe.bands, bands, sums, strict=True):
        unit = total / np.float32(_LATTICE_STD * math.sqrt(len(wavelengths)))
        if band.threshold is not None:
            unit = np.maximum(unit - np.float32(band.threshold), np.float32(0))
        deviation += (band.weight * contrast) * np.tanh(unit * band.gain)
    n_chroma = min(2, len(bands[-1]))
    ab = np.tanh(chroma.T / np.float32(_LATTICE_STD * math.sqrt(n_chroma)) * _CHROMA_GAIN)
    amplitude = recipe.chroma * contrast
    channels = []
    for mean, (ma, mb) in zip(recipe.mean, _CHROMA_MATRIX, strict=True):
        y = mean + deviation
        channels.append(y + (ma * amplitude) * ab[:, 0] + (mb * amplitude) * ab[:, 1])
    colour = np.stack(channels, axis=1)
    return np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# contrast measure


def _srgb_to_linear_lut() -> np.ndarray:
    """Linear value (256,) float64 of each 8-bit sRGB code (IEC 61966-2-1)."""
    c = np.arange(256) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


_LINEAR = _srgb_to_linear_lut()


def contrast_stats(rgb: np.ndarray) -> dict[str, float]:
    """Contrast of an sRGB image (H, W, 3) uint8: rms_contrast (std / mean of the linear Rec. 709
    luminance), mean_luminance (linear, [0, 1]), sift_keypoints (cv2.SIFT_create() at its
    defaults on the grey image), megapixels and sift_per_mp."""
    image = np.asarray(rgb)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"contrast_stats takes an (H, W, 3) uint8 image, not {image.shape} "
                         f"{image.dtype}")
    y = _LINEAR[image] @ REC709  # (H, W)
    mean = float(y.mean())
    rms = float(y.std()) / mean if mean > 0 else 0.0
    grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    keypoints = len(cv2.SIFT_create().detect(grey, None))
    megapixels = image.shape[0] * image.shape[1] / 1e6
    return {
        "rms_contrast": rms,
        "mean_luminance": mean,
        "sift_keypoints": float(keypoints),
        "megapixels": megapixels,
        "sift_per_mp": keypoints / megapixels,
    }


def material_patch(material: Material, seed: int = 0, size: int = 1024) -> np.ndarray:
    """The material (size, size, 3) uint8 baked on a flat square (the plane z = 0 of an object
    of diagonal 1 m) at PATCH_TEXEL m per texel, row i at y = (i + 0.5) texels."""
    if size < 16:
        raise ValueError(f"a contrast patch needs at least 16 texels per side, not {size}")
    s = (np.arange(size) + 0.5) * PATCH_TEXEL
    gy, gx = np.meshgrid(s, s, indexing="ij")
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(size * size)], axis=1)
    return material_texture(points, 1.0, seed, material).reshape(size, size, 3)


def material_contrast(material: Material, seed: int = 0, size: int = 1024) -> dict[str, float]:
    """contrast_stats of material_patch(material, seed, size): the per-material contrast figures
    at a fixed texel density (PATCH_TEXEL of the diagonal)."""
    stats = contrast_stats(material_patch(material, seed, size))
    log.debug("material %s: %s", material, stats)
    return stats
