"""Ground truth of one frame from joint angles, a robot model and a calibrated camera.

This is how the paper made its labels (encoders + hand-eye calibration + robot model), so the same code
serves rendered frames and real recordings. Visibility needs a render of the scene (depth and which link is
seen per pixel); without one, keypoints are only marked in or out of the image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robloc.camera import Intrinsics, check_transform, pixels_to_json, transform_points
from robloc.render.renderer import RenderResult
from robloc.robots import Robot

# A keypoint lies inside its joint housing, so whatever is drawn at its pixel is in front of it. Something
# counts as hiding it only if it is not the keypoint's own housing and lies at least this much in front.
OCCLUSION_MARGIN = 0.02  # metres


@dataclass
class FrameLabels:
    """Labels of one frame; arrays in the camera frame (OpenCV, metres) and in pixels."""

    robot: str
    q: np.ndarray  # (J,) radians
    T_cam_base: np.ndarray  # (4, 4)
    keypoint_names: list[str]
    keypoints_cam: np.ndarray  # (K, 3)
    keypoints_px: np.ndarray  # (K, 2); NaN for keypoints behind the camera
    in_image: np.ndarray  # (K,) bool
    occluded: np.ndarray  # (K,) bool: in the image but hidden by another part of the robot or another object
    mask_fraction: float | None = None  # share of the image covered by the visible robot

    @property
    def base_cam(self) -> np.ndarray:
        """(3,) the robot base origin in the camera frame (the first keypoint)."""
        return self.keypoints_cam[0]

    def to_json(self) -> dict[str, Any]:
        def rounded(a: np.ndarray, digits: int) -> list:
            return np.where(np.isfinite(a), np.round(a, digits), np.nan).tolist()

        return {
            "robot": self.robot,
            "q": rounded(self.q, 6),
            "T_cam_base": rounded(self.T_cam_base, 6),
            "base_cam": rounded(self.base_cam, 6),
            "keypoint_names": list(self.keypoint_names),
            "keypoints_cam": rounded(self.keypoints_cam, 6),
            "keypoints_px": pixels_to_json(self.keypoints_px),
            "in_image": [bool(x) for x in self.in_image],
            "occluded": [bool(x) for x in self.occluded],
            "mask_fraction": None if self.mask_fraction is None else round(float(self.mask_fraction), 6),
        }


def frame_labels(
    robot: Robot,
    q: np.ndarray,
    T_cam_base: np.ndarray,
    intrinsics: Intrinsics,
    render: RenderResult | None = None,
) -> FrameLabels:
    """Keypoints in the camera frame and in pixels, and, given a render, which ones are hidden."""
    q = robot.check_q(q)
    T_cam_base = check_transform(T_cam_base)
    kp_cam = transform_points(T_cam_base, robot.keypoints(q))
    kp_px = intrinsics.project(kp_cam)
    in_image = intrinsics.in_image(kp_px)
    occluded = np.zeros(robot.n_keypoints, dtype=bool)
    mask_fraction = None
    if render is not None:
        if render.mask.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"render is {render.mask.shape[::-1]}, intrinsics are {intrinsics.size}")
        occluded = _occluded(robot, kp_cam, kp_px, in_image, render)
        mask_fraction = float(render.mask.mean())
    return FrameLabels(
        robot=robot.name,
        q=q,
        T_cam_base=T_cam_base,
        keypoint_names=list(robot.keypoint_names),
        keypoints_cam=kp_cam,
        keypoints_px=kp_px,
        in_image=in_image,
        occluded=occluded,
        mask_fraction=mask_fraction,
    )


def own_links(robot: Robot) -> list[set[int]]:
    """Per keypoint, the links whose housing holds it: the nearest link with a mesh at or above the keypoint's
    frame, and that link's nearest meshed ancestor (a joint sits where two links meet)."""
    meshed = {v.link for v in robot.description.visuals}
    frames = robot.chain.frames

    def meshed_at_or_above(i: int) -> int:
        while i >= 0 and frames[i].name not in meshed:
            i = frames[i].parent
        return i

    result = []
    for name in robot.description.keypoint_frames:
        first = meshed_at_or_above(robot.chain.index(name))
        second = meshed_at_or_above(frames[first].parent) if first >= 0 else -1
        result.append({i for i in (first, second) if i >= 0})
    return result


def _occluded(
    robot: Robot, kp_cam: np.ndarray, kp_px: np.ndarray, in_image: np.ndarray, render: RenderResult
) -> np.ndarray:
    owners = own_links(robot)
    h, w = render.mask.shape
    occluded = np.zeros(len(kp_cam), dtype=bool)
    for k in np.flatnonzero(in_image):
        u = min(max(round(float(kp_px[k, 0])), 0), w - 1)
        v = min(max(round(float(kp_px[k, 1])), 0), h - 1)
        seen_link = int(render.link[v, u])
        in_front = render.depth[v, u] < kp_cam[k, 2] - OCCLUSION_MARGIN
        occluded[k] = bool(in_front and seen_link not in owners[k])
    return occluded
