"""The checks the project could not run without a GPU, as one script for a lent CUDA machine.

1. ``inference``: ``StereoEngine`` on CUDA in fp32 and fp16 (autocast), the fast backbone and
   LEAStereo, on synthetic street scenes rendered here at 1242x375: median latency (synchronised),
   peak GPU memory, D1 / EPE against the truth, and how far fp16 is from fp32 (max and mean |d|
   difference, D1 difference). OpenCV SGBM on the same pairs (CPU, grey) is timed for the ratio.
2. ``ddp``: two or more processes under torchrun on as many GPUs (nccl), a few training steps:
   every rank must end with the same weights and report the backend the trainer chose (the gloo
   twin is a test). Skipped, with a line saying so, on a machine with one GPU: nccl needs a GPU
   per rank. With ``--device cpu`` it runs two gloo processes instead.
3. ``train``: the co-teaching step's throughput on the GPU (``bench_train.py`` in one process),
   to size a long training run.

Everything goes to ``--out`` (``results.json``, ``results.md``), each check bounded by
``--limit-s`` seconds, so a partial run still reports what it measured. ``--device cpu`` runs the
same code on the CPU (fp16 skipped) to try the script where there is no GPU.

Usage:
    python bench/gpu_checks.py --out $OUT [--checks inference,ddp,train] [--pairs 8] [--limit-s 150]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CHECKS = ("inference", "ddp", "train")


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _median_ms(fn: Callable[[], Any], runs: int, device: str) -> float:
    times = []
    for _ in range(runs):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def inference(args: argparse.Namespace, deadline: float) -> list[dict[str, Any]]:
    """fp32 and fp16 engines per backbone on ``args.pairs`` synthetic scenes; one row each."""
    import torch

    from cot_stereo_ros.baselines import grey, sgbm_disparity
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.metrics import combine, disparity_metrics
    from cot_stereo_ros.models import build_model
    from cot_stereo_ros.synthetic.scenes import render_pair

    scenes = [render_pair(100_000 + i) for i in range(args.pairs)]
    sgbm_ms = statistics.median(_median_ms(lambda s=s: sgbm_disparity(grey(s.left), grey(s.right)), 3, "cpu")
                                for s in scenes[:3])  # on grey images, as stereo_image_proc and bench_latency run it
    precisions = ["fp32", "fp16"] if args.device.startswith("cuda") else ["fp32"]
    rows = []
    for backbone in args.backbones:
        model = None if backbone == "fast" else build_model(backbone)  # the shipped weights; LEAStereo untrained
        outputs: dict[str, list[np.ndarray]] = {}
        for precision in precisions:
            if time.monotonic() > deadline:
                rows.append({"backbone": backbone, "precision": precision, "skipped": "time limit"})
                continue
            if args.device.startswith("cuda"):
                torch.cuda.reset_peak_memory_stats()
            engine = StereoEngine(model, device=args.device, precision=precision, occlusion="none")
            engine.infer(scenes[0].left, scenes[0].right)  # warm-up (kernels, cudnn autotune)
            outputs[precision] = [engine.infer(s.left, s.right).disparity for s in scenes]
            ms = _median_ms(lambda e=engine: e.infer(scenes[0].left, scenes[0].right), args.runs, args.device)
            stats = combine([disparity_metrics(d, s.disp_left, valid=s.valid) for d, s in zip(outputs[precision], scenes)])
            row = {"backbone": backbone, "precision": precision, "median_ms": round(ms, 2),
                   "x_sgbm_cpu": round(ms / sgbm_ms, 3), "sgbm_cpu_ms": round(sgbm_ms, 1),
                   "d1_all": round(stats["d1_all"], 3), "epe_all": round(stats["epe_all"], 4)}
            if args.device.startswith("cuda"):
                row["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
            if precision != "fp32" and "fp32" in outputs:
                diff = np.concatenate([np.abs(a - b).ravel() for a, b in zip(outputs[precision], outputs["fp32"])])
                fp32 = next(r for r in rows if r["backbone"] == backbone and r["precision"] == "fp32")
                row.update(max_abs_diff_px=round(float(diff.max()), 4), mean_abs_diff_px=round(float(diff.mean()), 5),
                           d1_minus_fp32=round(row["d1_all"] - fp32["d1_all"], 3))
            rows.append(row)
            print(json.dumps(row), flush=True)
            del engine
    return rows


def ddp_worker(out: Path) -> None:
    """One rank: three co-teaching steps on CUDA (nccl under torchrun), then a digest of its weights."""
    import torch
    import torch.distributed as dist

    from bench_train import TensorPairs
    from cot_stereo_ros.config import load_config
    from cot_stereo_ros.training.trainer import train

    cfg = load_config("train.yaml", overrides=[
        "device=auto", "data.batch_size=2", "data.crop=null", "data.workers=0", "schedule.steps=3", "log.every=1",
        "log.progress=false", "log.tensorboard=false", "checkpoint.every=1000000"])
    backends: list[str] = []
    init = dist.init_process_group

    def recorded(backend: Any = None, *rest: Any, **kw: Any) -> Any:  # which backend the trainer asks for
        backends.append(str(backend))
        return init(backend, *rest, **kw)

    dist.init_process_group = recorded
    result = train(cfg, TensorPairs(str(out / "pairs.pt")), out_dir=str(out))
    h = hashlib.sha256()
    for net in result.networks:
        for k, v in sorted(net.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().numpy().tobytes())
    rank = os.environ.get("RANK", "0")
    (out / f"rank{rank}.json").write_text(json.dumps({"sha": h.hexdigest(), "backend": backends[0] if backends else None,
                                                      "device": str(next(result.networks[0].parameters()).device),
                                                      "torch_cuda": torch.version.cuda}))


def ddp(args: argparse.Namespace, deadline: float) -> dict[str, Any]:
    """torchrun over every GPU; the ranks' weight digests must agree."""
    import torch

    on_cuda = args.device.startswith("cuda")
    gpus = torch.cuda.device_count() if on_cuda else 2  # --device cpu: two gloo processes, to try the script
    if gpus < 2:
        return {"skipped": f"{gpus} GPU: nccl needs one GPU per rank, so DDP on CUDA needs two or more"}
    out = Path(args.out) / "ddp"
    out.mkdir(parents=True, exist_ok=True)
    from bench_train import render

    render(out / "pairs.pt", 4 * gpus, (256, 512))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={gpus}", __file__,
           "--ddp-worker", "--out", str(out)]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=max(30.0, deadline - time.monotonic()),
                              env=dict(os.environ, PYTHONPATH=f"{REPO / 'bench'}:{REPO}",
                                       **({} if on_cuda else {"OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""})))
    except subprocess.TimeoutExpired:
        return {"gpus": gpus, "ok": False, "error": "time limit"}
    if done.returncode != 0:
        return {"gpus": gpus, "ok": False, "error": done.stderr[-2000:]}
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(gpus)]
    return {"processes": gpus, "ok": len({r["sha"] for r in ranks}) == 1, "ranks": ranks}


def train_throughput(args: argparse.Namespace, deadline: float) -> dict[str, Any]:
    """bench_train.py in one process on this machine's default device (CUDA when there is one)."""
    cmd = [sys.executable, str(REPO / "bench" / "bench_train.py"), "--procs", "1", "--backbones", *args.backbones,
           "--batch", "2", "--steps", "5", "--json", str(Path(args.out) / "train.json")]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=max(30.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": "time limit"}
    if done.returncode != 0:
        return {"ok": False, "error": done.stderr[-2000:]}
    return {"ok": True, "rows": json.loads((Path(args.out) / "train.json").read_text())}


def environment(device: str) -> dict[str, Any]:
    import torch

    env = {"torch": torch.__version__, "cuda": torch.version.cuda, "cpu_cores": os.cpu_count()}
    if device.startswith("cuda") and torch.cuda.is_available():
        env.update(gpu=torch.cuda.get_device_name(0), gpus=torch.cuda.device_count(),
                   cudnn=torch.backends.cudnn.version())
    return env


def markdown(results: dict[str, Any]) -> str:
    lines = [f"Environment: {json.dumps(results['environment'])}", ""]
    rows = results.get("inference") or []
    if rows:
        lines += ["| backbone | precision | median ms (1242x375) | x SGBM on the CPU | peak GPU MB | D1 % | EPE px "
                  "| max / mean abs diff to fp32 (px) |", "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            if "skipped" in r:
                lines.append(f"| {r['backbone']} | {r['precision']} | skipped: {r['skipped']} | | | | | |")
                continue
            diff = f"{r['max_abs_diff_px']} / {r['mean_abs_diff_px']}" if "max_abs_diff_px" in r else ""
            lines.append(f"| {r['backbone']} | {r['precision']} | {r['median_ms']} | {r['x_sgbm_cpu']} "
                         f"| {r.get('peak_gpu_mb', '')} | {r['d1_all']} | {r['epe_all']} | {diff} |")
        lines.append("")
    for key in ("ddp", "train"):
        if key in results:
            lines.append(f"{key}: {json.dumps(results[key])}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder for results.json and results.md")
    p.add_argument("--checks", default=",".join(CHECKS), help=f"comma-separated subset of {','.join(CHECKS)}")
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu, to try the script without a GPU")
    p.add_argument("--backbones", nargs="+", default=["fast", "leastereo"])
    p.add_argument("--pairs", type=int, default=8, help="synthetic scenes scored in the inference check")
    p.add_argument("--runs", type=int, default=9, help="timed runs per latency median")
    p.add_argument("--limit-s", type=float, default=150.0, help="seconds allowed per check")
    p.add_argument("--ddp-worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.ddp_worker:
        ddp_worker(Path(args.out))
        return 0
    checks = [c for c in args.checks.split(",") if c]
    bad = [c for c in checks if c not in CHECKS]
    if bad:
        p.error(f"unknown check(s) {bad} (known: {', '.join(CHECKS)})")
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu_checks: no CUDA device here (use --device cpu to try the script on the CPU)", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"environment": environment(args.device)}
    runners = {"inference": inference, "ddp": ddp, "train": train_throughput}
    for check in checks:
        deadline = time.monotonic() + args.limit_s
        try:
            results[check] = runners[check](args, deadline)
        except Exception as exc:  # report and go on: the other checks still run
            results[check] = {"ok": False, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
        (out / "results.json").write_text(json.dumps(results, indent=1))
        (out / "results.md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO / "bench"))
    sys.exit(main())
