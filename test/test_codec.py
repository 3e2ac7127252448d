"""The one image codec: round trips for every encoding, padded rows, big-endian, compressed, errors."""
from __future__ import annotations

import array
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from cot_stereo_ros.codec import (
    SUPPORTED_ENCODINGS,
    CodecError,
    decode_any,
    decode_compressed,
    decode_image,
    encode_compressed,
    encode_image,
)

RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, (6, 10, 3), dtype=np.uint8)
SMOOTH = cv2.resize(RNG.integers(0, 256, (6, 8, 3), dtype=np.uint8), (64, 48), interpolation=cv2.INTER_CUBIC)
FLAT = np.zeros((8, 12, 3), np.uint8) + np.array([200, 100, 30], np.uint8)  # one colour


def msg(**fields):
    return SimpleNamespace(**fields)


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad", [0, 5])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "8UC3"])
def test_colour8_round_trip_exact(encoding, pad, big):
    f = encode_image(RGB, encoding, big_endian=big, row_padding=pad)
    assert f["step"] == RGB.shape[1] * (4 if "a" in encoding[3:] else 3) + pad
    np.testing.assert_array_equal(decode_image(msg(**f)), RGB)


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad", [0, 3])
@pytest.mark.parametrize("encoding", ["rgb16", "bgr16", "rgba16", "bgra16"])
def test_colour16_round_trip(encoding, pad, big):
    rgb16 = RNG.integers(0, 65536, (5, 7, 3), dtype=np.uint16)
    f = encode_image(rgb16, encoding, big_endian=big, row_padding=pad)
    native = decode_image(msg(**f), to_rgb8=False)
    assert native.dtype == np.uint16
    order = [2, 1, 0] if encoding.startswith("bgr") else [0, 1, 2]
    np.testing.assert_array_equal(native[:, :, order], rgb16)
    np.testing.assert_array_equal(decode_image(msg(**f)), (rgb16 >> 8).astype(np.uint8))


def test_big_endian_bytes_are_really_big_endian():
    f = encode_image(np.array([[0x0102]], np.uint16), "mono16", big_endian=True)
    assert f["is_bigendian"] == 1 and bytes(f["data"]) == b"\x01\x02"
    f = encode_image(np.array([[0x0102]], np.uint16), "mono16")
    assert bytes(f["data"]) == b"\x02\x01"


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad", [0, 2])
def test_mono_native_values(pad, big):
    m8 = RNG.integers(0, 256, (4, 9), dtype=np.uint8)
    m16 = RNG.integers(0, 65536, (4, 9), dtype=np.uint16)
    f32 = RNG.normal(size=(4, 9)).astype(np.float32)
    for arr, enc in ((m8, "mono8"), (m8, "8UC1"), (m16, "mono16"), (m16, "16UC1"), (f32, "32FC1")):
        f = encode_image(arr, enc, big_endian=big, row_padding=pad)
        out = decode_image(msg(**f), to_rgb8=False)
        assert out.dtype == arr.dtype and out.shape == arr.shape
        np.testing.assert_array_equal(out, arr)
    rgb = decode_image(msg(**encode_image(m16, "mono16", big_endian=big, row_padding=pad)))
    assert rgb.shape == (4, 9, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[:, :, 1], (m16 >> 8).astype(np.uint8))


def test_mono_from_rgb_is_grey():
    f = encode_image(FLAT, "mono8")
    grey = decode_image(msg(**f), to_rgb8=False)
    assert abs(int(grey[0, 0]) - round(0.299 * 200 + 0.587 * 100 + 0.114 * 30)) <= 1
    assert np.all(decode_image(msg(**f)) == grey[0, 0])


@pytest.mark.parametrize("bits", ["8", "16"])
@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_demosaics_to_the_right_colour(pattern, bits):
    enc = f"bayer_{pattern}{bits}"
    f = encode_image(FLAT, enc, big_endian=bits == "16", row_padding=4)
    raw = decode_image(msg(**f), to_rgb8=False)
    assert raw.ndim == 2 and raw.dtype == (np.uint8 if bits == "8" else np.uint16)
    out = decode_image(msg(**f))
    # interior pixels of a one-colour scene come back exactly as that colour
    np.testing.assert_array_equal(out[2:-2, 2:-2], FLAT[2:-2, 2:-2])


def test_bayer_on_a_texture_is_close():
    out = decode_image(msg(**encode_image(SMOOTH, "bayer_rggb8")))
    assert np.abs(out.astype(int) - SMOOTH)[2:-2, 2:-2].mean() < 3


def test_every_supported_encoding_encodes_and_decodes():
    for enc in SUPPORTED_ENCODINGS:
        arr = RNG.normal(size=(3, 4)).astype(np.float32) if enc == "32FC1" else RGB
        out = decode_image(msg(**encode_image(arr, enc)), to_rgb8=enc != "32FC1")
        assert out.shape[:2] == arr.shape[:2], enc


def test_data_as_bytes_list_and_array():
    f = encode_image(RGB, "rgb8")
    for data in (bytes(f["data"]), list(bytes(f["data"])), array.array("B", bytes(f["data"]))):
        np.testing.assert_array_equal(decode_image(msg(**{**f, "data": data})), RGB)


def test_last_row_padding_may_be_omitted():
    f = encode_image(RGB, "rgb8", row_padding=6)
    np.testing.assert_array_equal(decode_image(msg(**{**f, "data": f["data"][:-6]})), RGB)


def test_rosbags_message_objects():
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    Image, Header = ts.types["sensor_msgs/msg/Image"], ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    m = Image(header=Header(stamp=Time(sec=1, nanosec=2), frame_id="cam"), **encode_image(RGB, "bgr8", row_padding=2))
    raw = ts.serialize_cdr(m, "sensor_msgs/msg/Image")
    back = ts.deserialize_cdr(raw, "sensor_msgs/msg/Image")
    np.testing.assert_array_equal(decode_any(back), RGB)


@pytest.mark.parametrize(
    "fields, match",
    [
        (dict(encoding="yuv422"), "unsupported image encoding 'yuv422'"),
        (dict(encoding="weird"), "unsupported image encoding"),
        (dict(step=10), "step 10 is smaller"),
        (dict(data=np.zeros(5, np.uint8)), "needs 180 data bytes, got 5"),
        (dict(data=np.zeros(400, np.uint8)), "needs 180 data bytes, got 400"),
        (dict(height=0), "empty size"),
    ],
)
def test_bad_images_one_line_errors(fields, match):
    f = {**encode_image(RGB, "rgb8"), **fields}
    with pytest.raises(CodecError, match=match) as info:
        decode_image(msg(**f))
    assert "\n" not in str(info.value)


def test_float_image_is_not_rgb():
    with pytest.raises(CodecError, match="not a camera image.*check the topic remapping"):
        decode_image(msg(**encode_image(np.zeros((2, 2), np.float32), "32FC1")))


def test_not_an_image():
    with pytest.raises(CodecError, match="no 'encoding' field"):
        decode_image(object())


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_compressed_round_trip(fmt):
    smooth = SMOOTH
    form, data = encode_compressed(smooth, fmt)
    assert form == f"rgb8; {fmt} compressed bgr8"
    out = decode_compressed(msg(format=form, data=np.frombuffer(data, np.uint8)))
    if fmt == "png":
        np.testing.assert_array_equal(out, smooth)
    else:
        assert np.abs(out.astype(int) - smooth).mean() < 4
    grey_form, grey = encode_compressed(smooth[:, :, 0], fmt)
    g = decode_any(msg(format=grey_form, data=grey))
    assert g.shape == smooth.shape


def test_compressed_errors():
    with pytest.raises(CodecError, match="not a decodable"):
        decode_compressed(msg(format="jpeg", data=b"garbage bytes"))
    with pytest.raises(CodecError, match="no data"):
        decode_compressed(msg(format="png", data=b""))
    with pytest.raises(CodecError, match="compressedDepth"):
        decode_compressed(msg(format="16UC1; compressedDepth png", data=b"x"))
    with pytest.raises(CodecError, match="unsupported compression"):
        encode_compressed(RGB, "webp2")


def test_encode_errors():
    with pytest.raises(CodecError, match="unsupported image encoding"):
        encode_image(RGB, "nv12")
    with pytest.raises(CodecError, match="32FC1 needs an HxW"):
        encode_image(RGB, "32FC1")
    with pytest.raises(CodecError, match="convert to uint8"):
        encode_image(RGB.astype(np.float64), "rgb8")
