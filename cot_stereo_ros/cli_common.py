"""What the CLIs share: one-line user errors with a non-zero exit, never a traceback; the fusion flags.

A user error is any ``ValueError`` raised by this package's modules (each module's own error
class: BagError, CacheError, ConfigError, TrainError, CheckpointError, ...) or an ``OSError``
from the environment (disk full, permissions). Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import errno
import sys
from typing import Any, Callable, Sequence

from cot_stereo_ros.choices import PRECISIONS
from cot_stereo_ros.profiles import PROFILES

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130
MAX_ERROR_CHARS = 300  # an error line stays one readable line, whatever the input held


def add_profile_flags(p: argparse.ArgumentParser, verb: str, default: str) -> None:
    """``--profile``, ``--scale`` and ``--precision`` (None when not given: the profile's value, then
    the engine's); ``verb`` says what the CLI does with the output, ``default`` the profile without one."""
    p.add_argument("--profile", choices=PROFILES, default=None,
                   help=f"{verb} what disparity_node publishes with this profile (README \"Profiles\"); --scale, "
                        "--precision, --fill-inconsistent, --fuse-sgbm and --fuse-bm given explicitly override it "
                        f"(default: {default})")
    p.add_argument("--scale", type=float, default=None,
                   help="run the network on images resized by this factor in (0, 2] (above 1: upsampled; disparity "
                        "at the input size; default 1, or the profile's)")
    p.add_argument("--precision", default=None, choices=PRECISIONS,
                   help="the network's arithmetic (StereoEngine precision; bf16 needs AVX512-BF16/AMX or CUDA, int8 "
                        "the onnxruntime backend; see README; default auto, or the profile's)")


def add_fusion_flags(p: argparse.ArgumentParser, sgbm_default: str) -> None:
    """``--[no-]fuse-sgbm`` and ``--[no-]fuse-bm`` (the engine's ``fuse_sgbm`` / ``fuse_bm``; None
    when not given, so a profile's value stands); ``sgbm_default`` is what the help says without."""
    p.add_argument("--fuse-sgbm", action=argparse.BooleanOptionalAction, default=None,
                   help="replace the network's disparity by OpenCV SGBM's where SGBM's match passes the proxy "
                        f"labels' confidence tests (disparity_node's accurate profile; default {sgbm_default}, or the "
                        "profile's)")
    p.add_argument("--fuse-bm", action=argparse.BooleanOptionalAction, default=None,
                   help="the same with OpenCV StereoBM's confident matches (one cheap run; with --fuse-sgbm, where "
                        "SGBM is not confident; disparity_node's balanced profile; default off, or the profile's)")
    p.add_argument("--fuse-sgbm-config", metavar="YAML",
                   help="other settings for the SGBM fusion, as disparity_node's fuse_sgbm_config: overrides of "
                        "config/train.yaml's proxy section, and optionally sgbm_select: and planes: over config/fusion.yaml's "
                        "(e.g. {sgbm_select: {enabled: false}}: one SGBM run fewer)")


def fusion_options(path: str | None) -> dict[str, Any]:
    """The engine's ``fusion`` / ``sgbm_select`` / ``planes`` keyword arguments from ``--fuse-sgbm-config``
    (empty if not given)."""
    if not path:
        return {}
    from cot_stereo_ros.confident import fusion_file

    try:
        return fusion_file(path)
    except (ValueError, OSError) as exc:
        text = one_line(exc)
        raise FusionConfigError(f"--fuse-sgbm-config {text}" if str(path) in text
                                else f"--fuse-sgbm-config {path}: {text}") from None


class FusionConfigError(ValueError):
    """An unusable ``--fuse-sgbm-config`` file."""


def printable_line(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """``text`` as one printable line of at most ``limit`` characters: control characters and
    undecodable bytes escaped, newlines joined, the middle elided when too long."""
    flat = " ".join(text.split())
    safe = "".join(c if c.isprintable() else repr(c)[1:-1] for c in flat)
    if len(safe) <= limit:
        return safe
    tail = 30
    elided = f" [... {len(safe)} characters in all ...] "
    return safe[: limit - tail - len(elided)] + elided + safe[-tail:]


def is_user_error(exc: BaseException) -> bool:
    if isinstance(exc, OSError):
        return True
    return isinstance(exc, ValueError) and type(exc).__module__.startswith(("cot_stereo_ros", "__main__"))


def one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        where = f" ({exc.filename})" if exc.filename else ""
        return f"out of disk space{where}: nothing half-written was left; free space or write elsewhere"
    if isinstance(exc, OSError):
        text = f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else "")
    else:
        text = str(exc)
    text = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    return printable_line(text)


def run_cli(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """Call ``main(argv)`` with the package's log records printed plainly on stdout (the CLIs report
    through ``logging``; progress bars stay on stderr); user errors -> ``error: ...`` on stderr and
    exit code 2."""
    import logging

    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(message)s"))
    # the package's modules, and the CLI module itself when it runs as ``python -m`` (``__main__``)
    loggers = [logging.getLogger("cot_stereo_ros"), logging.getLogger("__main__")]
    saved = [(lg.level, lg.propagate) for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        lg.setLevel(logging.INFO)
        lg.propagate = False
    try:
        return main(argv)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BaseException as exc:
        if not is_user_error(exc):
            raise
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USER_ERROR
    finally:
        for lg, (level, propagate) in zip(loggers, saved):
            lg.removeHandler(handler)
            lg.setLevel(level)
            lg.propagate = propagate
