"""Stereo geometry from a camera_info pair: the one place f, baseline, cx offset and rectification
come from (the node, the bag tools and the writers all read them here).

Conventions (ROS sensor_msgs/CameraInfo, REP-104):
- the rectified intrinsics are the P matrices; ``fx = P[0,0]``, ``fy = P[1,1]``, ``cx = P[0,2]``,
  ``cy = P[1,2]`` of the left camera;
- the baseline comes from the RIGHT camera's P: ``Tx = P_right[0,3] = -fx * B``, so
  ``B = -Tx / fx`` (DisparityImage's ``t``); ``f`` is the right camera's fx;
- verged rigs have different principal points after rectification; ``cx_offset = cx_l - cx_r``
  is what DisparityImage subtracts: ``d = x_l - x_r - (cx_l - cx_r)``;
- images are "raw" (need rectifying) when any distortion coefficient is non-zero or R != I.

Works on any object with CameraInfo fields, ROS 2 names (``k d r p``, rclpy and rosbags) or
ROS 1 names (``K D R P``, rosbags reading a ROS 1 bag).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import cv2
import numpy as np


class GeometryError(ValueError):
    """A camera_info pair (or an image for it) that does not describe a usable stereo rig."""


def _get(msg: Any, name: str) -> Any:
    for n in (name, name.upper(), name.lower()):
        if hasattr(msg, n):
            return getattr(msg, n)
    raise GeometryError(f"camera_info has no {name!r} field (not a sensor_msgs CameraInfo?)")


def _matrix(msg: Any, name: str, shape: tuple[int, int], side: str) -> np.ndarray:
    values = np.asarray(_get(msg, name), dtype=np.float64).reshape(-1)
    if values.size != shape[0] * shape[1]:
        raise GeometryError(f"{side} camera_info {name.upper()} has {values.size} values, expected {shape[0] * shape[1]}")
    return values.reshape(shape)


@dataclasses.dataclass
class CameraModel:
    """One camera's calibration, as in CameraInfo (K, D, R, P, distortion model, size)."""

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    P: np.ndarray
    distortion_model: str = "plumb_bob"

    @classmethod
    def from_camera_info(cls, msg: Any, side: str = "") -> "CameraModel":
        width, height = int(_get(msg, "width")), int(_get(msg, "height"))
        P = _matrix(msg, "p", (3, 4), side)
        K = _matrix(msg, "k", (3, 3), side)
        R = _matrix(msg, "r", (3, 3), side)
        D = np.asarray(_get(msg, "d"), dtype=np.float64).reshape(-1)
        if not np.any(K):  # uncalibrated-but-rectified drivers leave K zero: the image is P's
            K = P[:, :3].copy()
        if not np.any(R):
            R = np.eye(3)
        model = str(_get(msg, "distortion_model") or "plumb_bob")
        cam = cls(width, height, K, D, R, P, model)
        cam.validate(side)
        return cam

    def validate(self, side: str = "") -> None:
        name = f"{side} camera_info".strip()
        if self.width <= 0 or self.height <= 0:
            raise GeometryError(f"{name} has an empty image size {self.width}x{self.height}")
        if not (self.P[0, 0] > 0 and self.P[1, 1] > 0):
            raise GeometryError(
                f"{name} P has no focal length (P[0,0]={self.P[0, 0]:g}, P[1,1]={self.P[1, 1]:g}): not calibrated")
        if not np.all(np.isfinite(self.P)) or not np.all(np.isfinite(self.K)) or not np.all(np.isfinite(self.D)):
            raise GeometryError(f"{name} has non-finite calibration values")

    @property
    def is_rectified(self) -> bool:
        return not np.any(self.D) and np.allclose(self.R, np.eye(3), atol=1e-9)

    def fields(self) -> dict[str, Any]:
        """CameraInfo fields with ROS 2 names (k, d, r, p as flat lists)."""
        return {
            "width": int(self.width),
            "height": int(self.height),
            "distortion_model": self.distortion_model,
            "d": [float(x) for x in self.D],
            "k": [float(x) for x in self.K.reshape(-1)],
            "r": [float(x) for x in self.R.reshape(-1)],
            "p": [float(x) for x in self.P.reshape(-1)],
        }

    def scaled(self, s: float) -> "CameraModel":
        """The same camera for the image resized by ``s`` (pixel-centre aligned, as cv2.resize)."""
        A = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])
        return CameraModel(
            int(round(self.width * s)), int(round(self.height * s)), A @ self.K, self.D.copy(), self.R.copy(),
            A @ self.P, self.distortion_model,
        )

    def rectify_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps from the rectified image (P) to the raw image (K, D, R)."""
        size = (self.width, self.height)
        newP = self.P[:, :3]
        if self.distortion_model == "equidistant":
            return cv2.fisheye.initUndistortRectifyMap(self.K, self.D[:4], self.R, newP, size, cv2.CV_32FC1)
        return cv2.initUndistortRectifyMap(self.K, self.D, self.R, newP, size, cv2.CV_32FC1)

    def raw_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of ``rectify_maps``: for each raw pixel, where it lies in the rectified image."""
        xs, ys = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        pts = np.stack([xs, ys], axis=-1).reshape(-1, 1, 2)
        if self.distortion_model == "equidistant":
            und = cv2.fisheye.undistortPoints(pts, self.K, self.D[:4], R=self.R, P=self.P[:, :3])
        else:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
            und = cv2.undistortPoints(pts, self.K, self.D, R=self.R, P=self.P[:, :3], criteria=crit)
        und = und.reshape(self.height, self.width, 2).astype(np.float32)
        return und[..., 0].copy(), und[..., 1].copy()


@dataclasses.dataclass
class StereoRig:
    """A calibrated stereo pair. ``fx, fy, cx, cy`` are the left rectified intrinsics."""

    left: CameraModel
    right: CameraModel
    _maps: Any = dataclasses.field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if (self.left.width, self.left.height) != (self.right.width, self.right.height):
            raise GeometryError(
                f"left camera_info is {self.left.width}x{self.left.height} but right is "
                f"{self.right.width}x{self.right.height}"
            )
        if self.baseline < 0:
            raise GeometryError(
                f"right camera_info P[0,3] = {self.right.P[0, 3]:g} > 0 gives a negative baseline "
                f"({self.baseline:g} m): are left and right swapped?"
            )

    # --- construction -----------------------------------------------------------------------
    @classmethod
    def from_camera_info(cls, left_info: Any, right_info: Any) -> "StereoRig":
        """The rig of a left/right CameraInfo pair (rclpy or rosbags, ROS 1 or ROS 2 field names)."""
        return cls(CameraModel.from_camera_info(left_info, "left"), CameraModel.from_camera_info(right_info, "right"))

    @classmethod
    def synthetic(
        cls,
        f: float,
        baseline: float,
        width: int,
        height: int,
        cx: float | None = None,
        cy: float | None = None,
        cx_offset: float = 0.0,
        distortion: tuple[float, ...] | None = None,
        rotation_deg: float = 0.0,
    ) -> "StereoRig":
        """A rig from scratch: focal length (px), baseline (m), image size.

        ``distortion`` (plumb_bob k1 k2 p1 p2 k3) and ``rotation_deg`` (a small rectifying rotation
        R, opposite for the two cameras) make the images raw: ``unrectify`` produces raw images
        from rectified ones and ``rectify`` recovers them. ``cx_offset`` makes a verged rig.
        """
        if not (f > 0 and width > 0 and height > 0 and baseline >= 0):
            raise GeometryError(f"synthetic rig needs f > 0, baseline >= 0 and a size, got f={f}, B={baseline}, {width}x{height}")
        cx = (width - 1) / 2.0 if cx is None else float(cx)
        cy = (height - 1) / 2.0 if cy is None else float(cy)
        D = np.asarray(distortion if distortion is not None else [0.0] * 5, dtype=np.float64)
        cams = []
        for i, sign in enumerate((1.0, -1.0)):
            cxi = cx - cx_offset * i
            P = np.array([[f, 0, cxi, -f * baseline * i], [0, f, cy, 0], [0, 0, 1, 0]], dtype=np.float64)
            R = cv2.Rodrigues(np.array([0.3, 1.0, 0.2]) * np.deg2rad(rotation_deg) * sign / np.linalg.norm([0.3, 1.0, 0.2]))[0]
            K = np.array([[f * 1.01, 0, cxi + 1.5 * sign], [0, f * 0.99, cy - 1.0], [0, 0, 1]]
                         ) if (np.any(D) or rotation_deg) else P[:, :3].copy()
            cams.append(CameraModel(int(width), int(height), K, D.copy(), R, P))
        return cls(cams[0], cams[1])

    def camera_info_fields(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """(left, right) CameraInfo fields (ROS 2 names), e.g. to write a bag."""
        return self.left.fields(), self.right.fields()

    # --- the numbers consumers need -------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.left.width

    @property
    def height(self) -> int:
        return self.left.height

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.left.width, self.left.height

    @property
    def fx(self) -> float:
        return float(self.left.P[0, 0])

    @property
    def fy(self) -> float:
        return float(self.left.P[1, 1])

    @property
    def cx(self) -> float:
        return float(self.left.P[0, 2])

    @property
    def cy(self) -> float:
        return float(self.left.P[1, 2])

    @property
    def f(self) -> float:
        """DisparityImage ``f``: the right camera's rectified fx."""
        return float(self.right.P[0, 0])

    @property
    def Tx(self) -> float:
        return float(self.right.P[0, 3])

    @property
    def baseline(self) -> float:
        """DisparityImage ``t`` (metres): ``-Tx / fx`` of the right P."""
        return -self.Tx / float(self.right.P[0, 0])

    @property
    def t(self) -> float:
        return self.baseline

    @property
    def cx_offset(self) -> float:
        """``cx_l - cx_r`` (px): subtracted from x_l - x_r in DisparityImage (0 for parallel rigs)."""
        return float(self.left.P[0, 2] - self.right.P[0, 2])

    @property
    def is_rectified(self) -> bool:
        """True when both cameras have zero distortion and R == I (images pass through)."""
        return self.left.is_rectified and self.right.is_rectified

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """Z = f * t / (d - cx_offset) for raw disparity d = x_l - x_r; NaN where not positive."""
        d = np.asarray(disparity, dtype=np.float32) - np.float32(self.cx_offset)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(self.f * self.baseline) / d
        z[~(d > 0)] = np.nan
        return z

    # --- images -------------------------------------------------------------------------------
    def _check(self, img: np.ndarray, side: str) -> None:
        if img.shape[0] != self.height or img.shape[1] != self.width:
            raise GeometryError(
                f"{side} image is {img.shape[1]}x{img.shape[0]} but its camera_info says {self.width}x{self.height}"
            )

    def rectify(self, left: np.ndarray, right: np.ndarray, force: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right); already rectified images pass through unless ``force``.

        The remap maps are computed once per rig and reused.
        """
        self._check(left, "left")
        self._check(right, "right")
        if self.is_rectified and not force:
            return left, right
        if self._maps is None:
            self._maps = (self.left.rectify_maps(), self.right.rectify_maps())
        (lx, ly), (rx, ry) = self._maps
        return (
            cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        )

    def unrectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw images that ``rectify`` turns back into ``left, right`` (writers of test bags)."""
        self._check(left, "left")
        self._check(right, "right")
        (lx, ly), (rx, ry) = self.left.raw_maps(), self.right.raw_maps()
        return (
            cv2.remap(left, lx, ly, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
            cv2.remap(right, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
        )

    def rectified(self) -> "StereoRig":
        """The rig of the rectified images (K = P, D = 0, R = I)."""
        cams = []
        for c in (self.left, self.right):
            cams.append(CameraModel(c.width, c.height, c.P[:, :3].copy(), np.zeros(5), np.eye(3), c.P.copy(), "plumb_bob"))
        return StereoRig(cams[0], cams[1])

    def scaled(self, s: float) -> "StereoRig":
        """The rig for images resized by ``s`` (inference at reduced resolution): f, cx, cy and
        the cx offset scale with the image, the baseline does not; disparities scale by ``s``."""
        if not s > 0:
            raise GeometryError(f"scale must be > 0, got {s}")
        return StereoRig(self.left.scaled(s), self.right.scaled(s))
