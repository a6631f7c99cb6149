"""`robloc calibrate --suggest N`: the joint configurations to record next, the ones that pin a fixed camera's
pose down the most.

Which configurations are recorded decides how well the pose is known: images of the arm in nearly one shape
leave it free to turn about their common line of sight. Candidates are drawn within the robot's sampling limits
and kept where the robot is in view of the calibrated camera (every keypoint in front of it and inside the image,
away from its edge), clear of itself (MuJoCo's collision check of its collision shapes) and above its mounting
plane. Each candidate's information about the pose (``robloc.fit.pose_information``: what its keypoints would
tell the fit) is weighed against what the recorded images already tell it, and candidates are taken one at a
time, each the one that shrinks the pose's uncertainty ellipsoid (the determinant of its covariance) most with
the ones taken before it (greedy D-optimal design). The covariance predicted after recording them is the
calibration's, updated with their information (``predicted_covariance``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.fileio import atomic_path
from robloc.fit import CALIBRATION_DEPTH_WEIGHT, pose_information
from robloc.robots import Robot

CANDIDATES = 1500  # joint configurations drawn per suggestion
EDGE_SHARE = 0.05  # a keypoint must lie this share of the image's side inside its edge
NEAR_M = 0.3  # ... and this far in front of the camera
PLANE_CLEARANCE_M = 0.03  # every keypoint beyond the base's this far above the mounting plane (z = 0)


@dataclass
class Suggestion:
    q: np.ndarray  # (N, n_joints) the configurations to record, in the order taken
    covariance_now: np.ndarray  # (6, 6) the calibration's
    covariance_after: np.ndarray  # (6, 6) predicted once they are recorded too
    candidates: int  # how many drawn configurations could be recorded (in view, clear)
    drawn: int

    @staticmethod
    def sigmas(cov: np.ndarray) -> tuple[float, float]:
        """(rotation 1-sigma in degrees, translation 1-sigma in metres): sqrt of each block's trace."""
        return float(np.degrees(np.sqrt(np.trace(cov[:3, :3])))), float(np.sqrt(np.trace(cov[3:, 3:])))


def recordable(robot: Robot, qs: np.ndarray, T_cam_base: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N,) bool: where the robot at ``qs`` is in view of the camera and above its mounting plane (the
    collision check is ``clear_of_itself``)."""
    kp = robot.keypoints(qs)  # (N, K, 3) in the base frame
    cam = kp @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    u, v = np.moveaxis(intrinsics.project(cam), -1, 0)  # NaN behind the camera: never inside
    mu, mv = EDGE_SHARE * intrinsics.width, EDGE_SHARE * intrinsics.height
    inside = (u > mu) & (u < intrinsics.width - mu) & (v > mv) & (v < intrinsics.height - mv) & (cam[..., 2] > NEAR_M)
    above = (kp[:, 1:, 2] > PLANE_CLEARANCE_M).all(1)
    return inside.all(1) & above


def clear_of_itself(robot: Robot, qs: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N,) bool: where the robot's collision shapes at ``qs`` touch neither each other nor the floor."""
    from robloc.render import Renderer, SceneConfig

    ok = np.zeros(len(qs), bool)
    with Renderer(robot, intrinsics.scaled(64, 48), SceneConfig(collision=True, floor=False)) as renderer:
        for i, q in enumerate(qs):
            renderer.set_pose(q)
            ok[i] = not renderer.in_contact()
    return ok


def predicted_covariance(covariance: np.ndarray, information_now: np.ndarray, added: np.ndarray) -> np.ndarray:
    """The pose's covariance once images of information ``added`` (6, 6) are recorded beside those of
    ``information_now``: the residuals' variance times the inverse of the information then, the variance the one
    that makes ``information_now`` explain the calibration's ``covariance`` on average over the six directions
    (a trace: a covariance from few images is singular, the sandwich's rank its number of images)."""
    s2 = float(np.trace(covariance @ information_now)) / 6
    return s2 * np.linalg.inv(information_now + added)


def suggest(
    robot: Robot, T_cam_base: np.ndarray, covariance: np.ndarray, recorded: np.ndarray, intrinsics: Intrinsics,
    n: int, seed: int = 0, candidates: int = CANDIDATES,
) -> Suggestion:  # fmt: skip
    """``n`` joint configurations to record next, for a camera calibrated at ``T_cam_base`` with ``covariance``
    from images at joint angles ``recorded`` (M, n_joints)."""
    if n < 1:
        raise InputError(f"--suggest takes how many configurations to suggest: at least 1, got {n}")
    rng = np.random.default_rng(seed)
    low, high = robot.sampling_limits.T
    drawn = rng.uniform(low, high, (candidates, robot.n_joints))
    keep = recordable(robot, drawn, T_cam_base, intrinsics)
    if keep.any():
        keep[keep] = clear_of_itself(robot, drawn[keep], intrinsics)
    pool = drawn[keep]
    if len(pool) < n:
        raise InputError(f"only {len(pool)} of {candidates} configurations drawn within {robot.name}'s limits keep "
                         f"it in view of this camera and clear of itself: {n} asked for")  # fmt: skip
    # what each image tells the calibration's own problem (its depth weight)
    now = pose_information(robot, np.asarray(recorded, np.float64), T_cam_base, intrinsics,
                           CALIBRATION_DEPTH_WEIGHT).sum(0)  # fmt: skip
    gains = pose_information(robot, pool, T_cam_base, intrinsics, CALIBRATION_DEPTH_WEIGHT)  # (P, 6, 6)
    total, taken = now.copy(), []
    for _ in range(n):
        logdets = np.linalg.slogdet(total[None] + gains)[1]
        logdets[taken] = -np.inf
        best = int(np.argmax(logdets))
        taken.append(best)
        total = total + gains[best]
    after = predicted_covariance(covariance, now, total - now)
    return Suggestion(pool[taken], covariance, after, len(pool), candidates)


def urscript(qs: np.ndarray, acceleration: float = 0.5, speed: float = 0.3) -> str:
    """The configurations as a URScript program of ``movej`` moves (joint angles in radians), with a pause at
    each for the camera."""
    lines = ["def robloc_calibration_poses():"]
    for q in qs:
        angles = ", ".join(f"{v:.5f}" for v in q)
        lines += [f"  movej([{angles}], a={acceleration}, v={speed})", "  sleep(1.0)"]
    lines.append("end")
    return "\n".join(lines) + "\n"


PROGRAM_WRITERS = {"urscript": (".script", "URScript movej moves", urscript)}  # a description's ``program``


@dataclass
class SuggestionFiles:
    suggestion: Suggestion
    yaml: Path  # the configurations and the predicted 1-sigma
    program: Path | None  # the same moves in the robot controller's language, where its description names one
    program_kind: str | None  # what that file holds, in words


def write_suggestions(
    robot: Robot, T_cam_base: np.ndarray, covariance: np.ndarray, recorded: np.ndarray, intrinsics: Intrinsics,
    n: int, path: str | Path,
) -> SuggestionFiles:  # fmt: skip
    """``suggest`` written where a person takes it to the robot: ``path`` (YAML: the joint names, the angles, the
    1-sigma now and predicted after) and, for a robot whose description names its controller's ``program``, the
    moves in that language beside it (``urscript``: ``path`` with the suffix ``.script``). Both atomically."""
    s = suggest(robot, T_cam_base, covariance, recorded, intrinsics, n)
    (r0, t0), (r1, t1) = s.sigmas(s.covariance_now), s.sigmas(s.covariance_after)
    path = Path(path)
    text = "# robloc calibrate --suggest: record these joint configurations too, then calibrate again\n"
    text += yaml.safe_dump({
        "robot": robot.name,
        "joint_names": list(robot.joint_names),
        "joint_angles_rad": [[round(float(v), 5) for v in q] for q in s.q],
        "uncertainty_1sigma": {"now": {"rotation_deg": round(r0, 4), "translation_m": round(t0, 5)},
                               "predicted_after": {"rotation_deg": round(r1, 4), "translation_m": round(t1, 5)}},
        "recordable_of_drawn": [s.candidates, s.drawn],
    }, sort_keys=False, width=200, default_flow_style=None)  # fmt: skip
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    program, kind = None, None
    if robot.description.program is not None:
        suffix, kind, writer = PROGRAM_WRITERS[robot.description.program]
        program = path.with_suffix(suffix)
        with atomic_path(program) as tmp:
            tmp.write_text(writer(s.q))
    return SuggestionFiles(s, path, program, kind)
