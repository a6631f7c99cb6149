"""Running a model over a split part, collecting what evaluation needs: outputs, ground truth, timing."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from robloc.camera import Intrinsics
from robloc.dataset.format import Dataset
from robloc.errors import InputError
from robloc.evaluate.metrics import Predictions, Targets
from robloc.model import check_data_fits
from robloc.train.data import DecodedSplit


@dataclass
class Evaluated:
    """Predictions and ground truth of one split part, with the frames they belong to."""

    pred: Predictions
    gt: Targets
    type_probs: np.ndarray  # (N, T)
    ids: np.ndarray  # (N,) frame ids
    images: DecodedSplit  # network-size images and masks, for pictures
    ms_per_image: float  # forward time per image, batch 1
    threads: int
    confidence: np.ndarray  # (N, K) the network's keypoint confidences (1 where it gives none)


def run_model(
    model: nn.Module, data: Dataset, protocol: str | None, part: str, batch_size: int = 32, progress: bool = True
) -> Evaluated:
    """The model's outputs on every frame of ``protocol``/``part``, and its forward time per image."""
    check_data_fits(model.config, data.keypoint_names, data.meta["robots"])
    frames = data.split(protocol, part)
    if not frames:
        raise InputError(f"split {protocol or '(first)'} part {part!r} of {data.root} has no frames")
    cfg = model.config
    camera = Intrinsics.from_dict(cfg.intrinsics)  # data from another camera is warped into the network's
    images = DecodedSplit(
        data, protocol, part, tuple(cfg.input_size), list(cfg.robots), [f.id for f in frames], progress=progress,
        camera=camera,
    )  # fmt: skip
    model = model.eval().to(memory_format=torch.channels_last)
    masks, types, probs, bases, joints, confidence = [], [], [], [], [], []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            b = images.batch(np.arange(start, min(len(images), start + batch_size)))
            out = model(b["image"])
            masks.append((out["mask_logits"][:, 0] > 0).numpy())
            p = torch.softmax(out["type_logits"], 1).numpy()
            probs.append(p)
            types.append(p.argmax(1))
            bases.append(out["base"].numpy())
            joints.append(out["joints"].numpy())
            c = out.get("keypoint_confidence")
            confidence.append(c.float().numpy() if c is not None else np.ones((len(p), len(cfg.keypoint_names))))
        one = images.batch(np.arange(1))["image"]
        for _ in range(3):
            model(one)
        t0 = time.perf_counter()
        repeats = 20
        for _ in range(repeats):
            model(one)
        ms = (time.perf_counter() - t0) / repeats * 1000
    pred = Predictions(np.concatenate(masks), np.concatenate(types), np.concatenate(bases), np.concatenate(joints))
    gt = Targets(
        images.masks[:] > 0, images.types.copy(), images.keypoints[:, 0].copy(), images.keypoints[:, 1:].copy()
    )
    return Evaluated(
        pred, gt, np.concatenate(probs), images.ids.copy(), images, ms, torch.get_num_threads(),
        np.concatenate(confidence),
    )  # fmt: skip
