"""Score a checkpoint and the OpenCV baselines on a dataset folder with ground truth.

    python -m cot_stereo_ros.evaluate DATASET_DIR [--checkpoint PATH] [--methods model,sgbm,bm]
        [--json OUT] [--panels DIR] [--max-pairs N] [--layout L] [--device cpu] [--num-disp 128]
        [--scale 1.0]

The folder is any layout ``datasets.readers`` knows (KITTI 2012/2015, Middlebury, Scene Flow, our
synthetic folders). The network is the shipped default checkpoint unless ``--checkpoint`` is given,
run through ``engine.StereoEngine`` (at ``--scale`` of the input resolution: the node's speed knob); the
baselines come from ``baselines``. All methods are scored
by ``metrics`` (invalid estimates KITTI-filled, density reported) and printed side by side.
The occlusion columns score the network's occlusion map, and for the baselines their invalid
pixels read as "occluded", against the true mask where the dataset has one.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np

from cot_stereo_ros.baselines import BASELINES
from cot_stereo_ros.choices import MAX_SCALE, backend_for
from cot_stereo_ros.cli_common import add_fusion_flags, add_profile_flags, fusion_options, run_cli
from cot_stereo_ros.datasets.readers import StereoPair, open_folder
from cot_stereo_ros.fileio import atomic_write
from cot_stereo_ros.metrics import combine, disparity_metrics, kitti_fill, occlusion_metrics
from cot_stereo_ros.outputs import colorize_disparity
from cot_stereo_ros.profiles import resolve_profile

METHODS = ("model", "sgbm", "bm")
COLUMNS = (  # (key, header, format)
    ("epe_all", "EPE", "{:.3f}"),
    ("d1_all", "D1%", "{:.2f}"),
    ("bad1_all", "bad1%", "{:.2f}"),
    ("bad2_all", "bad2%", "{:.2f}"),
    ("bad3_all", "bad3%", "{:.2f}"),
    ("epe_noc", "EPE-noc", "{:.3f}"),
    ("d1_noc", "D1-noc%", "{:.2f}"),
    ("density", "dens%", "{:.1f}"),
    ("occ_f1", "occF1", "{:.3f}"),
    ("occ_iou", "occIoU", "{:.3f}"),
    ("ms", "ms/pair", "{:.0f}"),
)


class EvaluateError(ValueError):
    """Bad input to the evaluation (no ground truth, unknown method, unusable checkpoint)."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cot_stereo_ros.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", help="dataset folder (KITTI, Middlebury, Scene Flow or synthetic layout)")
    p.add_argument("--checkpoint", help="network checkpoint (default: the shipped weights)")
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of model,sgbm,bm (default: all)")
    p.add_argument("--layout", help="force a layout instead of detecting it")
    p.add_argument("--json", help="write the results (per method and per pair) to this JSON file")
    p.add_argument("--panels", help="write a PNG panel per pair (left, truth, prediction, error) here")
    p.add_argument("--max-pairs", type=int, default=None, help="evaluate at most N pairs")
    p.add_argument("--device", default="cpu", help="inference device for the network (cpu, cuda)")
    p.add_argument("--num-disp", type=int, default=128, help="disparity range of the baselines (default 128)")
    add_profile_flags(p, "score", "the network alone")
    p.add_argument("--fill-inconsistent", action="store_true", default=None,
                   help="fill pixels that fail the left-right check with their background neighbour, to score "
                        "what disparity_node publishes by default (off: the network alone)")
    add_fusion_flags(p, sgbm_default="off")
    p.add_argument("--lr-blend", type=float, default=None,
                   help="with --fill-inconsistent: weight of the right view's estimate where the views agree "
                        "(default: the engine's, as in disparity_node; 0 = the left view's alone)")
    return p


def _model_method(checkpoint: str | None, device: str, scale: float | str = 1.0,
                  fill_inconsistent: bool = False,
                  lr_blend: float | None = None, precision: str = "auto",
                  occlusion: str = "range",
                  fuse_sgbm: bool = False,
                  fuse_bm: bool = False,
                  fusion: Mapping[str, Any] | None = None) -> Callable[[StereoPair], tuple[np.ndarray, np.ndarray | None]]:
    try:
        from cot_stereo_ros.engine import StereoEngine
    except ImportError as exc:
        raise EvaluateError(f"the network engine is not available ({exc}); use --methods sgbm,bm") from None
    if checkpoint is None:
        from cot_stereo_ros.models.checkpoint import default_checkpoint_path

        path = Path(default_checkpoint_path())
        if not path.is_file():
            raise EvaluateError(f"shipped checkpoint {path} is missing: pass --checkpoint or --methods sgbm,bm")
    else:
        path = Path(checkpoint)
        if not path.is_file():
            raise EvaluateError(f"--checkpoint {path}: no such file")
    blend = {} if lr_blend is None else {"lr_blend": lr_blend}
    try:
        engine = StereoEngine(checkpoint=str(path), device=device, scale=1.0 if scale == "auto" else scale,
                              fill_inconsistent=fill_inconsistent, precision=precision,
                              backend=backend_for(precision), occlusion=occlusion,
                              fuse_sgbm=fuse_sgbm, fuse_bm=fuse_bm, **blend, **(fusion or {}))
    except ValueError as exc:
        raise EvaluateError(str(exc)) from None
    pending = [scale == "auto"]

    def run(pair: StereoPair) -> tuple[np.ndarray, np.ndarray | None]:
        if pending[0]:  # profile realtime: measured on the first pair, as the node does on its first frame
            pending[0] = False
            engine.calibrate_scale(pair.left, pair.right)
        out = engine.infer(pair.left, pair.right)
        occ = getattr(out, "occlusion", None)
        return np.asarray(out.disparity, np.float32), (None if occ is None else np.asarray(occ, np.float32))

    run.engine = engine  # type: ignore[attr-defined]  # what the results record of its settings
    return run


def _effective_blend(runners: dict[str, Any]) -> float | None:
    """The two-view blend the network's engine ran with (None: no fill, or no network)."""
    engine = getattr(runners.get("model"), "engine", None)
    return engine.lr_blend if engine is not None and engine.fill_inconsistent else None


def _baseline_method(name: str, num_disp: int) -> Callable[[StereoPair], tuple[np.ndarray, np.ndarray | None]]:
    fn = BASELINES[name]

    def run(pair: StereoPair) -> tuple[np.ndarray, np.ndarray | None]:
        d = fn(pair.left, pair.right, num_disp=num_disp)
        return d, (~np.isfinite(d)).astype(np.float32)

    return run


def _colour_disp(d: np.ndarray, vmax: float, mask: np.ndarray | None = None) -> np.ndarray:
    valid = np.isfinite(d) if mask is None else mask
    return colorize_disparity(np.asarray(d, np.float32), valid, 0.0, vmax)


def _colour_error(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    v = np.clip(np.nan_to_num(err, nan=5.0) / 5.0, 0, 1)  # 0..5 px
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1].copy()
    img[~mask] = 0
    return img


def label_image(img: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``img`` with ``text`` written at its top left (panels of evaluate and the demo)."""
    img = np.array(img, order="C", copy=True)
    scale = max(0.35, img.shape[0] / 500)
    cv2.putText(img, text, (5, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (5, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_panel(path: Path, pair: StereoPair, preds: dict[str, np.ndarray], scores: dict[str, dict]) -> None:
    """Left | truth on the first row; prediction | error (0..5 px, after KITTI filling) per method
    below; pixels without truth (or without an estimate) are black."""
    valid = pair.valid if pair.valid is not None else np.zeros(pair.left.shape[:2], bool)
    vmax = float(np.percentile(pair.disp[valid], 99)) if pair.disp is not None and valid.any() else 64.0
    rows = [np.hstack([label_image(pair.left, pair.name), label_image(_colour_disp(pair.disp, vmax, valid), "truth")])]
    for name, d in preds.items():
        est = np.isfinite(d) & (d >= 0)
        err = np.abs(kitti_fill(d, est) - pair.disp)  # the error that is scored: after filling
        s = scores[name]
        rows.append(np.hstack([label_image(_colour_disp(d, vmax, est), f"{name} (black: no estimate)" if not est.all() else name),
                               label_image(_colour_error(err, valid), f"EPE {s['epe_all']:.2f} D1 {s['d1_all']:.1f}%")]))
    ok, buf = cv2.imencode(".png", np.vstack(rows)[..., ::-1])
    with atomic_write(path) as f:
        f.write(buf.tobytes())


def format_table(results: dict[str, dict[str, float]]) -> str:
    """Methods as rows, metrics as columns; '-' where a metric does not apply."""
    head = ["method"] + [h for _, h, _ in COLUMNS]
    lines = []
    for name, r in results.items():
        row = [name]
        for key, _, fmt in COLUMNS:
            v = r.get(key)
            row.append(fmt.format(v) if v is not None and np.isfinite(v) else "-")
        lines.append(row)
    widths = [max(len(x[i]) for x in [head] + lines) for i in range(len(head))]
    out = ["  ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(head, widths)))]
    out += ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))) for row in lines]
    return "\n".join(out)


def evaluate(dataset: str | Path, methods: Sequence[str] = METHODS, checkpoint: str | None = None,
             layout: str | None = None, max_pairs: int | None = None, panels: str | Path | None = None,
             device: str = "cpu", num_disp: int = 128, log: Callable[[str], Any] = print,
             scale: float | None = None, fill_inconsistent: bool | None = None, lr_blend: float | None = None,
             precision: str | None = None, profile: str | None = None,
             fuse_sgbm: bool | None = None, fuse_bm: bool | None = None,
             fuse_sgbm_config: str | Path | None = None) -> dict[str, Any]:
    """Run ``methods`` on every pair with ground truth; returns {'methods': {name: metrics}, 'per_pair': [...]}.
    ``scale``, ``fill_inconsistent``, ``lr_blend``, ``precision``, ``fuse_sgbm``, ``fuse_bm``: the network's inference options
    (see ``StereoEngine``; None: its default, or ``profile``'s: ``profiles.resolve_profile``, the explicit ones on
    top); ``fuse_sgbm_config``: a YAML of other SGBM fusion settings (``confident.fusion_file``)."""
    occlusion = "range"
    if profile is not None:
        try:
            res = resolve_profile(profile, {"scale": scale, "precision": precision, "fill_inconsistent": fill_inconsistent,
                                            "fuse_sgbm": fuse_sgbm, "fuse_bm": fuse_bm,
                                            "fuse_sgbm_config": str(fuse_sgbm_config) if fuse_sgbm_config else None},
                                  device=device)
        except ValueError as exc:
            raise EvaluateError(str(exc)) from None
        log(res.summary())
        scale, precision = res.settings["scale"], res.settings["precision"]
        fill_inconsistent, occlusion = res.settings["fill_inconsistent"], res.settings["occlusion"]
        fuse_sgbm, fuse_bm = res.settings["fuse_sgbm"], res.settings["fuse_bm"]
        fuse_sgbm_config = res.settings["fuse_sgbm_config"]
    scale = 1.0 if scale is None else scale
    precision = "auto" if precision is None else precision
    fill_inconsistent, fuse_sgbm, fuse_bm = bool(fill_inconsistent), bool(fuse_sgbm), bool(fuse_bm)
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise EvaluateError(f"unknown method(s) {', '.join(unknown) or '(none given)'} (known: {', '.join(METHODS)})")
    if max_pairs is not None and max_pairs < 1:
        raise EvaluateError(f"--max-pairs must be >= 1, got {max_pairs}")
    if scale != "auto" and not 0.0 < scale <= MAX_SCALE:
        raise EvaluateError(f"--scale must be in (0, {MAX_SCALE:g}], got {scale}")
    reader = open_folder(dataset, layout)
    if not reader.has_ground_truth:
        raise EvaluateError(f"{dataset}: {reader.layout} folder has no ground-truth disparity to score against")
    fusion = fusion_options(str(fuse_sgbm_config) if fuse_sgbm_config else None) if fuse_sgbm else {}
    runners = {m: (_model_method(checkpoint, device, scale, fill_inconsistent, lr_blend, precision, occlusion, fuse_sgbm,
                                 fuse_bm, fusion)
                   if m == "model"
                   else _baseline_method(m, num_disp)) for m in methods}
    per_method: dict[str, list[dict]] = {m: [] for m in methods}
    per_pair = []
    n = 0
    for i in range(len(reader)):
        if max_pairs is not None and n >= max_pairs:
            break
        pair = reader[i]
        if pair.disp is None:
            continue
        preds, scores = {}, {}
        for m, run in runners.items():
            t0 = time.perf_counter()
            d, occ = run(pair)
            ms = 1000.0 * (time.perf_counter() - t0)
            if d.shape != pair.disp.shape:
                raise EvaluateError(
                    f"{m} returned a {d.shape[1]}x{d.shape[0]} map for a {pair.disp.shape[1]}x{pair.disp.shape[0]} pair")
            s = disparity_metrics(d, pair.disp, valid=pair.valid, occ=pair.occ)
            if occ is not None and pair.occ is not None:
                s.update(occlusion_metrics(occ, pair.occ, valid=pair.valid))
            s["ms"] = ms
            preds[m], scores[m] = d, s
            per_method[m].append(s)
        per_pair.append({"name": pair.name, **{m: scores[m] for m in scores}})
        if panels is not None:
            write_panel(Path(panels) / f"{n:04d}_{pair.name.replace('/', '_')}.png", pair, preds, scores)
        n += 1
    if n == 0:
        raise EvaluateError(f"{dataset}: no pair with ground truth")
    log(f"{reader.layout}: {n} pair(s) from {dataset}")
    engine = getattr(runners.get("model"), "engine", None)
    return {"dataset": str(dataset), "layout": reader.layout, "pairs": n, "profile": profile,
            "scale": engine.scale if engine is not None else scale,
            "fill_inconsistent": fill_inconsistent, "lr_blend": _effective_blend(runners), "fuse_sgbm": fuse_sgbm,
            "fuse_bm": fuse_bm, "fuse_sgbm_config": fusion or None,
            "precision": getattr(getattr(runners.get("model"), "engine", None), "precision", None),
            "methods": {m: combine(per_method[m]) for m in methods}, "per_pair": per_pair}


def json_safe(obj: Any) -> Any:
    """JSON-safe copy: numpy scalars to Python, NaN/inf (a metric with no pixels) to null."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    res = evaluate(args.dataset, methods, args.checkpoint, args.layout, args.max_pairs, args.panels, args.device,
                   args.num_disp, log=lambda s: print(s, file=sys.stderr), scale=args.scale,
                   fill_inconsistent=args.fill_inconsistent, lr_blend=args.lr_blend, precision=args.precision,
                   profile=args.profile, fuse_sgbm=args.fuse_sgbm, fuse_bm=args.fuse_bm,
                   fuse_sgbm_config=args.fuse_sgbm_config)
    print(format_table(res["methods"]))
    if args.json:
        with atomic_write(args.json, "w") as f:
            json.dump(json_safe(res), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
