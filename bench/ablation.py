"""The paper's Table 1 ablation, rows (a)-(g) plus the single-network baseline, on synthetic scenes.

    .venv/bin/python bench/ablation.py --steps 300                 # every row, 300 steps each
    .venv/bin/python bench/ablation.py --rows g single --steps 50   # a subset
    .venv/bin/python bench/ablation.py --rows g --sweep coteach.l1=0.01,0.1,1 --steps 300   # tune a weight

Every row trains the fast backbone from the same initialisation (seed, or ``--init CKPT``) on the
same pre-rendered training scenes for the same number of steps (the budget; the R(T) and lr
schedules span it), then network A is scored on held-out scenes (another seed) with
``metrics.disparity_metrics``: EPE and D1 over all pixels and non-occluded ones. The paper's
numbers (Scene Flow AEPE) are printed beside for reference; they are not expected to be matched
by a CPU budget of minutes.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import TensorPairs  # noqa: E402

ROWS = {  # Table 1: Swap, DT, L_ph, L_sm, L_da ; paper AEPE (Scene Flow, px)
    "a": (["coteach.swap=false", "coteach.dynamic_threshold=false"], 3.68),
    "b": (["coteach.swap=true", "coteach.dynamic_threshold=false"], 2.35),
    "c": (["coteach.swap=false", "coteach.dynamic_threshold=true"], 3.10),
    "d": (["coteach.smoothness=false", "coteach.augmentation=false"], 4.72),
    "e": (["coteach.augmentation=false"], 3.97),
    "f": (["coteach.smoothness=false"], 1.86),
    "g": ([], 1.31),
    "single": (["coteach.mode=single"], None),
}


def render(path: Path, n: int, seed: int, scale: float, crop: list[int] | None) -> None:
    from cot_stereo_ros.datasets.torch_datasets import SyntheticStereoDataset

    ds = SyntheticStereoDataset(n, seed=seed, cfg={"render_scale": scale}, size=tuple(crop) if crop else None)
    torch.save([ds[i] for i in range(n)], path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--steps", type=int, default=20, help="the budget: optimiser steps per row")
    ap.add_argument("--train-pairs", type=int, default=64)
    ap.add_argument("--val-pairs", type=int, default=16)
    ap.add_argument("--scale", type=float, default=0.25, help="synthetic render_scale (0.25: 310x94)")
    ap.add_argument("--crop", nargs=2, type=int, default=[64, 160], help="training crop H W")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--max-disp", type=int, default=48)
    ap.add_argument("--init", help="checkpoint to start every row from (default: seeds 0/1)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="extra override for every row")
    ap.add_argument("--sweep", help="KEY=V1,V2,...: run each row once per value")
    ap.add_argument("--cache", default="/tmp/cot_ablation", help="folder for the rendered scenes (reused)")
    ap.add_argument("--out", default="/tmp/cot_ablation/runs")
    ap.add_argument("--json", help="append results (one JSON per line) to this file")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: best on a shared machine)")
    args = ap.parse_args()

    from cot_stereo_ros.config import load_config
    from cot_stereo_ros.training.trainer import train, validate

    torch.set_num_threads(args.threads)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    tag = f"s{args.scale}"
    tr, va = cache / f"train_{tag}_{args.train_pairs}.pt", cache / f"val_{tag}_{args.val_pairs}.pt"
    if not tr.is_file():
        render(tr, args.train_pairs, 0, args.scale, None)
    if not va.is_file():
        render(va, args.val_pairs, 1, args.scale, None)
    train_set, val_set = TensorPairs(str(tr)), TensorPairs(str(va))

    sweep = [("", [])]
    if args.sweep:
        key, _, values = args.sweep.partition("=")
        sweep = [(f" {key}={v}", [f"{key}={v}"]) for v in values.split(",")]
    base = [f"model.options={{max_disp: {args.max_disp}}}", f"data.batch_size={args.batch}",
            f"data.crop=[{args.crop[0]}, {args.crop[1]}]", "data.workers=0", f"schedule.steps={args.steps}",
            "log.every=10", f"log.val_every={10**9}", "log.progress=false", "log.tensorboard=false",
            f"checkpoint.every={10**9}", "log.val_at_start=false", *args.overrides]
    print(f"{len(train_set)} training scenes, {len(val_set)} held-out scenes, {args.steps} steps of {args.batch} "
          f"crops {args.crop[0]}x{args.crop[1]} per row; torch threads {torch.get_num_threads()}")
    print("| row | setting | EPE all | D1 all (%) | EPE noc | D1 noc (%) | paper AEPE | train s |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.rows:
        for label, extra in sweep:
            overrides, paper = ROWS[name]
            cfg = load_config("train.yaml", overrides=[*base, *overrides, *extra])
            t = time.monotonic()
            res = train(cfg, train_set, None, init=args.init, out_dir=Path(args.out) / f"{name}{label.replace(' ', '_')}")
            secs = time.monotonic() - t
            m = validate(res.networks[0], val_set, torch.device("cpu"))
            row = {"row": name, "setting": " ".join(overrides + extra) or "everything", "steps": res.step, **m,
                   "paper_aepe": paper, "train_s": round(secs, 1)}
            print(f"| ({name}){label} | {row['setting']} | {m['val_epe']:.3f} | {m['val_d1']:.2f} | {m['val_epe_noc']:.3f} "
                  f"| {m['val_d1_noc']:.2f} | {paper if paper is not None else '-'} | {secs:.0f} |", flush=True)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
