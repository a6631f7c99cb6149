"""A 3D view of every answer in Rerun (``robloc predict ... --rerun out.rrd`` or ``--rerun-spawn``): the image, the
predicted mask and 2D keypoints in the camera's frustum, and the robot's own meshes placed at the fitted
``T_cam_base`` and joint angles, with the 3D keypoints and the chain through them; one step per image on a
``frame`` timeline (and a ``time`` timeline for bags). Look at it and see at once whether the answer is right: a
fitted robot that does not sit on the image's robot is wrong.

The world is the camera's frame (x right, y down, z forward: the answers' frame). ``rerun-sdk`` is an optional
dependency: ``pip install 'robloc[view]'``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from robloc.errors import InputError
from robloc.infer.api import Prediction
from robloc.render.scene import linear_to_srgb
from robloc.robots import load_robot
from robloc.robots.meshes import visual_meshes

MESH_FACES = 4000  # per robot: enough to see the links' shape, small files


def require_rerun() -> Any:
    try:
        import rerun
    except ImportError:
        raise InputError("the 3D view needs rerun-sdk: pip install 'robloc[view]'") from None
    return rerun


class RerunView:
    """``view = RerunView("out.rrd")`` (or ``spawn=True``), ``view.log(i, rgb, prediction)``, ``view.close()``."""

    def __init__(self, path: str | Path | None = None, spawn: bool = False, name: str = "robloc"):
        if (path is None) == (not spawn):
            raise InputError("the 3D view goes to a file (--rerun FILE.rrd) or a viewer (--rerun-spawn), one of them")
        rr = require_rerun()
        self.rr = rr
        self.rec = rr.RecordingStream(name)
        if spawn:
            self.rec.spawn()
        else:
            self.path = Path(path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(self.path)
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self._meshes: set[str] = set()
        self._steps = 0

    def next_step(self) -> int:
        """The next free step on the ``frame`` timeline (images, then video frames, then bag images, in order)."""
        self._steps += 1
        return self._steps - 1

    def __enter__(self) -> RerunView:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

    def _robot_meshes(self, name: str) -> None:
        """Each link's mesh once (static), under the entity its transform moves."""
        if name in self._meshes:
            return
        import trimesh

        robot = load_robot(name)
        for i, vm in enumerate(visual_meshes(robot, MESH_FACES)):
            mesh = trimesh.load_mesh(vm.file)
            colour = np.round(255 * linear_to_srgb(vm.rgba[:3])).astype(int).tolist()
            self.rec.log(
                f"world/{name}/{vm.link}/mesh{i}",
                self.rr.Mesh3D(
                    vertex_positions=np.asarray(mesh.vertices, np.float32),
                    triangle_indices=np.asarray(mesh.faces, np.uint32),
                    vertex_normals=np.asarray(mesh.vertex_normals, np.float32),
                    albedo_factor=[*colour, 255],
                ),
                static=True,
            )
        self._meshes.add(name)

    def log(self, index: int, rgb: np.ndarray, p: Prediction, time_ns: int | None = None) -> None:
        """One image and its answer, at step ``index`` (and bag time ``time_ns``)."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=index)
        if time_ns is not None:
            rec.set_time("time", timestamp=np.datetime64(int(time_ns), "ns"))
        K = p.intrinsics
        rec.log("world/camera", rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height]))
        rec.log("world/camera/image", rr.Image(rgb))
        rec.log("world/camera/mask", rr.SegmentationImage(p.mask.astype(np.uint8), opacity=0.4))
        for name in self._meshes:  # another type's robot from an earlier frame: not this one
            rec.log(f"world/{name}", rr.Transform3D(translation=[0, 0, 0], scale=0.0))
        if not p.robot_found:
            rec.log("world/camera/keypoints", rr.Clear(recursive=False))
            rec.log("world/keypoints", rr.Clear(recursive=True))
            return
        rec.log("world/camera/keypoints", rr.Points2D(p.keypoints_px, radii=3.0, labels=list(p.keypoint_names),
                                                      colors=[255, 40, 40]))  # fmt: skip
        rec.log("world/keypoints", rr.Points3D(p.keypoints_cam, radii=0.02, colors=[255, 40, 40]))
        bones = load_robot(p.robot_type).bones if p.robot_type is not None else []
        rec.log("world/keypoints/chain", rr.LineStrips3D([p.keypoints_cam[[i, j]] for i, j in bones], radii=0.006,
                                                         colors=[40, 220, 80]))  # fmt: skip
        if p.T_cam_base is None or p.joint_angles is None or p.robot_type is None:
            return  # no fit: no robot to place
        self._robot_meshes(p.robot_type)
        robot = load_robot(p.robot_type)
        T = p.T_cam_base
        rec.log(f"world/{p.robot_type}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        R, t = robot.frame_poses(p.joint_angles)
        for i, frame in enumerate(robot.chain.frames):
            rec.log(f"world/{p.robot_type}/{frame.name}", rr.Transform3D(translation=t[i], mat3x3=R[i]))
