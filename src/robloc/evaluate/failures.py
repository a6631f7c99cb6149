"""Where the keypoints fail, by kind, and a picture of each frame that a person reads at a glance.

A keypoint fails when its 2D error is more than ``FAIL_SHARE`` of the robot's size in the image (the diagonal of
its true keypoints' extent; at least ``FAIL_MIN_PX``): a robot 400 px tall forgives 40 px, one 60 px tall 6 px.
Each failure is put in the first kind that holds, from what the labels know (the true keypoints, the true mask,
the close look's crop):

- ``outside the crop``: its true place lies outside the close look's crop, which could not have seen it;
- ``on another keypoint``: it sits on another keypoint's true place (within the same tolerance): the wrong joint;
- ``on the arm elsewhere``: on the robot's true mask, but at no keypoint;
- ``off the robot``: on the scene: a rack, a shelf, a tool (the labels do not tell a tool from the scene), or
  nothing.

The sheet shows, per frame, the robot's surroundings at the image's own resolution: the mask's missed pixels
blue and its false ones red, the true keypoints green, the predicted ones joined to them by a line, white where
right, and the failed ones lettered by kind.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robloc.fileio import write_image

FAIL_SHARE = 0.1
FAIL_MIN_PX = 3.0
KINDS = ("outside the crop", "on another keypoint", "on the arm elsewhere", "off the robot")
LETTERS = {"outside the crop": "C", "on another keypoint": "K", "on the arm elsewhere": "A", "off the robot": "B"}
MASK_SLACK_PX = 2  # a point this close to the true mask is on it (the mask's edge is a pixel's guess)
PANEL_SIDE = 256
SHEET_FRAMES = 24


def tolerance(gt_px: np.ndarray, in_image: np.ndarray) -> float:
    """The 2D error (px) beyond which a keypoint of this frame fails: ``FAIL_SHARE`` of the diagonal of its true
    keypoints' extent in the image, at least ``FAIL_MIN_PX``."""
    pts = gt_px[in_image] if in_image.any() else gt_px
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    return max(FAIL_MIN_PX, FAIL_SHARE * extent)


def classify(
    pred_px: np.ndarray, gt_px: np.ndarray, in_image: np.ndarray, true_mask: np.ndarray, box: np.ndarray | None
) -> list[str | None]:
    """Per keypoint (K): None where it is right or out of view, else its failure's kind (``KINDS``).
    ``pred_px``, ``gt_px`` (K, 2) and ``true_mask`` (H, W) in the frame's own image; ``box`` the close look's
    crop (x0, y0, x1, y1) there, or None."""
    tol = tolerance(gt_px, in_image)
    h, w = true_mask.shape
    near_mask = cv2.dilate(true_mask.astype(np.uint8), np.ones((2 * MASK_SLACK_PX + 1,) * 2, np.uint8)) > 0
    kinds: list[str | None] = []
    for k in range(len(gt_px)):
        p, g = pred_px[k], gt_px[k]
        if not in_image[k]:
            kinds.append(None)
            continue
        err = float(np.linalg.norm(p - g)) if np.isfinite(p).all() else np.inf
        if err <= tol:
            kinds.append(None)
        elif box is not None and not (box[0] <= g[0] <= box[2] and box[1] <= g[1] <= box[3]):
            kinds.append("outside the crop")
        elif np.isfinite(p).all() and any(
            np.linalg.norm(p - gt_px[j]) <= tol for j in range(len(gt_px)) if j != k and in_image[j]
        ):
            kinds.append("on another keypoint")
        elif np.isfinite(p).all() and 0 <= p[0] < w and 0 <= p[1] < h and near_mask[int(p[1]), int(p[0])]:
            kinds.append("on the arm elsewhere")
        else:
            kinds.append("off the robot")
    return kinds


def summarise(per_frame: list[list[str | None]], names: list[str], in_view: int) -> dict[str, Any]:
    """The counts ``compute_metrics`` reports: failed keypoints by kind and by keypoint, of ``in_view``."""
    kinds = [k for frame in per_frame for k in frame if k is not None]
    by_keypoint = {name: sum(frame[i] is not None for frame in per_frame) for i, name in enumerate(names)}
    return {
        "rule": f"2D error over {FAIL_SHARE:g} of the robot's keypoint extent (at least {FAIL_MIN_PX:g} px)",
        "keypoints_in_view": int(in_view),
        "failed": len(kinds),
        "kinds": {kind: kinds.count(kind) for kind in KINDS},
        "by_keypoint": by_keypoint,
        "frames_with_a_failure": sum(any(k is not None for k in frame) for frame in per_frame),
    }


def sheet_indices(per_frame: list[list[str | None]], limit: int = SHEET_FRAMES) -> list[int]:
    """The frames a sheet shows: all of them where they fit, else the worst half of ``limit`` (most failed
    keypoints) and the rest spread evenly over the others."""
    n = len(per_frame)
    if n <= limit:
        return list(range(n))
    failed = np.array([sum(k is not None for k in frame) for frame in per_frame])
    worst = [int(i) for i in np.argsort(-failed, kind="stable")[: limit // 2]]
    rest = [i for i in range(n) if i not in set(worst)]
    spread = [rest[int(j)] for j in np.linspace(0, len(rest) - 1, limit - len(worst))]
    return sorted(set(worst) | set(spread))


def panel(
    rgb: np.ndarray,
    true_mask: np.ndarray,
    pred_mask: np.ndarray | None,
    gt_px: np.ndarray,
    pred_px: np.ndarray,
    in_image: np.ndarray,
    kinds: list[str | None],
    caption: str,
) -> np.ndarray:
    """One frame's picture (``PANEL_SIDE`` square, RGB): the robot's surroundings cut from the full image."""
    pts = [gt_px[in_image]] + [pred_px[np.isfinite(pred_px).all(1)]]
    ys, xs = np.nonzero(true_mask)
    if len(xs):
        pts.append(np.array([[xs.min(), ys.min()], [xs.max(), ys.max()]], np.float64))
    pts = np.concatenate([p for p in pts if len(p)])
    h, w = true_mask.shape
    lo, hi = pts.min(0), pts.max(0)
    centre, side = (lo + hi) / 2, max(16.0, float((hi - lo).max()) * 1.2)
    x0, y0 = (centre - side / 2).round().astype(int)
    s = round(side)
    scale = PANEL_SIDE / s

    def cut(image: np.ndarray, fill: int = 0) -> np.ndarray:
        """The square (x0, y0, s) of ``image``, filled where it reaches past the image's edges."""
        out = np.full((s, s, *image.shape[2:]), fill, image.dtype)
        ax0, ay0, ax1, ay1 = max(0, x0), max(0, y0), min(w, x0 + s), min(h, y0 + s)
        if ax1 > ax0 and ay1 > ay0:
            out[ay0 - y0 : ay1 - y0, ax0 - x0 : ax1 - x0] = image[ay0:ay1, ax0:ax1]
        how = cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST
        return cv2.resize(out, (PANEL_SIDE, PANEL_SIDE), interpolation=how)

    view = cut(np.ascontiguousarray(rgb), 40).astype(np.float32)
    truth = cut(true_mask.astype(np.uint8)) > 0
    if pred_mask is not None:
        guess = cut(pred_mask.astype(np.uint8)) > 0
        for where, colour in ((truth & ~guess, (40, 90, 255)), (guess & ~truth, (255, 40, 40))):
            view[where] = 0.45 * view[where] + 0.55 * np.array(colour, np.float32)
    view = view.clip(0, 255).astype(np.uint8)

    def at(p: np.ndarray) -> tuple[int, int]:
        return round(float(p[0] - x0) * scale), round(float(p[1] - y0) * scale)

    for k in range(len(gt_px)):
        if not in_image[k]:
            continue
        g = at(gt_px[k])
        cv2.circle(view, g, 4, (60, 230, 60), 1, cv2.LINE_AA)
        if np.isfinite(pred_px[k]).all():
            p = at(pred_px[k])
            colour = (255, 255, 255) if kinds[k] is None else (255, 60, 60)
            cv2.line(view, g, p, colour, 1, cv2.LINE_AA)
            cv2.drawMarker(view, p, colour, cv2.MARKER_CROSS, 7, 1, cv2.LINE_AA)
            if kinds[k] is not None:
                cv2.putText(view, LETTERS[kinds[k]], (p[0] + 4, p[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                            (255, 230, 60), 1, cv2.LINE_AA)  # fmt: skip
    cv2.rectangle(view, (0, 0), (PANEL_SIDE - 1, 15), (0, 0, 0), -1)
    cv2.putText(view, caption, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return view


def write_sheet(panels: list[np.ndarray], path: Path, cols: int = 6) -> None:
    """The panels in rows of ``cols``, with a key line under them."""
    if not panels:
        return
    rows = (len(panels) + cols - 1) // cols
    width = min(cols, len(panels)) * PANEL_SIDE
    sheet = np.zeros((rows * PANEL_SIDE + 20, width, 3), np.uint8)
    for i, tile in enumerate(panels):
        r, c = divmod(i, cols)
        sheet[r * PANEL_SIDE : (r + 1) * PANEL_SIDE, c * PANEL_SIDE : (c + 1) * PANEL_SIDE] = tile
    key = ("green: true keypoint; cross: predicted (red: failed, lettered C crop, K another keypoint, "
           "A arm elsewhere, B off the robot); blue: mask missed; red: mask false")  # fmt: skip
    cv2.putText(sheet, key[: width // 6], (4, rows * PANEL_SIDE + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                (220, 220, 220), 1, cv2.LINE_AA)  # fmt: skip
    write_image(path, sheet)
