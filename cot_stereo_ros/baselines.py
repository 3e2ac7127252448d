"""Classical stereo baselines (OpenCV SGBM and BM), the one place they are configured.

Both return ``float32`` left-view disparity in pixels with invalid pixels (failed uniqueness or
left-right check, speckles, the unmatched left border) set to NaN; ``disparity_metrics`` fills
them the KITTI way for scoring, or pass ``fill=True`` to get a dense map (``metrics.kitti_fill``).

SGBM settings (3-way, 128 disparities, block 5) follow OpenCV's guidance for P1/P2
(8 and 32 x channels x block^2) with the usual post-filters (uniqueness 10, speckle window 100
and range 2 px, left-right check 1 px): a fair, commonly used configuration, not a tuned one.
"""
from __future__ import annotations

from typing import Any, Callable

import cv2
import numpy as np

from cot_stereo_ros.metrics import kitti_fill


class BaselineError(ValueError):
    """Images a baseline cannot process (shape mismatch, wrong type)."""


def _check(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape:
        raise BaselineError(f"left image is {left.shape} but right image is {right.shape}")
    if left.ndim not in (2, 3) or (left.ndim == 3 and left.shape[2] not in (1, 3)):
        raise BaselineError(f"images must be HxW or HxWx3, got {left.shape}")
    if left.dtype != np.uint8:
        raise BaselineError(f"images must be uint8, got {left.dtype}")
    return left, right


def _num_disp(num_disp: int, width: int) -> int:
    """A multiple of 16, at least 16 and below the image width."""
    n = max(16, (int(num_disp) // 16) * 16)
    return max(16, min(n, ((width - 1) // 16) * 16)) if width > 16 else 16


def _finish(raw: np.ndarray, fill: bool) -> np.ndarray:
    d = raw.astype(np.float32) / 16.0
    d[raw < 0] = np.nan  # OpenCV marks invalid as (minDisparity - 1) * 16
    return kitti_fill(d) if fill else d


def sgbm_matcher(width: int, channels: int, num_disp: int = 128, block_size: int = 5, uniqueness: int = 10,
                 speckle_size: int = 100, speckle_range: int = 2) -> cv2.StereoSGBM:
    """The one OpenCV SGBM configuration (3-way, P1/P2 by OpenCV's guidance, left-right check 1 px),
    for images ``width`` wide with ``channels`` channels; the proxy labels tighten its filters."""
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=_num_disp(num_disp, width),
        blockSize=block_size,
        P1=8 * channels * block_size**2,
        P2=32 * channels * block_size**2,
        disp12MaxDiff=1,
        preFilterCap=63,
        uniquenessRatio=uniqueness,
        speckleWindowSize=speckle_size,
        speckleRange=speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def padded_compute(make: Callable[[int], Any], left: np.ndarray, right: np.ndarray, num_disp: int) -> np.ndarray:
    """OpenCV's raw disparity (16x fixed point, negative: none) of ``left`` against ``right`` from the
    matcher ``make(width)`` builds, with ``num_disp`` black columns added on the left of both views
    and cropped off again. Unpadded, OpenCV gives the first ``num_disp`` columns no match at all
    (and the mirrored left-right check fails the last ones); padded, every column gets one, and a
    match that lands in the padding (x - d < 0, outside the other view) is dropped."""
    w = left.shape[1]
    pad = ((0, 0), (num_disp, 0)) + ((0, 0),) * (left.ndim - 2)
    raw = make(w + num_disp).compute(np.pad(left, pad), np.pad(right, pad))[:, num_disp:]
    outside = raw.astype(np.float32) / 16.0 > np.arange(w, dtype=np.float32)[None, :]
    return np.where(outside, np.int16(-16), raw)


def sgbm_disparity(left: np.ndarray, right: np.ndarray, num_disp: int = 128, block_size: int = 5,
                   fill: bool = False, pad: bool = False) -> np.ndarray:
    """OpenCV semi-global block matching (3-way) on an RGB (or grey) uint8 pair; ``pad``: on views
    padded by the range (:func:`padded_compute`), so that the first ``num_disp`` columns are matched too."""
    left, right = _check(left, right)
    cn = 1 if left.ndim == 2 else left.shape[2]

    def matcher(width: int) -> cv2.StereoSGBM:
        return sgbm_matcher(width, cn, num_disp, block_size)

    raw = padded_compute(matcher, left, right, num_disp) if pad else matcher(left.shape[1]).compute(left, right)
    return _finish(raw, fill)


def bm_matcher(width: int, num_disp: int = 128, block_size: int = 15, uniqueness: int = 15,
               texture_threshold: int = 10, speckle_size: int = 100, speckle_range: int = 32,
               lr_tolerance: int = 1) -> cv2.StereoBM:
    """The one OpenCV StereoBM configuration (prefilter cap 31; texture, uniqueness, speckle and
    left-right checks as given) for grey images ``width`` wide."""
    m = cv2.StereoBM_create(numDisparities=_num_disp(num_disp, width), blockSize=block_size)
    m.setPreFilterCap(31)
    m.setTextureThreshold(texture_threshold)
    m.setUniquenessRatio(uniqueness)
    m.setSpeckleWindowSize(speckle_size)
    m.setSpeckleRange(speckle_range)
    m.setDisp12MaxDiff(lr_tolerance)
    return m


def grey(img: np.ndarray) -> np.ndarray:
    """The grey image StereoBM matches (RGB converted; grey passed through)."""
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def bm_disparity(left: np.ndarray, right: np.ndarray, num_disp: int = 128, block_size: int = 15,
                 fill: bool = False) -> np.ndarray:
    """OpenCV block matching on the grey images of a uint8 pair."""
    left, right = _check(left, right)
    return _finish(bm_matcher(left.shape[1], num_disp, block_size).compute(grey(left), grey(right)), fill)


BASELINES: dict[str, Callable[..., np.ndarray]] = {"sgbm": sgbm_disparity, "bm": bm_disparity}
