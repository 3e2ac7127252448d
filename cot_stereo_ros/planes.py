"""Plane completion: where no classical matcher is confident, the plane of the pixel's image segment.

Segment-based stereo (Tao, Sawhney and Kumar, ICCV 2001; Klaus, Sormann and Karner, ICPR 2006): a
region of uniform colour usually lies on one surface, and most surfaces seen up close are planes
(walls, boards, the road, a car's door). The left image is cut into such regions by Felzenszwalb and
Huttenlocher's graph segmentation (:mod:`cot_stereo_ros.segmentation`: scikit-image's segments,
compiled); in each one a plane ``d = a x + b y + c`` is fitted
to the confident classical matches by iteratively reweighted least squares (Cauchy weights, so a
few wrong matches do not pull it), and where the fit holds (enough matches, most of them within
``inlier_px`` of the plane) it replaces the disparity of the segment's other pixels that differ
from it by more than ``min_gap``. It mends what the network gets wrong on large untextured surfaces,
where the matchers are confident only along the edges (docs/EXPERIMENTS.md, "planes of image
segments"). Settings: :class:`PlaneConfig`, defaults in config/fusion.yaml, section ``planes``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np
from numba import njit

COORD_UNIT = 100.0  # plane coordinates in hundreds of pixels: the normal equations stay well scaled
SLOPE_RIDGE = 1e-3  # a pull towards a fronto-parallel plane where the matches hardly span the segment


class PlaneError(ValueError):
    """Unusable plane-completion settings."""


@dataclass
class PlaneConfig:
    """Plane completion's settings (module doc); no defaults here: they are config/fusion.yaml's ``planes``."""

    enabled: bool
    resolution: float    # segment the left image resized by this factor (0.5: four times fewer pixels) ...
    max_pixels: int      # ... and by less where it would still have more pixels than this (cost grows with them)
    scale: float         # Felzenszwalb's scale: larger, bigger segments
    sigma: float         # Gaussian smoothing before segmenting, px
    min_size: int        # smallest segment, px (at the segmenting resolution)
    min_matches: int     # a segment needs this many confident matches ...
    min_share: float     # ... and this share of its pixels matched
    inlier_px: float     # a match within this of the plane is an inlier ...
    min_inliers: float   # ... and the plane holds where this share of the matches are
    min_gap: float       # replace only where the disparity differs from the plane by more, px
    cauchy_px: float     # scale of the Cauchy weights of the robust fit, px
    iterations: int      # reweighted least-squares rounds

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None = None) -> "PlaneConfig":
        """The shipped defaults overridden by ``cfg`` (unknown keys and bad values are an error)."""
        from cot_stereo_ros.config import shipped_settings

        out = shipped_settings(cls, "fusion.yaml", "planes", cfg, "planes", PlaneError)
        if not isinstance(out.enabled, bool):
            raise PlaneError(f"planes enabled must be true or false, got {out.enabled!r}")
        if not 0 < out.resolution <= 1 or out.scale <= 0 or out.sigma < 0 or out.min_size < 1 or out.max_pixels < 1:
            raise PlaneError("planes needs resolution in (0, 1], max_pixels >= 1, scale > 0, sigma >= 0 and "
                             "min_size >= 1")
        if out.min_matches < 3 or not 0 <= out.min_share <= 1 or not 0 <= out.min_inliers <= 1:
            raise PlaneError("planes needs min_matches >= 3 (a plane has three unknowns) and min_share and "
                             "min_inliers in [0, 1]")
        if out.inlier_px <= 0 or out.min_gap < 0 or out.cauchy_px <= 0 or out.iterations < 1:
            raise PlaneError("planes needs inlier_px > 0, min_gap >= 0, cauchy_px > 0 and iterations >= 1")
        return out


def segment_resolution(h: int, w: int, cfg: PlaneConfig) -> float:
    """The factor an HxW image is segmented at: ``resolution``, or less to stay within ``max_pixels``."""
    return min(cfg.resolution, float(np.sqrt(cfg.max_pixels / (h * w))))


def segments(left: np.ndarray, cfg: PlaneConfig) -> np.ndarray:
    """Felzenszwalb-Huttenlocher segment labels (0..n-1, int64) of an HxWx3 uint8 image, at full size."""
    from cot_stereo_ros.segmentation import felzenszwalb

    h, w = left.shape[:2]
    small = left
    factor = segment_resolution(h, w, cfg)
    if factor < 1:
        size = (max(1, round(w * factor)), max(1, round(h * factor)))
        small = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
    labels = felzenszwalb(small, cfg.scale, cfg.sigma, cfg.min_size)
    if small is not left:  # OpenCV resizes int32, not int64
        labels = cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(np.int64)
    return labels


def fit_planes(labels: np.ndarray, disp: np.ndarray, mask: np.ndarray, cauchy_px: float,
               iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """A robust plane per segment through ``disp`` at the ``mask`` pixels: coefficients (n, 3) of
    ``d = a x + b y + c`` (x, y in units of ``COORD_UNIT`` px) and the residual of each masked pixel
    (in ``np.nonzero(mask)`` order). All segments are solved at once from their normal equations;
    each round of reweighting is one compiled pass over the matches (nine ``np.bincount`` calls and
    the residuals took four to six times as long)."""
    n = int(labels.max()) + 1
    ys, xs = np.nonzero(mask)
    lab, d = labels[ys, xs], disp[ys, xs].astype(np.float64)
    x, y = xs / COORD_UNIT, ys / COORD_UNIT
    weight, residual = np.ones(len(xs)), np.empty(len(xs))
    ridge = np.diag([SLOPE_RIDGE, SLOPE_RIDGE, 1e-9])
    sums = _normal_sums(lab, x, y, d, weight, n)
    for i in range(iterations):  # PlaneConfig: at least one
        sums[:, 3], sums[:, 6], sums[:, 7] = sums[:, 1], sums[:, 2], sums[:, 5]  # the kernels fill the upper half
        coef = np.linalg.solve(sums[:, :9].reshape(n, 3, 3) + ridge, sums[:, 9:, None])[..., 0]
        sums = _reweigh(lab, x, y, d, coef, cauchy_px, residual, weight, n, i + 1 < iterations)
    return coef, residual


@njit(cache=True, nogil=True)
def _accumulate(s: np.ndarray, k: int, w: float, xi: float, yi: float, di: float) -> None:  # pragma: no cover - compiled
    """Add one match to segment ``k``'s row of the normal equations (see :func:`_normal_sums`)."""
    wx, wy = w * xi, w * yi
    s[k, 0] += wx * xi
    s[k, 1] += wx * yi
    s[k, 2] += wx
    s[k, 4] += wy * yi
    s[k, 5] += wy
    s[k, 8] += w
    s[k, 9] += wx * di
    s[k, 10] += wy * di
    s[k, 11] += w * di


@njit(cache=True, nogil=True)
def _normal_sums(lab: np.ndarray, x: np.ndarray, y: np.ndarray, d: np.ndarray, weight: np.ndarray,
                 n: int) -> np.ndarray:  # pragma: no cover - compiled
    """Per segment: the weighted normal matrix of the plane fit (row-major 3x3 over x, y, 1; its upper
    half only) and its right-hand side (x d, y d, d), as (n, 12)."""
    s = np.zeros((n, 12))
    for i in range(len(lab)):
        _accumulate(s, lab[i], weight[i], x[i], y[i], d[i])
    return s


@njit(cache=True, nogil=True)
def _reweigh(lab: np.ndarray, x: np.ndarray, y: np.ndarray, d: np.ndarray, coef: np.ndarray, cauchy_px: float,
             residual: np.ndarray, weight: np.ndarray, n: int, again: bool) -> np.ndarray:  # pragma: no cover - compiled
    """Each match's residual to its segment's plane and its Cauchy weight, in place; and, if
    ``again``, the normal sums under the new weights (else zeros), in the same pass."""
    s = np.zeros((n, 12))
    for i in range(len(lab)):
        k = lab[i]
        r = d[i] - (coef[k, 0] * x[i] + coef[k, 1] * y[i] + coef[k, 2])
        residual[i] = r
        weight[i] = 1.0 / (1.0 + (r / cauchy_px) ** 2)
        if again:
            _accumulate(s, k, weight[i], x[i], y[i], d[i])
    return s


def complete_planes(disp: np.ndarray, left: np.ndarray, confident: np.ndarray, keep: np.ndarray,
                    cfg: PlaneConfig, labels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``disp`` with each segment's plane (fitted to ``disp`` at the ``confident`` pixels) put where
    the fit holds, the pixel is not in ``keep`` and ``disp`` differs from the plane by more than
    ``min_gap``; and the mask of the pixels it changed. ``labels``: :func:`segments` of ``left``
    computed already (None: computed here)."""
    labels = segments(left, cfg) if labels is None else labels
    coef, residual = fit_planes(labels, disp, confident, cfg.cauchy_px, cfg.iterations)
    n = len(coef)
    size = np.bincount(labels.ravel(), minlength=n)
    lab = labels[confident]
    matches = np.bincount(lab, minlength=n)
    inliers = np.bincount(lab, weights=(np.abs(residual) < cfg.inlier_px).astype(np.float64), minlength=n)
    holds = (matches >= cfg.min_matches) & (matches >= cfg.min_share * size) & (inliers >= cfg.min_inliers * matches)
    return _put_planes(np.ascontiguousarray(labels), np.ascontiguousarray(disp), np.ascontiguousarray(keep), holds,
                       coef, cfg.min_gap)


@njit(cache=True, nogil=True)
def _put_planes(labels: np.ndarray, disp: np.ndarray, keep: np.ndarray, holds: np.ndarray, coef: np.ndarray,
                min_gap: float) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """:func:`complete_planes`' output and mask, pixel by pixel: the segment's plane where it
    ``holds``, the pixel is not kept, the plane is positive and ``disp`` is more than ``min_gap``
    from it (or not finite)."""
    h, w = labels.shape
    out = np.empty((h, w), np.float32)
    put = np.zeros((h, w), np.bool_)
    for yy in range(h):
        for xx in range(w):
            k, value = labels[yy, xx], disp[yy, xx]
            plane = coef[k, 0] * (xx / COORD_UNIT) + coef[k, 1] * (yy / COORD_UNIT) + coef[k, 2]
            if holds[k] and not keep[yy, xx] and plane > 0 and not abs(value - plane) <= min_gap:
                out[yy, xx], put[yy, xx] = plane, True
            else:
                out[yy, xx] = value
    return out, put
