"""The canonical-camera warp: how an image from any calibrated camera becomes one the network knows.

A network is trained for one camera (its ``model.json`` says which). Another pinhole camera at the same place
looking the same way sees the same rays, sampled elsewhere: the two images differ by a scale and a shift per
axis. So a user's image is resampled into the canonical camera (grey where the user's lens saw nothing), the
network's 3D answers need no change at all (same camera frame), and its pixels and mask map back with the
inverse. Inference, evaluation on other cameras and real recordings all use these functions.

A crop is the same thing: ``Intrinsics.crop(box, size)`` is a camera at the same place looking the same way
whose whole image is the box, so ``warp_image(image, user, crop)`` cuts the close look out of the user's image
at its own resolution, in one resampling, with exact geometry.
"""

from __future__ import annotations

import cv2
import numpy as np

from robloc.camera import Intrinsics

PAD_GREY = 128  # what a canonical image holds where the user's camera saw nothing (8-bit)


def canonical_warp(user: Intrinsics, canonical: Intrinsics) -> np.ndarray:
    """The 2x3 affine map from canonical pixels to the user's pixels."""
    sx, sy = user.fx / canonical.fx, user.fy / canonical.fy
    return np.array([[sx, 0.0, user.cx - sx * canonical.cx], [0.0, sy, user.cy - sy * canonical.cy]])


def map_pixels(px: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Pixels ``(..., 2)`` through a 2x3 affine map ``A`` (``canonical_warp``: canonical or crop pixels -> the
    user's)."""
    px = np.asarray(px, dtype=np.float64)
    return px @ A[:, :2].T + A[:, 2]


def same_camera(a: Intrinsics, b: Intrinsics, tolerance_px: float = 0.05) -> bool:
    """Whether two cameras sample the same pixels (then a warp is the identity)."""
    return a.size == b.size and np.allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], atol=tolerance_px)


def warp_image(
    image: np.ndarray, user: Intrinsics, canonical: Intrinsics, nearest: bool = False,
    shrunk: dict[tuple[int, int], np.ndarray] | None = None,
) -> np.ndarray:  # fmt: skip
    """The user's image (H, W[, C]) as the canonical camera would have seen it: PAD_GREY outside the user's view
    (0 for a mask, ``nearest=True``). ``shrunk``: the image's area-filtered copies by size, kept between calls on
    the same image (crops of one zoom shrink it alike: one filter for all of them, the same pixels)."""
    A = canonical_warp(user, canonical)
    size = (canonical.width, canonical.height)
    h, w = image.shape[:2]
    src = image
    scale = min(1.0 / A[0, 0], 1.0 / A[1, 1])
    if scale < 0.5 and not nearest:
        # Shrinking a lot aliases: first an area filter to about the target scale (as the training's resize),
        # then the exact affine warp from there. Pixel centres: u' = s u + (s - 1) / 2.
        target = (max(1, round(w * scale)), max(1, round(h * scale)))
        src = None if shrunk is None else shrunk.get(target)
        if src is None:
            src = cv2.resize(image, target, interpolation=cv2.INTER_AREA)
            if shrunk is not None:
                shrunk[target] = src
        sx, sy = src.shape[1] / w, src.shape[0] / h
        A = np.array([[sx], [sy]]) * A
        A[:, 2] += [(sx - 1) / 2, (sy - 1) / 2]
    flags = (cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP
    fill = 0 if nearest else PAD_GREY
    border = (fill,) * (image.shape[2] if image.ndim == 3 else 1)
    return cv2.warpAffine(src, A, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def unwarp_mask(mask: np.ndarray, user: Intrinsics, canonical: Intrinsics) -> np.ndarray:
    """A canonical-camera mask (h, w) back in the user's image (H, W), bool."""
    A = canonical_warp(user, canonical)
    out = cv2.warpAffine(mask.astype(np.uint8), A, user.size, flags=cv2.INTER_NEAREST, borderValue=0)
    return out.astype(bool)


def unwarp_logits(logits: np.ndarray, user: Intrinsics, canonical: Intrinsics, above: float = 0.0) -> np.ndarray:
    """A canonical-camera mask given by its logits (h, w) back in the user's image (H, W), bool: the logits
    interpolated bilinearly (``unwarp_logit_map``), then ``> above``. Where the user's image is finer than the
    canonical camera, the edge falls between the canonical pixels instead of on their blocks (mask IoU +0.002 on
    the validation renders at 512x424 against the thresholded mask warped by nearest neighbour). False outside
    the canonical image."""
    with np.errstate(invalid="ignore"):
        return unwarp_logit_map(logits, user, canonical) > above


def unwarp_logit_map(logits: np.ndarray, user: Intrinsics, canonical: Intrinsics) -> np.ndarray:
    """A canonical camera's logits (h, w) in the user's image (H, W) float32, interpolated bilinearly; NaN where
    the canonical image did not see (outside its footprint)."""
    A = canonical_warp(user, canonical)
    out = cv2.warpAffine(np.asarray(logits, np.float32), A, user.size, flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    # the canonical image's footprint, an axis-aligned rectangle (the map only scales and shifts): the user's pixel
    # centres whose canonical point lies inside [-0.5, size - 0.5), as nearest-neighbour warping takes them
    h, w = logits.shape
    (u0, v0), (u1, v1) = np.ceil(map_pixels(np.array([[-0.5, -0.5], [w - 0.5, h - 0.5]]), A)).astype(np.int64)
    inside = np.zeros(out.shape, dtype=bool)
    inside[max(v0, 0) : max(v1, 0), max(u0, 0) : max(u1, 0)] = True
    out[~inside] = np.nan
    return out
