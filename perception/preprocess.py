"""The one preprocessing definition shared by the edge and the cloud: bytes or arrays in, a model tensor out.

Any PNG or JPEG (RGB, grayscale, palette or with alpha; any size) is decoded with Pillow (8-bit RGB PNGs
with libspng where imagecodecs is installed: the same pixels in less CPU), converted to RGB, resized to the
model's input with an antialiased bilinear filter, scaled to [0, 1] and standardized with fixed per-channel
statistics. Rendered frames (``uint8`` arrays of shape ``(H, W, 3)``) go through the
same path, so a model never sees two kinds of input.

Errors are typed (see :mod:`perception.errors`) so that a service maps them to HTTP answers in one place:
undecodable bytes, a format other than PNG/JPEG, and images so large that decoding them is an attack
(a decompression bomb) are each refused before any model runs.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError

from perception.errors import DecodeError, ImageTooLargeError, UnsupportedFormatError

__all__ = ["ACCEPTED_FORMATS", "FAST_INPUT_SIZE", "SLOW_INPUT_SIZE", "Preprocessor", "decode_image"]

ACCEPTED_FORMATS = frozenset({"PNG", "JPEG"})
#: ``(height, width)`` of the slow model's input in the training recipe (``edgecloud-train``'s default); a
#: served model's own size is the one its model card records.
SLOW_INPUT_SIZE = (90, 160)
#: The fast tier's, 0.6 of the slow model's side.
FAST_INPUT_SIZE = (54, 96)

#: Channel statistics of the generated runway images (train split), fixed so preprocessing never drifts.
DEFAULT_MEAN = (0.365, 0.367, 0.363)
DEFAULT_STD = (0.217, 0.221, 0.227)


def _fast_png() -> Any:
    """``imagecodecs.spng_decode`` (libspng) where imagecodecs is installed, else ``None``."""
    try:
        import imagecodecs
    except ImportError:
        return None
    return imagecodecs.spng_decode if imagecodecs.SPNG.available else None


#: Looked up at import (about 60 ms), not on a service's first frame.
_SPNG = _fast_png()


def decode_image(data: bytes, *, max_pixels: int = 40_000_000,
                 png_decoder: Literal["auto", "pil"] = "auto") -> Image.Image | NDArray[np.uint8]:
    """Decode PNG or JPEG bytes to RGB, refusing anything else: a :class:`PIL.Image.Image`, or for an 8-bit
    RGB PNG with ``png_decoder="auto"`` and imagecodecs installed, the ``uint8`` ``(H, W, 3)`` array that
    libspng decodes (the same pixels as Pillow's, in about a quarter less CPU time on the 360x200 frames the
    load tests send). Pillow reads the header either way, so the format and the pixel limit are checked
    before any pixel is decoded.

    Raises:
        DecodeError: empty, truncated or corrupt bytes.
        UnsupportedFormatError: a decodable image that is not PNG or JPEG.
        ImageTooLargeError: more than ``max_pixels`` pixels (checked from the header, before decoding).
    """
    if not data:
        raise DecodeError("empty image body")
    try:
        with warnings.catch_warnings():
            # Pillow warns past its own pixel limit, which our limit, checked from the header below, replaces;
            # past twice its limit Image.open raises before the size is known (handled below)
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
            if img.format not in ACCEPTED_FORMATS:
                raise UnsupportedFormatError(f"image format {img.format} is not accepted (PNG or JPEG)")
            w, h = img.size
            if w < 1 or h < 1:
                raise DecodeError(f"image has no pixels ({w}x{h})")
            if w * h > max_pixels:
                raise ImageTooLargeError(f"image of {w}x{h} pixels exceeds the limit of {max_pixels} pixels")
            if png_decoder == "auto" and _SPNG is not None and img.format == "PNG" and img.mode == "RGB":
                arr = _SPNG(data)
                if arr.dtype == np.uint8 and arr.shape == (h, w, 3):
                    return arr
            img.load()
    except (UnsupportedFormatError, ImageTooLargeError, DecodeError):
        raise
    except Image.DecompressionBombError:
        hard = 2 * (Image.MAX_IMAGE_PIXELS or 0)
        limit = f"the limit of {max_pixels} pixels" if max_pixels <= hard else f"Pillow's limit of {hard} pixels"
        raise ImageTooLargeError(f"image exceeds {limit}") from None
    except UnidentifiedImageError:
        raise DecodeError("bytes are not a decodable image") from None
    except (OSError, SyntaxError, ValueError, RuntimeError) as exc:  # truncated or corrupt (SpngError: RuntimeError)
        raise DecodeError(f"image could not be decoded: {exc}") from None
    return img.convert("RGB") if img.mode != "RGB" else img


@dataclass(frozen=True)
class Preprocessor:
    """Resize to ``(height, width)`` and standardize; the model's input contract.

    Example::

        >>> pre = Preprocessor(height=72, width=128)
        >>> pre(np.zeros((200, 360, 3), dtype=np.uint8)).shape
        (3, 72, 128)
    """

    height: int = SLOW_INPUT_SIZE[0]
    width: int = SLOW_INPUT_SIZE[1]
    mean: tuple[float, float, float] = DEFAULT_MEAN
    std: tuple[float, float, float] = DEFAULT_STD

    def __post_init__(self) -> None:
        if self.height < 16 or self.width < 16:
            raise ValueError("the model input must be at least 16x16")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Preprocessor:
        return cls(int(data["height"]), int(data["width"]), tuple(data["mean"]), tuple(data["std"]))

    def resize(self, image: Image.Image | NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The image as ``uint8`` RGB of the model's size (``(height, width, 3)``)."""
        if isinstance(image, np.ndarray):
            if image.dtype != np.uint8:
                raise DecodeError(f"image arrays must be uint8, got {image.dtype}")
            if image.ndim == 2:
                image = np.repeat(image[..., None], 3, axis=2)
            if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
                raise DecodeError(f"image arrays must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}")
            if image.shape[2] == 1:
                image = np.repeat(image, 3, axis=2)
            image = Image.fromarray(np.ascontiguousarray(image[..., :3]))
        elif image.mode != "RGB":
            image = image.convert("RGB")
        if image.size != (self.width, self.height):
            image = image.resize((self.width, self.height), Image.Resampling.BILINEAR, reducing_gap=None)
        return np.asarray(image, dtype=np.uint8)

    def normalize(self, rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
        """``uint8`` ``(..., H, W, 3)`` to standardized ``float32`` ``(..., 3, H, W)``."""
        x = rgb.astype(np.float32) / 255.0
        x -= np.asarray(self.mean, dtype=np.float32)
        x /= np.asarray(self.std, dtype=np.float32)
        return np.ascontiguousarray(np.moveaxis(x, -1, -3))

    def __call__(self, image: bytes | Image.Image | NDArray[np.uint8]) -> NDArray[np.float32]:
        """Bytes (PNG/JPEG), a PIL image or a ``uint8`` array to a ``(3, height, width)`` float array."""
        if isinstance(image, bytes | bytearray | memoryview):
            image = decode_image(bytes(image))
        return self.normalize(self.resize(image))

    def batch(self, images: NDArray[np.uint8]) -> NDArray[np.float32]:
        """A batch of ``uint8`` frames ``(n, H, W, 3)`` to ``(n, 3, height, width)``."""
        return self.normalize(np.stack([self.resize(im) for im in images]))
