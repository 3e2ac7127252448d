"""Replay stereo pairs over ROS 2 topics to a disparity node and collect what it publishes.

Used by the demo (and usable by benchmarks): a probe node that publishes left/right images and
camera_info with identical stamps, the way a driver or ``ros2 bag play`` would, and waits for the
node's outputs of that stamp.
"""
from __future__ import annotations

import threading
import time
from typing import Any, Iterable

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from cot_stereo_ros.codec import encode_image
from cot_stereo_ros.ros.messages import camera_info_msg, image_msg, make_header
from cot_stereo_ros.ros.node import node_executor

OUTPUT_TYPES = {"disparity": DisparityImage, "occlusion": Image, "depth": Image, "points2": PointCloud2,
                "disparity_image": Image}
_RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)


def _stamp_ns(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class StereoReplay:
    """Spin ``nodes`` (e.g. a DisparityNode) with a probe that publishes pairs and collects outputs."""

    def __init__(self, context: Any, nodes: Iterable[Node] = (), outputs: Iterable[str] = ("disparity",),
                 frame_id: str = "left_camera_optical_frame") -> None:
        self.frame_id = frame_id
        self.probe = rclpy.create_node("stereo_replay", context=context)
        self.pubs = {s: self.probe.create_publisher(Image, f"{s}/image_rect", _RELIABLE) for s in ("left", "right")}
        self.info_pubs = {s: self.probe.create_publisher(CameraInfo, f"{s}/camera_info", _RELIABLE)
                          for s in ("left", "right")}
        self.received: dict[str, dict[int, Any]] = {}
        self._lock = threading.Lock()
        for name in outputs:
            self.received[name] = {}
            self.probe.create_subscription(OUTPUT_TYPES[name], name, self._store(name), _RELIABLE)
        self.executor = node_executor(context)
        for n in (*nodes, self.probe):
            self.executor.add_node(n)
        self._thread = threading.Thread(target=self.executor.spin, name="stereo_replay", daemon=True)
        self._thread.start()

    def _store(self, name: str):
        def cb(msg: Any) -> None:
            with self._lock:
                self.received[name][_stamp_ns(msg)] = msg
        return cb

    def wait_connected(self, timeout: float = 20.0) -> None:
        """Block until every publisher and output subscription has matched a peer."""
        subs = [s for s in self.probe.subscriptions]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pubs_ok = all(p.get_subscription_count() > 0 for p in [*self.pubs.values(), *self.info_pubs.values()])
            subs_ok = all(self.probe.count_publishers(s.topic_name) > 0 for s in subs)
            if pubs_ok and subs_ok:
                return
            time.sleep(0.05)
        raise TimeoutError("no disparity node answered on the stereo topics within "
                           f"{timeout:.0f} s (check remappings and ROS_DOMAIN_ID)")

    def send(self, stamp_ns: int, left: np.ndarray, right: np.ndarray, rig: Any | None,
             timeout: float = 60.0) -> dict[str, Any]:
        """Publish one pair (camera_info first) and return the outputs of that stamp."""
        header = make_header(stamp_ns, self.frame_id)
        if rig is not None:
            li, ri = rig.camera_info_fields()
            self.info_pubs["left"].publish(camera_info_msg(li, header))
            self.info_pubs["right"].publish(camera_info_msg(ri, header))
            time.sleep(0.05)  # camera_info before images, as a driver sends it
        self.pubs["left"].publish(image_msg(encode_image(left, "rgb8"), header))
        self.pubs["right"].publish(image_msg(encode_image(right, "rgb8"), header))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if all(stamp_ns in got for got in self.received.values()):
                    return {name: got.pop(stamp_ns) for name, got in self.received.items()}
            time.sleep(0.01)
        raise TimeoutError(f"no outputs for the pair stamped {stamp_ns} ns within {timeout:.0f} s")

    def close(self) -> None:
        self.executor.shutdown()
        self._thread.join(5)
        self.probe.destroy_node()
