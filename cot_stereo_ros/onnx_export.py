"""The ONNX export of a network for one input size (the engine's onnxruntime backend and the int8
quantiser both start from it).

:func:`export_onnx` writes a graph for one padded input size (H, W rounded up to the model's
``size_divisor``) with a dynamic batch axis, and stores the backbone name, build config and sizes
as metadata.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import torch

from .models import StereoModel, default_checkpoint_path, load_checkpoint

ONNX_OPSET = 17


def model_and_meta(checkpoint_or_model: str | os.PathLike | StereoModel | None) -> tuple[StereoModel, dict]:
    """(model, checkpoint metadata with its ``path``) of a checkpoint path, a model, or None = the shipped weights."""
    if isinstance(checkpoint_or_model, StereoModel):
        m = checkpoint_or_model
        return m, {"backbone": m.name, "config": dict(m.config), "provenance": {}}
    path = default_checkpoint_path() if checkpoint_or_model is None else Path(checkpoint_or_model)
    model, meta = load_checkpoint(path)
    meta["path"] = str(path)
    return model, meta


def export_onnx(checkpoint_or_model: str | os.PathLike | StereoModel, path: str | os.PathLike,
                height: int, width: int, opset: int = ONNX_OPSET) -> Path:
    """Export a checkpoint (or model) to ONNX for inputs of ``height`` x ``width``.

    The graph's inputs ``left``, ``right`` are Bx3xHpxWp float32 RGB in [0, 1] with (Hp, Wp) =
    (height, width) rounded up to the model's ``size_divisor`` and a dynamic batch B; output
    ``disparity`` Bx1xHpxWp. The backbone name, build config and sizes are stored as metadata.
    """
    import onnx

    from .fileio import atomic_write

    model, meta = model_and_meta(checkpoint_or_model)
    if height <= 0 or width <= 0:
        raise ValueError(f"export size must be positive, got {height}x{width}")
    hp, wp = model.padded_size(int(height), int(width))
    was_training = model.training
    model = model.eval().cpu()
    dummy = (torch.rand(1, 3, hp, wp), torch.rand(1, 3, hp, wp))
    path = Path(path)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "model.onnx"
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer warnings about shape checks turned into constants
            torch.onnx.export(model, dummy, str(raw), input_names=["left", "right"], output_names=["disparity"],
                              dynamic_axes={"left": {0: "batch"}, "right": {0: "batch"}, "disparity": {0: "batch"}},
                              opset_version=opset, dynamo=False, do_constant_folding=True)
        proto = onnx.load(str(raw))
        info = {"backbone": model.name, "config": json.dumps(model.config), "max_disp": str(model.max_disp),
                "size_divisor": str(model.size_divisor), "height": str(hp), "width": str(wp),
                "input": "RGB float32 in [0, 1], Bx3xHxW", "provenance": json.dumps(meta.get("provenance", {}),
                                                                                    default=str)}
        for k, v in info.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = k, v
        with atomic_write(path) as f:
            f.write(proto.SerializeToString())
    model.train(was_training)
    return path
