"""``python -m cot_stereo_ros.make_drive OUT``: write a synthetic stereo drive as a bag.

For trying the bag tools without a recording: ``make_drive drive.bag --frames 40`` then
``train_from_bag drive.bag``. Frames come from ``synthetic.scenes.render_drive`` (procedural streets,
``--domain shifted`` for another day and other cameras).
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import Sequence

from cot_stereo_ros.bags.writer import FORMATS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m cot_stereo_ros.make_drive",
        description="Write a synthetic stereo drive (left/right images + camera_info) as a ROS 1 or ROS 2 bag.",
    )
    p.add_argument("out", help="output bag: a .bag file (ros1) or a bag folder (sqlite3, mcap); must not exist")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="bag format (default: ros1 when OUT ends in .bag, else mcap)")
    p.add_argument("--frames", type=int, default=40, help="number of stereo pairs (default 40)")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the drive in Hz (default 10)")
    p.add_argument("--compressed", action="store_true", help="write CompressedImage (JPEG) instead of raw Image")
    p.add_argument("--png", action="store_true", help="with --compressed: PNG instead of JPEG")
    p.add_argument("--unrectified", action="store_true",
                   help="write raw images through a known lens distortion (camera_info says so)")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="offset the right camera's stamps by up to this many ms (unsynchronised cameras)")
    p.add_argument("--domain", default=None, help="synthetic domain preset: default | shifted")
    p.add_argument("--scale", type=float, default=0.5,
                   help="render at this fraction of the 1242x375 rig (default 0.5: 621x188)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    fmt = args.format or ("ros1" if args.out.endswith(".bag") else "mcap")
    try:
        from cot_stereo_ros.bags.writer import drive_frames, write_drive

        if args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        if not args.scale > 0:
            raise ValueError(f"--scale must be > 0, got {args.scale}")
        cfg = {"render_scale": args.scale, "drive": {"fps": args.fps}}
        if args.domain:
            cfg["domain"] = args.domain
        t0 = time.monotonic()
        gen = drive_frames(args.frames, args.seed, cfg)
        first = next(gen)
        rig = first[2]

        def frames():
            yield first[0], first[1]
            for left, right, _ in gen:
                yield left, right

        topics = write_drive(args.out, frames(), rig, fmt=fmt, compressed=args.compressed,
                             compression="png" if args.png else "jpeg", unrectified=args.unrectified,
                             rate_hz=args.fps, jitter_ms=args.jitter_ms, seed=args.seed)
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        print(f"error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 2
    logging.getLogger(__name__).info(f"wrote {args.out} ({fmt}, {args.frames} pairs {rig.width}x{rig.height}, "
                                     f"topics {topics.left_image}, "
                                     f"{topics.right_image}, {topics.left_info}, {topics.right_info}) "
                                     f"in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    from cot_stereo_ros.cli_common import run_cli

    sys.exit(run_cli(main))
