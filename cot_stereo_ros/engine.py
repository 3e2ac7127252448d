"""StereoEngine: the one way to infer (node, bag inference, evaluation, demo all call it).

numpy in (HxWx3 or NxHxWx3 uint8 RGB, left and right), numpy out (float32 disparity and
occlusion at input resolution). Steps: validate, to [0, 1] float, optionally resize by ``scale``,
run the network (PyTorch on CPU or CUDA, with fp16/bf16 autocast by ``precision``, or ONNX Runtime), the right-view
pass batched with the left one when occlusion is wanted, resize back (disparity values times the
width ratio), occlusion from :mod:`cot_stereo_ros.occlusion`. With ``fill_inconsistent`` the
pixels that fail the left-right consistency check (mismatches and occlusions) take the smaller of
their valid row neighbours (``metrics.kitti_fill``: background is extended into occluded bands),
and those that pass it average the two views' estimates (``lr_blend``, ``occlusion.fuse_left_right``).

ONNX: :func:`export_onnx` (``onnx_export.py``) writes a graph for one padded input size (H, W rounded up to the
model's ``size_divisor``) with a dynamic batch axis; the engine pads the input (edge replicate,
bottom/right, exactly as the PyTorch model pads) to that size and crops the output. Without an
explicit ``onnx_path`` the engine exports on first use for each new size into a private temp
folder (a few seconds, once per size).
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import tempfile
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Mapping

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .choices import BACKENDS, FILL_ORDERS, MAX_SCALE, OCCLUSION, PRECISIONS
from .metrics import kitti_fill
from .models import StereoModel
from .occlusion import estimate_occlusion, fuse_left_right, split_two_view, two_view_batch
from .planes import PlaneConfig, complete_planes, segments
from .onnx_export import ONNX_OPSET, export_onnx, model_and_meta  # noqa: F401  (export_onnx: public API here too)

LR_BLEND = 0.5  # weight of the right view's estimate where the views agree (chosen on validation, docs/EXPERIMENTS.md)


@dataclasses.dataclass
class StereoOutput:
    """``disparity``: float32 HxW (NxHxW for a batch), pixels of the left view at input resolution;
    ``occlusion``: same shape in [0, 1] (1 = occluded), or None when disabled."""

    disparity: np.ndarray
    occlusion: np.ndarray | None = None


def _validate(left: Any, right: Any) -> tuple[np.ndarray, np.ndarray, bool]:
    """Check the pair before torch sees it; returns NxHxWx3 arrays and whether input was batched."""
    for tag, img in (("left", left), ("right", right)):
        if not isinstance(img, np.ndarray):
            raise ValueError(f"{tag} image must be a numpy array, got {type(img).__name__}")
        if img.dtype != np.uint8:
            raise ValueError(f"{tag} image must be uint8 RGB, got dtype {img.dtype}")
        if img.ndim not in (3, 4):
            raise ValueError(f"{tag} image must be HxWx3 (or NxHxWx3), got shape {img.shape}")
        if img.shape[-1] != 3:
            raise ValueError(f"{tag} image must have 3 channels (RGB), got shape {img.shape}")
        if img.size == 0:
            raise ValueError(f"{tag} image is empty: shape {img.shape}")
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in size: {left.shape} vs {right.shape}")
    batched = left.ndim == 4
    return (left if batched else left[None]), (right if batched else right[None]), batched


def _resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r} (use cpu, cuda, cuda:N or auto)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available (this torch: "
                         f"{torch.__version__}); use device='cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {device!r} (use cpu, cuda, cuda:N or auto)")
    return dev


_AUTOCAST = {"bf16": torch.bfloat16, "fp16": torch.float16}


def _resolve_precision(precision: str, backend: str, device: torch.device) -> str:
    """What ``precision`` means on ``device`` ("fp32", "bf16" or "fp16"), or ValueError."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r} (known: {', '.join(PRECISIONS)})")
    if precision == "auto":
        return "fp16" if device.type == "cuda" else "fp32"
    if precision == "int8":
        if backend != "onnxruntime":
            raise ValueError("precision int8 needs backend='onnxruntime' (ONNX Runtime's quantised kernels)")
        return precision
    if precision != "fp32" and backend != "torch":
        raise ValueError(f"precision {precision} needs backend='torch' (the ONNX graph is float32; int8 is quantised)")
    if precision == "fp16" and device.type != "cuda":
        raise ValueError("precision fp16 needs a CUDA device; on the CPU use bf16")
    if precision == "bf16" and device.type == "cpu" and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        raise ValueError("precision bf16: this CPU has no bfloat16 support (AVX512-BF16/AMX); use fp32")
    return precision


class _OnnxRunner:
    """ONNX Runtime sessions, one per padded input size (exported on demand or given)."""

    def __init__(self, model: StereoModel | None, onnx_path: str | os.PathLike | None, threads: int | None,
                 int8_from: Path | None = None) -> None:
        import onnxruntime as ort

        self._ort, self._model, self._threads = ort, model, threads
        self._int8_from = int8_from  # int8: graphs are quantised from this checkpoint (cached per size)
        self._sessions: dict[tuple[int, int], Any] = {}
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._fixed: tuple[int, int] | None = None
        self.meta: dict[str, str] = {}
        if onnx_path is not None:
            sess = self._open(Path(onnx_path))
            shape = sess.get_inputs()[0].shape
            if not (isinstance(shape[2], int) and isinstance(shape[3], int)):
                raise ValueError(f"{onnx_path}: ONNX input must have a fixed height and width, got {shape}")
            self._fixed = (shape[2], shape[3])
            self._sessions[self._fixed] = sess
            self.meta = dict(sess.get_modelmeta().custom_metadata_map)

    def _open(self, path: Path) -> Any:
        opts = self._ort.SessionOptions()
        opts.graph_optimization_level = self._ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if self._threads:
            opts.intra_op_num_threads = int(self._threads)
            opts.inter_op_num_threads = 1
        if os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE":  # same choice as torch's OpenMP:
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # no busy-wait
        try:
            return self._ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ValueError(f"{path}: cannot load ONNX model: {str(exc).splitlines()[0][:200]}") from None

    def session_for(self, hp: int, wp: int) -> tuple[Any, tuple[int, int]]:
        if self._fixed is not None:
            fh, fw = self._fixed
            if hp > fh or wp > fw:
                raise ValueError(f"image needs {hp}x{wp} (padded) but the ONNX model was exported for {fh}x{fw}")
            return self._sessions[self._fixed], self._fixed
        if (hp, wp) not in self._sessions:
            if self._tmp is None:
                self._tmp = tempfile.TemporaryDirectory(prefix="cot_stereo_onnx_")
            if self._int8_from is not None:
                from .quantize import cached_model

                path = cached_model(self._int8_from, hp, wp)
            else:
                path = Path(self._tmp.name) / f"model_{hp}x{wp}.onnx"
                export_onnx(self._model, path, hp, wp)
            self._sessions[(hp, wp)] = self._open(path)
        return self._sessions[(hp, wp)], (hp, wp)

    def __call__(self, left: torch.Tensor, right: torch.Tensor, divisor: int) -> torch.Tensor:
        b, _, h, w = left.shape
        hp, wp = -(-h // divisor) * divisor, -(-w // divisor) * divisor
        sess, (eh, ew) = self.session_for(hp, wp)
        pad = (0, ew - w, 0, eh - h)
        feeds = {"left": F.pad(left, pad, mode="replicate").numpy() if any(pad) else left.numpy(),
                 "right": F.pad(right, pad, mode="replicate").numpy() if any(pad) else right.numpy()}
        out = sess.run(["disparity"], feeds)[0]
        return torch.from_numpy(out[:, :, :h, :w].copy())


def image_tensor(batch: np.ndarray) -> torch.Tensor:
    """NxHxWx3 uint8 -> Nx3xHxW float in [0, 1]. Read-only arrays (decoded straight from a message
    buffer) are copied as uint8 first: torch warns about sharing memory it cannot write."""
    a = np.ascontiguousarray(batch)
    t = torch.from_numpy(a) if a.flags.writeable else torch.tensor(a)
    return t.permute(0, 3, 1, 2).float().div_(255.0)


class StereoEngine:
    """Rectified stereo pair (uint8 RGB numpy) -> :class:`StereoOutput`.

    ``checkpoint``: a checkpoint path, a :class:`StereoModel`, None for the shipped default
    weights, or (backend onnxruntime) a ``.onnx`` file written by :func:`export_onnx`. A model
    object is used as is: the engine moves it to ``device`` and puts it in eval mode.
    ``backend``: "torch" | "onnxruntime" (``onnx_path`` optional, see module doc).
    ``device``: "cpu" | "cuda" | "cuda:N" | "auto" (torch backend).
    ``precision`` (torch backend): "auto" (fp16 autocast on CUDA, float32 on the CPU), "fp32",
    "bf16" (autocast: convolutions in bfloat16; on CPUs with native bf16 (AVX512-BF16/AMX)
    1.1-1.3x faster at the same accuracy, docs/EXPERIMENTS.md) or "fp16" (CUDA only). The disparity
    arithmetic (soft-argmin, warps, upsampling) stays float32 in every mode.
    ``threads``: CPU threads (torch: ``torch.set_num_threads``, process-wide; ORT: intra-op).
    On a shared, overloaded CPU set ``OMP_WAIT_POLICY=PASSIVE`` before starting Python: idle
    worker threads then sleep instead of spinning (measured 5-10x faster there; see
    docs/EXPERIMENTS.md), for torch's OpenMP and, by this engine, for ONNX Runtime too.
    ``scale`` in (0, 2]: run on images resized by ``scale`` (disparity values are multiplied by the
    width ratio and the maps resized back). Above 1 the views are upsampled (bicubic) and the
    network matches over ``scale`` times its range, so that it still covers ``max_disp`` px of the
    original image (torch backend, a backbone whose aggregation is shared by all levels: ``fast``);
    it helps on small images of fine structures (Middlebury at quarter size: docs/EXPERIMENTS.md,
    "upsampled inference") and costs about ``scale**2`` the network's time (2.4x at 1.5, 640x480).
    ``occlusion``: "range" | "lrcheck" | "union" | "none".
    ``fill_inconsistent``: replace the disparity of pixels that fail the left-right check by their
    background row neighbour (needs the right-view pass on every call; see docs/EXPERIMENTS.md).
    ``lr_blend`` in [0, 1] (with ``fill_inconsistent``): where the check passes, the disparity is
    ``(1 - lr_blend) d_L + lr_blend d_R(x - d_L)``; 0 keeps the left view's estimate.
    ``fuse_sgbm``: where OpenCV SGBM's match on the pair passes the proxy labels'
    confidence tests (:mod:`.confident`, ``fusion`` = overrides of config/train.yaml's ``proxy``
    section, e.g. ``{"resolution": 0.5}``: SGBM on the views at half size, the realtime profile's
    fusion), it replaces the network's disparity (the occlusion map stays the network's). On the
    real development set the fusion lowers D1 by 19-26 % per group, at the cost of three SGBM runs
    per pair with the choice below (docs/BENCHMARKS.md). ``fuse_bm``: the same with OpenCV StereoBM's confident matches (one run
    with its own checks, about a third of SGBM's time; ``bm_fusion`` = overrides of
    config/fusion.yaml's ``bm`` section); fewer pixels, less gain. Both: SGBM's matches first,
    StereoBM's where SGBM is not confident. With ``fuse_sgbm``, where neither is confident SGBM's
    unfiltered match still replaces the network's disparity when its census cost is clearly lower
    (:func:`.confident.select_by_cost`, a third SGBM run; ``sgbm_select`` = overrides of
    config/fusion.yaml's ``sgbm_select`` section, e.g. ``{"enabled": False}``).
    ``fill_order`` (with ``fill_inconsistent`` and a fusion): "after" fills the network's
    inconsistent pixels once the confident matches are in place, so that they are fill sources too;
    "before" fills from the network's consistent pixels alone and fuses afterwards; None: the
    shipped ``fill_order`` of config/fusion.yaml.
    ``planes`` (with ``fuse_sgbm``): overrides of config/fusion.yaml's ``planes`` section, the plane
    completion that ends the SGBM fusion (:mod:`.planes`: in each image segment whose confident
    matches lie on a plane, that plane replaces the disparity the matchers did not give; e.g.
    ``{"enabled": False}``). It costs about as much as the rest of the fusion (the segmentation),
    so StereoBM's cheap fusion (``fuse_bm`` alone) goes without it.
    """

    def __init__(self, checkpoint: str | os.PathLike | StereoModel | None = None, backend: str = "torch",
                 device: str = "cpu", threads: int | None = None, scale: float = 1.0,
                 occlusion: str = "range", onnx_path: str | os.PathLike | None = None,
                 fill_inconsistent: bool = False, lr_blend: float = LR_BLEND, precision: str = "auto",
                 fuse_sgbm: bool = False, fusion: Mapping[str, Any] | None = None, fuse_bm: bool = False,
                 bm_fusion: Mapping[str, Any] | None = None, sgbm_select: Mapping[str, Any] | None = None,
                 fill_order: str | None = None, planes: Mapping[str, Any] | None = None) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r} (known: {', '.join(BACKENDS)})")
        if occlusion not in OCCLUSION:
            raise ValueError(f"unknown occlusion method {occlusion!r} (known: {', '.join(OCCLUSION)})")
        if isinstance(scale, bool) or not (isinstance(scale, (int, float)) and 0.0 < float(scale) <= MAX_SCALE):
            raise ValueError(f"scale must be in (0, {MAX_SCALE:g}], got {scale!r}")
        if float(scale) > 1.0 and backend != "torch":
            raise ValueError(f"scale above 1 (upsampled inference) runs on the torch backend only, not {backend}")
        if threads is not None and (not isinstance(threads, int) or threads < 0):
            raise ValueError(f"threads must be a non-negative integer or None, got {threads!r}")
        if not isinstance(fill_inconsistent, bool):
            raise ValueError(f"fill_inconsistent must be True or False, got {fill_inconsistent!r}")
        if isinstance(lr_blend, bool) or not isinstance(lr_blend, (int, float)) or not 0.0 <= lr_blend <= 1.0:
            raise ValueError(f"lr_blend must be a number in [0, 1], got {lr_blend!r}")
        self.backend, self.occlusion, self.scale = backend, occlusion, float(scale)
        self.fill_inconsistent, self.lr_blend = fill_inconsistent, float(lr_blend)
        for name, value in (("fuse_sgbm", fuse_sgbm), ("fuse_bm", fuse_bm)):
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be True or False, got {value!r}")
        self.fuse_sgbm, self.fuse_bm, self.fusion, self.bm_fusion = fuse_sgbm, fuse_bm, None, None
        self.fill_order = shipped_fill_order() if fill_order is None else fill_order
        if self.fill_order not in FILL_ORDERS:
            raise ValueError(f"unknown fill_order {self.fill_order!r} (known: {', '.join(FILL_ORDERS)})")
        self.selection = None  # confident.SelectConfig of fuse_sgbm
        self.fused_share: float | None = None  # share of the last output's pixels taken from the classical matchers
        if fuse_sgbm or fusion is not None or sgbm_select is not None:
            from .confident import ProxyConfig, SelectConfig

            self.fusion = ProxyConfig.from_dict(fusion)  # ProxyError: a ValueError
            if self.fusion.agree_network is not None:
                raise ValueError("fusion: agree_network compares SGBM with the network it would replace; leave it null")
            if self.fusion.planes:
                raise ValueError("fusion: planes is the fusion's own last step (the planes settings); leave proxy planes false")
            self.selection = SelectConfig.from_dict(sgbm_select)
        if fuse_bm or bm_fusion is not None:
            from .confident import BMConfig

            self.bm_fusion = BMConfig.from_dict(bm_fusion)
        self.planes = None  # planes.PlaneConfig of fuse_sgbm
        if fuse_sgbm or planes is not None:
            self.planes = PlaneConfig.from_dict(planes)  # PlaneError: a ValueError
        self.threads = threads or None
        self.device = _resolve_device(device) if backend == "torch" else torch.device("cpu")
        self.precision = _resolve_precision(precision, backend, self.device)  # "fp32" | "bf16" | "fp16"
        if backend == "onnxruntime" and self.device.type != "cpu":
            raise ValueError("the onnxruntime backend runs on the CPU here; use backend='torch' for CUDA")
        if self.threads and backend == "torch":
            torch.set_num_threads(self.threads)
        is_onnx_file = isinstance(checkpoint, (str, os.PathLike)) and str(checkpoint).endswith(".onnx")
        if is_onnx_file and backend != "onnxruntime":
            raise ValueError(f"{checkpoint}: an ONNX file needs backend='onnxruntime'")
        if is_onnx_file:  # a bare exported graph: everything we need is in its metadata
            if onnx_path is not None:
                raise ValueError("pass the .onnx file either as checkpoint or as onnx_path, not both")
            self.model = None
            self._onnx = _OnnxRunner(None, checkpoint, self.threads)
            md = self._onnx.meta
            try:
                self._info = {"name": md["backbone"], "max_disp": int(md["max_disp"]),
                              "size_divisor": int(md["size_divisor"]), "params": None}
            except (KeyError, ValueError):
                raise ValueError(f"{checkpoint}: not an ONNX file written by export_onnx (metadata missing)") from None
            self.meta = {"path": str(checkpoint), "backbone": md["backbone"],
                         "provenance": json.loads(md.get("provenance", "{}") or "{}")}
        else:
            model, self.meta = model_and_meta(checkpoint)
            self.model = model.to(self.device).eval()
            self._info = {"name": model.name, "max_disp": model.max_disp, "size_divisor": model.size_divisor,
                          "params": model.num_parameters()}
            int8_from = None
            if self.precision == "int8" and onnx_path is None:
                int8_from = Path(self.meta["path"]) if "path" in self.meta else None
                if int8_from is None:
                    raise ValueError("precision int8 with an in-memory model: quantise it first "
                                     "(python -m cot_stereo_ros.quantize) and pass onnx_path")
            self._onnx = (_OnnxRunner(self.model, onnx_path, self.threads, int8_from)
                          if backend == "onnxruntime" else None)
            with self._matched_range():  # a backbone that cannot widen its range says so now
                pass
        self._lock = threading.Lock()  # one inference at a time (torch threads are process-wide)
        self._segment_pool: ThreadPoolExecutor | None = None

    # -- what the node logs and the messages need --------------------------------------------------
    @property
    def max_disp(self) -> int:
        """Largest disparity the network can output, in pixels of the images it runs on."""
        return self._info["max_disp"]

    @property
    def model_name(self) -> str:
        return self._info["name"]

    def describe(self) -> str:
        """One line for start-up logs."""
        src = self.meta.get("path", "in-memory model")
        prov = self.meta.get("provenance") or {}
        steps = f", {prov['steps']} steps" if "steps" in prov else ""
        threads = f", {self.threads} threads" if self.threads else ""
        amp = f" {self.precision}" if self.precision != "fp32" else ""
        params = f", {self._info['params']:,} params" if self._info["params"] else ""
        fill = f"; left-right fill (blend {self.lr_blend:g})" if self.fill_inconsistent else ""
        fuse = f"; confident {self.fused_matchers} matches fused" if self.fused_matchers else ""
        if self.fuse_sgbm and self.fusion.resolution < 1.0:
            fuse += f" (SGBM on the views at {self.fusion.resolution:g} resolution)"
        if self.fuse_sgbm and self.selection.enabled:
            fuse += ", SGBM's unfiltered match where its census cost is lower"
        if fuse and self.fill_inconsistent:
            fuse += f", the fill {self.fill_order} the fusion"
        if self.plane_completion:
            fuse += ", then the planes of image segments"
        up = " (upsampled, matching over its range x scale)" if self.scale > 1.0 else ""
        return (f"{self.model_name} (max_disp {self.max_disp}{params}{steps}) "
                f"from {src}; backend {self.backend} on {self.device}{amp}{threads}; scale {self.scale:g}{up}; "
                f"occlusion {self.occlusion}{fill}{fuse}")

    @property
    def plane_completion(self) -> bool:
        """Whether the SGBM fusion ends with the planes of image segments."""
        return self.fuse_sgbm and self.planes.enabled

    @property
    def fused_matchers(self) -> str:
        """The classical matchers fused into the output, for people ("SGBM and StereoBM"; "" if none)."""
        return " and ".join(m for m, on in (("SGBM", self.fuse_sgbm), ("StereoBM", self.fuse_bm)) if on)

    # -- weights (online adaptation) ---------------------------------------------------------------
    def exclusive(self) -> threading.Lock:
        """The engine's lock, held during each inference. A learner sharing the device holds it for
        its own steps, so the two never compete for the cores and weights change only between frames."""
        return self._lock

    def weights(self) -> dict[str, torch.Tensor]:
        """A copy of the served network's parameters and buffers (torch backend), taken between two inferences."""
        if self.model is None or self._onnx is not None:
            raise ValueError("the network's weights are only reachable with backend='torch'")
        with self._lock:
            return {k: v.detach().clone() for k, v in self.model.state_dict().items()}

    def load_weights(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Replace the network's weights between two inferences (same architecture; torch backend)."""
        if self.model is None or self._onnx is not None:
            raise ValueError("the network's weights can only be replaced with backend='torch'")
        with self._lock:
            self.model.load_state_dict(state_dict, strict=True)

    # -- inference -------------------------------------------------------------------------------
    def _matched_range(self) -> contextlib.AbstractContextManager:
        """Above scale 1 the network matches over ``scale`` times its range (the original image's
        ``max_disp`` px); at or below 1 over its own."""
        if self.scale <= 1.0 or self.model is None:
            return contextlib.nullcontext()
        return self.model.disparity_range(8 * math.ceil(self.max_disp * self.scale / 8))

    def _run(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        if self._onnx is not None:
            return self._onnx(left, right, self._info["size_divisor"])
        left, right = left.to(self.device), right.to(self.device)
        if self.precision != "fp32":
            with torch.autocast(self.device.type, dtype=_AUTOCAST[self.precision]):
                return self.model(left, right).float()
        return self.model(left, right)

    def calibrate_scale(self, left: np.ndarray, right: np.ndarray, runs: int = 3) -> tuple[float, dict[str, Any]]:
        """Set ``scale`` to the largest of ``profiles.REALTIME_SCALES`` at which one view of this pair
        (with the fusion of classical matches, if on) takes no longer than OpenCV SGBM on it (the
        realtime profile); where even the smallest scale with the fusion is slower than SGBM, the
        fusion is switched off (``profiles.pick_realtime_setting``). Returns (scale, timings;
        "fusion_dropped": True where it was). SGBM runs on the grey images, as stereo_image_proc and
        ``bench/bench_latency.py`` run it (on the three colour channels it takes 1.2-1.4x as long)."""
        from .baselines import grey, sgbm_disparity
        from .profiles import pick_realtime_setting

        matchers = self.fuse_sgbm, self.fuse_bm

        def network(scale: float, fused: bool) -> None:
            self.scale = float(scale)
            self.fuse_sgbm, self.fuse_bm = matchers if fused else (False, False)
            self.infer(left, right, occlusion=False)

        grey_left, grey_right = grey(left), grey(right)
        before = self.scale
        try:
            scale, fused, timing = pick_realtime_setting(network, lambda: sgbm_disparity(grey_left, grey_right),
                                                         any(matchers), runs=runs)
        except BaseException:  # bad input: the engine stays as it was
            self.scale, (self.fuse_sgbm, self.fuse_bm) = before, matchers
            raise
        self.scale = float(scale)
        self.fuse_sgbm, self.fuse_bm = matchers if fused else (False, False)
        timing["fusion_dropped"] = any(matchers) and not fused
        return scale, timing

    def infer(self, left: np.ndarray, right: np.ndarray, occlusion: bool | None = None) -> StereoOutput:
        """Disparity (and occlusion unless disabled) of a pair or a batch of pairs.

        ``occlusion=False`` skips the right-view pass for this call (None: the engine's setting).
        Raises ValueError on bad input (size mismatch, not 3 channels, not uint8, empty).
        """
        lnp, rnp, batched = _validate(left, right)
        full = (lnp, rnp)
        want_occ = self.occlusion != "none" and occlusion is not False
        two_views = want_occ or self.fill_inconsistent
        n, h, w, _ = lnp.shape
        lnp, rnp = scale_images(lnp, self.scale), scale_images(rnp, self.scale)
        hs, ws = lnp.shape[1:3]
        lt, rt = image_tensor(lnp), image_tensor(rnp)
        segmenting = None
        if self.plane_completion:  # the left images' segments, meanwhile (single-threaded)
            segmenting = self._segmenter().submit(lambda: [segments(im, self.planes) for im in full[0]])
        with self._lock, torch.inference_mode(), self._matched_range():
            occ = None
            if two_views:  # right view = flip(net(flip(R), flip(L))), batched with the left pass
                d_left, d_right, _ = split_two_view(self._run(*two_view_batch(lt, rt)).float().cpu(), n)
                if want_occ:
                    occ = estimate_occlusion(d_left, d_right, self.occlusion)
            else:
                d_left = self._run(lt, rt).float().cpu()
        disp_np = d_left[:, 0].numpy().astype(np.float32, copy=False)
        fusing = self.fuse_sgbm or self.fuse_bm
        to_fill = None  # the consistent mask, where the fill waits for the fusion
        if self.fill_inconsistent:
            fused, consistent = fuse_left_right(d_left, d_right, self.lr_blend)
            disp_np, consistent_np = fused[:, 0].numpy(), consistent[:, 0].numpy()
            if fusing and self.fill_order == "after":
                to_fill = consistent_np
            else:
                disp_np = np.stack([kitti_fill(d, ok) for d, ok in zip(disp_np, consistent_np)])
        occ_np = occ[:, 0].numpy().astype(np.float32, copy=False) if occ is not None else None
        if (hs, ws) != (h, w):
            disp_np = _resize_batch(disp_np, w, h, cv2.INTER_LINEAR) * np.float32(w / ws)
            if occ_np is not None:
                occ_np = np.clip(_resize_batch(occ_np, w, h, cv2.INTER_LINEAR), 0.0, 1.0)
            if to_fill is not None:
                to_fill = _resize_batch(to_fill.astype(np.uint8), w, h, cv2.INTER_NEAREST).astype(bool)
        if fusing:
            fills = [None] * n if to_fill is None else list(to_fill)
            # the segments are awaited only by the planes, so the matchers' runs overlap their end
            labels = [None] * n if segmenting is None else [functools.partial(_nth_result, segmenting, i) for i in range(n)]
            fused = [self._fused(d, lf, rf, ok, lab) for d, lf, rf, ok, lab in zip(disp_np, *full, fills, labels)]
            disp_np = np.stack([d for d, _ in fused])
            self.fused_share = float(np.mean([share for _, share in fused]))
        if not batched:
            disp_np = disp_np[0]
            occ_np = occ_np[0] if occ_np is not None else None
        return StereoOutput(disparity=disp_np, occlusion=occ_np)

    def _segmenter(self) -> ThreadPoolExecutor:
        """One worker thread for the planes' segmentation, which needs only the left image and so
        runs while the network and SGBM do (on a core they leave idle); made on first use."""
        if self._segment_pool is None:
            self._segment_pool = ThreadPoolExecutor(1, thread_name_prefix="segments")
        return self._segment_pool

    def _fused(self, disp: np.ndarray, left: np.ndarray, right: np.ndarray, consistent: np.ndarray | None = None,
               labels: Callable[[], np.ndarray] | None = None) -> tuple[np.ndarray, float]:
        """``disp`` with the classical matchers' confident matches in their place (``fuse_sgbm``
        first, then ``fuse_bm`` where SGBM is not confident), the pixels neither ``consistent`` nor
        matched filled from their row neighbours (``consistent`` None: ``disp`` is filled already),
        then SGBM's unfiltered match where its census cost is clearly lower than the network's
        (filled) disparity's, then the plane completion (:mod:`.planes`, fitted to the confident
        matches; ``labels``: returns the left image's segments, computed meanwhile; None: computed
        here); and the share of pixels the matchers took."""
        from .confident import bm_confident, proxy_labels, select_by_cost

        out, confident = disp, np.zeros(disp.shape, bool)
        for on, match, cfg in ((self.fuse_bm, bm_confident, self.bm_fusion), (self.fuse_sgbm, proxy_labels, self.fusion)):
            if on:  # StereoBM first, so that SGBM's matches overwrite it where both are confident
                matched, sure = match(left, right, cfg)
                out, confident = np.where(sure, matched, out), confident | sure
        if consistent is not None:
            out = kitti_fill(out, consistent | confident)
        taken = confident
        if self.fuse_sgbm and self.selection.enabled:  # SGBM's match is weighed against the network's own map
            network = disp if consistent is None else kitti_fill(disp, consistent)
            match, chosen = select_by_cost(network, confident, left, right, self.fusion, self.selection)
            out, taken = np.where(chosen, match, out), confident | chosen
        if self.plane_completion:
            out, _ = complete_planes(out, left, confident, taken, self.planes, None if labels is None else labels())
        return out.astype(np.float32, copy=False), float(taken.mean())


def _nth_result(future: Future, i: int) -> Any:
    """Item ``i`` of a future's result (waits for it)."""
    return future.result()[i]


def shipped_fill_order() -> str:
    """config/fusion.yaml's ``fill_order``: whether the left-right fill runs "after" the fusion or "before" it."""
    from .config import ConfigError, config_path, load_yaml

    path = config_path("fusion.yaml")
    order = load_yaml(path).get("fill_order")
    if order not in FILL_ORDERS:
        raise ConfigError(f"{path}: fill_order must be one of {', '.join(FILL_ORDERS)}, got {order!r}")
    return str(order)


def scale_images(batch: np.ndarray, scale: float) -> np.ndarray:
    """NxHxWx3 uint8 images as the network sees them at inference ``scale``: area-averaged to
    ``round(H * scale)`` x ``round(W * scale)`` (OpenCV: 3-5x cheaper than torch's antialias),
    bicubic above 1."""
    if scale == 1.0:
        return batch
    n, h, w = batch.shape[:3]
    return _resize_batch(batch, max(1, round(w * scale)), max(1, round(h * scale)),
                         cv2.INTER_AREA if scale < 1.0 else cv2.INTER_CUBIC)


def _resize_batch(a: np.ndarray, width: int, height: int, interpolation: int) -> np.ndarray:
    """``cv2.resize`` of every image of a batch (N x H x W [x C]) to ``width`` x ``height``."""
    return np.stack([cv2.resize(x, (width, height), interpolation=interpolation) for x in a])
