"""Reading a user's image: what robloc accepts (8-bit colour) and the one-line refusal of everything else."""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from robloc.errors import InputError

MAX_IMAGE_PIXELS = 50_000_000  # larger photos are looked at reduced (``reduction``; a 8K photo has 33 M)
# a file that says it is larger is refused before it is decoded (not a photograph: a 16K one has 132 M); under
# PIL's own guard against decompression bombs (twice its Image.MAX_IMAGE_PIXELS), whose warning it replaces
REFUSED_PIXELS = 150_000_000
MIN_IMAGE_SIDE = 16


def reduction(width: int, height: int) -> int:
    """The integer factor a ``width`` x ``height`` image is reduced by to be looked at: 1 up to
    ``MAX_IMAGE_PIXELS``, else the smallest that brings it under (a phone's or DSLR's 9000x6000: 2)."""
    return max(1, math.ceil(math.sqrt(width * height / MAX_IMAGE_PIXELS)))


def reduced(rgb: np.ndarray, factor: int) -> np.ndarray:
    """``rgb`` (H, W, 3) reduced by ``factor``: each pixel the mean of the ones it covers."""
    h, w = rgb.shape[:2]
    return cv2.resize(rgb, (w // factor, h // factor), interpolation=cv2.INTER_AREA)


def read_image(image: Any) -> np.ndarray:
    """A path, a PIL image or an (H, W, 3) uint8 array -> (H, W, 3) uint8 RGB.

    Images over ``MAX_IMAGE_PIXELS`` are read whole (``Localiser.predict`` then looks at them reduced, see
    ``reduction``); only files that claim more than ``REFUSED_PIXELS`` are refused, before decoding.
    The network saw 8-bit colour photographs only, so anything else is refused with an ``InputError`` that
    says what it is, rather than guessed at: grey (one channel), an alpha channel (what is behind a transparent
    pixel?), 16-bit or float samples (which range is white?). Palette and CMYK images are colour and converted.
    """
    name = "the image"
    if isinstance(image, (str, Path)):
        name = str(image)
        with _opened(Path(image)) as im:
            image = _from_pil(im, name)
    elif isinstance(image, Image.Image):
        image = _from_pil(image, "the image")
    else:
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise InputError(f"an image array must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    h, w = image.shape[:2]
    _check_size(w, h, name)
    return np.ascontiguousarray(image)


def check_intrinsics(intrinsics: Any, width: int, height: int, name: str = "the image") -> None:
    """Refuse intrinsics (a ``robloc.camera.Intrinsics``) made for another image size than ``width`` x ``height``."""
    if intrinsics.size != (width, height):
        raise InputError(f"{name} is {width}x{height} but the intrinsics are for {intrinsics.width}x"
                         f"{intrinsics.height}")  # fmt: skip


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file that ``read_image`` would take, from its header alone (nothing decoded):
    a recording's images checked before anything is written. A file damaged past its header is found when read."""
    with _opened(Path(path)) as im:
        _refused_mode(im, str(path))
        _check_size(im.width, im.height, str(path))
        return im.width, im.height


@contextlib.contextmanager
def _opened(path: Path) -> Iterator[Image.Image]:
    """The image file opened (its header read), every failure of it one ``InputError``."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # ours says it in one line
            im = Image.open(path)
        with im:
            if im.width * im.height > REFUSED_PIXELS:
                raise InputError(f"{path} is {im.width}x{im.height}: larger than {REFUSED_PIXELS} pixels")
            yield im
    except FileNotFoundError:
        raise InputError(f"{path} does not exist") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a folder, not an image") from None
    except Image.DecompressionBombError:
        raise InputError(f"{path} is larger than {REFUSED_PIXELS} pixels: not a photograph robloc reads") from None
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(f"{path} is not a readable image ({str(e).splitlines()[0]})") from None


def _check_size(w: int, h: int, name: str) -> None:
    if min(h, w) < MIN_IMAGE_SIDE:
        raise InputError(f"{name} is {w}x{h}: too small to find a robot in (at least {MIN_IMAGE_SIDE} px a side)")
    if h * w > REFUSED_PIXELS:
        raise InputError(f"{name} is {w}x{h}: larger than {REFUSED_PIXELS} pixels")


_REFUSED_MODES = {
    "1": "a black-and-white (1-bit) image",
    "L": "a grayscale image",
    "LA": "a grayscale image with alpha",
    "I": "a 32-bit integer (grey) image",
    "F": "a floating-point (grey) image",
    "RGBA": "an RGBA image (it has an alpha channel)",
    "RGBa": "an RGBA image (it has an alpha channel)",
    "PA": "a palette image with alpha",
    "La": "a grayscale image with alpha",
}


def _from_pil(im: Image.Image, name: str) -> np.ndarray:
    _refused_mode(im, name)
    im.load()  # decode it all: a truncated file fails here, not later
    return np.asarray(im.convert("RGB"))


def _refused_mode(im: Image.Image, name: str) -> None:
    mode = im.mode
    if mode.startswith("I;16") or mode in ("RGB;16", "BGR;16"):
        what = "a 16-bit image"
    elif mode == "P" and "transparency" in im.info:
        what = "a palette image with transparency"
    else:
        what = _REFUSED_MODES.get(mode)
    if what is not None:
        raise InputError(
            f"{name} is {what} (mode {mode}): robloc needs 8-bit colour (RGB); convert it first, "
            "for example with PIL: Image.open(path).convert('RGB')"
        )
