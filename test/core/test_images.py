import numpy as np
import pytest

from arm_ros.core.errors import ImageError
from arm_ros.core.images import RAW_ENCODINGS, decode_image
from arm_ros.io.writer import compressed_msg, image_msg
from arm_ros.testing.synthetic import synthetic_frame


@pytest.mark.parametrize("encoding", sorted(RAW_ENCODINGS))
def test_raw_round_trip(encoding):
    rgb = synthetic_frame(3, 32, 24, camera=1)
    out = decode_image(image_msg(0, rgb, encoding))
    if encoding == "mono8":  # grey: all channels equal the luminance
        assert np.allclose(out[..., 0], out[..., 2]) and out.shape == rgb.shape
    else:
        assert np.array_equal(out, rgb)


def test_row_padding_is_honoured():
    rgb = synthetic_frame(1, 10, 4)
    msg = image_msg(0, rgb, "rgb8")
    padded = np.zeros((4, 40), np.uint8)
    padded[:, :30] = rgb.reshape(4, 30)
    msg.step, msg.data = 40, padded.ravel()
    assert np.array_equal(decode_image(msg), rgb)


@pytest.mark.parametrize("fmt, tol", [("png", 0), ("jpeg", 6)])
def test_compressed_round_trip(fmt, tol):
    rgb = synthetic_frame(5, 64, 48)
    out = decode_image(compressed_msg(0, rgb, fmt))
    assert np.abs(out.astype(int) - rgb).mean() <= tol


def test_resize_to_encoder_size():
    out = decode_image(image_msg(0, synthetic_frame(0, 64, 48), "bgr8"), size=(32, 20))
    assert out.shape == (20, 32, 3)


def test_unknown_encoding_is_named():
    msg = image_msg(0, synthetic_frame(0, 8, 8), "rgb8")
    msg.encoding = "yuv422"
    with pytest.raises(ImageError, match="'yuv422'"):
        decode_image(msg)


def test_short_data_is_reported():
    msg = image_msg(0, synthetic_frame(0, 8, 8), "rgb8")
    msg.data = msg.data[:10]
    with pytest.raises(ImageError, match="does not match its 10 data bytes"):
        decode_image(msg)


def test_corrupt_jpeg_is_reported():
    msg = compressed_msg(0, synthetic_frame(0, 8, 8), "jpeg")
    msg.data = np.frombuffer(b"not a jpeg", np.uint8)
    with pytest.raises(ImageError, match="does not decode"):
        decode_image(msg)


@pytest.mark.parametrize("source, size, factor", [((640, 480), (96, 72), 4), ((640, 480), (224, 224), 2),
                                                   ((224, 224), (224, 224), 1), ((640, 480), (640, 480), 1)])
def test_jpeg_decodes_at_the_largest_scale_that_keeps_the_model_size(source, size, factor):
    """A JPEG for a smaller model decodes at 1/2, 1/4 or 1/8 (never below the model's size) and
    comes out as the full decode + resize would, within JPEG's own error."""
    import cv2

    from arm_ros.core.images import _REDUCED, _reduced_flag, jpeg_size

    rgb = synthetic_frame(2, *source)
    msg = compressed_msg(0, rgb, "jpeg")
    assert jpeg_size(np.frombuffer(msg.data, np.uint8)) == source
    assert _reduced_flag(source, size) == _REDUCED.get(factor, cv2.IMREAD_COLOR)
    full = cv2.resize(cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1], size,
                      interpolation=cv2.INTER_AREA)
    out = decode_image(msg, size)
    assert out.shape == (size[1], size[0], 3)
    assert np.abs(out.astype(int) - full).mean() <= 3


def test_png_and_odd_jpeg_headers_decode_in_full():
    from arm_ros.core.images import jpeg_size

    png = compressed_msg(0, synthetic_frame(1, 64, 48), "png")
    assert jpeg_size(np.frombuffer(png.data, np.uint8)) is None
    assert decode_image(png, (16, 12)).shape == (12, 16, 3)
    assert jpeg_size(np.frombuffer(b"\xff\xd8\x00garbage", np.uint8)) is None
