"""The census matching cost: how well a disparity map explains a rectified pair, pixel by pixel.

The census transform of a pixel is one bit per neighbour of a (2r+1)x(2r+1) window: is the
neighbour darker than the centre? It depends only on the order of intensities, so gain, exposure
and gamma differences between the two cameras leave it unchanged. The cost of a disparity ``d``
at left pixel (x, y) is the Hamming distance between the left census there and the right census
at (x - d, y), averaged over a ``window`` x ``window`` box (OpenCV's box filter).

Used by the engine's SGBM fusion (:func:`cot_stereo_ros.confident.select_by_cost`) to choose,
where SGBM is not confident, between the network's disparity and SGBM's unfiltered match. OpenCV
has no census transform, hence this module (numpy, one 64-bit word per pixel: r <= 3).
"""
from __future__ import annotations

import cv2
import numpy as np

MAX_RADIUS = 3  # (2r+1)^2 - 1 bits must fit one uint64


def census_transform(grey: np.ndarray, radius: int = 3) -> np.ndarray:
    """HxW uint64 census of an HxW uint8 image (edges replicated)."""
    if not 1 <= radius <= MAX_RADIUS:
        raise ValueError(f"census radius must be 1..{MAX_RADIUS}, got {radius!r}")
    g = np.asarray(grey)
    if g.ndim != 2:
        raise ValueError(f"census needs one grey HxW image, got shape {g.shape}")
    h, w = g.shape
    padded = np.pad(g, radius, mode="edge")
    out = np.zeros((h, w), np.uint64)
    bit = 0
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dy == 0 and dx == 0:
                continue
            darker = padded[radius + dy:radius + dy + h, radius + dx:radius + dx + w] < g
            out |= darker.astype(np.uint64) << np.uint64(bit)
            bit += 1
    return out


def census_cost(census_left: np.ndarray, census_right: np.ndarray, disparity: np.ndarray, window: int = 9) -> np.ndarray:
    """HxW float32: the window-averaged Hamming distance of each left pixel's census to the right
    census at ``x - round(d)`` (matches left of the image take its first column; a non-finite
    disparity counts as all 64 bits different, so it never wins a comparison)."""
    h, w = disparity.shape
    finite = np.isfinite(disparity)
    x_match = np.arange(w, dtype=np.float32)[None, :] - np.where(finite, disparity, 0.0)
    xr = np.clip(np.rint(x_match), 0, w - 1).astype(np.intp)
    distance = np.bitwise_count(census_left ^ np.take_along_axis(census_right, xr, axis=1)).astype(np.float32)
    distance[~finite] = 64.0
    return cv2.blur(distance, (window, window))
