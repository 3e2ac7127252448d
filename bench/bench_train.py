"""Training throughput (pairs/s) of the co-teaching step at 256x512 crops, one process and two (torchrun).

    .venv/bin/python bench/bench_train.py                      # fast backbone, 1 and 2 processes
    .venv/bin/python bench/bench_train.py --backbones fast leastereo --batch 1 --steps 1

Each configuration runs ``training.trainer.train`` (the real loop: DataLoader, augmentation, both
networks, Adam, logging) on a few pre-rendered synthetic scenes held in memory, so the number is
the training step's cost, not the renderer's. pairs/s = pairs per step (batch x processes) over
the median ``step_s`` of the steps after the warm-up ones. Two processes split the CPU cores
(``OMP_NUM_THREADS = cores / processes``), as torchrun users should.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


class TensorPairs(torch.utils.data.Dataset):
    """Pairs from a ``torch.save``d list of sample dicts."""

    def __init__(self, path: str) -> None:
        self.samples = torch.load(path, weights_only=True)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int):
        return self.samples[i]


def render(path: Path, n: int, crop: tuple[int, int]) -> None:
    from cot_stereo_ros.datasets.torch_datasets import SyntheticStereoDataset

    ds = SyntheticStereoDataset(n, seed=123, size=crop)
    torch.save([ds[i] for i in range(n)], path)


def worker(args) -> None:
    """One training run (or one rank of it); rank 0 writes the step times as JSON."""
    from cot_stereo_ros.config import load_config
    from cot_stereo_ros.training.trainer import train

    cfg = load_config("train.yaml", overrides=[
        f"model.name={args.backbone}", f"data.batch_size={args.batch}", "data.crop=null", "data.workers=1",
        f"schedule.steps={args.warmup + args.steps}", "log.every=1", "log.progress=false", "log.tensorboard=false",
        "checkpoint.every=1000000", f"coteach.mode={args.mode}"])
    result = train(cfg, TensorPairs(args.data), out_dir=args.out)
    if int(os.environ.get("RANK", "0")) == 0:
        times = [h["step_s"] for h in result.history if "step_s" in h][args.warmup:]
        Path(args.out, "times.json").write_text(json.dumps(times))


def run(backbone: str, procs: int, args, data: Path, tmp: Path) -> dict:
    out = tmp / f"{backbone}-{procs}"
    cmd = ([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}"]
           if procs > 1 else [sys.executable])
    cmd += [__file__, "--worker", "--backbone", backbone, "--data", str(data), "--out", str(out), "--batch", str(args.batch),
            "--steps", str(args.steps), "--warmup", str(args.warmup), "--mode", args.mode]
    threads = args.threads or max(1, (os.cpu_count() or 1) // procs)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    t = time.monotonic()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode < 0:  # killed by a signal: on Linux SIGKILL is what the OOM killer sends
        raise SystemExit(f"{backbone} x{procs} killed by signal {-done.returncode}"
                         f"{' (out of memory?)' if done.returncode == -9 else ''}")
    if done.returncode != 0:
        raise SystemExit(f"{backbone} x{procs} failed:\n{done.stderr[-3000:]}")
    times = json.loads((out / "times.json").read_text())
    step = statistics.median(times)
    return {"backbone": backbone, "processes": procs, "threads_per_process": threads, "batch_per_process": args.batch,
            "mode": args.mode,
            "crop": list(args.crop), "median_step_s": round(step, 3), "pairs_per_s": round(args.batch * procs / step, 3),
            "steps_timed": len(times), "wall_s": round(time.monotonic() - t, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backbones", nargs="+", default=["fast"])
    ap.add_argument("--procs", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--batch", type=int, default=2, help="pairs per process and step")
    ap.add_argument("--steps", type=int, default=4, help="timed steps")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--crop", nargs=2, type=int, default=[256, 512])
    ap.add_argument("--mode", default="coteach", choices=["coteach", "single", "supervised"])
    ap.add_argument("--threads", type=int, help="OMP threads per process (default: cores / processes)")
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--backbone", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "pairs.pt"
        render(data, max(args.procs) * args.batch * 2, tuple(args.crop))
        rows = []
        for backbone in args.backbones:
            for procs in args.procs:
                rows.append(run(backbone, procs, args, data, tmp))
                print(json.dumps(rows[-1]), flush=True)
    print(f"\ntorch {torch.__version__}, {os.cpu_count()} CPU cores")
    print("| backbone | processes x threads | batch/process | median step (s) | pairs/s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backbone']} | {r['processes']} x {r['threads_per_process']} | {r['batch_per_process']} "
              f"| {r['median_step_s']} | {r['pairs_per_s']} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
