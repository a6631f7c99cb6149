"""Pictures for surfaces and backdrops: procedural textures, and crops of real photos from a user's folder.

Real photographs give a model trained on renders real image statistics (clutter, lighting, camera noise);
procedural ones keep the generator working with no photos at all. Every choice draws from the caller's random
generator, so a frame's pictures follow from its seed alone.
"""

from __future__ import annotations

import colorsys
import hashlib
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from robloc.errors import InputError

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
TEXTURE_KINDS = ("flat", "gradient", "checker", "stripes", "noise", "tiles")


def random_colour(rng: np.random.Generator, saturation: tuple[float, float] = (0.0, 0.6)) -> np.ndarray:
    """An RGB colour in 0-1, biased to the muted colours of labs and workshops."""
    h = rng.uniform()
    s = rng.uniform(*saturation) ** 1.5
    v = rng.uniform(0.15, 0.95)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 4) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amplitude, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.uniform(size=(cells, cells)).astype(np.float32)
        out += amplitude * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amplitude
        amplitude *= 0.5
    out /= total
    return (out - out.min()) / max(1e-6, float(out.max() - out.min()))


def procedural_texture(rng: np.random.Generator, size: int, kind: str | None = None) -> np.ndarray:
    """A (size, size, 3) uint8 texture of one of ``TEXTURE_KINDS`` (chosen at random if not given)."""
    kind = kind or TEXTURE_KINDS[rng.integers(len(TEXTURE_KINDS))]
    a, b = random_colour(rng), random_colour(rng)
    t = np.linspace(0.0, 1.0, size, dtype=np.float32)
    if kind == "flat":
        w = np.zeros((size, size), np.float32)
    elif kind == "gradient":
        angle = rng.uniform(0, 2 * np.pi)
        x, y = np.meshgrid(t, t)
        w = np.clip(np.cos(angle) * x + np.sin(angle) * y, 0, None)
        w = w / max(1e-6, float(w.max()))
    elif kind == "checker":
        n = int(rng.integers(2, 12))
        x, y = np.meshgrid(np.arange(size), np.arange(size))
        w = (((x * n) // size + (y * n) // size) % 2).astype(np.float32)
    elif kind == "stripes":
        n = int(rng.integers(2, 20))
        x = np.arange(size)[None, :].repeat(size, 0)
        w = (((x * n) // size) % 2).astype(np.float32)
        if rng.uniform() < 0.5:
            w = w.T
    elif kind == "noise":
        w = _value_noise(rng, size)
    elif kind == "tiles":
        n = int(rng.integers(2, 8))
        x, y = np.meshgrid(np.arange(size), np.arange(size))
        grout = ((x * n) % size < size // 40 + 1) | ((y * n) % size < size // 40 + 1)
        w = grout.astype(np.float32)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    img = ((1 - w[..., None]) * a + w[..., None] * b).astype(np.float32)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(rng.uniform(0, 0.04))  # grain
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


class PhotoLibrary:
    """A folder of photos (searched recursively), read lazily with a small cache of decoded images."""

    def __init__(self, folder: str | Path, cache_size: int = 256, max_side: int = 512):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"--backgrounds {self.folder} is not a folder")
        self.files = sorted(p for p in self.folder.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file())
        if not self.files:
            raise InputError(f"--backgrounds {self.folder} holds no photos ({', '.join(PHOTO_SUFFIXES)})")
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_size = cache_size
        self._max_side = max_side

    def __len__(self) -> int:
        return len(self.files)

    def subset(self, indices: list[int]) -> PhotoLibrary:
        """The same folder's photos ``indices`` only (in their order), as a library of their own."""
        part = PhotoLibrary.__new__(PhotoLibrary)
        part.folder, part.files = self.folder, [self.files[i] for i in indices]
        part._cache, part._cache_size, part._max_side = OrderedDict(), self._cache_size, self._max_side
        return part

    def content_hash(self) -> str:
        """SHA-256 over the photos' relative names and bytes: which photos a data set was made with."""
        h = hashlib.sha256()
        for p in self.files:
            h.update(str(p.relative_to(self.folder)).encode())
            h.update(p.read_bytes())
        return h.hexdigest()

    def image(self, index: int) -> np.ndarray:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        try:
            with Image.open(self.files[index]) as im:
                im = im.convert("RGB")
                im.thumbnail((self._max_side, self._max_side))
                arr = np.asarray(im)
        except OSError:  # an unreadable photo: a grey stand-in keeps the frame deterministic
            arr = np.full((64, 64, 3), 128, np.uint8)
        self._cache[index] = arr
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arr

    def crop(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        """A random crop of a random photo, resized to (height, width, 3), sometimes mirrored."""
        img = self.image(int(rng.integers(len(self.files))))
        h, w = img.shape[:2]
        aspect = width / height
        scale = rng.uniform(0.5, 1.0)
        ch = max(8, min(h, round(min(h, w / aspect) * scale)))
        cw = max(8, min(w, round(ch * aspect)))
        y0 = int(rng.integers(0, h - ch + 1))
        x0 = int(rng.integers(0, w - cw + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        if rng.uniform() < 0.5:
            crop = crop[:, ::-1]
        return cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_LINEAR)


def backdrop(rng: np.random.Generator, width: int, height: int, photos: PhotoLibrary | None) -> np.ndarray:
    """An image to show where the scene has nothing: a photo crop if photos are given (most of the time)."""
    if photos is not None and rng.uniform() < 0.8:
        return photos.crop(rng, width, height)
    small = procedural_texture(rng, 64, ("gradient", "noise", "flat")[rng.integers(3)])
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
