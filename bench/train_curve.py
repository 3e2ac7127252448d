"""Held-out EPE / D1 along one short training run (the probe behind README "Training" choices).

    .venv/bin/python bench/train_curve.py [STEPS (40)] [key.sub=value overrides ...]
    .venv/bin/python bench/train_curve.py 100 coteach.augmentation=false
    .venv/bin/python bench/train_curve.py 100 "augment.scale=[1.0, 1.25]"

Trains with config/train.yaml plus the overrides given (fast backbone, max_disp 48, batch 4,
64x160 crops) on the 64 training scenes that bench/ablation.py renders (render_scale 0.25, seed 0)
and validates network A on its 16 held-out scenes (seed 1) four times along the run; prints the
loss terms every 20 steps and the mean predicted disparity of three held-out scenes at the end.
The scenes are rendered into /tmp/cot_ablation on first use (shared with bench/ablation.py).
"""
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import TensorPairs  # noqa: E402

from cot_stereo_ros.config import load_config  # noqa: E402
from cot_stereo_ros.training.trainer import train  # noqa: E402

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 40
extra = sys.argv[2:]
TRAIN, VAL = Path("/tmp/cot_ablation/train_s0.25_64.pt"), Path("/tmp/cot_ablation/val_s0.25_16.pt")
if not (TRAIN.is_file() and VAL.is_file()):  # the same scenes bench/ablation.py renders
    from ablation import render  # noqa: E402

    TRAIN.parent.mkdir(parents=True, exist_ok=True)
    render(TRAIN, 64, 0, 0.25, None)
    render(VAL, 16, 1, 0.25, None)
tr, va = TensorPairs(str(TRAIN)), TensorPairs(str(VAL))
base = ["model.options={max_disp: 48}", "data.batch_size=4", "data.crop=[64, 160]", "data.workers=0", f"schedule.steps={steps}",
        "log.every=20", "log.progress=false", "log.tensorboard=false", "log.val_at_start=true", f"log.val_every={steps // 4}"]
cfg = load_config("train.yaml", overrides=base + extra)
t = time.time()
r = train(cfg, tr, va, out_dir=os.environ.get("PROBE_OUT", "/tmp/probe_run"))
print("time", round(time.time() - t))
for h in r.history:
    if "val_epe" in h:
        print("VAL", h["step"], round(h["val_epe"], 3), round(h["val_d1"], 2))
    else:
        print(h["step"], " ".join(f"{k}={h[k]:.3g}" for k in ("R", "ph_A", "sm_A", "da_A", "occ_A", "lr") if k in h))
m = r.networks[0].eval()
for i in range(3):
    s = va[i]
    with torch.no_grad():
        d = m(s["left"][None], s["right"][None])[0, 0]
    gt = s["disp"][0]
    print("gt", round(float(gt.mean()), 2), round(float(gt.max()), 2), "pred", round(
        float(d.min()), 2), round(float(d.mean()), 2), round(float(d.max()), 2))
