r"""Inference latency per backbone x backend at 1242x375 and half size, against OpenCV SGBM and BM.

Each configuration runs in a fresh subprocess (so its peak RSS, ``ru_maxrss``, is its own) and
times ``StereoEngine.infer`` (uint8 RGB numpy in, float32 disparity out, all conversions
included) on a synthetic street scene. The machine is shared and noisy, so every configuration
times OpenCV StereoSGBM (3-way, 128 disparities, block 5: stereo_image_proc's matcher) on the
same pair in the same process, in alternating blocks (``--block`` runs of one, then of the
other: each runs with its own caches and thread pool warm, as in a node, while slow drifts of the
host hit both), and reports its own ratio to that SGBM. OpenMP's wait policy is left unset by
default (what a user gets); ``--omp-wait-policy PASSIVE`` is the setting for an overloaded host.
Weights are random (speed does not depend on them).

Usage:
    .venv/bin/python bench/bench_latency.py                     # full table (markdown on stdout)
    .venv/bin/python bench/bench_latency.py --runs 7 --threads 2 --backbones fast
    .venv/bin/python bench/bench_latency.py --backbones fast --backends torch --sizes full --scales 1.0 0.8 \\
        --precisions auto bf16 --repeat 5                       # the speed goal, robust to a noisy host
    .venv/bin/python bench/bench_latency.py --leastereo-full    # also LEAStereo at 1242x375 (slow, GBs)
    .venv/bin/python bench/bench_latency.py --backbones fast --backends torch --scales 1.0 0.75 0.6
                                                                # the engine's inference scale (speed knob)
    .venv/bin/python bench/bench_latency.py --backbones fast --backends torch --scales 0.6 0.7 \
        --only "profile realtime" "@ scale [0-9.]+$"            # the realtime profile, with and without its fusion
    .venv/bin/python bench/bench_latency.py --backbones fast --backends torch --scales 0.8 \
        --only "profile balanced" "left-right fill( \+ StereoBM fusion)?$"  # balanced, its fusion, StereoBM's, none
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SIZES = {"full": (375, 1242), "half": (188, 621), "vga": (480, 640)}


def _sgbm():
    import cv2

    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5, P1=8 * 3 * 25, P2=32 * 3 * 25,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def _classical(kind: str):
    import cv2

    matcher = _sgbm() if kind == "sgbm" else cv2.StereoBM_create(numDisparities=128, blockSize=15)

    def run(left: np.ndarray, right: np.ndarray) -> np.ndarray:
        gl, gr = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        return matcher.compute(gl, gr).astype(np.float32) / 16.0
    return run


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def worker(cfg: dict, pair_path: str, runs: int, threads: int, block: int = 1) -> dict:
    """Runs in the subprocess: time one configuration, alternating blocks of ``block`` runs with SGBM."""
    import cv2

    cv2.setNumThreads(threads)
    data = np.load(pair_path)
    left, right = data["left"], data["right"]
    sgbm = _classical("sgbm")
    if cfg["kind"] in ("sgbm", "bm"):
        fn = _classical(cfg["kind"])
        label = cfg["kind"]
    else:
        import torch

        from cot_stereo_ros.engine import StereoEngine
        from cot_stereo_ros.models import build_model

        torch.manual_seed(0)
        model = build_model(cfg["backbone"], **cfg.get("options", {}))
        if cfg.get("precision") == "int8":  # quantised from a checkpoint file: the shipped one (cached per size)
            model = None
        fusion = dict(cfg.get("fusion") or {})
        select = fusion.pop("sgbm_select", None)  # as in the node's fuse_sgbm_config
        planes = fusion.pop("planes", None)
        engine = StereoEngine(model, backend=cfg["backend"], threads=threads, scale=cfg.get("scale", 1.0),
                              precision=cfg.get("precision", "auto"),
                              occlusion="range" if cfg.get("occlusion") else "none",
                              fill_inconsistent=bool(cfg.get("fill")), fuse_sgbm=bool(cfg.get("fuse")),
                              fuse_bm=bool(cfg.get("fuse_bm")), fusion=fusion or None, sgbm_select=select,
                              planes=planes)
        fn = lambda l, r: engine.infer(l, r).disparity  # noqa: E731
        label = engine.describe()
    base_rss = _rss_mb()
    t0 = time.perf_counter()
    fn(left, right)  # warm-up (ONNX export + session on first use, allocator, oneDNN kernels)
    warm_s = time.perf_counter() - t0
    sgbm(left, right)
    wall, cpu, ref = [], [], []
    while len(wall) < runs:  # alternate blocks of `block` runs of the method and of SGBM
        for _ in range(min(block, runs - len(wall))):
            c0, t0 = time.process_time(), time.perf_counter()
            fn(left, right)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        for _ in range(min(block, runs - len(ref))):
            t0 = time.perf_counter()
            sgbm(left, right)
            ref.append(time.perf_counter() - t0)
    med, ref_med = statistics.median(wall), statistics.median(ref)
    return {"label": label, "median_ms": 1000 * med, "cpu_ms": 1000 * statistics.median(cpu),
            "sgbm_ms": 1000 * ref_med, "ratio": med / ref_med, "warmup_s": warm_s,
            "peak_rss_mb": _rss_mb(), "base_rss_mb": base_rss, "runs": runs, "block": block}


def _configs(args) -> list[tuple[str, dict]]:
    out = []
    precisions = [{} if p == "auto" else {"precision": p} for p in args.precisions if p != "int8"]
    ort_precisions = [{}] + ([{"precision": "int8"}] if "int8" in args.precisions else [])
    for size in args.sizes:
        out += [(size, {"kind": "sgbm"}), (size, {"kind": "bm"})]
        for backbone in args.backbones:
            if backbone == "leastereo" and size == "full" and not args.leastereo_full:
                continue
            for scale in args.scales:
                sc = {} if scale == 1.0 else {"scale": scale}
                for backend in args.backends:
                    for pc in (precisions if backend == "torch" else ort_precisions):
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": backend, **sc, **pc}))
                if backbone == "fast":
                    for opts in args.fast_options:  # architecture variants (random weights)
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch",
                                           "options": json.loads(opts), **sc}))
                    for pc in precisions:
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch", "occlusion": True,
                                           **sc, **pc}))
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch", "occlusion": True,
                                           "fill": True, **sc, **pc}))
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch", "occlusion": True,
                                           "fill": True, "fuse": True, **sc, **pc}))  # disparity_node's defaults
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch", "occlusion": True,
                                           "fill": True, "fuse_bm": True, **sc, **pc}))  # profile balanced's fusion
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch", "occlusion": True,
                                           "fill": True, "fuse": True, "fuse_bm": True, **sc, **pc}))  # both fusions
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch",
                                           "fuse_bm": True, **sc, **pc}))  # one view + StereoBM fusion
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch", "fuse": True,
                                           "fusion": _profile_fusion("realtime"), "profile_fusion": "realtime",
                                           **sc, **pc}))  # profile realtime: one view + half-resolution SGBM
                        out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch", "occlusion": True,
                                           "fill": True, "fuse": True, "fusion": _profile_fusion("balanced"),
                                           "profile_fusion": "balanced", **sc, **pc}))  # profile balanced
                        for fo in args.fusion_options:  # other confidence tests for the fusion
                            out.append((size, {"kind": "model", "backbone": backbone, "backend": "torch",
                                               "occlusion": True, "fill": True, "fuse": True,
                                               "fusion": json.loads(fo), **sc, **pc}))
    if args.only:  # the classical references stay: every ratio needs them
        out = [(size, c) for size, c in out if c["kind"] != "model" or any(re.search(k, _name(c)) for k in args.only)]
    return out


def _profile_fusion(profile: str) -> dict:
    """A profile's shipped fuse_sgbm_config as the worker's ``fusion``."""
    from cot_stereo_ros.config import load_yaml
    from cot_stereo_ros.profiles import resolve_profile

    return dict(load_yaml(resolve_profile(profile).settings["fuse_sgbm_config"]))


def _name(cfg: dict) -> str:
    if cfg["kind"] == "sgbm":
        return "OpenCV StereoSGBM (3-way, 128 disp, block 5)"
    if cfg["kind"] == "bm":
        return "OpenCV StereoBM (128 disp, block 15)"
    scale = f" @ scale {cfg['scale']:g}" if cfg.get("scale", 1.0) != 1.0 else ""
    scale += f" {cfg['precision']}" if cfg.get("precision") else ""
    extra = ((" + occlusion (2-view pass)" if cfg.get("occlusion") else "") + (" + left-right fill" if cfg.get("fill") else "")
             + (" + SGBM fusion" if cfg.get("fuse") else "") + (" + StereoBM fusion" if cfg.get("fuse_bm") else "")
             + (f" (profile {cfg['profile_fusion']}'s: half resolution)" if cfg.get("profile_fusion") else
                " " + json.dumps(cfg["fusion"], separators=(",", ":")) if cfg.get("fusion") else ""))
    if cfg.get("options"):
        extra += " " + json.dumps(cfg["options"], separators=(",", ":"))
    return f"{cfg['backbone']} / {cfg['backend']}{scale}{extra}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=["full", "half"], choices=sorted(SIZES))
    p.add_argument("--backbones", nargs="+", default=["fast", "leastereo"])
    p.add_argument("--backends", nargs="+", default=["torch", "onnxruntime"])
    p.add_argument("--scales", nargs="+", type=float, default=[1.0],
                   help="network inference scales (StereoEngine scale; disparity still at full size)")
    p.add_argument("--precisions", nargs="+", default=["auto"], choices=["auto", "fp32", "bf16", "int8"],
                   help="StereoEngine precision of the torch rows (bf16: CPUs with AVX512-BF16/AMX); int8 adds "
                        "ONNX Runtime int8 rows (the shipped weights quantised, cached)")
    p.add_argument("--fast-options", nargs="*", default=[], metavar="JSON",
                   help='also time fast-backbone variants built with these options, e.g. \'{"max_disp": 128}\'')
    p.add_argument("--fusion-options", nargs="*", default=[], metavar="JSON",
                   help="also the node's defaults with these fuse_sgbm confidence tests, e.g. '{\"lr_tolerance\": 0}', "
                        "and census-cost choice, e.g. '{\"sgbm_select\": {\"enabled\": false}}'")
    p.add_argument("--only", nargs="*", default=[], metavar="TEXT",
                   help="time only the model configurations whose name matches one of these regular expressions "
                        "(SGBM and BM always)")
    p.add_argument("--runs", type=int, default=5, help="timed runs per configuration (median reported)")
    p.add_argument("--repeat", type=int, default=1,
                   help="rounds over all configurations (each a fresh subprocess); the table reports medians")
    p.add_argument("--block", type=int, default=3,
                   help="alternate blocks of this many runs of each method and of SGBM (1: interleave run by "
                        "run, which lets each disturb the other's caches and thread pool)")
    p.add_argument("--threads", type=int, default=2, help="threads for torch, onnxruntime and OpenCV")
    p.add_argument("--leastereo-full", action="store_true", help="also LEAStereo at 1242x375 (minutes, GBs of RAM)")
    p.add_argument("--omp-wait-policy", default="default", choices=["PASSIVE", "ACTIVE", "default"],
                   help="OpenMP idle threads sleep (PASSIVE), spin (ACTIVE) or spin briefly then sleep "
                        "(default: the variable unset, what a user gets); spinning is faster on an idle "
                        "machine and 5-10x slower on a shared, overloaded one")
    p.add_argument("--json", help="also write the raw results here")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--pair", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker), args.pair, args.runs, args.threads, args.block)))
        return 0

    from cot_stereo_ros.synthetic.scenes import render_pair

    configs = _configs(args)
    results: list[list[dict]] = [[] for _ in configs]
    errors: dict[int, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        pairs = {}
        for size in args.sizes:
            h, w = SIZES[size]
            s = render_pair(0, {"rig": {"width": w, "height": h}})
            pairs[size] = str(Path(tmp) / f"{size}.npz")
            np.savez(pairs[size], left=s.left, right=s.right)
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), OMP_WAIT_POLICY=args.omp_wait_policy)
        if args.omp_wait_policy == "default":
            env.pop("OMP_WAIT_POLICY")
        for rep in range(args.repeat):  # round robin: a slow spell of the host hits every configuration
            for i, (size, cfg) in enumerate(configs):
                if i in errors:
                    continue
                cmd = [sys.executable, __file__, "--worker", json.dumps(cfg), "--pair", pairs[size],
                       "--runs", str(args.runs), "--threads", str(args.threads), "--block", str(args.block)]
                res = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if res.returncode != 0:
                    errors[i] = (res.stderr.strip().splitlines() or ["?"])[-1]
                    print(f"{size} {_name(cfg)}: FAILED: {errors[i]}", file=sys.stderr, flush=True)
                    continue
                r = json.loads(res.stdout.strip().splitlines()[-1])
                r.update(size=size, name=_name(cfg), load=os.getloadavg()[0], repeat=rep)
                results[i].append(r)
                print(f"[{rep + 1}/{args.repeat}] {size} {r['name']}: {r['median_ms']:.0f} ms (SGBM {r['sgbm_ms']:.0f} ms, "
                      f"x{r['ratio']:.2f}), peak {r['peak_rss_mb']:.0f} MB, load {r['load']:.1f}", file=sys.stderr, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps([r for rs in results for r in rs] +
                                              [{"name": _name(configs[i][1]), "error": e} for i, e in errors.items()], indent=1))
    policy = "unset" if args.omp_wait_policy == "default" else args.omp_wait_policy
    print(f"\nMachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; threads {args.threads}; "
          f"OMP_WAIT_POLICY={policy}; median of {args.runs} runs after one warm-up, in blocks of {args.block} "
          f"alternating with SGBM; {args.repeat} round(s) over all configurations (medians over rounds, ratio range "
          f"= lowest and highest round); random weights.\n")
    print("| size | method | median ms | CPU ms | SGBM ms (same process) | ratio to SGBM | ratio range | peak RSS MB "
          "| load avg |")
    print("|---|---|---|---|---|---|---|---|---|")
    med = statistics.median
    for i, (size, cfg) in enumerate(configs):
        hw = "x".join(map(str, SIZES[size][::-1]))
        rs = results[i]
        if not rs:
            print(f"| {hw} | {_name(cfg)} | failed: {errors.get(i, '?')[:60]} | | | | | | |")
            continue
        ratios = [r["ratio"] for r in rs]
        print(f"| {hw} | {_name(cfg)} | {med(r['median_ms'] for r in rs):.0f} | {med(r['cpu_ms'] for r in rs):.0f} | "
              f"{med(r['sgbm_ms'] for r in rs):.0f} | {med(ratios):.2f} | {min(ratios):.2f}-{max(ratios):.2f} | "
              f"{max(r['peak_rss_mb'] for r in rs):.0f} | {med(r['load'] for r in rs):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
