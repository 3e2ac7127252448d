"""The one implementation of the stereo metrics (training validation, evaluation, benchmarks).

- EPE: mean |d_est - d_gt| (pixels) over pixels with ground truth.
- D1 (KITTI "F1"): % of pixels whose error is > 3 px **and** > 5 % of the true disparity.
- bad-N: % of pixels whose error is > N px (N = 1, 2, 3).
Each over ``all`` pixels with ground truth and over ``noc`` (non-occluded) ones when the true
occlusion is known. ``density``: % of ground-truth pixels where the method gave an estimate.
Invalid estimates (non-finite or negative, or outside ``pred_valid``) are filled the KITTI-devkit
way before scoring (``kitti_fill``), so sparse methods are compared fairly; the density says how
much was filled. Occlusion maps are scored by precision, recall, F1 and IoU against the truth.

Inputs are numpy arrays or torch tensors (``HxW``, or with leading singleton dims such as
``1xHxW``); results are plain dicts of floats. Percentages are in [0, 100]; occlusion scores in
[0, 1]. ``combine`` pools per-image results by pixel counts (as the KITTI devkit does).
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np

D1_ABS, D1_REL = 3.0, 0.05
BAD_THRESHOLDS = (1, 2, 3)


class MetricsError(ValueError):
    """Inputs that cannot be scored (shape mismatch, wrong dimensionality)."""


def truth_valid(disp: np.ndarray) -> np.ndarray:
    """Pixels of a synthetic disparity map that carry ground truth: every surface, not the sky.

    The sky is at infinity (disparity 0). Like KITTI's LiDAR truth, which has no return there, it
    is neither supervised nor scored: no matcher can recover 0 from a textureless sky, and a
    cost-volume network would otherwise spend its capacity on a prior for it.
    """
    return np.asarray(disp) > 0


def _array(x: Any, name: str, dtype=np.float32) -> np.ndarray:
    if x is None:
        return None
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise MetricsError(f"{name} must be an HxW map (leading singleton dims allowed), got shape {tuple(np.shape(x))}")
    return a.astype(dtype, copy=False)


def _same_shape(ref: np.ndarray, **others: np.ndarray | None) -> None:
    """Raise a MetricsError naming the first map whose shape differs from the prediction's."""
    for name, a in others.items():
        if a is not None and a.shape != ref.shape:
            raise MetricsError(f"{name} has shape {a.shape} but the prediction has {ref.shape}")


def _fill_rows(d: np.ndarray, ok: np.ndarray, interior_min: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise: interior invalid runs take min(left, right) valid neighbour, border runs the
    nearest valid value. Returns the filled map and the mask of pixels that now have a value."""
    h, w = d.shape
    idx = np.broadcast_to(np.arange(w), (h, w))
    prev = np.maximum.accumulate(np.where(ok, idx, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(ok, idx, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    has_prev, has_next = prev >= 0, nxt < w
    dp = d[rows, np.clip(prev, 0, w - 1)]
    dn = d[rows, np.clip(nxt, 0, w - 1)]
    both = np.minimum(dp, dn) if interior_min else dp
    out = np.where(ok, d, np.where(has_prev & has_next, both, np.where(has_prev, dp, dn)))
    return out, ok | has_prev | has_next


def kitti_fill(disp: Any, valid: Any = None) -> np.ndarray:
    """Fill invalid disparities like the KITTI devkit (``interpolateBackground``).

    Each invalid run inside a row takes the smaller of its two neighbouring valid disparities
    (background, not foreground, is extended into holes); runs at a row's ends take the nearest
    valid value; rows with no valid pixel are then filled along the columns the same way. A map
    with no valid pixel at all becomes zeros. ``valid`` defaults to finite and >= 0.
    """
    d = _array(disp, "disparity").astype(np.float32, copy=True)
    ok = np.isfinite(d) & (d >= 0)
    if valid is not None:
        v = _array(valid, "valid mask", bool)
        _same_shape(d, **{"valid mask": v})
        ok &= v
    if not ok.any():
        return np.zeros_like(d)
    d = np.where(ok, d, 0.0).astype(np.float32)
    d, ok = _fill_rows(d, ok)
    if not ok.all():
        dt, okt = _fill_rows(d.T, ok.T)
        d, ok = dt.T, okt.T
    return np.ascontiguousarray(d, dtype=np.float32)


def _scores(err: np.ndarray, gt: np.ndarray, mask: np.ndarray, suffix: str) -> dict[str, float]:
    e, g = err[mask], gt[mask]
    n = int(e.size)
    out = {f"n_{suffix}": float(n)}
    if n == 0:
        out.update({f"epe_{suffix}": float("nan"), f"d1_{suffix}": float("nan")})
        out.update({f"bad{t}_{suffix}": float("nan") for t in BAD_THRESHOLDS})
        return out
    out[f"epe_{suffix}"] = float(e.mean(dtype=np.float64))
    out[f"d1_{suffix}"] = float(100.0 * np.count_nonzero((e > D1_ABS) & (e > D1_REL * np.abs(g))) / n)
    for t in BAD_THRESHOLDS:
        out[f"bad{t}_{suffix}"] = float(100.0 * np.count_nonzero(e > t) / n)
    return out


def disparity_metrics(pred: Any, gt: Any, valid: Any = None, occ: Any = None, pred_valid: Any = None,
                      fill: bool = True) -> dict[str, float]:
    """EPE, D1, bad-1/2/3 over all and (when ``occ`` is given) non-occluded pixels, and density.

    ``pred``: estimated disparity (invalid: non-finite, negative, or False in ``pred_valid``).
    ``gt``: true disparity; ``valid``: where it is known (default: finite and >= 0).
    ``occ``: true occlusion (True = occluded), defines ``noc = valid & ~occ``.
    ``fill``: KITTI-fill invalid estimates first (otherwise they count as errors of |gt|).
    Keys: ``epe_all d1_all bad1_all bad2_all bad3_all n_all`` (+ ``_noc``), ``density``.
    """
    p = _array(pred, "prediction")
    g = _array(gt, "ground truth")
    _same_shape(p, **{"ground truth": g})
    v = _array(valid, "valid mask", bool)
    o = _array(occ, "occlusion mask", bool)
    pv = _array(pred_valid, "prediction valid mask", bool)
    _same_shape(p, **{"valid mask": v, "occlusion mask (occ)": o, "prediction valid mask": pv})
    gt_ok = np.isfinite(g) & (g >= 0) if v is None else v & np.isfinite(g)
    est_ok = np.isfinite(p) & (p >= 0)
    if pv is not None:
        est_ok &= pv
    n_gt = int(np.count_nonzero(gt_ok))
    density = 100.0 * np.count_nonzero(est_ok & gt_ok) / n_gt if n_gt else float("nan")
    filled = kitti_fill(p, est_ok) if fill else np.where(est_ok, p, 0.0)
    err = np.abs(filled - np.where(gt_ok, g, 0.0))
    out = {"density": float(density)}
    out.update(_scores(err, g, gt_ok, "all"))
    if o is not None:
        out.update(_scores(err, g, gt_ok & ~o, "noc"))
    return out


def occlusion_metrics(pred_occ: Any, true_occ: Any, valid: Any = None, threshold: float = 0.5) -> dict[str, float]:
    """Precision, recall, F1 and IoU of a predicted occlusion map (bool, or a probability
    thresholded at ``threshold``) against the true mask, over ``valid`` pixels (default all).
    A score with an empty denominator is 1.0 when both maps agree there (nothing to find, nothing
    found) and 0.0 otherwise. Also ``occ_true_frac`` and ``occ_pred_frac``."""
    p = _array(pred_occ, "predicted occlusion")
    t = _array(true_occ, "true occlusion", bool)
    _same_shape(p, **{"true occlusion": t})
    m = np.ones_like(t) if valid is None else _array(valid, "valid mask", bool)
    _same_shape(p, **{"valid mask": m})
    pb = (p > threshold) if p.dtype != bool else p
    pb, tb = pb[m], t[m]
    tp = int(np.count_nonzero(pb & tb))
    fp = int(np.count_nonzero(pb & ~tb))
    fn = int(np.count_nonzero(~pb & tb))

    def ratio(a: int, b: int) -> float:
        return a / b if b else (1.0 if a == 0 and fp + fn == 0 else 0.0)

    n = max(int(pb.size), 1)
    return {
        "occ_precision": ratio(tp, tp + fp),
        "occ_recall": ratio(tp, tp + fn),
        "occ_f1": ratio(2 * tp, 2 * tp + fp + fn),
        "occ_iou": ratio(tp, tp + fp + fn),
        "occ_true_frac": float(np.count_nonzero(tb)) / n,
        "occ_pred_frac": float(np.count_nonzero(pb)) / n,
    }


def combine(results: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Pool per-image results: ``*_all``/``*_noc`` weighted by their pixel counts ``n_all``/``n_noc``
    (the same as scoring all pixels of all images at once); other keys (density, occlusion
    scores) are plain means over the images that have them; NaNs are skipped."""
    results = list(results)
    out: dict[str, float] = {}
    if not results:
        return out
    keys = sorted({k for r in results for k in r})
    for k in keys:
        if k.startswith("n_"):
            out[k] = float(sum(r.get(k, 0.0) for r in results))
            continue
        suffix = k.rsplit("_", 1)[-1]
        vals, weights = [], []
        for r in results:
            if k not in r or not np.isfinite(r[k]):
                continue
            w = r.get(f"n_{suffix}", 1.0) if suffix in ("all", "noc") else 1.0
            vals.append(r[k])
            weights.append(w)
        total = float(sum(weights))
        out[k] = float(np.dot(vals, weights) / total) if total > 0 else float("nan")
    return out
