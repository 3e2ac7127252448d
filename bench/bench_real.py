"""Accuracy on real photographs: the network against OpenCV SGBM, in the same run.

Groups (each scored on all pixels with ground truth and on the non-occluded ones):

- ``kitti2012``: ``DATA/real_dev/kitti2012`` (the driving domain; sparse lidar truth, ``disp_occ``
  only, so "noc" equals "all" there);
- ``eth3d``: ``DATA/real_dev/eth3d`` (grey, small disparities; ``mask0nocc.png``);
- ``middlebury2014Q``: ``DATA/real_dev/middlebury2014Q`` (``mask0nocc.png``);
- ``motorcycle``: the Middlebury 2014 Motorcycle pair that scikit-image installs (no occlusion mask);
- ``aloe`` (only with ``--opencv-data DIR``): the Middlebury 2006 Aloe pair of OpenCV's sample data
  (``aloeL.jpg``, ``aloeR.jpg``: JPEG views; ``aloeGT.png``: the left view's disparity, 0 = unknown), a
  real pair outside the development set, scored at half size (views area-averaged, the truth's
  every second pixel halved) as the issue's Middlebury 2005/06 check was. Debian ships it:
  ``apt-get download opencv-doc && dpkg-deb -x opencv-doc_*.deb /tmp/opencv-doc``, then
  ``--opencv-data /tmp/opencv-doc/usr/share/doc/opencv-doc/examples/data``.

Configurations (``--configs``): ``node`` (what disparity_node publishes with its shipped defaults,
profile accurate: the two-view pass with the left-right fill and blend, and SGBM's confident
matches fused, and SGBM's unfiltered match where its census cost is clearly lower, then the planes
of image segments: ``cot_stereo_ros.planes``), ``node_nosel`` (the same without that census-cost
choice), ``node_noplanes`` (the same without the plane completion), ``node_noedge`` (the same
with the proxy section's ``edge_margin`` 0: SGBM's matches kept on the near side of depth edges), ``node_bm`` (the same with
StereoBM's confident matches where SGBM is not confident: ``fuse_sgbm`` and ``fuse_bm``),
``nofuse`` (the same without the fusion), ``network`` (the left view's estimate alone),
``realtime`` (the README's bf16 recipe from before the realtime profile fused SGBM: scale 0.8, one
view, no fusion, bf16 where the CPU has it, else fp32), ``balanced`` (the balanced profile: both
views and the fill at scale 0.8, SGBM's confident matches on the views at half size fused,
config/fusion_balanced.yaml), ``balanced_bm``
(the same with StereoBM's confident matches instead: the profile before),
``node@S`` and ``network@S`` (those two with the network at inference scale S, e.g. 1.5:
upsampled views), ``realtime@S`` (the realtime profile at scale S, the one it measured on a CPU:
one view, SGBM's confident matches at half resolution fused, config/fusion_realtime.yaml;
``network@S`` is the profile without its fusion), ``realtime_bm@S``
(the profile with StereoBM's confident matches fused instead), ``balanced_nobm`` (balanced without
any fusion), ``int8`` (the
left view alone through ONNX Runtime int8, ``cot_stereo_ros.quantize``; not in the default set:
each image size is quantised once, about half a minute), ``sgbm``
(``baselines.sgbm_disparity``, KITTI-filled by the metrics; the bar every ratio is taken against:
OpenCV's SGBM as its users run it, its first ``num_disp`` columns without a match) and
``sgbm_padded`` (the same on views padded by the range, as the node's fusion runs it; not a bar). SGBM's
range is the scene's ``ndisp`` from ``calib.txt`` rounded up to 16 where it is plausible (below
half the width: Middlebury), else 128 (KITTI, ETH3D, whose calib.txt says ndisp = width).
Metrics: ``cot_stereo_ros.metrics`` (D1 = error > 3 px and > 5 %, bad-2, EPE), pooled over the
pixels of a group. The data folder is an argument; it is not part of the repository.

Usage:
    .venv/bin/python bench/bench_real.py ../shared/data [--checkpoint PATH | --checkpoint NAME=PATH ...]
        [--groups kitti2012,eth3d,middlebury2014Q,motorcycle] [--configs node,nofuse,network,realtime,sgbm]
        [--fuse-sgbm-config FILE] [--opencv-data DIR] [--json out.json] [--markdown out.md]
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cot_stereo_ros.evaluate import json_safe

GROUPS = ("kitti2012", "eth3d", "middlebury2014Q", "motorcycle")
CONFIGS = ("node", "node_nosel", "node_noplanes", "node_noedge", "node_bm", "nofuse", "network", "realtime", "sgbm",
           "sgbm_padded",
           "int8", "balanced", "balanced_bm", "balanced_nobm", "realtime@SCALE", "realtime_bm@SCALE")
REALTIME_SCALE = 0.8  # README's real-time recipe
METRICS = (("d1", "D1 %", "{:.2f}"), ("bad2", "bad-2 %", "{:.2f}"), ("epe", "EPE px", "{:.2f}"))


def group_folder(data: Path, group: str, scratch: Path, opencv_data: Path | None = None) -> Path:
    """The dataset folder of a group (the Motorcycle and Aloe pairs are written to ``scratch`` first)."""
    if group == "motorcycle":
        from cot_stereo_ros.datasets.readers import save_motorcycle_folder

        return save_motorcycle_folder(scratch / "motorcycle")
    if group == "aloe":
        from cot_stereo_ros.datasets.readers import DatasetError, save_aloe_folder

        if opencv_data is None:
            raise DatasetError("the aloe group needs --opencv-data DIR (OpenCV's sample data)")
        return save_aloe_folder(opencv_data, scratch / "aloe")
    return data / "real_dev" / group


def sgbm_range(pair) -> int:
    """SGBM's disparity range for a pair: calib.txt's ndisp (rounded up to 16) when plausible, else 128."""
    ndisp = (pair.meta.get("calib") or {}).get("ndisp")
    width = pair.left.shape[1]
    if ndisp and 0 < ndisp < width / 2:
        return int(max(128, 16 * math.ceil(ndisp / 16)))
    return 128


def make_runners(configs: list[str], checkpoints: dict[str, str | None],
                 fusion: dict[str, Any] | None = None) -> dict[str, Callable]:
    """``{column label: f(pair) -> disparity}`` for every configuration x checkpoint; ``fusion``:
    the engine's ``fusion`` / ``sgbm_select`` for ``node`` and ``node_bm`` (``--fuse-sgbm-config``)."""
    fusion = fusion or {}
    from cot_stereo_ros.baselines import sgbm_disparity
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.profiles import fastest_precision

    runners: dict[str, Callable] = {}
    for cfg in configs:
        if cfg in ("sgbm", "sgbm_padded"):
            runners[cfg] = (lambda pad: lambda p: sgbm_disparity(p.left, p.right, num_disp=sgbm_range(p), pad=pad))(
                cfg == "sgbm_padded")
            continue
        for name, ckpt in checkpoints.items():
            if cfg == "node":  # profile accurate: both views, the fill and SGBM's confident matches
                eng = StereoEngine(ckpt, fill_inconsistent=True, fuse_sgbm=True, **fusion)
            elif cfg == "node_nosel":  # the same without the census-cost choice where SGBM is not confident
                eng = StereoEngine(ckpt, fill_inconsistent=True, fuse_sgbm=True, sgbm_select={"enabled": False})
            elif cfg == "node_noplanes":  # the same without the plane completion (the default before it)
                eng = StereoEngine(ckpt, fill_inconsistent=True, fuse_sgbm=True, planes={"enabled": False})
            elif cfg == "node_noedge":  # the same with SGBM's matches kept on the near side of depth edges
                eng = StereoEngine(ckpt, fill_inconsistent=True, fuse_sgbm=True, fusion={"edge_margin": 0})
            elif cfg == "node_bm":  # the same with StereoBM's matches where SGBM is not confident (both fusions)
                eng = StereoEngine(ckpt, fill_inconsistent=True, fuse_sgbm=True, fuse_bm=True, **fusion)
            elif cfg == "nofuse":  # the same without the SGBM fusion (the node's default before it)
                eng = StereoEngine(ckpt, fill_inconsistent=True)
            elif cfg == "network":
                eng = StereoEngine(ckpt, occlusion="none")
            elif cfg == "balanced":  # profile balanced: both views and the fill at 0.8, half-size SGBM's matches
                eng = _profile_engine(ckpt, "balanced")
            elif cfg == "balanced_bm":  # the same with StereoBM's matches instead (the profile before)
                eng = _profile_engine(ckpt, "balanced", fuse_bm=True)
            elif cfg == "balanced_nobm":  # the same without any fusion (the profile before StereoBM's)
                eng = _profile_engine(ckpt, "balanced", fuse_sgbm=False)
            elif cfg.startswith("node@"):  # the node's defaults with the network at another scale
                eng = StereoEngine(ckpt, fill_inconsistent=True, fuse_sgbm=True, scale=float(cfg[5:]), **fusion)
            elif cfg.startswith("network@"):
                eng = StereoEngine(ckpt, occlusion="none", scale=float(cfg[8:]))
            elif cfg.startswith(("realtime@", "realtime_bm@")):  # profile realtime at a fixed scale (what it
                eng = _profile_engine(ckpt, "realtime", scale=float(cfg.split("@", 1)[1]),  # measured on a CPU)
                                      fuse_bm=True if cfg.startswith("realtime_bm@") else None)
            elif cfg == "int8":  # the network alone, ONNX Runtime int8 (quantised per image size, cached)
                eng = StereoEngine(ckpt, backend="onnxruntime", precision="int8", occlusion="none")
            else:
                eng = StereoEngine(ckpt, occlusion="none", scale=REALTIME_SCALE,
                                   precision=fastest_precision("cpu")[0])
            label = cfg if len(checkpoints) == 1 else f"{name}:{cfg}"
            runners[label] = (lambda e: lambda p: np.asarray(e.infer(p.left, p.right).disparity, np.float32))(eng)
    return runners


def _profile_engine(ckpt: str | None, profile: str, **explicit: Any) -> Any:
    """The engine a profile gives (with ``explicit`` settings on top), as the node builds it."""
    from cot_stereo_ros.cli_common import fusion_options
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.profiles import resolve_profile

    st = resolve_profile(profile, explicit).settings
    return StereoEngine(ckpt, scale=st["scale"], precision=st["precision"], fill_inconsistent=st["fill_inconsistent"],
                        occlusion=st["occlusion"], fuse_sgbm=st["fuse_sgbm"], fuse_bm=st["fuse_bm"],
                        **(fusion_options(st["fuse_sgbm_config"]) if st["fuse_sgbm"] else {}))


def run(data: Path, groups: list[str], configs: list[str], checkpoints: dict[str, str | None],
        log: Callable[[str], Any] = print, fusion: dict[str, Any] | None = None,
        opencv_data: Path | None = None) -> dict[str, Any]:
    """Score every runner on every pair of every group; pooled metrics per group and per pair."""
    with tempfile.TemporaryDirectory() as scratch:
        folders = {g: group_folder(data, g, Path(scratch), opencv_data) for g in groups}
        return run_folders(folders, configs, checkpoints, log, fusion)


def run_folders(folders: dict[str, Path], configs: list[str], checkpoints: dict[str, str | None],
                log: Callable[[str], Any] = print, fusion: dict[str, Any] | None = None) -> dict[str, Any]:
    """:func:`run` on explicit ``{group name: dataset folder}``."""
    from cot_stereo_ros.datasets.readers import open_folder
    from cot_stereo_ros.metrics import combine, disparity_metrics

    runners = make_runners(configs, checkpoints, fusion)
    results: dict[str, Any] = {"groups": {}, "per_pair": {}}
    for g, folder in folders.items():
        reader = open_folder(folder)
        per: dict[str, list[dict]] = {k: [] for k in runners}
        rows = []
        t0 = time.perf_counter()
        for i in range(len(reader)):
            pair = reader[i]
            if pair.disp is None:
                continue
            row = {"name": pair.name}
            for label, fn in runners.items():
                d = fn(pair)
                s = disparity_metrics(d, pair.disp, valid=pair.valid, occ=pair.occ)
                per[label].append(s)
                row[label] = {k: s[k] for k in ("d1_all", "epe_all", "bad2_all")}
            rows.append(row)
        results["groups"][g] = {label: combine(v) for label, v in per.items()}
        results["groups"][g]["_pairs"] = len(rows)
        results["per_pair"][g] = rows
        log(f"{g}: {len(rows)} pairs, {time.perf_counter() - t0:.0f} s")
    return results


def markdown(results: dict[str, Any]) -> str:
    """One table: group x region rows, a column per configuration, and D1 / SGBM's D1 where SGBM ran."""
    groups = results["groups"]
    labels = [k for k in next(iter(groups.values())) if not k.startswith("_")]
    head = ["group (pairs)", "pixels", "metric"] + labels
    if "sgbm" in labels:
        head += [f"{lb} / sgbm" for lb in labels if lb != "sgbm"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g, res in groups.items():
        for region in ("all", "noc"):
            if not all(np.isfinite(res[lb].get(f"d1_{region}", float("nan"))) for lb in labels):
                continue
            for key, name, fmt in METRICS:
                vals = [res[lb][f"{key}_{region}"] for lb in labels]
                row = [f"{g} ({res['_pairs']})", region, name] + [fmt.format(v) for v in vals]
                if "sgbm" in labels:
                    ref = res["sgbm"][f"{key}_{region}"]
                    row += [f"{res[lb][f'{key}_{region}'] / ref:.2f}x" for lb in labels if lb != "sgbm"]
                lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="the shared data folder (holds real_dev/)")
    p.add_argument("--checkpoint", action="append", default=[],
                   help="network checkpoint, or NAME=PATH; repeat to compare (default: the shipped weights)")
    p.add_argument("--groups", default=",".join(GROUPS), help=f"comma-separated subset of {','.join(GROUPS)}")
    p.add_argument("--configs", default="node,nofuse,network,realtime,sgbm",
                   help=f"comma-separated subset of {','.join(CONFIGS)} (int8 quantises per image size: slow)")
    p.add_argument("--fuse-sgbm-config", metavar="YAML",
                   help="other SGBM fusion settings for node and node_bm, as disparity_node's fuse_sgbm_config")
    p.add_argument("--opencv-data", type=Path, metavar="DIR",
                   help="OpenCV's sample data folder (aloeL.jpg, aloeR.jpg, aloeGT.png): adds the aloe group")
    p.add_argument("--json", type=Path, help="write every figure (pooled and per pair) here")
    p.add_argument("--markdown", type=Path, help="write the table here")
    args = p.parse_args(argv)
    groups = [g for g in args.groups.split(",") if g]
    if args.opencv_data is not None and "aloe" not in groups:
        groups.append("aloe")
    configs = [c for c in args.configs.split(",") if c]
    known = GROUPS + ("aloe",)
    bad = [g for g in groups if g not in known] + [c for c in configs if c not in CONFIGS
                                                   and not re.fullmatch(r"realtime(_bm)?@(0\.\d+|1(\.0)?)", c)
                                                   and not re.fullmatch(r"(node|network)@\d+(\.\d+)?", c)]
    if bad:
        p.error(f"unknown group/config {bad} (groups: {known}, configs: {CONFIGS})")
    checkpoints: dict[str, str | None] = {}
    for spec in args.checkpoint or ["shipped"]:
        name, _, path = spec.rpartition("=") if "=" in spec else (Path(spec).stem, "", spec)
        checkpoints[name] = None if path == "shipped" else path
    from cot_stereo_ros.cli_common import fusion_options
    from cot_stereo_ros.datasets.readers import DatasetError

    try:
        res = run(args.data, groups, configs, checkpoints, log=lambda s: print(s, file=sys.stderr),
                  fusion=fusion_options(args.fuse_sgbm_config), opencv_data=args.opencv_data)
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table = markdown(res)
    print(table)
    if args.json:
        args.json.write_text(json.dumps(json_safe({"checkpoints": checkpoints, "fuse_sgbm_config": args.fuse_sgbm_config,
                                                   **res}), indent=1))
    if args.markdown:
        args.markdown.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
