"""Running a model over a split part exactly as ``robloc predict`` runs it (``Localiser.read`` then ``answer``, on
each frame's own image and camera), collecting what evaluation needs: outputs, ground truth, timing."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from robloc.camera import points_box
from robloc.dataset.decoded import DecodedSplit
from robloc.dataset.format import Dataset, Frame
from robloc.errors import InputError
from robloc.evaluate.fitted import Fitted, score_fits
from robloc.infer.api import Localiser, Reading
from robloc.metrics import Predictions, Targets
from robloc.model import check_data_fits
from robloc.warp import warp_image


@dataclass
class Evaluated:
    """Predictions and ground truth of the frames of one split part where a robot was found (all of them for a
    one-network model), with the frames they belong to. Masks and pictures are in the finder's camera."""

    pred: Predictions
    gt: Targets
    type_probs: np.ndarray  # (N, T)
    ids: np.ndarray  # (N,) frame ids
    images: DecodedSplit  # network-size images and masks, for pictures
    ms_per_image: float  # the networks' time per image (``Localiser.read``), batch 1, median
    threads: int
    confidence: np.ndarray  # (N, K) the network's keypoint confidences (1 where it gives none)
    keypoints_px: np.ndarray  # (N, K, 2) in each frame's own image
    not_found_ids: np.ndarray  # frames with a robot where none was found (two stages)
    without_robot: int = 0  # frames drawn without the robot (``Frame.robot_visible`` false)
    said_no_robot: int = 0  # ... of which the model said "no robot"
    boxes: np.ndarray | None = None  # (N, 4) the close look's last crop in each frame's own image (two stages)


def run_localiser(
    loc: Localiser,
    data: Dataset,
    protocol: str | None,
    part: str,
    progress: bool = True,
    fit: bool = True,
    true_boxes: bool = False,
) -> tuple[Evaluated, Fitted | None]:
    """The model's answers on every frame of ``protocol``/``part`` (raw, and fitted the three ways of
    ``robloc.evaluate.fitted``), and its time per image. ``true_boxes`` (two stages): the close look starts from
    the box around the true mask instead of the finder's, which shows what the finder costs."""
    if loc.close_alone:
        raise InputError(
            "this is a close look alone: score it on whole frames behind a finder "
            "(`robloc stack --finder RUN --close RUN --out DIR`, then evaluate DIR)"
        )
    if true_boxes and not loc.two_stage:
        raise InputError("true boxes replace a finder's: only a two-stage model has one")
    check_data_fits(loc.config, data.keypoint_names, data.meta["robots"])
    frames = data.split(protocol, part)
    if not frames:
        raise InputError(f"split {protocol or '(first)'} part {part!r} of {data.root} has no frames")
    robots = list(loc.robots)
    readings: list[tuple[Frame, Reading]] = []
    times = []
    for f in tqdm(frames, desc="predicting", unit="frame", disable=not progress):
        rgb = data.rgb(f)
        box = points_box(np.argwhere(data.mask(f))[:, ::-1]) if true_boxes and f.robot_visible else None
        t0 = time.perf_counter()
        readings.append((f, loc.read(rgb, data.frame_intrinsics(f), box=box)))
        times.append(time.perf_counter() - t0)
    empty = [r for f, r in readings if not f.robot_visible]  # scored apart: the answer must be "no robot"
    readings = [(f, r) for f, r in readings if f.robot_visible]
    found = [(f, r) for f, r in readings if r.robot_found]
    if not found:
        raise InputError(f"no robot was found in any frame of {data.root} ({protocol or '(first)'}/{part})")
    images = DecodedSplit(
        data, protocol, part, tuple(loc.config.input_size), robots, [f.id for f, _ in found], progress=progress,
        camera=loc.canonical,
    )  # fmt: skip
    order = {int(i): n for n, i in enumerate(images.ids)}
    found.sort(key=lambda fr: order[fr[0].id])
    answers = [loc.answer(r, fit=False) for _, r in found]
    kp = np.stack([p.raw_keypoints_cam for p in answers])
    masks = np.stack([warp_image(p.mask.astype(np.uint8), r.user, loc.canonical, nearest=True) > 0
                      for p, (_, r) in zip(answers, found, strict=True)])  # fmt: skip
    probs = np.stack([[p.type_probs[name] for name in robots] for p in answers])
    pred = Predictions(masks, probs.argmax(1), kp[:, 0], kp[:, 1:])
    gt = Targets(
        images.masks[:] > 0, images.types.copy(), images.keypoints[:, 0].copy(), images.keypoints[:, 1:].copy()
    )
    ev = Evaluated(
        pred, gt, probs, images.ids.copy(), images, float(np.median(times) * 1000), torch.get_num_threads(),
        np.stack([p.keypoint_confidence for p in answers]), np.stack([p.raw_keypoints_px for p in answers]),
        np.array([f.id for f, r in readings if not r.robot_found], np.int64),
        len(empty), sum(not r.robot_found for r in empty),
        np.stack([r.box for _, r in found]).astype(np.float64) if loc.two_stage else None,
    )  # fmt: skip
    fitted = score_fits(loc, found, progress, true_mask=data.mask) if fit else None
    return ev, fitted
