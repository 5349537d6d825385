"""What a real RGB-D camera does to a perfect rendering: depth noise, holes and colour effects.

Depth (metres, 0 = no return), after a stereo camera of the RealSense D435 class:
- axial noise grows with the square of the distance, σ(z) = k·z² (k = 0.0038 /m: subpixel 0.08 at
  ~425 px focal length and a 50 mm baseline gives σ = z²·0.08/(425·0.05)), half of it spatially
  correlated (blurred low-resolution noise), half per pixel;
- holes at depth edges (the second view does not see the pixel): pixels within 2 px of a jump of
  more than 2 cm are dropped with probability 0.5–0.9;
- missing returns in blobs (low-texture or dark surfaces) over 0–3 % of the frame, plus salt
  dropouts;
- quantisation to whole millimetres happens when the frame is written as 16-bit mm.
Colour: exposure gain, gamma, white balance, sensor noise and occasional defocus blur.
"""

from __future__ import annotations

import cv2
import numpy as np

AXIAL_K = 0.0038  # 1/m: σ_z = AXIAL_K · z²


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> np.ndarray:
    """Zero-mean, unit-variance noise with features about `cell` pixels across."""
    h, w = shape
    small = rng.standard_normal((max(2, h // cell + 2), max(2, w // cell + 2))).astype(np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return big / max(float(big.std()), 1e-6)


def noisy_depth(depth: np.ndarray, rng: np.random.Generator, k: float = AXIAL_K) -> np.ndarray:
    """Apply the stereo depth model to a perfect depth image (m); returns a new array (m, 0 = none)."""
    z = depth.astype(np.float64).copy()
    valid = z > 0
    sigma = k * z**2
    z += sigma * (0.7 * _smooth_noise(rng, z.shape, 24) + 0.7 * rng.standard_normal(z.shape))
    # holes at depth discontinuities
    zf = np.where(valid, depth, 10.0).astype(np.float32)
    grad = np.maximum(cv2.dilate(zf, np.ones((5, 5), np.uint8)) - cv2.erode(zf, np.ones((5, 5), np.uint8)), 0)
    edge = grad > 0.02
    z[edge & (rng.uniform(size=z.shape) < rng.uniform(0.5, 0.9))] = 0.0
    # missing returns in blobs and as salt
    blob_frac = rng.uniform(0.0, 0.03)
    if blob_frac > 0:
        n = _smooth_noise(rng, z.shape, 16)
        z[n > np.quantile(n, 1.0 - blob_frac)] = 0.0
    z[rng.uniform(size=z.shape) < 0.002] = 0.0
    z[~valid] = 0.0
    z[z < 0] = 0.0
    return z


def camera_colour(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Exposure, white balance, gamma, sensor noise and sometimes blur on an RGB uint8 image."""
    img = rgb.astype(np.float32) / 255.0
    img *= rng.uniform(0.75, 1.25) * rng.uniform(0.92, 1.08, size=3)
    img = np.clip(img, 0, 1) ** rng.uniform(0.8, 1.25)
    img += rng.normal(0.0, rng.uniform(0.0, 0.025), size=img.shape)
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if rng.uniform() < 0.3:
        k = int(rng.choice([3, 5]))
        out = cv2.GaussianBlur(out, (k, k), 0)
    return out
