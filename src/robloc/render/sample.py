"""One rendered frame with its labels and an overlay, written to a folder: the quickest check by eye."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from robloc.camera import Intrinsics, look_at
from robloc.fileio import write_image, write_json
from robloc.groundtruth import FrameLabels, frame_labels
from robloc.render.renderer import Renderer, RenderResult
from robloc.robots import Robot
from robloc.visualize import draw_overlay


def orbit_eye(target: np.ndarray, azimuth_deg: float, elevation_deg: float, distance: float) -> np.ndarray:
    """Camera position at ``distance`` from ``target``, azimuth about +z from +x, elevation above the xy plane."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    offset = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return np.asarray(target, dtype=np.float64) + distance * offset


def render_view(
    robot: Robot,
    q: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    camera: np.ndarray | None = None,
    eye: np.ndarray | None = None,
    target: np.ndarray | None = None,
) -> tuple[RenderResult, FrameLabels]:
    """``robot`` at ``q`` (default: its description's view pose, ``Robot.view_pose``) seen from ``eye`` or from
    ``camera`` (azimuth, elevation, distance around ``target``; default: a view of the whole arm), with its
    labels."""
    q = robot.view_pose if q is None else q
    intrinsics = intrinsics or Intrinsics.kinect_v2()
    target = np.array([0.0, 0.0, 0.35 * robot.reach]) if target is None else target
    if eye is None:
        az, el, dist = (35.0, 25.0, 0.5 + 1.4 * robot.reach) if camera is None else camera
        eye = orbit_eye(target, az, el, dist)
    T_cam_base = look_at(eye, target)
    with Renderer(robot, intrinsics) as renderer:
        frame = renderer.render(q, T_cam_base)
    return frame, frame_labels(robot, q, T_cam_base, intrinsics, frame)


def render_sample(
    robot: Robot,
    out: Path,
    q: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    camera: np.ndarray | None = None,
    eye: np.ndarray | None = None,
    target: np.ndarray | None = None,
) -> FrameLabels:
    """Render ``robot`` at ``q`` and write ``rgb.png``, ``mask.png``, ``labels.json``, ``overlay.png`` and the
    camera as ``camera.yaml`` (a ROS camera_info, for ``robloc predict --intrinsics``)."""
    intrinsics = intrinsics or Intrinsics.kinect_v2()
    frame, labels = render_view(robot, q, intrinsics, camera, eye, target)
    out.mkdir(parents=True, exist_ok=True)
    write_image(out / "rgb.png", frame.rgb)
    write_image(out / "mask.png", frame.mask)
    write_json(out / "labels.json", {"intrinsics": intrinsics.to_dict(), **labels.to_json()})
    intrinsics.to_yaml(out / "camera.yaml")
    overlay = draw_overlay(
        frame.rgb, frame.mask, labels.keypoints_px, base_px=labels.keypoints_px[0], occluded=labels.occluded
    )
    write_image(out / "overlay.png", overlay)
    return labels
