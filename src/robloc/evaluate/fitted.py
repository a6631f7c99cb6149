"""The kinematic fit run over an evaluated split: what it makes of the network's keypoints, against the truth.

Three settings, as a user meets them: joint angles unknown (the fit finds them and the base pose, in its gauge:
q1 = q6 = 0, so the truth is put in the same gauge before comparing, and q1, q6 are not scored); the same with
the robot type given by the user (`robloc predict --robot`), whose link lengths fix the scale a wrong type
guess gets wrong; and joint angles given by the controller (the fit finds only the camera-to-base pose:
hand-eye calibration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from robloc.camera import Intrinsics
from robloc.dataset.format import Dataset
from robloc.evaluate.metrics import angle_errors_deg, rotation_errors_deg
from robloc.fit import GAUGE_JOINTS, Observation, TooFewKeypoints, fit_robot, gauge_fixed
from robloc.robots import load_robot


@dataclass
class Fitted:
    keypoints: np.ndarray  # (N, K, 3) fitted keypoints, joint angles unknown
    type_given_keypoints: np.ndarray  # (N, K, 3) the same, fitted with the true robot type
    rotation_error_deg: np.ndarray  # (N,) base orientation, in the fit's gauge
    joint_angle_error_deg: np.ndarray  # (N, 6), NaN for the gauge joints
    residual_px: np.ndarray  # (N,)
    calibration_rotation_error_deg: np.ndarray  # (N,) joint angles given
    calibration_translation_error_m: np.ndarray  # (N,)
    failed: int  # frames whose keypoints could not be fitted at all (NaN above)


def fit_split(
    raw_keypoints: np.ndarray,
    confidence: np.ndarray,
    robot_types: np.ndarray,
    ids: np.ndarray,
    data: Dataset,
    robots: list[str],
    camera: Intrinsics,
    progress: bool = True,
) -> Fitted:
    """Fit every frame's raw keypoints (N, K, 3), with the predicted robot type for the unknown-angle fit and
    the true one for the calibration (a user knows which robot they have)."""
    n = len(ids)
    kp = np.full(raw_keypoints.shape, np.nan)
    kp_type_given = np.full(raw_keypoints.shape, np.nan)
    rot, res, cal_rot, cal_t = (np.full(n, np.nan) for _ in range(4))
    failed = 0
    angles = np.full((n, 6), np.nan)
    scored = [j for j in range(6) if j not in GAUGE_JOINTS]
    for i in tqdm(range(n), desc="kinematic fit", unit="frame", disable=not progress):
        frame = data.frame(int(ids[i]))
        obs = Observation.from_network(raw_keypoints[i], camera, confidence[i])
        predicted = load_robot(robots[int(robot_types[i])])
        try:
            fit = fit_robot(predicted, obs, camera)
        except TooFewKeypoints:  # e.g. all behind the camera: nothing to fit
            failed += 1
            continue
        kp[i], res[i] = fit.keypoints_cam, fit.residual_px
        q_gt, T_gt = gauge_fixed(predicted, frame.q, frame.T_cam_base)
        rot[i] = rotation_errors_deg(fit.T_cam_base[:3, :3], T_gt[:3, :3])
        angles[i, scored] = angle_errors_deg(fit.q[scored], q_gt[scored])
        truth = load_robot(frame.robot)
        same = truth.name == predicted.name
        kp_type_given[i] = fit.keypoints_cam if same else fit_robot(truth, obs, camera).keypoints_cam
        calibration = fit_robot(truth, obs, camera, q=frame.q)
        cal_rot[i] = rotation_errors_deg(calibration.T_cam_base[:3, :3], frame.T_cam_base[:3, :3])
        cal_t[i] = np.linalg.norm(calibration.T_cam_base[:3, 3] - frame.T_cam_base[:3, 3])
    return Fitted(kp, kp_type_given, rot, angles, res, cal_rot, cal_t, failed)
