"""The metrics, one definition each, shared by training's validation and by evaluation reports.

The paper's four (Section V, Table II):
- mask accuracy: share of pixels whose predicted class (robot probability > 0.5) matches the ground truth, at
  the network's 256x212;
- robot type accuracy: share of images whose most likely type is the true one;
- joint position error: Euclidean distance in cm, averaged over the keypoints after the base (a UR's 7,
  shoulder_pan .. flange) and over the images;
- base position error: Euclidean distance of the base in cm, averaged over the images.
Plus mask IoU (intersection over union of robot pixels, per image, averaged; 1 where both are empty), and for
the kinematic fit: the angle of the rotation between the fitted and the true base orientation (degrees), and the
wrapped difference of joint angles (degrees).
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


def mask_false_missed(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """How a mask errs, mean over images (N, H, W): the false share (its pixels that are not robot, over its
    pixels; 0 for an empty mask) and the missed share (robot pixels it leaves out, over the robot's; 0 for an
    image without one). A fat mask's false share is above its missed share."""
    p, g = np.asarray(pred, bool), np.asarray(gt, bool)
    p, g = p.reshape(len(p), -1), g.reshape(len(g), -1)
    false = (p & ~g).sum(1) / np.maximum(p.sum(1), 1)
    missed = (g & ~p).sum(1) / np.maximum(g.sum(1), 1)
    return float(false.mean()), float(missed.mean())


def rank_correlation(score: np.ndarray, error: np.ndarray) -> float:
    """Spearman's rank correlation of a quality score with an error, signed so that a score that is high where the
    error is low reads positive (1: it orders the answers exactly as their errors do); NaN with fewer than 3
    finite pairs."""
    from scipy.stats import spearmanr

    a, b = np.asarray(score, np.float64), np.asarray(error, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    return float(-spearmanr(a[ok], b[ok]).statistic)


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


# -- beyond the paper -------------------------------------------------------------------------------------------
ADD_MAX_M = 0.10  # DREAM: ADD accuracy curve from 0 to 10 cm
PCK_MAX_PX = 20.0  # DREAM: PCK curve from 0 to 20 px


def distribution_cm(errors_m: np.ndarray) -> dict[str, float]:
    """Mean, median and 95th percentile of errors given in metres, in cm."""
    e = np.asarray(errors_m, np.float64) * 100
    return {"mean": float(e.mean()), "median": float(np.median(e)), "p95": float(np.percentile(e, 95))}


def auc(values: np.ndarray, max_threshold: float, steps: int = 1000) -> float:
    """Area under the accuracy-threshold curve (share of values below t, for t from 0 to max), normalised to 0-1.

    This is DREAM's definition for ADD (mean 3D keypoint distance per image, 0-10 cm) and PCK (2D keypoint
    distance, 0-20 px).
    """
    v = np.sort(np.asarray(values, np.float64).ravel())
    if len(v) == 0:
        return float("nan")
    t = np.linspace(0.0, max_threshold, steps)
    accuracy = np.searchsorted(v, t, side="right") / len(v)
    return float(np.trapezoid(accuracy, t) / max_threshold)


def add_auc(pred_kp: np.ndarray, gt_kp: np.ndarray) -> float:
    """ADD AUC over all keypoints (N, K, 3) in metres: per image the mean 3D distance over the K keypoints
    (robloc: all of the robot's, base included), then the AUC from 0 to 10 cm."""
    return auc(joint_errors(pred_kp, gt_kp).mean(axis=1), ADD_MAX_M)


def pck_auc(pred_px: np.ndarray, gt_px: np.ndarray, in_image: np.ndarray) -> float:
    """PCK AUC over the keypoints whose ground truth lies inside the image (N, K, 2 pixels at the data set's
    image size; a prediction behind the camera counts as infinitely far), from 0 to 20 px."""
    d = np.linalg.norm(np.asarray(pred_px, np.float64) - np.asarray(gt_px, np.float64), axis=-1)
    d = np.where(np.isfinite(d), d, np.inf)
    return auc(d[np.asarray(in_image, bool)], PCK_MAX_PX)


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, n_classes: int) -> np.ndarray:
    """(T, T) counts: rows true type, columns predicted type."""
    m = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(m, (np.asarray(gt, int), np.asarray(pred, int)), 1)
    return m


def rotation_errors_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Angle (degrees) of the rotation taking each predicted orientation (..., 3, 3) to the true one."""
    c = (np.einsum("...ji,...ji->...", R_pred, R_gt) - 1.0) / 2.0  # trace(R_pred^T R_gt) = cos(angle) * 2 + 1
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def angle_errors_deg(q_pred: np.ndarray, q_gt: np.ndarray) -> np.ndarray:
    """Joint angle differences (degrees), wrapped to [0, 180]."""
    return np.degrees(np.abs(np.angle(np.exp(1j * (np.asarray(q_pred) - np.asarray(q_gt))))))


def line_of_sight_errors(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each camera-frame point's error split along the camera's line of sight through the true point and across
    it: (signed along, + where the prediction is farther than the truth; across), both (...,) in metres. One image
    pins a point's direction far better than its distance, so where an answer's error lies says what limits it."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    ray = gt / np.linalg.norm(gt, axis=-1, keepdims=True)
    e = pred - gt
    along = (e * ray).sum(-1)
    return along, np.linalg.norm(e - along[..., None] * ray, axis=-1)


def line_of_sight_summary(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """``line_of_sight_errors`` over (N, J, 3) points, per image (mean over its points), in cm: the along and
    across errors' mean and median, the signed along error's median (the answers' bias in distance), the share of
    the squared error that lies along the line of sight, and the median ratio of predicted to true distance."""
    ok = np.isfinite(pred).all(-1) & np.isfinite(gt).all(-1)
    if not ok.any():
        return {}
    along, across = line_of_sight_errors(np.where(ok[..., None], pred, 1.0), np.where(ok[..., None], gt, 1.0))
    along, across = np.where(ok, along, np.nan), np.where(ok, across, np.nan)
    frames = ok.any(-1)
    a = np.nanmean(np.abs(along[frames]), -1) * 100
    c = np.nanmean(across[frames], -1) * 100
    s = np.nanmean(along[frames], -1) * 100
    ratio = np.linalg.norm(pred[ok], axis=-1) / np.linalg.norm(gt[ok], axis=-1)
    return {
        "along_cm_mean": float(a.mean()),
        "along_cm_median": float(np.median(a)),
        "across_cm_mean": float(c.mean()),
        "across_cm_median": float(np.median(c)),
        "along_signed_cm_median": float(np.median(s)),
        "along_share": float(np.nansum(along[frames] ** 2) / np.nansum(along[frames] ** 2 + across[frames] ** 2)),
        "distance_ratio_median": float(np.median(ratio)),
    }
