"""The accepted values of the engine's options, in one torch-free place.

The node's parameter declarations, the CLIs' argument choices and the engine's checks all read
these tuples, so a new value is added once (the inference profiles are in ``profiles.PROFILES``).
"""
from __future__ import annotations

BACKENDS = ("torch", "onnxruntime")
PRECISIONS = ("auto", "fp32", "bf16", "fp16", "int8")  # int8: ONNX Runtime static quantisation (quantize.py)
OCCLUSION_METHODS = ("range", "lrcheck", "union")  # how occlusion is estimated (cot_stereo_ros.occlusion)
OCCLUSION = (*OCCLUSION_METHODS, "none")  # the engine's and the node's option: a method, or no occlusion
FILL_ORDERS = ("after", "before")  # the left-right fill relative to the classical matchers' fusion (engine)
MAX_SCALE = 2.0  # largest inference scale: above 1 the views are upsampled (bicubic) and the range widened


def backend_for(precision: str) -> str:
    """The backend a precision runs on, for the CLIs that have no ``--backend``: int8 is ONNX
    Runtime's quantised graph, everything else PyTorch."""
    return "onnxruntime" if precision == "int8" else "torch"
