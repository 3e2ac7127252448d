"""The one image codec: sensor_msgs Image / CompressedImage fields <-> numpy.

Works on any object with the sensor_msgs fields (rclpy messages, rosbags messages, a
SimpleNamespace in tests): nothing here imports rclpy or rosbags. Used by the node (live topics),
the bag reader (recorded drives) and the bag writers / publishers (encoders).

Decoding honours ``step`` (row padding) and ``is_bigendian``; bayer encodings are demosaiced with
OpenCV. ``decode_image(msg)`` gives the project's image convention (HxWx3 uint8 RGB);
``decode_image(msg, to_rgb8=False)`` gives the native values (e.g. uint16 for mono16, float32 for
32FC1, the raw mosaic for bayer).

Encoders return plain values: ``encode_image`` a dict of Image fields whose ``data`` is a 1-D
uint8 numpy array (what rosbags message classes take; for an rclpy message use
``array.array("B", data.tobytes())`` or ``data.tobytes()``), ``encode_compressed`` the
CompressedImage ``(format, bytes)``.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import cv2
import numpy as np


class CodecError(ValueError):
    """An image message that cannot be decoded (or an array that cannot be encoded)."""


class _Enc(NamedTuple):
    channels: int
    dtype: str  # numpy base type ('u1', 'u2', 'f4')
    layout: str  # 'mono', 'rgb', 'bgr', 'rgba', 'bgra', 'bayer', 'float'


ENCODINGS: dict[str, _Enc] = {
    "mono8": _Enc(1, "u1", "mono"),
    "8UC1": _Enc(1, "u1", "mono"),
    "mono16": _Enc(1, "u2", "mono"),
    "16UC1": _Enc(1, "u2", "mono"),
    "rgb8": _Enc(3, "u1", "rgb"),
    "bgr8": _Enc(3, "u1", "bgr"),
    "8UC3": _Enc(3, "u1", "bgr"),  # OpenCV's default channel order, as cv_bridge treats it
    "rgba8": _Enc(4, "u1", "rgba"),
    "bgra8": _Enc(4, "u1", "bgra"),
    "rgb16": _Enc(3, "u2", "rgb"),
    "bgr16": _Enc(3, "u2", "bgr"),
    "rgba16": _Enc(4, "u2", "rgba"),
    "bgra16": _Enc(4, "u2", "bgra"),
    "32FC1": _Enc(1, "f4", "float"),
}
for _pat in ("rggb", "bggr", "gbrg", "grbg"):
    ENCODINGS[f"bayer_{_pat}8"] = _Enc(1, "u1", "bayer")
    ENCODINGS[f"bayer_{_pat}16"] = _Enc(1, "u2", "bayer")

# OpenCV 4.5+/5 names the pattern by its top-left 2x2 block, the same way ROS does.
_BAYER_TO_RGB = {
    "rggb": cv2.COLOR_BayerRGGB2RGB,
    "bggr": cv2.COLOR_BayerBGGR2RGB,
    "gbrg": cv2.COLOR_BayerGBRG2RGB,
    "grbg": cv2.COLOR_BayerGRBG2RGB,
}
# Position (row, col) of R, G1, G2, B in the 2x2 block, for mosaicing in the encoder.
_BAYER_SITES = {
    "rggb": {"r": (0, 0), "b": (1, 1)},
    "bggr": {"r": (1, 1), "b": (0, 0)},
    "gbrg": {"r": (1, 0), "b": (0, 1)},
    "grbg": {"r": (0, 1), "b": (1, 0)},
}

SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(ENCODINGS)


def _field(msg: Any, name: str) -> Any:
    try:
        return getattr(msg, name)
    except AttributeError:
        raise CodecError(f"message has no {name!r} field (not a sensor_msgs Image?)") from None


def _as_bytes(data: Any) -> np.ndarray:
    """The message's data as a flat uint8 array, without copying where the buffer allows."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype != np.uint8 else data.reshape(-1)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a list of ints
        return np.asarray(data, dtype=np.uint8)


def _encoding_info(encoding: str) -> _Enc:
    info = ENCODINGS.get(encoding)
    if info is None:
        info = ENCODINGS.get(encoding.lower()) if encoding.lower() != encoding else None
    if info is None:
        raise CodecError(
            f"unsupported image encoding {encoding!r} (supported: {', '.join(SUPPORTED_ENCODINGS)})"
        )
    return info


def _canonical(encoding: str) -> str:
    return encoding if encoding in ENCODINGS else encoding.lower()


def decode_image(msg: Any, to_rgb8: bool = True) -> np.ndarray:
    """Decode a sensor_msgs/Image (any object with its fields) to numpy.

    ``to_rgb8=True``: HxWx3 uint8 RGB for every colour, mono and bayer encoding (16-bit values
    are scaled by 1/256; alpha dropped; bayer demosaiced). 32FC1 has no colour meaning and raises.
    ``to_rgb8=False``: native values in native byte order: HxW for one channel, HxWxC for colour
    in the message's own channel order, dtype uint8/uint16/float32.
    """
    encoding = str(_field(msg, "encoding"))
    height, width = int(_field(msg, "height")), int(_field(msg, "width"))
    step = int(_field(msg, "step"))
    big = bool(getattr(msg, "is_bigendian", 0))
    info = _encoding_info(encoding)
    encoding = _canonical(encoding)
    if height <= 0 or width <= 0:
        raise CodecError(f"{encoding} image has an empty size {width}x{height}")
    itemsize = np.dtype(info.dtype).itemsize
    row_bytes = width * info.channels * itemsize
    if step < row_bytes:
        raise CodecError(f"{encoding} image step {step} is smaller than width*bytes_per_pixel = {row_bytes}")
    buf = _as_bytes(_field(msg, "data"))
    need = step * (height - 1) + row_bytes
    if buf.size < need or buf.size > step * height:
        raise CodecError(
            f"{encoding} {width}x{height} image with step {step} needs {step * height} data bytes, got {buf.size}"
        )
    if buf.size < step * height:  # last row's padding omitted: pad so the strided view is uniform
        buf = np.concatenate([buf, np.zeros(step * height - buf.size, np.uint8)])
    rows = buf[: step * height].reshape(height, step)[:, :row_bytes]
    dtype = np.dtype(info.dtype).newbyteorder(">" if big else "<")
    arr = np.ascontiguousarray(rows).view(dtype).reshape(height, width, info.channels)
    arr = arr.astype(np.dtype(info.dtype), copy=False)  # native byte order
    if info.channels == 1:
        arr = arr[:, :, 0]
    if not to_rgb8:
        return arr
    return _native_to_rgb8(arr, encoding, info)


def _native_to_rgb8(arr: np.ndarray, encoding: str, info: _Enc) -> np.ndarray:
    if info.layout == "float":
        raise CodecError(f"{encoding} holds measurements (depth, disparity), not a camera image: the stereo inputs "
                         "must be camera images (rgb8, bgr8, mono8, mono16, bayer_*, yuv422, ...); check the topic "
                         "remapping (from Python, decode_image(msg, to_rgb8=False) returns the values)")
    if info.layout == "bayer":
        rgb = cv2.cvtColor(np.ascontiguousarray(arr), _BAYER_TO_RGB[encoding[6:10]])
    elif info.layout == "mono":
        rgb = np.repeat(arr[:, :, None], 3, axis=2)
    elif info.layout in ("rgb", "rgba"):
        rgb = arr[:, :, :3]
    else:  # bgr, bgra
        rgb = arr[:, :, 2::-1]
    if rgb.dtype == np.uint16:
        rgb = (rgb >> 8).astype(np.uint8)
    return np.ascontiguousarray(rgb)


def _rgb_input(array: np.ndarray, encoding: str) -> np.ndarray:
    """HxWx3 RGB (or HxWx4 RGBA) colour input; a 2-D array is grey, replicated."""
    if array.ndim == 2:
        return np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        return array
    raise CodecError(f"cannot encode an array of shape {array.shape} as {encoding}: expected HxWx3 RGB or HxW")


def _to_depth(array: np.ndarray, dtype: str, encoding: str) -> np.ndarray:
    """uint8 <-> uint16 as the encoding needs (8 -> 16 bit scales by 257)."""
    if dtype == "u1":
        if array.dtype == np.uint8:
            return array
        if array.dtype == np.bool_:
            return array.astype(np.uint8) * 255
        raise CodecError(f"cannot encode {array.dtype} values as 8-bit {encoding}: convert to uint8 first")
    if array.dtype == np.uint16:
        return array
    if array.dtype == np.uint8:
        return array.astype(np.uint16) * 257
    raise CodecError(f"cannot encode {array.dtype} values as 16-bit {encoding}: convert to uint16 first")


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    h, w = rgb.shape[:2]
    out = rgb[:, :, 1].copy()  # green everywhere, then R and B on their sites
    sites = _BAYER_SITES[pattern]
    (ry, rx), (by, bx) = sites["r"], sites["b"]
    out[ry:h:2, rx:w:2] = rgb[ry:h:2, rx:w:2, 0]
    out[by:h:2, bx:w:2] = rgb[by:h:2, bx:w:2, 2]
    return out


def encode_image(array: np.ndarray, encoding: str, big_endian: bool = False, row_padding: int = 0) -> dict[str, Any]:
    """Encode a numpy image as sensor_msgs/Image fields.

    Colour input is RGB (HxWx3, or HxWx4 RGBA) in the project's convention and is converted to
    the encoding's channel order (grey for mono*, a mosaic for bayer_*); a 2-D array is taken as
    the native single-channel values (grey, a raw mosaic, or 32FC1 values). 8-bit input to a
    16-bit encoding is scaled by 257. ``row_padding`` bytes are added to each row (``step``),
    ``big_endian`` sets ``is_bigendian`` and the byte order; both exist to test decoders.
    Returns ``dict(height, width, encoding, is_bigendian, step, data)``, data a flat uint8 array.
    """
    info = _encoding_info(encoding)
    encoding = _canonical(encoding)
    array = np.asarray(array)
    if array.ndim not in (2, 3) or array.shape[0] == 0 or array.shape[1] == 0:
        raise CodecError(f"cannot encode an array of shape {array.shape} as {encoding}")
    if info.layout == "float":
        if array.ndim != 2:
            raise CodecError(f"{encoding} needs an HxW array, got shape {array.shape}")
        native = array.astype(np.float32)
    elif info.layout in ("mono", "bayer"):
        if array.ndim == 2:
            native = _to_depth(array, info.dtype, encoding)
        else:
            rgb = _to_depth(_rgb_input(array, encoding)[:, :, :3], info.dtype, encoding)
            if info.layout == "mono":
                native = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
            else:
                native = _mosaic(rgb, encoding[6:10])
    else:
        rgb = _to_depth(_rgb_input(array, encoding), info.dtype, encoding)
        if rgb.shape[2] == 3 and info.channels == 4:
            alpha = np.full(rgb.shape[:2] + (1,), np.iinfo(rgb.dtype).max, rgb.dtype)
            rgb = np.concatenate([rgb, alpha], axis=2)
        rgb = rgb[:, :, : info.channels]
        native = rgb[:, :, [2, 1, 0] + ([3] if info.channels == 4 else [])] if info.layout.startswith("bgr") else rgb
    height, width = native.shape[:2]
    dtype = np.dtype(info.dtype).newbyteorder(">" if big_endian else "<")
    rows = np.ascontiguousarray(native.astype(dtype, copy=False)).view(np.uint8).reshape(height, -1)
    if row_padding:
        rows = np.concatenate([rows, np.zeros((height, int(row_padding)), np.uint8)], axis=1)
    return {
        "height": int(height),
        "width": int(width),
        "encoding": encoding,
        "is_bigendian": int(bool(big_endian)),
        "step": int(rows.shape[1]),
        "data": np.ascontiguousarray(rows).reshape(-1),
    }


def decode_compressed(msg: Any, to_rgb8: bool = True) -> np.ndarray:
    """Decode a sensor_msgs/CompressedImage (JPEG or PNG) to HxWx3 uint8 RGB.

    ``to_rgb8=False`` keeps what the file holds: HxW for grey, uint16 for 16-bit PNG, RGB order
    for colour. compressedDepth (image_transport's depth codec) is not an image here and raises.
    """
    fmt = str(_field(msg, "format")).lower()
    if "compresseddepth" in fmt:
        raise CodecError(f"unsupported CompressedImage format {fmt!r} (compressedDepth is not a camera image)")
    buf = _as_bytes(_field(msg, "data"))
    if buf.size == 0:
        raise CodecError("CompressedImage has no data")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CodecError(f"CompressedImage data ({buf.size} bytes, format {fmt!r}) is not a decodable JPEG/PNG")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if not to_rgb8:
        return img
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise CodecError(f"CompressedImage decodes to {img.dtype}, not an 8/16-bit image")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, :3])


def encode_compressed(array: np.ndarray, fmt: str = "jpeg", quality: int = 95) -> tuple[str, bytes]:
    """Encode an RGB (HxWx3) or grey (HxW) uint8 image as CompressedImage ``(format, data)``.

    The format string follows image_transport's compressed plugin ("rgb8; jpeg compressed bgr8").
    """
    fmt = fmt.lower()
    if fmt not in ("jpeg", "jpg", "png"):
        raise CodecError(f"unsupported compression format {fmt!r} (use jpeg or png)")
    array = np.asarray(array)
    if array.dtype != np.uint8 or array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise CodecError(f"encode_compressed needs HxWx3 or HxW uint8, got {array.dtype} {array.shape}")
    ext, params = (".png", []) if fmt == "png" else (".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    name = "png" if fmt == "png" else "jpeg"
    if array.ndim == 3:
        ok, buf = cv2.imencode(ext, cv2.cvtColor(array, cv2.COLOR_RGB2BGR), params)
        fmt_str = f"rgb8; {name} compressed bgr8"
    else:
        ok, buf = cv2.imencode(ext, array, params)
        fmt_str = f"mono8; {name} compressed mono8"
    if not ok:
        raise CodecError(f"OpenCV could not encode a {array.shape} image as {name}")
    return fmt_str, buf.tobytes()


def is_compressed(msg: Any) -> bool:
    """True for a CompressedImage-like object (has ``format``, no ``encoding``)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def decode_any(msg: Any, to_rgb8: bool = True) -> np.ndarray:
    """Decode an Image or a CompressedImage, whichever ``msg`` is."""
    return decode_compressed(msg, to_rgb8) if is_compressed(msg) else decode_image(msg, to_rgb8)
