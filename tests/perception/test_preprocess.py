from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from perception.errors import DecodeError, ImageTooLargeError, InputError, UnsupportedFormatError
from perception.preprocess import Preprocessor, decode_image

PRE = Preprocessor(height=72, width=128)


def _encode(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, fmt, **kw)
    return buf.getvalue()


@pytest.mark.parametrize("mode", ["RGB", "L", "RGBA", "P", "LA", "I;16", "1"])
@pytest.mark.parametrize("size", [(360, 200), (7, 3), (1, 1), (1000, 1000)])
def test_any_png_mode_and_size_becomes_the_model_input(mode, size):
    img = Image.new("RGB", size, (120, 60, 30)).convert(mode)
    x = PRE(_encode(img, "PNG"))
    assert x.shape == (3, 72, 128) and x.dtype == np.float32 and np.isfinite(x).all()


def test_jpeg_and_grayscale_are_accepted():
    rgb = (np.random.default_rng(0).random((200, 360, 3)) * 255).astype(np.uint8)
    x = PRE(_encode(Image.fromarray(rgb), "JPEG", quality=95))
    assert x.shape == (3, 72, 128)
    gray = PRE(_encode(Image.fromarray(rgb[..., 0]), "PNG"))
    assert np.allclose(gray[0] * PRE.std[0] + PRE.mean[0], gray[1] * PRE.std[1] + PRE.mean[1], atol=1e-6)


def test_bytes_and_array_give_the_same_tensor():
    rgb = (np.random.default_rng(1).random((200, 360, 3)) * 255).astype(np.uint8)
    a = PRE(rgb)
    b = PRE(_encode(Image.fromarray(rgb), "PNG"))
    c = PRE.batch(rgb[None])[0]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    # standardization: a mid-grey image maps near zero
    grey = PRE(np.full((10, 10, 3), round(255 * PRE.mean[0]), np.uint8))
    assert np.abs(grey).max() < 0.05


def test_arrays_of_other_layouts():
    assert PRE(np.zeros((30, 40), np.uint8)).shape == (3, 72, 128)
    assert PRE(np.zeros((30, 40, 1), np.uint8)).shape == (3, 72, 128)
    assert PRE(np.zeros((30, 40, 4), np.uint8)).shape == (3, 72, 128)
    with pytest.raises(DecodeError, match="uint8"):
        PRE(np.zeros((30, 40, 3), np.float32))
    with pytest.raises(DecodeError, match=r"got \(30, 40, 2\)"):
        PRE(np.zeros((30, 40, 2), np.uint8))


@pytest.mark.parametrize("data, error, message", [
    (b"", DecodeError, "empty"),
    (b"\x00" * 100, DecodeError, "not a decodable image"),
    (b"GIF89a" + b"\x00" * 50, DecodeError, "decod"),
])
def test_undecodable_bytes(data, error, message):
    with pytest.raises(error, match=message):
        decode_image(data)


def test_truncated_and_wrong_magic():
    png = _encode(Image.new("RGB", (64, 64), (1, 2, 3)), "PNG")
    with pytest.raises(DecodeError):
        decode_image(png[: len(png) // 2])
    with pytest.raises(DecodeError):
        decode_image(b"\x89PNX" + png[4:])


def test_other_formats_are_refused():
    with pytest.raises(UnsupportedFormatError, match="GIF"):
        decode_image(_encode(Image.new("RGB", (8, 8)), "GIF"))
    with pytest.raises(UnsupportedFormatError, match="BMP"):
        decode_image(_encode(Image.new("RGB", (8, 8)), "BMP"))


def test_decompression_bombs_are_refused_from_the_header():
    bomb = _encode(Image.new("1", (12_000, 12_000)), "PNG")  # 144 Mpx in a few kB, past Pillow's warning
    assert len(bomb) < 100_000
    with pytest.raises(ImageTooLargeError, match="12000x12000 pixels exceeds the limit of 40000000 pixels"):
        decode_image(bomb)
    # past twice Pillow's limit it refuses before the size is read: the message still names ours
    huge = _encode(Image.new("1", (20_000, 10_000)), "PNG")
    with pytest.raises(ImageTooLargeError, match="^image exceeds the limit of 40000000 pixels$"):
        decode_image(huge)
    with pytest.raises(ImageTooLargeError):
        decode_image(_encode(Image.new("RGB", (100, 100)), "PNG"), max_pixels=5000)
    assert issubclass(ImageTooLargeError, InputError)


def test_preprocessor_round_trips_its_settings():
    assert Preprocessor.from_dict(PRE.to_dict()) == PRE
    with pytest.raises(ValueError):
        Preprocessor(height=8, width=128)


def test_an_rgb_png_decodes_to_the_same_pixels_with_libspng_as_with_pillow():
    pytest.importorskip("imagecodecs")
    from loadtest.stream import generated_stream

    for f in generated_stream(3, seed=11).frames:
        fast, ref = decode_image(f.data), decode_image(f.data, png_decoder="pil")
        assert isinstance(fast, np.ndarray) and isinstance(ref, Image.Image)
        np.testing.assert_array_equal(fast, np.asarray(ref))
        np.testing.assert_array_equal(Preprocessor(54, 96)(fast), Preprocessor(54, 96)(ref))
    png = _encode(Image.new("RGB", (64, 32), (10, 20, 30)), "PNG")
    with pytest.raises(DecodeError):
        decode_image(png[: len(png) - 20])  # truncated: libspng's error is a DecodeError too
    for mode in ("L", "P", "RGBA"):  # other modes take Pillow's path, to RGB
        img = decode_image(_encode(Image.new(mode, (8, 8)), "PNG"))
        assert isinstance(img, Image.Image) and img.mode == "RGB"
