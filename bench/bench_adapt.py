"""The real adaptation protocol: train_from_bag on real images (no ground truth), then scored with truth.

Cases (``--cases``):

- ``driving``: adapt on the real drive (``DATA/kitti_raw_0001_drive``, a ROS 2 bag), score
  ``real_dev/kitti2012`` (the same rig, other scenes and day: what a user's adaptation must
  deliver) and the other real groups (what it costs elsewhere);
- ``tta-<group>``: test-time adaptation: adapt on a real set's images (``kitti2012``, ``eth3d``,
  ``middlebury2014Q``), score the same scenes;
- ``gen-<group>``: generalisation: adapt on half the scenes of a set (``eth3d``,
  ``middlebury2014Q``: the split below), score the other half;
- ``table1-<row>``: the driving case with the paper's own recipe (co-teaching, L_ph + L_sm + L_da,
  range-map occlusion, no proxy labels, no prior) and one row (a)-(g) of its Table 1.

Each case runs the real CLI (``python -m cot_stereo_ros.train_from_bag``, its defaults unless
``--set``/``--tfb`` say otherwise), then ``bench_real`` scores the starting and the adapted network
(node defaults and network alone) beside SGBM in the same run. The report's own drive figures
(held-out photometric error, fraction failing the left-right check) are printed for the driving
case. Ground truth is only ever read by the scoring.

Usage:
    .venv/bin/python bench/bench_adapt.py ../shared/data --cases driving,tta-eth3d [--out runs/adapt_protocol]
        [--time-budget 900] [--tfb "--set train.coteach.proxy=1.0 ..."]
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_real  # noqa: E402

from cot_stereo_ros.evaluate import json_safe  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SPLITS = {  # generalisation: adapt on the first list, score the second (scene folders)
    "eth3d": (["electro_1l", "electro_1s", "electro_2l", "electro_2s", "forest_1s", "terrace_1s", "terrains_1l",
               "terrains_1s"], ["electro_3l", "electro_3s", "forest_2s", "terrace_2s", "terrains_2l", "terrains_2s"]),
    "middlebury2014Q": (["Adirondack", "ArtL", "Jadeplant", "Pipes"], ["Recycle", "Shelves", "Vintage"]),
}
SCORE = ("kitti2012", "eth3d", "middlebury2014Q", "motorcycle")
PAPER = ("--set train.coteach.mode=coteach --set train.coteach.smoothness=true --set train.coteach.augmentation=true "
         "--set train.coteach.l3=0 --set train.coteach.proxy=0 --set train.coteach.occlusion=range")
TABLE1 = {  # the paper's Table 1 rows on the real drive, from its full recipe (PAPER): Swap, DT, L_ph, L_sm, L_da
    "a": "--set train.coteach.swap=false --set train.coteach.dynamic_threshold=false",
    "b": "--set train.coteach.dynamic_threshold=false",
    "c": "--set train.coteach.swap=false",
    "d": "--set train.coteach.smoothness=false --set train.coteach.augmentation=false",
    "e": "--set train.coteach.augmentation=false",
    "f": "--set train.coteach.smoothness=false",
    "g": "",
}


def subset(root: Path, scenes: list[str], where: Path) -> Path:
    """A folder of symlinks to some scene folders of a Middlebury-layout set."""
    where.mkdir(parents=True, exist_ok=True)
    for s in scenes:
        (where / s).symlink_to((root / s).resolve())
    return where


def adapt(inputs: list[Path], out: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "cot_stereo_ros.train_from_bag", *map(str, inputs), "--out", str(out),
           "--no-progress", "--time-budget", str(args.time_budget), "--restart", *shlex.split(args.tfb)]
    print("$", " ".join(cmd), file=sys.stderr, flush=True)
    log = out.with_suffix(".log")
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        rc = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env=dict(os.environ)).returncode
    if rc != 0:
        print(f"train_from_bag failed ({rc}); see {log}", file=sys.stderr)
        return None
    return json.loads((out / "report.json").read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, help="the shared data folder (real_dev/, kitti_raw_0001_drive/)")
    p.add_argument("--cases", default="driving,tta-eth3d,tta-middlebury2014Q,tta-kitti2012,gen-eth3d")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "adapt_protocol")
    p.add_argument("--time-budget", type=float, default=900.0)
    p.add_argument("--tfb", default="", help="extra train_from_bag arguments (one string)")
    p.add_argument("--init", default="shipped", help="starting checkpoint to score against (default: shipped)")
    args = p.parse_args(argv)
    real = args.data / "real_dev"
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        motorcycle = bench_real.group_folder(args.data, "motorcycle", scratch)
        for case in [c for c in args.cases.split(",") if c]:
            out = args.out / case
            if case.startswith("table1-"):  # the driving case with one row of the paper's Table 1
                row = case.split("-", 1)[1]
                args_row = argparse.Namespace(**{**vars(args), "tfb": f"{PAPER} {TABLE1[row]} {args.tfb}"})
                report = adapt([args.data / "kitti_raw_0001_drive"], out, args_row)
                score = {"kitti2012": real / "kitti2012"}
            elif case == "driving":
                report = adapt([args.data / "kitti_raw_0001_drive"], out, args)
                score = {g: (motorcycle if g == "motorcycle" else real / g) for g in SCORE}
            elif case.startswith("tta-"):
                g = case[4:]
                report = adapt([real / g], out, args)
                score = {g: real / g}
            elif case.startswith("gen-"):
                g = case[4:]
                train, test = SPLITS[g]
                report = adapt([subset(real / g, train, scratch / case / "train")], out, args)
                score = {f"{g} (other scenes)": subset(real / g, test, scratch / case / "test")}
            else:
                raise SystemExit(f"unknown case {case!r}")
            if report is None:  # recorded as failed, the other cases still run
                continue
            ckpts = {"start": None if args.init == "shipped" else args.init,
                     "adapted": report["check"]["adapted_weights"]}  # the judged network, even where the start was kept
            res = bench_real.run_folders(score, ["node", "network", "sgbm"], ckpts,
                                         log=lambda s: print(s, file=sys.stderr))
            (out / "real.json").write_text(json.dumps(json_safe(res), indent=1))
            b, a = report.get("before") or {}, report.get("after") or {}
            for g, r in res["groups"].items():
                rows.append((case, g, r, report, b, a))
    print("| case | scored on | start D1 (node) | adapted D1 (node) | change | SGBM D1 | adapted / SGBM | "
          "start EPE | adapted EPE | SGBM EPE | network alone: start -> adapted D1 | steps, time | held-out drive "
          "photometric / LR failures |")
    print("|" + "---|" * 13)
    for case, g, r, rep, b, a in rows:
        s0, s1, sg = r["start:node"], r["adapted:node"], r["sgbm"]
        drive = (f"{b.get('photometric_l1_in_view', float('nan')):.2f} -> "
                 f"{a.get('photometric_l1_in_view') or float('nan'):.2f} / "
                 f"{b.get('lr_failure_fraction', float('nan')):.3f} -> {a.get('lr_failure_fraction', float('nan')):.3f}"
                 if b and a else "-")
        print(f"| {case} | {g} | {s0['d1_all']:.2f} | {s1['d1_all']:.2f} | {100 * (s1['d1_all'] / s0['d1_all'] - 1):+.0f} % | "
              f"{sg['d1_all']:.2f} | {s1['d1_all'] / sg['d1_all']:.2f}x | {s0['epe_all']:.2f} | {s1['epe_all']:.2f} | "
              f"{sg['epe_all']:.2f} | {r['start:network']['d1_all']:.2f} -> {r['adapted:network']['d1_all']:.2f} | "
              f"{rep['steps']}, {rep['time_s']['train']:.0f} s | {drive} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
