"""CLI: train CoT-Stereo (or the single-network / supervised baselines) on synthetic scenes or a folder.

    python -m cot_stereo_ros.train --out runs/a [--config FILE] [--set key.sub=value ...] [--init CKPT]
    python -m cot_stereo_ros.train --resume runs/a [--set budget.time_s=600]
    torchrun --nproc_per_node=2 -m cot_stereo_ros.train --out runs/a ...      # DistributedDataParallel

Defaults: config/train.yaml (section ``dataset`` picks the data). The result is
``OUT/network_a.pt`` (models/checkpoint format), with ``state.pt``, ``metrics.csv`` and ``tb/``.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from .config import ConfigError, load_config, merge, parse_overrides


def build_datasets(ds_cfg: dict, proxy_cfg: dict | None = None):
    """(train, val) datasets from the ``dataset`` config section (``proxy_cfg``: the ``proxy`` section,
    for ``dataset.proxy_sources``)."""
    from torch.utils.data import ConcatDataset, Subset

    source = str(ds_cfg["source"])
    if source == "synthetic":
        from .datasets.torch_datasets import SyntheticStereoDataset

        kw = dict(cfg=ds_cfg.get("synthetic") or {}, domain=ds_cfg.get("domain"))
        parts = [SyntheticStereoDataset(int(ds_cfg["pairs"]), seed=int(ds_cfg["seed"]), **kw)]
        val = SyntheticStereoDataset(int(ds_cfg["val_pairs"]), seed=int(
            ds_cfg["seed"]) + 1, **kw) if ds_cfg["val_pairs"] else None
    else:
        from .datasets.torch_datasets import FolderStereoDataset

        folders = [str(f) for f in ds_cfg["source"]] if isinstance(ds_cfg["source"], (list, tuple)) else [source]
        for folder in folders:
            if not Path(folder).is_dir():
                raise ConfigError(f"dataset.source {folder!r} is neither 'synthetic' nor a dataset folder")
        parts = [FolderStereoDataset(f, ds_cfg.get("layout")) for f in folders]
        last = parts[-1]  # validation: the last N pairs of the last folder
        k = min(int(ds_cfg["val_pairs"] or 0), len(last) - 1)
        val = Subset(last, range(len(last) - k, len(last))) if k > 0 else None
        if val is not None:
            parts[-1] = Subset(last, range(len(last) - k))
    parts += proxy_parts(ds_cfg, proxy_cfg)
    return (parts[0] if len(parts) == 1 else ConcatDataset(parts)), val


def proxy_parts(ds_cfg: dict, proxy_cfg: dict | None) -> list:
    """``dataset.proxy_sources``: folders of real pairs (images only: a folder's own ground truth is
    never read) whose confident SGBM matches are the targets, each ``dataset.proxy_repeat`` times."""
    sources = ds_cfg.get("proxy_sources") or []
    if not sources:
        return []
    from .datasets.torch_datasets import FolderImageDataset
    from .proxy import ProxyLabelDataset

    for folder in sources:
        if not Path(folder).is_dir():
            raise ConfigError(f"dataset.proxy_sources: {folder!r} is not a folder")
    repeat = int(ds_cfg.get("proxy_repeat") or 1)
    return [ProxyLabelDataset(FolderImageDataset(str(f)), proxy_cfg, as_truth=True) for f in sources] * repeat


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cot_stereo_ros.train", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n", 1)[1])
    ap.add_argument("--config", help="YAML file overriding config/train.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override one setting, e.g. --set schedule.steps=2000 (repeatable)")
    ap.add_argument("--out", help="output folder (network_a.pt, state.pt, metrics.csv, tb/)")
    ap.add_argument("--resume", metavar="DIR", help="continue the run saved in DIR exactly")
    ap.add_argument("--init", help="checkpoint to start both networks from (B gets small noise)")
    args = ap.parse_args(argv)
    if not args.out and not args.resume:
        ap.error("give --out DIR (new run) or --resume DIR")
    from .training.trainer import TrainError, load_state, train

    try:
        if args.resume:
            out = Path(args.resume)
            saved = load_state(out / "state.pt")["config"]
            cfg = merge(saved, parse_overrides(args.overrides))  # the saved run, plus budget/log changes
        else:
            out = Path(args.out)
            cfg = load_config("train.yaml", args.config, args.overrides)
        train_set, val_set = build_datasets(cfg["dataset"], cfg.get("proxy"))
        result = train(cfg, train_set, val_set, init=args.init, out_dir=out, resume=bool(args.resume))
    except (ConfigError, TrainError, ValueError) as exc:
        print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        state = "interrupted, state saved" if result.interrupted else "done"
        val = "" if not result.validation else " " + " ".join(f"{k}={v:.3f}" for k, v in result.validation.items())
        logging.getLogger(__name__).info(f"{state}: step {result.step}/{result.total_steps}{val}; "
                                         f"network A: {result.checkpoint}")
    return 130 if result.interrupted else 0


if __name__ == "__main__":
    from .cli_common import run_cli

    sys.exit(run_cli(main))
