"""The metrics, one definition each, shared by training's validation and by evaluation reports.

The paper's four (Section V, Table II):
- mask accuracy: share of pixels whose predicted class (robot probability > 0.5) matches the ground truth, at
  the network's 256x212;
- robot type accuracy: share of images whose most likely type is the true one;
- joint position error: Euclidean distance in cm, averaged over the 7 keypoints after the base (shoulder_pan
  .. flange) and over the images;
- base position error: Euclidean distance of the base in cm, averaged over the images.
Plus mask IoU (intersection over union of robot pixels, per image, averaged; 1 where both are empty).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Predictions:
    """A model's outputs for N images, as numpy arrays (camera frame, metres)."""

    mask: np.ndarray  # (N, H, W) bool
    robot_type: np.ndarray  # (N,) class index
    base: np.ndarray  # (N, 3)
    joints: np.ndarray  # (N, J, 3): the keypoints after the base


@dataclass
class Targets:
    mask: np.ndarray  # (N, H, W) bool
    robot_type: np.ndarray  # (N,)
    base: np.ndarray  # (N, 3)
    joints: np.ndarray  # (N, J, 3)


def mask_accuracy(pred: np.ndarray, gt: np.ndarray) -> float:
    return float((np.asarray(pred, bool) == np.asarray(gt, bool)).mean())


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    p, g = np.asarray(pred, bool), np.asarray(gt, bool)
    p, g = p.reshape(len(p), -1), g.reshape(len(g), -1)
    inter = (p & g).sum(1)
    union = (p | g).sum(1)
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    return float(iou.mean())


def type_accuracy(pred: np.ndarray, gt: np.ndarray) -> float:
    return float((np.asarray(pred) == np.asarray(gt)).mean())


def joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N, J) Euclidean distances in metres."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def base_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N,) Euclidean distances in metres."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def paper_metrics(pred: Predictions, gt: Targets) -> dict[str, float]:
    """The paper's four numbers and mask IoU."""
    return {
        "mask_accuracy": mask_accuracy(pred.mask, gt.mask),
        "mask_iou": mask_iou(pred.mask, gt.mask),
        "type_accuracy": type_accuracy(pred.robot_type, gt.robot_type),
        "joint_error_cm": float(joint_errors(pred.joints, gt.joints).mean() * 100),
        "base_error_cm": float(base_errors(pred.base, gt.base).mean() * 100),
    }
