"""Weight averaging of fine-tuned copies of one network (a "model soup", Wortsman et al., ICML 2022).

Runs continued from the same weights stay in one basin of the loss, so the average of their
weights is itself a good network, and often a better one than each run: the runs' individual
drifts (towards one data family, one augmentation) partly cancel. The shipped stage-8 weights
are the uniform average of the stage-7 weights and two continuations of them
(docs/MODEL_CARD.md). Only checkpoints of one architecture can be averaged (the same backbone,
the same weight names and shapes); integer buffers are taken from the first.

    python -m cot_stereo_ros.models.soup OUT.pt IN.pt [IN.pt ...] [--weights 1 1 2] [--note TEXT]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from .checkpoint import CheckpointError, model_from_checkpoint_dict, read_checkpoint, save_checkpoint


def _weights(weights: Sequence[float] | None, n: int) -> list[float]:
    return [1.0] * n if weights is None else [float(x) for x in weights]


def averaged_state(states: Sequence[Mapping[str, torch.Tensor]], weights: Sequence[float] | None = None,
                   names: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
    """The weighted mean of ``states`` (state_dicts of one architecture); ``weights`` default to
    equal. Floating tensors are averaged, others (counters) copied from the first. ``names`` label
    the states in errors. CheckpointError where the states do not match."""
    if not states:
        raise CheckpointError("a soup needs at least one checkpoint")
    names = list(names) if names is not None else [f"checkpoint {i + 1}" for i in range(len(states))]
    w = _weights(weights, len(states))
    if len(w) != len(states):
        raise CheckpointError(f"{len(w)} weight(s) for {len(states)} checkpoint(s)")
    if any(not x >= 0 for x in w) or sum(w) <= 0:
        raise CheckpointError(f"soup weights must be >= 0 with a positive sum, got {w}")
    first = states[0]
    for name, state in zip(names[1:], states[1:]):
        if set(state) != set(first):
            odd = sorted(set(state) ^ set(first))
            raise CheckpointError(f"{name}: not the architecture of {names[0]} (weights {odd[:3]} differ)")
        for key, value in first.items():
            if state[key].shape != value.shape:
                raise CheckpointError(f"{name}: weight {key!r} has shape {tuple(state[key].shape)}, "
                                      f"{names[0]} has {tuple(value.shape)}")
    total = sum(w)
    out: dict[str, torch.Tensor] = {}
    for key, value in first.items():
        if value.is_floating_point():
            out[key] = sum(s[key].double() * (x / total) for s, x in zip(states, w)).to(value.dtype)
        else:
            out[key] = value.clone()
    return out


def soup_checkpoint(paths: Sequence[str | Path], out: str | Path, weights: Sequence[float] | None = None,
                    provenance: Mapping[str, Any] | None = None) -> Path:
    """Write the weight average of checkpoints ``paths`` to ``out`` (the first one's architecture
    and config); its provenance records the ingredients and weights."""
    data = [read_checkpoint(p) for p in paths]
    backbones = {d["backbone"] for d in data}
    if len(backbones) > 1:
        raise CheckpointError(f"cannot average backbones {sorted(backbones)}: {', '.join(map(str, paths))}")
    state = averaged_state([d["state_dict"] for d in data], weights, [str(p) for p in paths])
    model = model_from_checkpoint_dict({**data[0], "state_dict": state}, paths[0])
    prov = {"soup": [{"checkpoint": str(p), "weight": x} for p, x in zip(paths, _weights(weights, len(paths)))],
            **(provenance or {})}
    return save_checkpoint(out, model, prov)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cot_stereo_ros.models.soup",
                                description="Average the weights of checkpoints of one architecture.")
    p.add_argument("out", type=Path, help="the averaged checkpoint to write")
    p.add_argument("checkpoints", nargs="+", type=Path, help="checkpoints to average (one architecture)")
    p.add_argument("--weights", nargs="+", type=float, default=None, help="one weight per checkpoint (default: equal)")
    p.add_argument("--note", default=None, help="a line for the provenance (e.g. what the ingredients are)")
    args = p.parse_args(argv)
    try:
        out = soup_checkpoint(args.checkpoints, args.out, args.weights,
                              {"note": args.note} if args.note else None)
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}: the average of {len(args.checkpoints)} checkpoint(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
