"""The one checkpoint format: everything needed to rebuild, use and trace a trained network.

A checkpoint is a ``torch.save``d dict::

    {"format": "cot_stereo_ros.checkpoint", "version": 1,
     "backbone": "fast", "config": {... build kwargs incl. max_disp, mean, std ...},
     "normalisation": {"mean": [r, g, b], "std": [r, g, b], "input": "RGB float in [0, 1]"},
     "state_dict": {...},
     "provenance": {"data": ..., "steps": ..., "recipe": ..., "git_rev": ..., "date": ...},
     "extra": {...} or None}          # e.g. trainer state (optimisers, step) for resume

Only tensors and plain Python values (dict/list/str/int/float/bool/None) may go in, so every file
loads with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import datetime as _dt
import io
import pickle
import subprocess
import warnings
from pathlib import Path
from typing import Any, Mapping

import torch

from ..fileio import atomic_write
from .base import StereoModel
from .registry import available_backbones, build_model

FORMAT = "cot_stereo_ros.checkpoint"
VERSION = 1
_REPO = Path(__file__).resolve().parents[2]


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


def default_checkpoint_path() -> Path:
    """Path of the shipped default weights (``cot_stereo_ros/weights/default.pt``)."""
    path = Path(__file__).resolve().parents[1] / "weights" / "default.pt"
    if not path.is_file():
        raise CheckpointError(f"{path}: no shipped weights exist yet; pass a checkpoint "
                              "(e.g. one written by train_from_bag)")
    return path


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(_REPO), *args], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _provenance(given: Mapping[str, Any] | None) -> dict[str, Any]:
    prov = dict(given or {})
    if "git_rev" not in prov:
        rev = _git("rev-parse", "HEAD")
        if rev and _git("status", "--porcelain", "--untracked-files=no"):
            rev += "-dirty"
        prov["git_rev"] = rev or "unknown"
    prov.setdefault("date", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    prov.setdefault("torch", str(torch.__version__))
    return prov


def _plain(obj: Any, where: str) -> Any:
    """``obj`` as tensors + plain Python values only (what weights_only loading accepts)."""
    if obj is None or type(obj) in (bool, int, float, str, bytes) or isinstance(obj, torch.Tensor):
        return obj
    if isinstance(obj, (bool, int, float, str)):  # subclasses (TorchVersion, IntEnum, ...)
        return type(obj).__mro__[-2](obj) if not isinstance(obj, str) else str(obj)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Mapping):
        return {_plain(k, where): _plain(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if hasattr(obj, "dtype") and hasattr(obj, "shape"):  # numpy array / scalar
        import numpy as np

        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else torch.from_numpy(arr.copy())
    raise ValueError(f"checkpoint field {where} holds a {type(obj).__name__}: only tensors, numbers, "
                     "strings, lists and dicts can be stored")


def checkpoint_dict(model: StereoModel, provenance: Mapping[str, Any] | None = None,
                    extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The dict that :func:`save_checkpoint` writes (state on CPU)."""
    if not isinstance(model, StereoModel) or not model.name:
        raise ValueError(f"can only checkpoint a registered StereoModel, got {type(model).__name__}")
    return {
        "format": FORMAT,
        "version": VERSION,
        "backbone": model.name,
        "config": _plain(dict(model.config), "config"),
        "normalisation": {"mean": model.mean.flatten().tolist(), "std": model.std.flatten().tolist(),
                          "input": "RGB float in [0, 1]"},
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "provenance": _plain(_provenance(provenance), "provenance"),
        "extra": _plain(dict(extra), "extra") if extra is not None else None,
    }


def save_checkpoint(path: str | Path, model: StereoModel, provenance: Mapping[str, Any] | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``model`` (+ provenance, + optional trainer ``extra``) atomically to ``path``."""
    data = checkpoint_dict(model, provenance, extra)
    buf = io.BytesIO()
    torch.save(data, buf)
    path = Path(path)
    with atomic_write(path) as f:
        f.write(buf.getvalue())
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw, validated checkpoint dict (for the trainer's resume); CheckpointError if unusable."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file")
    try:
        with warnings.catch_warnings():  # foreign pickles make torch warn before it refuses them
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" in str(exc).lower():
            raise CheckpointError(f"{path}: not a cot_stereo_ros checkpoint: it holds Python objects that "
                                  "safe (weights_only) loading refuses") from None
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated, corrupt or not a torch "
                              f"file): {str(exc).strip()[:200]}") from None
    except Exception as exc:  # torch raises RuntimeError/EOFError/... on bad files
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated, corrupt or not a "
                              f"torch file; {type(exc).__name__}: {first})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        what = "a bare state_dict?" if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{path}: not a cot_stereo_ros checkpoint (no format tag {FORMAT!r}; {what})")
    version = data.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r} is not supported "
                              f"(this code reads up to {VERSION})")
    for key, typ in (("backbone", str), ("config", dict), ("state_dict", dict)):
        if not isinstance(data.get(key), typ):
            raise CheckpointError(f"{path}: checkpoint field {key!r} is missing or not a {typ.__name__}")
    if data["backbone"] not in available_backbones():
        raise CheckpointError(f"{path}: unknown backbone {data['backbone']!r} "
                              f"(known: {', '.join(available_backbones())})")
    return data


def model_from_checkpoint_dict(data: Mapping[str, Any], path: str | Path = "<checkpoint>") -> StereoModel:
    """Rebuild the network of a (validated) checkpoint dict and load its weights."""
    try:
        model = build_model(data["backbone"], shipped=False, **data["config"])
    except ValueError as exc:
        raise CheckpointError(f"{path}: cannot rebuild backbone {data['backbone']!r}: {exc}") from None
    try:
        model.load_state_dict(data["state_dict"], strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = " ".join(lines[1:3]) if len(lines) > 1 else lines[0] if lines else ""
        raise CheckpointError(f"{path}: weights do not match backbone {data['backbone']!r} "
                              f"with config {data['config']}: {detail[:300]}") from None
    return model


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[StereoModel, dict[str, Any]]:
    """Rebuild the model of checkpoint ``path`` (in eval mode) -> (model, meta).

    ``meta`` is the checkpoint dict without ``state_dict`` (backbone, config, normalisation,
    provenance, extra).
    """
    data = read_checkpoint(path, map_location)
    model = model_from_checkpoint_dict(data, path).to(map_location)
    model.eval()
    meta = {k: v for k, v in data.items() if k != "state_dict"}
    return model, meta


def grown_model(path: str | Path, **options: Any) -> StereoModel:
    """The network of checkpoint ``path`` with build ``options`` changed that only add modules
    (e.g. the fast backbone's ``volume_context_channels``): every saved weight is loaded, the
    added modules keep their initialisation. The backbones' added stages start as the identity
    (zero-initialised outputs), so the grown network computes what the saved one did and training
    continues from there. CheckpointError if a saved weight has no place or changes shape."""
    data = read_checkpoint(path)
    try:
        model = build_model(data["backbone"], shipped=False, **{**data["config"], **options})
    except ValueError as exc:
        raise CheckpointError(f"{path}: cannot grow backbone {data['backbone']!r} with {options}: {exc}") from None
    own = model.state_dict()
    for key, value in data["state_dict"].items():
        if key not in own or own[key].shape != value.shape:
            raise CheckpointError(f"{path}: {options} does not only add modules: saved weight {key!r} "
                                  f"{tuple(value.shape)} has no place in the grown network")
    model.load_state_dict(data["state_dict"], strict=False)
    return model
