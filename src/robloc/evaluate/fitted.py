"""The kinematic fit run over an evaluated split: what it makes of the network's keypoints, against the truth.

Three settings, as a user meets them: joint angles unknown (the fit finds them and the base pose, in its gauge:
the robot's gauge joints at 0, a UR's q1 and q6, so the truth is put in the same gauge before comparing, and the
gauge joints are not scored); the same with
the robot type given by the user (`robloc predict --robot`), whose link lengths fix the scale a wrong type
guess gets wrong; and joint angles given by the controller (the fit finds only the camera-to-base pose:
hand-eye calibration).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from robloc.fit import free_joints, gauge_fixed
from robloc.metrics import angle_errors_deg, mask_iou, rotation_errors_deg
from robloc.robots import load_robot

if TYPE_CHECKING:
    from robloc.dataset.format import Frame
    from robloc.infer import Localiser


@dataclass
class Fitted:
    keypoints: np.ndarray  # (N, K, 3) fitted keypoints, joint angles unknown
    type_given_keypoints: np.ndarray  # (N, K, 3) the same, fitted with the true robot type
    rotation_error_deg: np.ndarray  # (N,) base orientation, in the fit's gauge
    joint_angle_error_deg: np.ndarray  # (N, n_joints), NaN for the gauge joints
    residual_px: np.ndarray  # (N,)
    calibration_rotation_error_deg: np.ndarray  # (N,) joint angles given
    calibration_translation_error_m: np.ndarray  # (N,)
    failed: int  # frames whose keypoints could not be fitted at all (NaN above)
    robot_type: np.ndarray | None = None  # (N,) the type predict returns with the fit (class index; -1: not fitted)
    # render and compare (``Localiser.refine``), NaN without it: the answer's quality score, its rendered
    # silhouette's IoU with the true mask, and the close look's mask's IoU beside it (both in the user's image)
    quality: np.ndarray | None = None  # (N,)
    silhouette_iou: np.ndarray | None = None  # (N,)
    mask_iou: np.ndarray | None = None  # (N,)
    # (N, K, 3) keypoints of the true joint angles at the camera pose fitted from them (DREAM's ADD: PnP with the
    # joint configuration known), NaN where it could not be fitted
    calibration_keypoints: np.ndarray | None = None
    # (N,) the answer's own expected error (``Prediction.expected_error_m``), NaN where the model has no error model
    expected_error: np.ndarray | None = None


def score_fits(
    loc: Localiser, readings: list, progress: bool = True, true_mask: Callable[[Frame], np.ndarray] | None = None
) -> Fitted:
    """Fit every frame's reading (``Localiser.answer``, as ``robloc predict`` does) three ways and score each
    against the frame's truth: with the predicted robot type, with the true one (``--robot``), and with the true
    type and joint angles (``--joint-angles``: the camera pose alone). ``readings``: (Frame, Reading) pairs;
    ``true_mask``: frame -> its true mask (H, W) bool, for the masks' IoU where render and compare gives a
    silhouette."""
    n = len(readings)
    k = len(loc.keypoint_names)
    kp, kp_type_given = np.full((n, k, 3), np.nan), np.full((n, k, 3), np.nan)
    rot, res, cal_rot, cal_t = (np.full(n, np.nan) for _ in range(4))
    failed = 0
    angles = None
    types = np.full(n, -1, np.int64)
    quality, sil_iou, masks_iou, expected = (np.full(n, np.nan) for _ in range(4))
    cal_kp = np.full((n, k, 3), np.nan)
    for i, (frame, reading) in enumerate(tqdm(readings, desc="kinematic fit", unit="frame", disable=not progress)):
        fit = loc.answer(reading)
        if fit.T_cam_base is None:  # too few keypoints to fit: nothing to score
            failed += 1
            continue
        predicted = load_robot(fit.robot_type)
        types[i] = loc.robots.index(fit.robot_type)
        if angles is None:
            angles = np.full((n, predicted.n_joints), np.nan)
        scored = free_joints(predicted)
        kp[i], res[i] = fit.keypoints_cam, fit.fit_residual_px
        if fit.quality is not None:
            quality[i] = fit.quality
        if fit.expected_error_m is not None:
            expected[i] = fit.expected_error_m
        if fit.silhouette is not None and true_mask is not None:
            truth = true_mask(frame)[None]
            sil_iou[i], masks_iou[i] = mask_iou(fit.silhouette[None], truth), mask_iou(fit.mask[None], truth)
        q_gt, T_gt = gauge_fixed(predicted, frame.q, frame.T_cam_base)
        rot[i] = rotation_errors_deg(fit.T_cam_base[:3, :3], T_gt[:3, :3])
        angles[i, scored] = angle_errors_deg(fit.joint_angles[scored], q_gt[scored])
        same = frame.robot == fit.robot_type
        kp_type_given[i] = fit.keypoints_cam if same else loc.answer(reading, robot=frame.robot).keypoints_cam
        calibration = loc.answer(reading, robot=frame.robot, joint_angles=frame.q)
        if calibration.T_cam_base is not None:
            cal_rot[i] = rotation_errors_deg(calibration.T_cam_base[:3, :3], frame.T_cam_base[:3, :3])
            cal_t[i] = np.linalg.norm(calibration.T_cam_base[:3, 3] - frame.T_cam_base[:3, 3])
            cal_kp[i] = calibration.keypoints_cam
    if angles is None:
        angles = np.full((n, len(readings[0][0].q) if readings else 0), np.nan)
    return Fitted(kp, kp_type_given, rot, angles, res, cal_rot, cal_t, failed, types, quality, sil_iou, masks_iou,
                  cal_kp, expected)  # fmt: skip
