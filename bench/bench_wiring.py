"""Wiring check: supervised training on textured random-shift pairs must reach EPE < 1 px.

The test suite runs this for the fast backbone (test/test_models.py); LEAStereo's 3D network is
too slow for the suite's time budget on a 2-core CPU, so it runs here:

    .venv/bin/python bench/bench_wiring.py --backbone leastereo --iters 1200 --clip 1.0
        # (without --clip LEAStereo stays on a position-pattern plateau; docs/EXPERIMENTS.md)

Prints the held-out EPE every 25 iterations; exit status 0 when the final EPE < 1 px.
"""
from __future__ import annotations

import argparse
import sys
import time

import torch
import torch.nn.functional as F

from cot_stereo_ros.models import build_model

SIZES = {"fast": dict(size=(48, 96), max_disp=32, max_shift=16),
         "leastereo": dict(size=(48, 96), max_disp=48, max_shift=24)}


def texture(b: int, h: int, w: int, g: torch.Generator) -> torch.Tensor:
    """Multi-scale smooth noise in [0, 1] (natural-image-like spectrum)."""
    t = torch.zeros(b, 3, h, w)
    for s in (2, 4, 8, 16):
        n = torch.rand(b, 3, h // s + 1, w // s + 1, generator=g)
        t += F.interpolate(n, size=(h, w), mode="bilinear", align_corners=False) / s
    lo, hi = t.amin((1, 2, 3), keepdim=True), t.amax((1, 2, 3), keepdim=True)
    return (t - lo) / (hi - lo)


def shift_batch(b: int, h: int, w: int, max_shift: int, g: torch.Generator):
    """Pairs with a random constant disparity d per sample: left(x) = right(x - d)."""
    d = torch.randint(1, max_shift + 1, (b,), generator=g)
    tex = texture(b, h, w + max_shift, g)
    left = torch.stack([tex[i, :, :, max_shift - d[i]: max_shift - d[i] + w] for i in range(b)])
    right = tex[:, :, :, max_shift:max_shift + w]
    disp = d.float().view(b, 1, 1, 1).expand(b, 1, h, w)
    valid = (torch.arange(w).view(1, 1, 1, w) >= d.view(b, 1, 1, 1)).expand(b, 1, h, w)
    return left, right, disp, valid


def train(backbone: str, iters: int, lr: float = 1e-3, seed: int = 0, log=print, cfg: dict | None = None,
          clip: float | None = None, warmup: int = 0) -> float:
    cfg = cfg or SIZES[backbone]
    (h, w), max_shift = cfg["size"], cfg["max_shift"]
    torch.manual_seed(seed)
    model = build_model(backbone, max_disp=cfg["max_disp"])
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda it: min(1.0, (it + 1) / warmup) if warmup else 1.0)
    g, t0, epe = torch.Generator().manual_seed(seed + 1), time.time(), float("nan")
    held_out = shift_batch(8, h, w, max_shift, torch.Generator().manual_seed(99))
    for it in range(iters + 1):
        if it % 25 == 0 or it == iters:
            model.eval()
            with torch.no_grad():
                l, r, d, v = held_out
                epe = (model(l, r) - d).abs()[v].mean().item()
            log(f"{backbone} iter {it:4d}  held-out EPE {epe:.3f} px  ({time.time() - t0:.0f} s)")
        if it == iters:
            break
        model.train()
        l, r, d, v = shift_batch(4, h, w, max_shift, g)
        loss = sum(F.smooth_l1_loss(p[v], d[v]) for p in model(l, r, all_stages=True))
        opt.zero_grad()
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        opt.step()
        sched.step()
    return epe


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backbone", default="leastereo", choices=sorted(SIZES))
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clip", type=float, default=None, help="clip the gradient norm to this (the trainer's grad_clip)")
    p.add_argument("--warmup", type=int, default=0, help="linear learning-rate warm-up over this many steps")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), help="image size (default per backbone)")
    p.add_argument("--max-disp", type=int, help="network max_disp (default per backbone)")
    p.add_argument("--max-shift", type=int, help="largest true disparity (default per backbone)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = dict(SIZES[args.backbone])
    if args.size:
        cfg["size"] = tuple(args.size)
    if args.max_disp:
        cfg["max_disp"] = args.max_disp
    if args.max_shift:
        cfg["max_shift"] = args.max_shift
    print(f"{args.backbone}: {cfg}, lr {args.lr}, seed {args.seed}, clip {args.clip}, warmup {args.warmup}", flush=True)
    epe = train(args.backbone, args.iters, args.lr, args.seed, log=lambda s: print(s, flush=True), cfg=cfg,
                clip=args.clip, warmup=args.warmup)
    print(f"final EPE {epe:.3f} px: {'PASS' if epe < 1 else 'FAIL'} (< 1 px)")
    return 0 if epe < 1 else 1


if __name__ == "__main__":
    sys.exit(main())
