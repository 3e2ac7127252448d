"""Entry point of the ``disparity_node`` executable (``ros2 run cot_stereo_ros disparity_node``).

``--help`` is answered before rclpy or torch is imported, so it is instant and works without a
ROS environment.
"""
from __future__ import annotations

import argparse
import sys

USAGE = """\
disparity_node: learned stereo disparity, occlusion, depth and point clouds.

Subscribes  left/image_rect, right/image_rect (sensor_msgs/Image; CompressedImage on
            <topic>/compressed with -p image_transport:=compressed), left/camera_info,
            right/camera_info
Publishes   disparity (stereo_msgs/DisparityImage), occlusion, depth (REP-118), points2,
            disparity_image (optional), /diagnostics

Parameters (defaults in config/disparity_node.yaml): checkpoint, backend (torch|onnxruntime),
device (cpu|cuda), threads, scale, fill_inconsistent, lr_blend, image_transport, approximate_sync,
approximate_sync_tolerance_seconds, queue_size, lazy, outputs.*, occlusion.*, point_cloud.rgb,
diagnostics_period, warn_throttle_seconds; qos_overrides.<topic>.<publisher|subscription>.*

ROS arguments follow --ros-args, e.g.
  disparity_node --ros-args -p scale:=0.5 -r left/image_rect:=/cam/left/image_rect \\
      -r right/image_rect:=/cam/right/image_rect -r left/camera_info:=/cam/left/camera_info \\
      -r right/camera_info:=/cam/right/camera_info
"""


def parse_args(argv: list[str]) -> argparse.Namespace:
    """Parse the non-ROS part of the command line (everything before ``--ros-args``)."""
    own = argv[: argv.index("--ros-args")] if "--ros-args" in argv else argv
    parser = argparse.ArgumentParser(
        prog="disparity_node", description=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    return parser.parse_args(own)


def main(argv: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or ROS shutdown; 0 on a clean exit, 2 on a bad configuration."""
    argv = sys.argv[1:] if argv is None else argv
    parse_args(argv)

    import rclpy  # noqa: PLC0415  (after parsing: --help stays fast)
    from rclpy.executors import ExternalShutdownException

    from cot_stereo_ros.config import ConfigError
    from cot_stereo_ros.ros.node import DisparityNode, NodeConfigError, node_executor

    rclpy.init(args=["disparity_node", *argv])
    node = None
    executor = node_executor()
    try:
        try:
            node = DisparityNode()
        except (NodeConfigError, ConfigError) as exc:
            print(f"disparity_node: {exc}", file=sys.stderr)
            return 2
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
