"""Choosing a two-stage model's settings on validation data: its "no robot" gate (the close look's mean keypoint
confidence that keeps a chosen share of the robots the finder found) and its mask's threshold (the logit with the
best mean mask IoU). Confidences and logits are the close look's own (each close look trained anew has others), so
both are chosen per model and written into its ``model.json`` (``robloc stack``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.errors import InputError
from robloc.evaluate.metrics import mask_iou
from robloc.infer.api import Localiser
from robloc.infer.stages import CLOSE_MIN_MASK_SHARE, MASK_LOGIT, MASK_LOGITS

KEEP = 0.99  # of the robots the finder found, the share the gate lets through


def choose_gate(loc: Localiser, data_dirs: list[str | Path], keep: float = KEEP, progress: bool = True) -> dict:
    """The gate (``close_min_confidence``) that keeps ``keep`` of the robots found on every frame showing one in
    ``data_dirs`` (labelled data sets, validation seeds), and how it was chosen; frames drawn without the robot
    say how often it then answers "no robot" where there is none."""
    if not 0.0 < keep <= 1.0:
        raise InputError(f"the share of robots to keep must be in (0, 1], got {keep}")
    robots, empties, sets = [], [], []
    for d in data_dirs:
        data = Dataset(d)
        sets.append({"data": Path(d).name, "preset": data.meta.get("preset"), "seed": data.meta.get("seed")})
        for f in tqdm(data.frames, desc=f"gate {Path(d).name}", unit="frame", disable=not progress):
            look = loc.first_look(data.rgb(f), data.frame_intrinsics(f))
            score = -1.0 if look is None or look.crop_mask.mean() < CLOSE_MIN_MASK_SHARE else look.confidence.mean()
            (robots if f.robot_visible else empties).append(float(score))
    found = np.array([s for s in robots if s >= 0])
    if not len(found):
        raise InputError("the finder found no robot in the data given: no gate can be chosen from them")
    gate = float(np.quantile(found, 1.0 - keep))
    out: dict[str, Any] = {"close_min_confidence": round(gate, 4), "keep": keep, "chosen_on": sets,
                           "robot_frames": len(robots), "found_by_finder": len(found),
                           "confirmed": int((found >= gate).sum())}  # fmt: skip
    if empties:
        out["frames_without_robot"] = len(empties)
        out["said_no_robot"] = int(sum(s < gate for s in empties))
    return out


def choose_mask_logit(
    loc: Localiser, data_dirs: list[str | Path], logits: tuple[float, ...] = MASK_LOGITS, progress: bool = True
) -> dict:
    """The close look's mask threshold (``mask_logit``): of ``logits``, the one whose masks, as ``predict`` answers
    them, have the best mean IoU with the true masks of the frames showing a robot in ``data_dirs`` (labelled
    validation sets; at each image's own resolution; frames where no robot was found count as 0 whatever the
    threshold), with the mean IoU each threshold gave."""
    if not logits:
        raise InputError("no mask thresholds to choose from")
    if not loc.two_stage:
        raise InputError("a mask threshold is chosen for a two-stage model's close look: this model has none")
    ious, sets = [], []
    for d in data_dirs:
        data = Dataset(d)
        sets.append({"data": Path(d).name, "preset": data.meta.get("preset"), "seed": data.meta.get("seed")})
        frames = [f for f in data.frames if f.robot_visible]
        for f in tqdm(frames, desc=f"mask {Path(d).name}", unit="frame", disable=not progress):
            reading = loc.read(data.rgb(f), data.frame_intrinsics(f))
            if reading.look is None:
                ious.append([0.0] * len(logits))
                continue
            true = data.mask(f)[None]
            ious.append([mask_iou(reading.look.mask(reading.user, t)[None], true) for t in logits])
    if not ious:
        raise InputError("the data given show no robot: no mask threshold can be chosen from them")
    mean = np.mean(ious, axis=0)
    # the best mean IoU; among equal ones the threshold nearest the built-in one (equal masks at every threshold)
    best = min(range(len(logits)), key=lambda i: (-round(float(mean[i]), 12), abs(logits[i] - MASK_LOGIT)))
    return {"logit": float(logits[best]), "chosen_on": sets, "robot_frames": len(ious),
            "mean_iou": {f"{t:g}": round(float(m), 4) for t, m in zip(logits, mean, strict=True)}}  # fmt: skip
