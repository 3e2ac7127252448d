"""The node's parameters: one table (``PARAMS``: description, read-only, choices, range), their
shipped defaults (``config/disparity_node.yaml``) and the checks the node runs at start-up and on
every ``ros2 param set``. The node declares each with :func:`descriptor`, so ``ros2 param
describe`` shows the same text, choices and ranges."""
from __future__ import annotations

import dataclasses
import re
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from cot_stereo_ros.choices import BACKENDS, MAX_SCALE, OCCLUSION, PRECISIONS
from cot_stereo_ros.config import ConfigError, config_path, load_yaml
from cot_stereo_ros.profiles import PROFILES

NODE_NAME = "disparity_node"
CONFIG_FILE = "disparity_node.yaml"


class NodeConfigError(ValueError):
    """A parameter value the node cannot start with."""


@dataclasses.dataclass(frozen=True)
class _Spec:
    description: str
    read_only: bool = False
    choices: tuple[str, ...] = ()
    range: tuple[float, float] | None = None


PARAMS: dict[str, _Spec] = {
    "profile": _Spec("accurate (the defaults below) | balanced (scale 0.8, fastest precision) | realtime (one view, "
                     "no fill or occlusion, fastest precision, the scale that meets SGBM's time on the first frame); "
                     "scale, precision, fill_inconsistent and occlusion.method given explicitly override it", True,
                     PROFILES),
    "checkpoint": _Spec("model checkpoint (.pt); empty = the shipped weights", True),
    "backend": _Spec("inference backend", True, BACKENDS),
    "onnx_path": _Spec("backend onnxruntime: an exported .onnx of the checkpoint (export_onnx); empty = "
                       "export on first use for each image size", True),
    "device": _Spec("inference device: cpu, cuda, cuda:N or auto (torch backend)", True),
    "threads": _Spec("CPU threads for inference (0 = library default)", True, range=(0, 256)),
    "scale": _Spec("inference scale: the network sees images resized by this factor (above 1: upsampled, for "
                   "small images of fine structures, scale^2 the network's time); disparity is rescaled to the input "
                   "resolution, so f and the published disparity stay consistent", True, range=(0.1, MAX_SCALE)),
    "precision": _Spec("torch backend: auto (fp16 autocast on CUDA, float32 on the CPU), fp32, bf16 (convolutions "
                       "in bfloat16; needs a CPU with AVX512-BF16/AMX or CUDA) or fp16 (CUDA); backend onnxruntime: "
                       "int8 (quantised convolutions, built per image size and cached, or onnx_path)", True,
                       PRECISIONS),
    "fill_inconsistent": _Spec("replace the disparity of pixels that fail the left-right consistency check "
                               "(occluded bands, mismatches) by their background row neighbour; runs the "
                               "right-view pass on every frame", True),
    "fuse_sgbm": _Spec("where OpenCV SGBM's match passes the proxy labels' confidence tests (uniqueness, a "
                       "mirrored left-right check, speckles), it replaces the network's disparity, and elsewhere "
                       "its unfiltered match where its census cost is clearly lower, then planes fitted to the "
                       "confident matches per image segment (config/fusion.yaml, planes); three SGBM runs and a "
                       "segmentation per frame", True),
    "fuse_sgbm_config": _Spec("a YAML file of confidence tests for fuse_sgbm, over config/train.yaml's proxy "
                              "section (e.g. {lr_tolerance: 0.0}: one SGBM run, OpenCV's own check only), and "
                              "optionally sgbm_select: over config/fusion.yaml's census-cost choice (e.g. "
                              "{sgbm_select: {enabled: false}}: one SGBM run fewer) and planes: over its plane completion (e.g. "
                              "{planes: {enabled: false}}); empty = the shipped settings", True),
    "fuse_bm": _Spec("where OpenCV StereoBM's match passes its own checks (texture, uniqueness, left-right, "
                     "speckles; config/fusion.yaml), it replaces the network's disparity; one cheap run per frame "
                     "(profile balanced); with fuse_sgbm too, StereoBM's matches where SGBM is not confident", True),
    "lr_blend": _Spec("with fill_inconsistent: weight of the right view's estimate where the two views agree "
                      "(0 = the left view's alone)", True, range=(0.0, 1.0)),
    "image_transport": _Spec("raw: sensor_msgs/Image on left|right/image_rect; compressed: "
                             "sensor_msgs/CompressedImage on <image topic>/compressed", True, ("raw", "compressed")),
    "approximate_sync": _Spec("false: left/right stamps must be identical; true: within the tolerance"),
    "approximate_sync_tolerance_seconds": _Spec("largest left/right stamp difference paired in approximate sync",
                                                range=(0.0, 1.0)),
    "queue_size": _Spec("messages kept per image input while waiting for a partner", range=(1, 100)),
    "lazy": _Spec("compute only the outputs that have subscribers"),
    "outputs.disparity": _Spec("publish disparity (stereo_msgs/DisparityImage)"),
    "outputs.occlusion": _Spec("publish occlusion (sensor_msgs/Image)"),
    "outputs.depth": _Spec("publish depth (REP-118 32FC1 metres, NaN invalid)"),
    "outputs.points2": _Spec("publish points2 (organised sensor_msgs/PointCloud2)"),
    "outputs.disparity_image": _Spec("publish disparity_image (rgb8 colourised disparity)"),
    "occlusion.method": _Spec("how occlusion is estimated", True, OCCLUSION),
    "occlusion.format": _Spec("occlusion topic format: 32FC1 probability or mono8 mask", False,
                              ("probability", "mask")),
    "occlusion.threshold": _Spec("occlusion probability at or above which a pixel counts as occluded",
                                 range=(0.0, 1.0)),
    "occlusion.mask_disparity": _Spec("also mark occluded pixels invalid in disparity, depth and points2"),
    "point_cloud.rgb": _Spec("add the left image's colour to points2"),
    "max_pixels": _Spec("frames larger than this many pixels (width x height) are skipped with a warning: a "
                        "multi-megapixel pair would take GBs and seconds; 0 = no limit", range=(0, 1_000_000_000)),
    "adapt.enabled": _Spec("online adaptation: a background learner adapts the network to these cameras on the "
                           "frames it sees and hands over weights that pass a held-out check (backend torch)"),
    "adapt.max_share": _Spec("largest share of wall-clock time the learner may take", range=(0.01, 1.0)),
    "adapt.every_n_frames": _Spec("offer every n-th published frame to the learner", range=(1, 10000)),
    "adapt.lr": _Spec("learning rate of online adaptation", range=(1e-7, 1e-2)),
    "adapt.save_path": _Spec("write the weights in use (checkpoint format) here every adapt.save_every_s and at "
                             "shutdown; empty = not saved", True),
    "adapt.config": _Spec("a YAML file overriding the learner's settings in config/online.yaml (pair memory, "
                          "check, recipe); empty = the shipped ones", True),
    "adapt.save_every_s": _Spec("seconds between saves of the adapted weights", range=(1.0, 86400.0)),
    "adapt.reset": _Spec("set true to return to the starting weights (flips back to false)"),
    "diagnostics_period": _Spec("seconds between /diagnostics messages", True, range=(0.1, 60.0)),
    "warn_throttle_seconds": _Spec("at most one warning of a kind per this many seconds", range=(0.0, 3600.0)),
}


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def shipped_defaults() -> dict[str, Any]:
    """Flat ``{parameter: default}`` from the shipped ``config/disparity_node.yaml``."""
    data = load_yaml(config_path(CONFIG_FILE))
    try:
        params = data[NODE_NAME]["ros__parameters"]
    except (KeyError, TypeError):
        raise ConfigError(f"{config_path(CONFIG_FILE)}: expected {NODE_NAME}.ros__parameters") from None
    flat = _flatten(params)
    missing, unknown = sorted(set(PARAMS) - set(flat)), sorted(set(flat) - set(PARAMS))
    if missing or unknown:
        raise ConfigError(f"{config_path(CONFIG_FILE)}: missing {missing}, unknown {unknown}")
    return flat


def descriptor(name: str, spec: _Spec, default: Any) -> ParameterDescriptor:
    """The ROS descriptor of a parameter: its description, read-only flag, choices and range."""
    desc = ParameterDescriptor(name=name, description=spec.description, read_only=spec.read_only)
    if spec.choices:
        desc.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.range is not None:
        lo, hi = spec.range
        if isinstance(default, bool):
            pass
        elif isinstance(default, int):
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return desc


def validate_parameter(name: str, value: Any) -> str | None:
    """The reason ``value`` is not acceptable for parameter ``name``, or None."""
    spec = PARAMS.get(name)
    if spec is None:
        return None
    if name == "device" and not re.fullmatch(r"cpu|cuda|cuda:\d+|auto", str(value)):
        return f"device must be cpu, cuda, cuda:N or auto, got {value!r}"
    if spec.choices and value not in spec.choices:
        return f"{name} must be one of {', '.join(spec.choices)}, got {value!r}"
    if spec.range is not None and not isinstance(value, bool) and isinstance(value, (int, float)):
        lo, hi = spec.range
        if not (lo <= value <= hi):
            return f"{name} must be in [{lo:g}, {hi:g}], got {value!r}"
    return None
