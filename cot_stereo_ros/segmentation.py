"""Felzenszwalb and Huttenlocher's graph segmentation, the segments of the plane completion.

The same segments as scikit-image's ``skimage.segmentation.felzenszwalb`` (0.26), label for label:
the image in [0, 1] smoothed by the same Gaussian, the same 8-neighbour colour-distance edges
sorted by the same ``np.argsort``, the same merge rule (an edge joins two segments when its weight
is below both segments' internal difference plus ``scale / size``; the float32 rounding of that
threshold included), the same removal of segments under ``min_size`` and labels numbered in the
raster order of each segment's first pixel. Why not scikit-image's: on a KITTI frame it takes
0.6-0.9 s of profile accurate's 1.6 s, most of it the merge loop; with the loop and the edge weights
compiled by numba the whole takes 0.4-0.5x that time (bench/bench_segmentation.py), and with the GIL
released it runs beside the network on the engine's worker thread (docs/EXPERIMENTS.md, "a faster
segmentation"). OpenCV's implementation (opencv-contrib, which
cannot be installed beside opencv-python-headless) segments differently and scored worse.
"""
from __future__ import annotations

import numpy as np
from numba import njit
from scipy import ndimage

GAUSS_TRUNCATE = 4.0  # scipy's and scikit-image's default: the kernel reaches 4 sigma


def felzenszwalb(image: np.ndarray, scale: float, sigma: float, min_size: int) -> np.ndarray:
    """Segment labels (HxW int64, 0..n-1) of an HxWxC or HxW uint8 image; ``scale`` as in the paper's
    k on 0-255 images (larger: bigger segments), ``sigma`` the smoothing in px, ``min_size`` in px."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"felzenszwalb needs an HxW or HxWxC image, got shape {np.shape(image)}")
    if img.dtype != np.uint8:
        raise ValueError(f"felzenszwalb needs uint8 images, got {img.dtype}")
    smooth = ndimage.gaussian_filter(img / 255.0, sigma=(sigma, sigma, 0), mode="reflect", truncate=GAUSS_TRUNCATE)
    h, w = smooth.shape[:2]
    costs = _edge_costs(smooth)
    order = np.argsort(costs)
    return _merge(order, costs[order], h, w, scale / 255.0, int(min_size)).reshape(h, w)


@njit(cache=True, nogil=True)
def _edge_costs(img: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Colour distance of each pixel to its right, lower, lower-right and upper-right neighbour:
    four blocks in that order, each in raster order (the edge numbering of :func:`_edge`)."""
    h, w, _ = img.shape
    out = np.empty(h * (w - 1) + (h - 1) * w + 2 * (h - 1) * (w - 1))
    k = 0
    for y in range(h):
        for x in range(w - 1):
            out[k] = _distance(img, y, x, y, x + 1)
            k += 1
    for y in range(h - 1):
        for x in range(w):
            out[k] = _distance(img, y, x, y + 1, x)
            k += 1
    for y in range(h - 1):
        for x in range(w - 1):
            out[k] = _distance(img, y, x, y + 1, x + 1)
            k += 1
    for y in range(1, h):
        for x in range(w - 1):
            out[k] = _distance(img, y, x, y - 1, x + 1)
            k += 1
    return out


@njit(cache=True, nogil=True)
def _distance(img: np.ndarray, y0: int, x0: int, y1: int, x1: int) -> float:  # pragma: no cover - compiled
    total = 0.0  # summed channel by channel, in order, as numpy sums three values
    for ch in range(img.shape[2]):
        d = img[y0, x0, ch] - img[y1, x1, ch]
        total += d * d
    return np.sqrt(total)


@njit(cache=True, nogil=True)
def _edge(e: int, h: int, w: int) -> tuple[int, int]:  # pragma: no cover - compiled
    """The two pixels (flat indices) of edge ``e`` of :func:`_edge_costs`."""
    right, down, diag = h * (w - 1), (h - 1) * w, (h - 1) * (w - 1)
    if e < right:
        y, x = e // (w - 1), e % (w - 1)
        return y * w + x, y * w + x + 1
    e -= right
    if e < down:
        y, x = e // w, e % w
        return y * w + x, (y + 1) * w + x
    e -= down
    if e < diag:
        y, x = e // (w - 1), e % (w - 1)
        return y * w + x, (y + 1) * w + x + 1
    e -= diag
    y, x = e // (w - 1) + 1, e % (w - 1)
    return y * w + x, (y - 1) * w + x + 1


@njit(cache=True, nogil=True)
def _root(forest: np.ndarray, n: int) -> int:  # pragma: no cover - compiled
    while forest[n] != n:
        forest[n] = forest[forest[n]]  # path halving
        n = forest[n]
    return n


@njit(cache=True, nogil=True)
def _merge(order: np.ndarray, costs: np.ndarray, h: int, w: int, scale: float,
           min_size: int) -> np.ndarray:  # pragma: no cover - compiled
    """Labels after the greedy merge over the sorted edges and the removal of small segments;
    a segment's root is its smallest pixel index, so labels follow the raster order of first pixels."""
    n = h * w
    forest = np.arange(n)
    size = np.ones(n, np.int64)
    inner = np.zeros(n)
    for i in range(len(order)):
        p, q = _edge(order[i], h, w)
        a, b = _root(forest, p), _root(forest, q)
        if a == b:
            continue
        limit = min(np.float32(inner[a] + scale / size[a]), np.float32(inner[b] + scale / size[b]))
        if costs[i] < limit:
            lo, hi = min(a, b), max(a, b)
            forest[hi] = lo
            size[lo] = size[a] + size[b]
            inner[lo] = costs[i]
    for i in range(len(order)):
        p, q = _edge(order[i], h, w)
        a, b = _root(forest, p), _root(forest, q)
        if a != b and (size[a] < min_size or size[b] < min_size):
            lo, hi = min(a, b), max(a, b)
            forest[hi] = lo
            size[lo] = size[a] + size[b]
    labels = np.empty(n, np.int64)
    count = 0
    for i in range(n):
        r = _root(forest, i)
        if r == i:
            labels[i] = count
            count += 1
        else:
            labels[i] = labels[r]
    return labels
