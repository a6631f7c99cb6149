"""Overlays a person can check by eye: the mask tinted, keypoints marked, as in the paper's Fig. 7.

Ground truth keypoints are green crosses, predicted ones red circles, the base magenta.
"""

from __future__ import annotations

import cv2
import numpy as np

GREEN = (40, 220, 40)
RED = (230, 40, 40)
MAGENTA = (255, 0, 255)
MASK_TINT = (255, 170, 0)


def draw_overlay(
    rgb: np.ndarray,
    mask: np.ndarray | None = None,
    keypoints_px: np.ndarray | None = None,
    predicted_px: np.ndarray | None = None,
    base_px: np.ndarray | None = None,
    occluded: np.ndarray | None = None,
    tint: float = 0.45,
) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3) uint8 with the mask tinted and keypoints (K, 2) drawn.

    Occluded ground-truth keypoints are drawn thinner. Points outside the image or NaN are skipped.
    """
    out = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    h, w = out.shape[:2]
    scale = max(1, round(max(h, w) / 256))
    if mask is not None:
        m = mask.astype(bool)
        out[m] = ((1 - tint) * out[m] + tint * np.array(MASK_TINT)).astype(np.uint8)
    if keypoints_px is not None:
        for k, (u, v) in enumerate(np.asarray(keypoints_px, dtype=np.float64)):
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            thin = occluded is not None and bool(occluded[k])
            cv2.drawMarker(
                out, (round(u), round(v)), GREEN, cv2.MARKER_CROSS, 6 * scale, 1 if thin else scale + 1, cv2.LINE_AA
            )
    if predicted_px is not None:
        for u, v in np.asarray(predicted_px, dtype=np.float64):
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(out, (round(u), round(v)), 3 * scale, RED, scale, cv2.LINE_AA)
    if base_px is not None:
        u, v = np.asarray(base_px, dtype=np.float64)
        if np.isfinite(u) and np.isfinite(v):
            cv2.circle(out, (round(u), round(v)), 4 * scale, MAGENTA, scale + 1, cv2.LINE_AA)
    return out
