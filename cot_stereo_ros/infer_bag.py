"""``python -m cot_stereo_ros.infer_bag BAG --out OUT``: a bag with disparity and occlusion added.

The output bag holds the original stereo topics (images and camera_info, copied unchanged), the
rectified left image when the input was raw (``<ns>/left/image_rect``), and per stereo pair:

- ``<ns>/disparity``: stereo_msgs/DisparityImage, built by ``outputs.compute_outputs``, the code
  the node publishes with (f and t from the right camera_info, cx offset, invalid = min - 1);
- ``<ns>/occlusion``: sensor_msgs/Image 32FC1 probability in [0, 1] (``--occlusion-format mask``: mono8);
- optionally ``<ns>/depth`` (REP-118 32FC1 metres) and ``<ns>/disparity_image`` (colourised).

Headers are the left image's. ROS 1 input gives a ROS 1 bag; ROS 2 input gives mcap (or sqlite3
with ``--format sqlite3``). The bag appears whole or not at all.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from cot_stereo_ros.choices import backend_for
from cot_stereo_ros.cli_common import add_fusion_flags, add_profile_flags, fusion_options, run_cli
from cot_stereo_ros.profiles import resolve_profile


class InferBagError(ValueError):
    """An infer_bag run that cannot go ahead."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m cot_stereo_ros.infer_bag",
        description="Run the stereo network over a recorded drive and write a bag with the original stereo "
                    "topics plus disparity (stereo_msgs/DisparityImage) and occlusion, for rviz / Foxglove / rqt.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("bags", nargs="+", metavar="BAG", help="ROS 1 .bag file(s), a ROS 2 bag folder, or .db3/.mcap file(s)")
    p.add_argument("--out", required=True, help="output bag (a .bag file for ROS 1 input, a folder for ROS 2); must not exist")
    p.add_argument("--checkpoint", default=None, help="network weights (default: the shipped weights)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    add_profile_flags(p, "write", "accurate")
    p.add_argument("--format", choices=("mcap", "sqlite3"), default="mcap", help="output storage for ROS 2 input")
    p.add_argument("--ns", default=None, help="namespace of the added topics (default: that of the left camera, e.g. /stereo)")
    p.add_argument("--left", default=None, help="left image topic (default: discovered)")
    p.add_argument("--right", default=None, help="right image topic")
    p.add_argument("--left-info", default=None, help="left camera_info topic")
    p.add_argument("--right-info", default=None, help="right camera_info topic")
    p.add_argument("--sync", choices=("exact", "approximate"), default="approximate", help="stamp pairing")
    p.add_argument("--tolerance", type=float, default=0.01, help="approximate sync tolerance (s)")
    p.add_argument("--rectify", choices=("auto", "always", "never"), default="auto", help="rectification")
    p.add_argument("--start", type=float, default=None, help="first second of the bag to process")
    p.add_argument("--end", type=float, default=None, help="last second of the bag to process")
    p.add_argument("--max-pairs", type=int, default=None, help="process at most this many pairs")
    p.add_argument("--occlusion-format", choices=("probability", "mask"), default="probability",
                   help="occlusion as 32FC1 probability or mono8 mask")
    p.add_argument("--occlusion-threshold", type=float, default=0.5, help="mask threshold")
    p.add_argument("--fill-inconsistent", action=argparse.BooleanOptionalAction, default=None,
                   help="fill pixels that fail the left-right check with their background neighbour (default on, "
                        "as in disparity_node, or the profile's)")
    add_fusion_flags(p, sgbm_default="on, as in disparity_node")
    p.add_argument("--lr-blend", type=float, default=None,
                   help="with --fill-inconsistent: weight of the right view's estimate where the views agree "
                        "(default: as in disparity_node)")
    p.add_argument("--depth", action="store_true", help="also write <ns>/depth (REP-118, needs camera_info)")
    p.add_argument("--color", action="store_true", help="also write <ns>/disparity_image (colourised, rgb8)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _namespace(left_topic: str) -> str:
    parts = [p for p in left_topic.split("/") if p]
    for i, part in enumerate(parts):
        if "left" in part.lower() or part in ("image_2", "image_0", "cam0", "infra1"):
            return "/" + "/".join(parts[:i]) if i else "/stereo"
    return "/stereo"


def _header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    from cot_stereo_ros.bags.writer import header

    return header(stamp_ns, frame_id)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.monotonic()
    from cot_stereo_ros.bags.reader import BagError, BagSource, ExtractOptions, no_pairs_message, resolve_bag_paths
    from cot_stereo_ros.bags.writer import DISPARITY, IMAGE, BagWriter
    from cot_stereo_ros.codec import encode_image
    from cot_stereo_ros.outputs import OutputOptions, compute_outputs

    paths = resolve_bag_paths(args.bags)
    ros1 = paths[0].suffix == ".bag"
    fmt = "ros1" if ros1 else args.format
    out = Path(args.out)
    if out.exists():
        raise InferBagError(f"--out {out}: already exists (choose another output path)")
    if args.lr_blend is not None and not 0.0 <= args.lr_blend <= 1.0:
        raise InferBagError(f"--lr-blend must be in [0, 1], got {args.lr_blend}")
    if ros1 and out.suffix != ".bag":
        raise InferBagError(f"--out {out}: the input is ROS 1, so the output is a ROS 1 bag: name it *.bag")
    opts = ExtractOptions(left=args.left, right=args.right, left_info=args.left_info, right_info=args.right_info,
                          sync=args.sync, tolerance_s=args.tolerance, rectify=args.rectify, start_s=args.start,
                          end_s=args.end, min_change=0.0, max_pairs=args.max_pairs)
    want = ["disparity", "occlusion"] + (["depth"] if args.depth else []) + (["disparity_image"] if args.color else [])
    progress = not args.no_progress and sys.stderr.isatty()
    n = 0
    log = logging.getLogger(__name__)
    with BagSource(paths, opts, log=log.info, progress=progress) as src:  # bag problems first, then the model
        from cot_stereo_ros.engine import StereoEngine

        if args.checkpoint is None:
            from cot_stereo_ros.models.checkpoint import default_checkpoint_path

            checkpoint = default_checkpoint_path()
        else:
            checkpoint = Path(args.checkpoint)
            if not checkpoint.is_file():
                raise InferBagError(f"--checkpoint {checkpoint}: no such file")
        blend = {} if args.lr_blend is None else {"lr_blend": args.lr_blend}
        given = {"scale": args.scale, "precision": args.precision, "fill_inconsistent": args.fill_inconsistent,
                 "fuse_sgbm": args.fuse_sgbm, "fuse_bm": args.fuse_bm, "fuse_sgbm_config": args.fuse_sgbm_config}
        res = resolve_profile(args.profile or "accurate", given, device=args.device)
        log.info(res.summary())
        st = res.settings
        if st["occlusion"] == "none":
            want.remove("occlusion")
        try:
            engine = StereoEngine(checkpoint=str(checkpoint), device=args.device, fill_inconsistent=st["fill_inconsistent"],
                                  precision=st["precision"], backend=backend_for(st["precision"]),
                                  scale=1.0 if st["scale"] == "auto" else st["scale"],
                                  occlusion=st["occlusion"], fuse_sgbm=st["fuse_sgbm"], fuse_bm=st["fuse_bm"], **blend,
                                  **(fusion_options(st["fuse_sgbm_config"]) if st["fuse_sgbm"] else {}))
        except ValueError as exc:
            raise InferBagError(str(exc)) from None
        pending = [st["scale"] == "auto"]  # realtime: measured on the first pair, as the node does
        max_disp = float(getattr(engine, "max_disp", None) or getattr(getattr(engine, "model", None), "max_disp", 192.0))
        options = OutputOptions(disparity_range=max_disp, occlusion_format=args.occlusion_format,
                                occlusion_threshold=args.occlusion_threshold)
        ns = (args.ns or _namespace(src.topics.left)).rstrip("/") or ""
        topics = {k: f"{ns}/{k}" for k in want}
        rect_topic = f"{ns}/left/image_rect"
        with BagWriter(out, fmt) as w:
            def copy(conn, t_ns, raw):
                w.write_raw(conn.topic, t_ns, conn.msgtype, raw)

            for pair in src.pairs(tap=copy):
                if pending[0]:
                    pending[0] = False
                    scale, timing = engine.calibrate_scale(pair.left, pair.right)
                    log.info(f"profile realtime: scale {scale:g} (one view no slower than SGBM on this CPU)" +
                             ("; the fusion switched off: with it even the smallest scale was slower than SGBM"
                              if timing.get("fusion_dropped") else ""))
                result = engine.infer(pair.left, pair.right)
                rig = src.report.rig
                if rig is not None and (rig.width, rig.height) != (pair.left.shape[1], pair.left.shape[0]):
                    rig = None
                outs = compute_outputs(result.disparity, rig, options, left_rgb=pair.left,
                                       occlusion=result.occlusion, want=want)
                hdr = _header(pair.stamp_ns, pair.frame_id)
                for name, fields in outs.fields.items():
                    if name == "disparity":
                        msg = {"header": hdr, **fields, "image": {"header": hdr, **fields["image"]}}
                        w.write(topics[name], pair.stamp_ns, DISPARITY, msg)
                    else:
                        w.write(topics[name], pair.stamp_ns, IMAGE, {"header": hdr, **fields})
                if src.report.rectified_by_us:
                    w.write(rect_topic, pair.stamp_ns, IMAGE, {"header": hdr, **encode_image(pair.left, "rgb8")})
                n += 1
            if n == 0:
                raise BagError(no_pairs_message(src.report))
        for line in src.report.summary_lines():
            log.info(line)
    added = ", ".join(topics.values()) + (f", {rect_topic}" if src.report.rectified_by_us else "")
    log.info(f"wrote {out} ({fmt}): {n} pairs, added {added}; took {time.monotonic() - t0:.1f} s")
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    return run_cli(main, argv)


if __name__ == "__main__":
    sys.exit(cli())
