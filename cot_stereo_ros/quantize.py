"""INT8 inference on the CPU: ONNX Runtime static quantisation of the exported network.

``python -m cot_stereo_ros.quantize --size H W [--checkpoint PT] [--calibration FOLDER ...] --out
model_int8.onnx`` exports the checkpoint for one input size (:func:`cot_stereo_ros.onnx_export.export_onnx`)
and quantises it: QDQ format, int8 weights per output channel, uint8 activations calibrated on
a few hundred pairs (rectified pairs of ``--calibration`` folders, images only, and synthetic
scenes rendered at that size, each also as a real camera would deliver it), each activation's
range cut to its 0.01-99.99 percentiles of the calibration set (min/max gave twice the error against float32 on the real set:
docs/EXPERIMENTS.md, "INT8"). Only the **convolutions** are quantised, and not all of them: the
first (it sees the raw image, with the normalisation folded into its weights) and the heads
whose outputs are disparities, offsets or upsampling weights (``FLOAT_HEADS``) stay float32, as
does everything else (the cost volume's correlation, soft-argmin, the disparity upsampling).
On CPUs without VNNI (AVX2 only) the weights use 7 bits (``reduce_range``), as ONNX Runtime
advises: its AVX2 u8s8 kernel can saturate with full-range weights.

The engine serves the result with ``backend="onnxruntime", precision="int8"``: given as
``onnx_path`` (or as the checkpoint), or built on first use per input size from synthetic
calibration scenes and kept in a cache folder (``$COT_STEREO_CACHE/onnx`` or
``~/.cache/cot_stereo_ros/onnx``), keyed by the checkpoint's content, the size and the recipe (``RECIPE``).
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from cot_stereo_ros.cli_common import run_cli

CALIBRATION_SYNTHETIC = 32  # synthetic scenes in a default calibration set (each also through a camera: 64 pairs)
QUANTISED_OPS = ("Conv",)
CALIBRATION_PERCENTILE = 99.99  # activation ranges: this percentile of the calibration set (and 100 minus it)
FLOAT_HEADS = ("ctx_out", "vctx_out", "ref_out", "up_mask")  # the fast backbone's output convolutions
RECIPE = 4  # the quantisation recipe above; part of the cache key, so that graphs of an older recipe are rebuilt


class QuantizeError(ValueError):
    """A quantisation that cannot run (bad size, no calibration pairs, not an exportable model)."""


def has_vnni(flags: Iterable[str] | None = None) -> bool:
    """AVX512-VNNI or AVX-VNNI: ONNX Runtime's int8 kernels can use full-range weights."""
    from cot_stereo_ros.profiles import cpu_flags

    f = cpu_flags() if flags is None else set(flags)
    return bool(f & {"avx512_vnni", "avx_vnni", "amx_int8"})


def synthetic_pairs(height: int, width: int, n: int = CALIBRATION_SYNTHETIC, seed: int = 900_000,
                    camera: bool = True) -> Iterator[tuple]:
    """``n`` street and objects scenes rendered at ``height`` x ``width`` (deterministic), each
    followed by a copy as a real camera would deliver it (``training.camera``: grey, noise,
    exposure, blur, JPEG; the shipped ``camera`` settings) unless ``camera`` is false: real images
    reach activations that clean renders do not (docs/EXPERIMENTS.md, "the int8 recipe")."""
    import torch

    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.training.camera import CameraConfig, camera_copy

    realism = CameraConfig.from_dict({"enabled": True})
    generator = torch.Generator().manual_seed(seed)
    for i in range(n):
        cfg = {"rig": {"width": int(width), "height": int(height)}}
        if i % 2:
            cfg["family"] = "objects"
        s = render_pair(seed + i, cfg)
        yield s.left, s.right
        if camera:
            yield camera_copy(realism, s.left, s.right, generator)


def folder_pairs(folders: Sequence[str | Path], height: int, width: int, limit: int | None = None) -> Iterator[tuple]:
    """The images of folders of rectified pairs, resized to ``height`` x ``width`` (never their truth)."""
    import cv2

    from cot_stereo_ros.datasets.folder_pairs import FolderPairs

    pairs = FolderPairs([Path(f) for f in folders])
    for i in range(len(pairs) if limit is None else min(limit, len(pairs))):
        left, right = pairs.load(i)
        if left.shape[:2] != (height, width):
            left, right = (cv2.resize(x, (width, height), interpolation=cv2.INTER_AREA) for x in (left, right))
        yield left, right


class _Reader:
    """ONNX Runtime's CalibrationDataReader over (left, right) uint8 pairs, padded as the engine pads.

    Served one pair per ``set_range`` window: the percentile calibration keeps every activation of
    a window in memory, so one pair at a time bounds it (the histograms are merged between windows)."""

    def __init__(self, pairs: Sequence[tuple], hp: int, wp: int) -> None:
        self._pairs = pairs
        self.hp, self.wp = hp, wp
        self._next, self._end = 0, len(pairs)
        self.count = 0

    def __len__(self) -> int:
        return len(self._pairs)

    def set_range(self, start_index: int, end_index: int) -> None:
        self._next, self._end = start_index, min(end_index, len(self._pairs))

    def _tensor(self, img: np.ndarray) -> np.ndarray:
        x = img.astype(np.float32).transpose(2, 0, 1)[None] / 255.0
        h, w = x.shape[-2:]
        return np.pad(x, ((0, 0), (0, 0), (0, self.hp - h), (0, self.wp - w)), mode="edge")

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._next >= self._end:
            return None
        left, right = self._pairs[self._next]
        self._next += 1
        if left.shape[0] > self.hp or left.shape[1] > self.wp:
            raise QuantizeError(f"calibration pair of {left.shape[1]}x{left.shape[0]} exceeds the export size "
                                f"{self.wp}x{self.hp}")
        self.count += 1
        return {"left": self._tensor(left), "right": self._tensor(right)}

    def rewind(self) -> None:
        self._next, self._end = 0, len(self._pairs)


def quantize_model(checkpoint: Any, out: str | Path, height: int, width: int, pairs: Iterable[tuple],
                   vnni: bool | None = None) -> Path:
    """Export ``checkpoint`` (path, model or None = shipped) for ``height`` x ``width`` and write its
    int8 QDQ graph to ``out`` (atomically), calibrated on ``pairs``."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from cot_stereo_ros.onnx_export import export_onnx
    from cot_stereo_ros.fileio import atomic_write

    if height <= 0 or width <= 0:
        raise QuantizeError(f"size must be positive, got {height}x{width}")
    pairs = list(pairs)
    if not pairs:
        raise QuantizeError("no calibration pairs: give --calibration folders or leave the synthetic scenes on")
    vnni = has_vnni() if vnni is None else vnni
    with tempfile.TemporaryDirectory(prefix="cot_stereo_quant_") as tmp:
        fp32 = export_onnx(checkpoint, Path(tmp) / "fp32.onnx", height, width)
        meta = {p.key: p.value for p in onnx.load(str(fp32)).metadata_props}
        hp, wp = int(meta["height"]), int(meta["width"])
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(fp32), str(prepared), skip_symbolic_shape=True)
        reader = _Reader(pairs, hp, wp)
        keep = float_convs(onnx.load(str(prepared)))
        q = Path(tmp) / "int8.onnx"
        with contextlib.redirect_stdout(io.StringIO()):  # the calibrator prints a line per window
            quantize_static(str(prepared), str(q), reader, quant_format=QuantFormat.QDQ, per_channel=True,
                            reduce_range=not vnni, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=list(QUANTISED_OPS), nodes_to_exclude=keep,
                            calibrate_method=CalibrationMethod.Percentile,
                            extra_options={"CalibPercentile": CALIBRATION_PERCENTILE,
                                           "CalibStridedMinMax": 1})  # (ONNX Runtime windows any calibrator so)
        proto = onnx.load(str(q))
        del proto.metadata_props[:]
        for k, v in {**meta, "precision": "int8", "calibration_pairs": str(reader.count),
                     "reduce_range": str(not vnni), "recipe": str(RECIPE),
                     "float_convs": ",".join(keep)}.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = k, v
        with atomic_write(Path(out)) as f:
            f.write(proto.SerializeToString())
    return Path(out)


def float_convs(graph_model: Any) -> list[str]:
    """Names of the convolutions that stay float32: the first layer (no convolution upstream of it:
    it sees the raw image, with the input normalisation folded into its weights) and the
    ``FLOAT_HEADS``, named by their weights."""
    g = graph_model.graph
    producer = {o: n for n in g.node for o in n.output}

    def after_a_conv(tensor: str) -> bool:
        todo, seen = [tensor], set()
        while todo:
            node = producer.get(todo.pop())
            if node is None or id(node) in seen:
                continue
            if node.op_type == "Conv":
                return True
            seen.add(id(node))
            todo.extend(node.input)
        return False

    return [n.name for n in g.node if n.op_type == "Conv"
            and (n.input[1].split(".")[0] in FLOAT_HEADS or not after_a_conv(n.input[0]))]


def cache_dir() -> Path:
    base = os.environ.get("COT_STEREO_CACHE")
    return Path(base) / "onnx" if base else Path.home() / ".cache" / "cot_stereo_ros" / "onnx"


def cached_model(checkpoint_path: Path, height: int, width: int, vnni: bool | None = None) -> Path:
    """The cached int8 graph of a checkpoint for this padded size, built (synthetic calibration) if missing."""
    vnni = has_vnni() if vnni is None else vnni
    digest = hashlib.sha256(Path(checkpoint_path).read_bytes()).hexdigest()[:16]
    path = cache_dir() / f"{digest}_{height}x{width}_int8r{RECIPE}{'' if vnni else '_rr'}.onnx"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        quantize_model(checkpoint_path, path, height, width, synthetic_pairs(height, width), vnni)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cot_stereo_ros.quantize",
                                description="Build the int8 ONNX graph of a checkpoint for one input size (serve it "
                                            "with backend onnxruntime, precision int8, onnx_path FILE).")
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), required=True, help="input image size")
    p.add_argument("--checkpoint", default=None, help="checkpoint (.pt); default: the shipped weights")
    p.add_argument("--calibration", nargs="*", default=[], metavar="FOLDER",
                   help="folders of rectified pairs (left/ + right/, or a layout evaluate reads) for calibration")
    p.add_argument("--max-pairs", type=int, default=300, help="at most this many pairs from the folders")
    p.add_argument("--synthetic", type=int, default=CALIBRATION_SYNTHETIC,
                   help="synthetic scenes rendered at the size, each also with camera realism, added to the calibration "
                        f"set (default {CALIBRATION_SYNTHETIC})")
    p.add_argument("--out", required=True, help="output .onnx file")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    import itertools

    args = build_parser().parse_args(argv)
    h, w = args.size
    pairs = itertools.chain(folder_pairs(args.calibration, h, w, args.max_pairs) if args.calibration else (),
                            synthetic_pairs(h, w, args.synthetic))
    out = quantize_model(args.checkpoint, args.out, h, w, pairs)
    logging.getLogger(__name__).info(f"wrote {out} (int8 convolutions, {'full-range' if has_vnni() else '7-bit'} weights)")
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    return run_cli(main, argv)


if __name__ == "__main__":
    sys.exit(cli())
