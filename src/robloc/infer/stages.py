"""The two-stage path: find the robot in the whole image, then look closely at it.

Stage 1, the finder, is a whole-frame network in its canonical camera (``robloc.warp``): its mask and keypoints
give the robot's box in the user's image, or say there is no robot. Stage 2, the close look, is a crop network
(``robloc.model.cropnet``) on a square crop around that box, cut from the user's image at its own resolution
through the crop camera (``Intrinsics.crop``: the same centre and orientation, zoomed): one resampling, exact
geometry. Its keypoints map back into the user's image by the crop's affine map, its 3D points need no change
(the crop camera's frame is the user camera's), and its mask is pasted back into the full image. A second close
look on the box the first one found corrects a finder's box that was off (a robot cut by the crop, say).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from robloc.camera import Intrinsics, points_box, square_box
from robloc.errors import InputError
from robloc.warp import canonical_warp, map_pixels, unwarp_logit_map, unwarp_logits, unwarp_mask, warp_image

# Every knob of this path (how many looks, which views vote, when to search, how a box is cut and grown) is a
# field of ``robloc.infer.settings.InferenceSettings``, saved with each model; the functions here take them as
# arguments. What stays here defines things rather than tunes them:
# the gate's "sure robot" mask pixels: a crop mask logit above this (probability 0.95; ``GATE_FEATURES``)
SURE_LOGIT = 3.0
# the built-in "no robot" gate: mean keypoint confidence at least this (0.177 on lab seed 11, 300 frames at
# 512x424, and 0.175 on freecam seed 13, 500, keep 99 % of their robots), the first look's mask on at least this
# share of its crop
CLOSE_MIN_CONFIDENCE = 0.17
CLOSE_MIN_MASK_SHARE = 0.01


@dataclass
class Found:
    """What the finder says: whether there is a robot, and its box (u0, v0, u1, v1) in the user's image."""

    robot_found: bool
    box: np.ndarray | None
    mask_pixels: int  # the finder's mask pixels in its own camera
    peak_logit: float = 0.0  # the finder's highest mask logit anywhere in its camera


@dataclass
class CloseLook:
    """Stage 2's answer on one crop, in the user's image and camera frame."""

    crop: Intrinsics  # the crop's camera
    box: np.ndarray  # the square crop box (u0, v0, u1, v1) in the user's image
    keypoints_px: np.ndarray  # (K, 2) user pixels
    keypoints_cam: np.ndarray  # (K, 3) camera frame, metres
    confidence: np.ndarray  # (K,)
    type_logits: np.ndarray  # (T,)
    crop_mask: np.ndarray  # (S, S) bool: logit > 0, what boxes, the edge rule and the "no robot" gate use
    # (T, K, 3): the keypoints in each robot type's metres, from a close look whose depth depends on the type
    keypoints_cam_by_type: np.ndarray | None = None
    crop_logits: np.ndarray | None = None  # (S, S) the mask's logits (None: only ``crop_mask`` is known)

    def mask(self, user: Intrinsics, logit: float) -> np.ndarray:
        """The mask pasted back into the user's image (H, W) bool (False outside the crop): the crop's pixels
        whose mask logit is above ``logit`` (a model's own is its settings' ``mask_logit``), the logits interpolated
        to the user's pixels (``robloc.warp.unwarp_logits``) where they are known."""
        if self.crop_logits is None:
            return unwarp_mask(self.crop_mask.astype(np.uint8), user, self.crop)
        return unwarp_logits(self.crop_logits, user, self.crop, logit)


def find_robot(
    mask_logits: np.ndarray, keypoints_px: np.ndarray, user: Intrinsics, canonical: Intrinsics, min_pixels: int
) -> Found:
    """The robot's box from the finder's canonical mask logits (h, w) and keypoints (K, 2, in the user's pixels):
    the box around the keypoints in the image and the connected parts of the mask (logit above 0) that touch it
    (the mask alone is spotty on a distant robot, the keypoints alone miss the links' extent); no robot where the
    mask has fewer than ``min_pixels``."""
    mask_canonical = (mask_logits > 0).astype(np.uint8)
    pixels, peak = int(mask_canonical.sum()), float(mask_logits.max())
    if pixels < min_pixels:
        return Found(False, None, pixels, peak)
    kp = np.asarray(keypoints_px, dtype=np.float64)
    kp = kp[user.in_image(kp)]
    # the mask's parts in the finder's own small camera (where the user's camera saw something), their boxes
    # mapped into the user's image and cut to it
    (u0, v0), (u1, v1) = map_pixels(np.array([[-0.5, -0.5], [user.width - 0.5, user.height - 0.5]]),
                                    canonical_warp(canonical, user))  # fmt: skip
    seen = np.zeros_like(mask_canonical, dtype=np.uint8)
    rows = slice(max(0, int(np.ceil(v0))), max(0, int(np.ceil(v1))))  # pixel centres inside the user's view
    cols = slice(max(0, int(np.ceil(u0))), max(0, int(np.ceil(u1))))
    seen[rows, cols] = 1
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask_canonical.astype(np.uint8) & seen, connectivity=8)
    to_user = canonical_warp(user, canonical)
    boxes = [points_box(kp)] if len(kp) else []
    near = square_box(boxes[0], 1.5) if boxes else None
    for i in range(1, n):
        x, y, w, h, _ = stats[i]
        corners = map_pixels(np.array([[x - 0.5, y - 0.5], [x + w - 0.5, y + h - 0.5]]), to_user)
        lo = np.maximum(corners[0], -0.5)
        hi = np.minimum(corners[1], [user.width - 0.5, user.height - 0.5])
        b = np.concatenate([lo, hi])
        if near is None or (b[0] < near[2] and b[2] > near[0] and b[1] < near[3] and b[3] > near[1]):
            boxes.append(b)
    if not boxes:
        return Found(False, None, pixels, peak)
    b = np.stack(boxes)
    return Found(True, np.array([b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()]), pixels, peak)


def crop_camera(
    box: np.ndarray, user: Intrinsics, size: int, scale: float, min_side: float
) -> tuple[Intrinsics, np.ndarray]:
    """The crop camera of ``size`` pixels a side around ``box`` (its square grown ``scale`` times), and that
    square box in the user's image; a square smaller than ``min_side`` pixels is grown to it."""
    square = square_box(box, scale, min_side=min_side)
    return user.crop(square, size), square


def look_closely(
    network: Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]],
    rgb: np.ndarray,
    user: Intrinsics,
    box: np.ndarray,
    size: int,
    scale: float,
    min_side: float,
) -> CloseLook:
    """Run the close-look ``network`` (crops (B, 3, S, S) float32, cameras (B, 4) -> outputs) on the crop around
    ``box`` of the user's image ``rgb`` (its square grown ``scale`` times, at least ``min_side`` pixels)."""
    return look_at_views(network, rgb, user, box, size, (scale,), min_side)[0]


def look_at_views(
    network: Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]],
    rgb: np.ndarray,
    user: Intrinsics,
    box: np.ndarray,
    size: int,
    scales: tuple[float, ...],
    min_side: float,
) -> list[CloseLook]:
    """The close look on crops around ``box`` grown each of ``scales`` times, in one batch of the network."""
    return look_at_boxes(network, rgb, user, [box] * len(scales), size, scales, min_side)


def shifted_boxes(box: np.ndarray, shifts: tuple[float, ...]) -> list[np.ndarray]:
    """``box`` (u0, v0, u1, v1) moved by each of ``shifts`` (shares of its longer side) right, left, down and up."""
    box = np.asarray(box, dtype=np.float64)
    side = max(box[2] - box[0], box[3] - box[1])
    moves = [(d, 0.0) for s in shifts for d in (s, -s)] + [(0.0, d) for s in shifts for d in (s, -s)]
    return [box + side * np.array([du, dv, du, dv]) for du, dv in moves]


def look_at_boxes(
    network: Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]],
    rgb: np.ndarray,
    user: Intrinsics,
    boxes: list[np.ndarray],
    size: int,
    scales: tuple[float, ...],
    min_side: float,
) -> list[CloseLook]:
    """The close look on the crop around each of ``boxes`` (grown ``scales`` times, one per box; squares at least
    ``min_side`` pixels), in one batch of the network."""
    cameras, images, params = _crops(rgb, user, boxes, size, scales, min_side)
    out = network(images, params)
    points = np.concatenate([out["base"][:, None], out["joints"]], 1).astype(np.float64)  # (B, K, 3)
    by_type = None
    if "keypoint_depth_by_type" in out:  # each type's depths: the points slid along their rays
        ratio = out["keypoint_depth_by_type"].astype(np.float64) / out["keypoint_depth"][:, None].astype(np.float64)
        by_type = points[:, None] * ratio[..., None]  # (B, T, K, 3)
    return [
        CloseLook(
            crop=crop,
            box=square,
            keypoints_px=map_pixels(out["keypoints_px"][i].astype(np.float64), canonical_warp(user, crop)),
            keypoints_cam=points[i],
            confidence=out["keypoint_confidence"][i].astype(np.float64),
            type_logits=out["type_logits"][i].astype(np.float64),
            crop_mask=out["mask_logits"][i, 0] > 0,
            keypoints_cam_by_type=None if by_type is None else by_type[i],
            crop_logits=out["mask_logits"][i, 0].copy(),  # not a view: the batch's outputs are let go
        )
        for i, (crop, square) in enumerate(cameras)
    ]


def types_at_boxes(
    network: Callable[[np.ndarray, np.ndarray], np.ndarray],
    rgb: np.ndarray,
    user: Intrinsics,
    boxes: list[np.ndarray],
    size: int,
    scales: tuple[float, ...],
    min_side: float,
) -> np.ndarray:
    """The type logits (B, T) of the close look on the crops ``look_at_boxes`` would cut, from ``network``
    (crops, cameras) -> type logits: the type vote's views, whose keypoints and masks nobody reads."""
    _, images, params = _crops(rgb, user, boxes, size, scales, min_side)
    return np.asarray(network(images, params), dtype=np.float64)


def _crops(
    rgb: np.ndarray, user: Intrinsics, boxes: list[np.ndarray], size: int, scales: tuple[float, ...], min_side: float
) -> tuple[list[tuple[Intrinsics, np.ndarray]], np.ndarray, np.ndarray]:
    """The crop cameras (and squares) around ``boxes`` grown ``scales`` times, their images as the network takes
    them (B, 3, S, S) in [0, 1] and their cameras' fx, fy, cx, cy (B, 4)."""
    cameras = [crop_camera(box, user, size, s, min_side) for box, s in zip(boxes, scales, strict=True)]
    shrunk: dict[tuple[int, int], np.ndarray] = {}  # crops of one zoom (the shifted views) shrink the image alike
    images = np.stack([warp_image(rgb, user, crop, shrunk=shrunk) for crop, _ in cameras])
    params = np.array([[c.fx, c.fy, c.cx, c.cy] for c, _ in cameras], dtype=np.float32)
    return cameras, images.transpose(0, 3, 1, 2).astype(np.float32) / 255.0, params


def together(looks: list[CloseLook]) -> CloseLook:
    """Several looks at one robot as one answer: the first look's, with the type logits the looks give on
    average (a vote on the robot type; the keypoints stay the first look's)."""
    return voted(looks[0], [look.type_logits for look in looks[1:]])


def voted(look: CloseLook, others: list[np.ndarray]) -> CloseLook:
    """``look`` with the mean of its type logits and those of ``others`` (more views' logits), the rest its own."""
    if not others:
        return look
    return replace(look, type_logits=np.mean([look.type_logits, *others], axis=0))


def with_distal(look: CloseLook, wrist: CloseLook, distal: tuple[int, ...]) -> CloseLook:
    """``look`` with its ``distal`` keypoints (pixels, 3D points, per-type points and confidences) taken from the
    wrist pass's ``wrist`` look wherever that look is at least as sure of them."""
    take = np.zeros(len(look.confidence), bool)
    take[list(distal)] = True
    take &= wrist.confidence >= look.confidence
    if not take.any():
        return look

    def merged(a: np.ndarray | None, b: np.ndarray | None, axis: int = 0) -> np.ndarray | None:
        if a is None or b is None:
            return a
        shape = [1] * a.ndim
        shape[axis] = len(take)
        return np.where(take.reshape(shape), b, a)

    return replace(
        look,
        keypoints_px=merged(look.keypoints_px, wrist.keypoints_px),
        keypoints_cam=merged(look.keypoints_cam, wrist.keypoints_cam),
        confidence=merged(look.confidence, wrist.confidence),
        keypoints_cam_by_type=merged(look.keypoints_cam_by_type, wrist.keypoints_cam_by_type, axis=1),
    )


def search_boxes(box: np.ndarray, tiles: tuple[tuple[float, int], ...]) -> list[np.ndarray]:
    """Squares inside ``box`` (u0, v0, u1, v1): for each (share, n) of ``tiles``, squares of ``share`` times its
    longer side, n per axis spread from one edge to the other (one, centred, along an axis shorter than that)."""
    u0, v0, u1, v1 = np.asarray(box, dtype=np.float64)
    squares = []
    for share, n in tiles:
        side = share * max(u1 - u0, v1 - v0)
        us = np.linspace(u0 + side / 2, u1 - side / 2, n) if u1 - u0 > side else [(u0 + u1) / 2]
        vs = np.linspace(v0 + side / 2, v1 - side / 2, n) if v1 - v0 > side else [(v0 + v1) / 2]
        squares += [np.array([u - side / 2, v - side / 2, u + side / 2, v + side / 2]) for u in us for v in vs]
    return squares


def tiled_mask(looks: list[CloseLook], user: Intrinsics, logit: float) -> np.ndarray:
    """The mask (H, W) bool in the user's image that several looks give together: at each pixel, the mean of the
    mask logits of the looks whose crops see it (``robloc.warp.unwarp_logit_map``), each weighted by how far the
    pixel lies from its crop's sides (1 at the centre, 0 on a side: a link a crop cuts is read less surely near the
    cut), above ``logit``; False where no crop sees it. Looks at tiles of a crop (``search_boxes``) see the robot's
    outline with finer pixels than the one look at the whole crop. Worked out only in the window of the user's
    image that the crops cover (a camera with the user's own pixels there)."""
    out = np.zeros((user.height, user.width), dtype=bool)
    boxes = np.stack([look.box for look in looks])
    c0, r0 = np.clip(np.floor(boxes[:, :2].min(axis=0) + 0.5), 0, [user.width, user.height]).astype(int)
    c1, r1 = np.clip(np.ceil(boxes[:, 2:].max(axis=0) + 0.5), 0, [user.width, user.height]).astype(int)
    if c1 <= c0 or r1 <= r0:
        return out
    window = user.crop((c0 - 0.5, r0 - 0.5, c1 - 0.5, r1 - 0.5), (int(c1 - c0), int(r1 - r0)))
    total = weight = 0.0
    for look in looks:
        s = look.crop_logits.shape[0]
        near = np.minimum(np.arange(s) + 0.5, s - 0.5 - np.arange(s)) / (s / 2)  # 1 / s on a side, 1 in the middle
        w = np.nan_to_num(unwarp_logit_map(np.minimum.outer(near, near), window, look.crop), nan=0.0)
        total = total + w * np.nan_to_num(unwarp_logit_map(look.crop_logits, window, look.crop), nan=0.0)
        weight = weight + w
    out[r0:r1, c0:c1] = (weight > 0) & (total > logit * weight)
    return out


def surest(looks: list[CloseLook], max_edge: float) -> int:
    """The index of the look whose keypoints the close look is the most confident of (their mean confidence), the
    first look or one whose mask keeps off its crop's edge (``edge_share``)."""
    scores = [float(look.confidence.mean()) if i == 0 or edge_share(look) <= max_edge else -np.inf
              for i, look in enumerate(looks)]  # fmt: skip
    return int(np.argmax(scores))


def edge_share(look: CloseLook) -> float:
    """The share of the crop's outermost pixels (its one-pixel frame) that the close look's mask covers."""
    m = look.crop_mask
    frame = np.concatenate([m[0], m[-1], m[1:-1, 0], m[1:-1, -1]])
    return float(frame.mean())


def cut_sides(look: CloseLook, user: Intrinsics, min_share: float, keypoint_edge: float) -> np.ndarray:
    """Which sides of the crop (left, top, right, bottom) the close look's mask runs into, on more than
    ``min_share`` of that side's pixels, or one of its keypoints lies at or beyond it (within ``keypoint_edge``
    of the crop's side, a share of it), where that side lies inside the user's image (a robot cut by the image's
    own border is not cut by the crop)."""
    m = look.crop_mask
    share = np.array([m[:, 0].mean(), m[0].mean(), m[:, -1].mean(), m[-1].mean()])
    n = m.shape[0]
    kp = map_pixels(look.keypoints_px, canonical_warp(look.crop, user))
    kp = kp[np.isfinite(kp).all(1)]
    near = keypoint_edge * n
    if len(kp):
        at = np.array([kp[:, 0].min() < near, kp[:, 1].min() < near, kp[:, 0].max() > n - 1 - near,
                       kp[:, 1].max() > n - 1 - near])  # fmt: skip
        share = np.where(at, np.inf, share)
    u0, v0, u1, v1 = look.box
    inside = np.array([u0 > 0.5, v0 > 0.5, u1 < user.width - 1.5, v1 < user.height - 1.5])
    return (share > min_share) & inside


def grown_box(
    look: CloseLook, user: Intrinsics, share: float, min_share: float, keypoint_edge: float
) -> np.ndarray | None:
    """The close look's crop box grown by ``share`` of its side on each side its mask runs into (``cut_sides``
    with ``min_share`` and ``keypoint_edge``), or None where it cuts none."""
    cut = cut_sides(look, user, min_share, keypoint_edge)
    if not cut.any():
        return None
    box = np.asarray(look.box, dtype=np.float64)
    side = float(box[2] - box[0])
    return box + side * share * np.array([-1.0, -1.0, 1.0, 1.0]) * cut


def cut_share(look: CloseLook, user: Intrinsics, keypoint_edge: float) -> float:
    """How much of the crop's cut sides the mask covers (their pixels' mean; 0 where it cuts none: ``cut_sides``
    with any of its pixels and ``keypoint_edge``)."""
    m = look.crop_mask
    sides = [m[:, 0], m[0], m[:, -1], m[-1]]
    cut = cut_sides(look, user, 0.0, keypoint_edge)
    return float(np.mean([s.mean() for s, c in zip(sides, cut, strict=True) if c])) if cut.any() else 0.0


def _log_odds(p: float) -> float:
    p = min(max(p, 1e-4), 1.0 - 1e-4)
    return float(np.log(p / (1.0 - p)))


def _mask_probability(look: CloseLook) -> float:
    """The close look's mean probability over its mask's pixels (0 without a mask or its logits)."""
    if look.crop_logits is None or not look.crop_mask.any():
        return 0.0
    return float(np.mean(1.0 / (1.0 + np.exp(-look.crop_logits[look.crop_mask]))))


# What a "no robot" gate can read of the finder, the first close look (on the finder's box) and the last pass's
# look, each larger where a robot is likelier. ``confidence`` is the gate of a model chosen on robots alone; the
# others are what a gate fitted on robots and robot-free frames weighs (``robloc.pipeline.gate``): most robot-free
# boxes hold a pedestal, a cylinder or a photo's object that the close look calls robot with a low confidence, a
# thin or unsure mask, or all three, and the passes' looks at it (searched, then on the box the first found) stay
# unsure where a robot's grow sure.
LOOK_FEATURES: dict[str, Callable[[CloseLook], float]] = {
    "confidence_log_odds": lambda look: _log_odds(float(look.confidence.mean())),
    "mask_probability_log_odds": lambda look: _log_odds(_mask_probability(look)),
    "mask_share_log_odds": lambda look: _log_odds(float(look.crop_mask.mean())),
    "sure_share_log_odds": lambda look: _log_odds(
        float((look.crop_logits > SURE_LOGIT).mean()) if look.crop_logits is not None else 0.0
    ),
}
GateFeature = Callable[[Found, CloseLook, CloseLook], float]  # (found, first look, last look) -> value


def _of_first(feature: Callable[[CloseLook], float]) -> GateFeature:
    return lambda found, first, last: feature(first)


def _of_last(feature: Callable[[CloseLook], float]) -> GateFeature:
    return lambda found, first, last: feature(last)


GATE_FEATURES: dict[str, GateFeature] = {
    "confidence": lambda found, first, last: float(first.confidence.mean()),
    **{name: _of_first(f) for name, f in LOOK_FEATURES.items()},
    "finder_peak_logit": lambda found, first, last: found.peak_logit,
    **{f"last_{name}": _of_last(f) for name, f in LOOK_FEATURES.items()},
}


@dataclass(frozen=True)
class Gate:
    """The "no robot" gate: the close look confirms the finder's robot when its first look's mask covers at least
    ``min_mask_share`` of its crop and the score, a weighted sum of standardised ``GATE_FEATURES``, is at least
    ``threshold``. A gate that reads the last pass's look (a ``last_`` feature) scores once the passes are done;
    any other on the first look, before the rest is looked at. One feature with weight 1, mean 0, scale 1 is a
    plain threshold on it (the built-in gate: mean keypoint confidence ``CLOSE_MIN_CONFIDENCE``). Chosen per model
    on validation data (``robloc.pipeline.gate.choose_gate``) and kept in its two-stage ``model.json``."""

    threshold: float = CLOSE_MIN_CONFIDENCE
    features: tuple[str, ...] = ("confidence",)
    weights: tuple[float, ...] = (1.0,)
    mean: tuple[float, ...] = (0.0,)
    scale: tuple[float, ...] = (1.0,)
    bias: float = 0.0
    min_mask_share: float = CLOSE_MIN_MASK_SHARE

    def __post_init__(self) -> None:
        unknown = [f for f in self.features if f not in GATE_FEATURES]
        if unknown:
            raise InputError(f"the gate reads {unknown[0]!r}, which this robloc does not know")
        n = len(self.features)
        if not (n and len(self.weights) == len(self.mean) == len(self.scale) == n):
            raise InputError("a gate needs a weight, a mean and a scale for each of its features")

    @property
    def reads_last(self) -> bool:
        """Whether the gate scores the last pass's look too (then only once the passes are done)."""
        return any(f.startswith("last_") for f in self.features)

    def features_of(self, found: Found, first: CloseLook, last: CloseLook | None = None) -> np.ndarray:
        if last is None and self.reads_last:
            raise ValueError("this gate reads the last pass's look")
        return np.array([GATE_FEATURES[f](found, first, last) for f in self.features])

    def scores(self, values: np.ndarray) -> np.ndarray:
        """The scores (N,) of feature values (N, F), in the order of ``features``."""
        z = (np.asarray(values, dtype=np.float64) - np.asarray(self.mean)) / np.asarray(self.scale)
        return z @ np.asarray(self.weights) + self.bias

    def score(self, found: Found, first: CloseLook, last: CloseLook | None = None) -> float:
        return float(self.scores(self.features_of(found, first, last)[None])[0])

    def sees_robot(self, found: Found, first: CloseLook, last: CloseLook | None = None) -> bool:
        """Whether the close looks confirm the finder's robot (``found``): its ``first`` look on the finder's box
        and, for a gate that reads it, the ``last`` pass's look. Without ``last``, a gate that reads it answers
        for the first look's part alone (its mask's share), as ``predict`` asks before it goes on."""
        if float(first.crop_mask.mean()) < self.min_mask_share:
            return False
        if last is None and self.reads_last:
            return True
        return self.score(found, first, last) >= self.threshold

    @classmethod
    def from_json(cls, d: dict[str, Any] | None) -> Gate:
        """The gate a two-stage ``model.json`` keeps (``choose_gate``'s record; one of a model made before gates
        had several features holds only ``close_min_confidence``); the built-in one for None or {}."""
        if not d:
            return cls()
        if "features" not in d:
            return cls(threshold=float(d["close_min_confidence"]))
        try:
            return cls(threshold=float(d["threshold"]), features=tuple(d["features"]),
                       weights=tuple(map(float, d["weights"])), mean=tuple(map(float, d["mean"])),
                       scale=tuple(map(float, d["scale"])), bias=float(d.get("bias", 0.0)),
                       min_mask_share=float(d.get("min_mask_share", CLOSE_MIN_MASK_SHARE)))  # fmt: skip
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"a model.json gate is malformed ({e})") from None

    def to_json(self) -> dict[str, Any]:
        return {"features": list(self.features), "weights": [round(w, 6) for w in self.weights],
                "mean": [round(m, 6) for m in self.mean], "scale": [round(s, 6) for s in self.scale],
                "bias": round(self.bias, 6), "threshold": round(self.threshold, 6),
                "min_mask_share": self.min_mask_share}  # fmt: skip


def along_skeleton(look: CloseLook, user: Intrinsics, bones: list[tuple[int, int]], band: float) -> np.ndarray:
    """The close look's crop mask (S, S) bool, only its connected parts that touch the band ``band`` times the
    crop's side wide around the segments joining its keypoints (``Robot.bones``). The whole mask if it is one
    part, ``band`` is 0, or no part touches the band."""
    if band <= 0 or not bones:
        return look.crop_mask
    mask = look.crop_mask.astype(np.uint8)
    n, parts = cv2.connectedComponents(mask, connectivity=8)
    if n <= 2:  # the background and at most one part
        return look.crop_mask
    kp = map_pixels(look.keypoints_px, canonical_warp(look.crop, user))
    known = np.isfinite(kp).all(1)
    # a keypoint far outside the crop is pulled to a square around it (the band's direction there changes; no
    # such keypoint lies on the crop's robot anyway), so that drawing cannot overflow
    side = mask.shape[0]
    kp = np.round(np.clip(np.nan_to_num(kp), -4 * side, 5 * side)).astype(np.int64)
    road = np.zeros_like(mask)
    width = max(1, round(band * side))
    for i, j in bones:
        if known[i] and known[j]:
            cv2.line(road, (int(kp[i, 0]), int(kp[i, 1])), (int(kp[j, 0]), int(kp[j, 1])), 1, width)
    keep = np.unique(parts[(road > 0) & (mask > 0)])
    keep = keep[keep > 0]
    return np.isin(parts, keep) if len(keep) else look.crop_mask


def box_of(look: CloseLook, user: Intrinsics, bones: list[tuple[int, int]] | None, band: float) -> np.ndarray | None:
    """The robot's box as a close look sees it: its mask (given the robot's ``bones``, only the parts along its
    skeleton: ``along_skeleton``) and its confident keypoints in the image."""
    boxes = []
    ys, xs = np.nonzero(along_skeleton(look, user, bones or [], band))
    if len(xs):  # the mask's box in the crop, mapped into the user's image and cut to it (as the image shows it)
        corners = map_pixels(np.array([[xs.min() - 0.5, ys.min() - 0.5], [xs.max() + 0.5, ys.max() + 0.5]]),
                             canonical_warp(user, look.crop))  # fmt: skip
        lo = np.maximum(corners[0], -0.5)
        hi = np.minimum(corners[1], [user.width - 0.5, user.height - 0.5])
        if (hi > lo).all():
            boxes.append(np.concatenate([lo, hi]))
    kp = look.keypoints_px[user.in_image(look.keypoints_px) & (look.confidence > 0.5)]
    if len(kp):
        boxes.append(points_box(kp))
    if not boxes:
        return None
    b = np.stack(boxes)
    return np.array([b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()])
