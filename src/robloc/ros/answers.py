"""robloc's answers as a ROS bag that plays back beside the input (Foxglove, RViz, ``ros2 bag play``), each message
stamped with its image's time:

- ``/tf``: the camera's optical frame -> the robot's base (``T_cam_base``, the fitted chain's), a transform to put
  on a TF tree;
- ``/robloc/joint_states``: the fitted joint angles (``sensor_msgs/JointState``, the bag's joint names);
- ``/robloc/mask`` (``mono8``, 255 on the robot) and ``/robloc/overlay`` (``rgb8``) images;
- ``/robloc/keypoints``: the keypoints in the camera frame as a ``MarkerArray`` (spheres, and the chain as a line).

A frame where no robot was found, or the fit did not run, gets the images and no transform. The bag is written
under a temporary name and moved into place when closed, also after an error: what was done is kept.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from robloc.errors import InputError
from robloc.infer.api import Prediction
from robloc.ros import require_rosbags
from robloc.ros.bags import BagImage
from robloc.ros.messages import header, make, serialize, typestore

TOPICS = {
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
    "joints": ("/robloc/joint_states", "sensor_msgs/msg/JointState"),
    "mask": ("/robloc/mask", "sensor_msgs/msg/Image"),
    "overlay": ("/robloc/overlay", "sensor_msgs/msg/Image"),
    "keypoints": ("/robloc/keypoints", "visualization_msgs/msg/MarkerArray"),
}


class AnswerBag:
    """``with AnswerBag(path, ros1=...) as out: out.write(image, prediction, overlay)``. ``path`` ending in
    ``.bag`` is a ROS 1 bag; anything else a ROS 2 bag folder with MCAP storage."""

    def __init__(self, path: str | Path, base_frame: str = "robloc_base", camera_frame: str | None = None):
        require_rosbags()
        self.path = Path(path)
        self.ros1 = self.path.suffix.lower() == ".bag"
        self.base_frame = base_frame
        self.camera_frame = camera_frame
        self.ts = typestore(self.ros1)
        if self.path.exists() and not _is_answers(self.path):
            raise InputError(f"{self.path} exists and is not a robloc answers bag: choose another --bag-out")
        # written inside a hidden folder beside it, under its own name (rosbags names a ROS 2 bag's files after
        # its folder), then moved into place
        self._parent = self.path.with_name(f".{self.path.name}.partial")
        _remove(self._parent)
        self._parent.mkdir(parents=True)
        self._tmp = self._parent / self.path.name
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self._writer = Writer(self._tmp)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self._writer = Writer(self._tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {
            key: self._writer.add_connection(topic, msgtype, typestore=self.ts)
            for key, (topic, msgtype) in TOPICS.items()
        }
        self.frames = 0

    def __enter__(self) -> AnswerBag:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Finish the bag and move it into place (what was written so far, after an error too)."""
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        _remove(self.path)
        self._tmp.rename(self.path)
        self._parent.rmdir()

    def _put(self, key: str, t_ns: int, message: Any) -> None:
        _, msgtype = TOPICS[key]
        self._writer.write(self._connections[key], t_ns, serialize(self.ts, message, msgtype, self.ros1))

    def write(self, image: BagImage, p: Prediction, overlay: np.ndarray, joint_names: list[str] | None = None) -> None:
        """One image's answers, stamped with its time and recorded at its bag time."""
        ts, t, bag_t = self.ts, image.stamp_ns, image.bag_time_ns
        frame = self.camera_frame or image.frame_id or "camera"
        if p.robot_found and p.T_cam_base is not None:
            T = p.T_cam_base
            x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
            transform = make(
                ts, "geometry_msgs/msg/Transform",
                translation=make(ts, "geometry_msgs/msg/Vector3", x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                rotation=make(ts, "geometry_msgs/msg/Quaternion", x=float(x), y=float(y), z=float(z), w=float(w)),
            )  # fmt: skip
            stamped = make(
                ts, "geometry_msgs/msg/TransformStamped", header=header(ts, t, frame),
                child_frame_id=self.base_frame, transform=transform,
            )  # fmt: skip
            self._put("tf", bag_t, make(ts, "tf2_msgs/msg/TFMessage", transforms=[stamped]))
        if p.robot_found and p.joint_angles is not None:
            names = joint_names or [f"joint_{i}" for i in range(len(p.joint_angles))]
            self._put("joints", bag_t, make(
                ts, "sensor_msgs/msg/JointState", header=header(ts, t, ""), name=list(names),
                position=np.asarray(p.joint_angles, np.float64),
            ))  # fmt: skip
        mask = p.mask.astype(np.uint8) * 255
        self._put("mask", bag_t, _image(ts, t, frame, mask, "mono8"))
        self._put("overlay", bag_t, _image(ts, t, frame, overlay, "rgb8"))
        self._put("keypoints", bag_t, _markers(ts, t, frame, p))
        self.frames += 1


def _image(ts: Any, t: int, frame: str, pixels: np.ndarray, encoding: str) -> Any:
    h, w = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    return make(
        ts, "sensor_msgs/msg/Image", header=header(ts, t, frame), height=h, width=w, encoding=encoding,
        is_bigendian=0, step=w * channels, data=np.ascontiguousarray(pixels, np.uint8).ravel(),
    )  # fmt: skip


def _markers(ts: Any, t: int, frame: str, p: Prediction) -> Any:
    """The keypoints as spheres and the chain through them as a line (DELETEALL first: nothing stale stays)."""
    clear = make(ts, "visualization_msgs/msg/Marker", header=header(ts, t, frame), action=3)
    markers = [clear]
    if p.robot_found and np.isfinite(p.keypoints_cam).all():
        points = [
            make(ts, "geometry_msgs/msg/Point", x=float(a), y=float(b), z=float(c)) for a, b, c in p.keypoints_cam
        ]
        identity = make(ts, "geometry_msgs/msg/Pose", orientation=make(ts, "geometry_msgs/msg/Quaternion", w=1.0))
        for i, (kind, size, colour) in enumerate(((7, 0.04, (1.0, 0.1, 0.1)), (4, 0.01, (0.1, 0.9, 0.2)))):
            markers.append(make(
                ts, "visualization_msgs/msg/Marker", header=header(ts, t, frame), ns="robloc", id=i, type=kind,
                action=0, pose=identity, scale=make(ts, "geometry_msgs/msg/Vector3", x=size, y=size, z=size),
                color=make(ts, "std_msgs/msg/ColorRGBA", r=colour[0], g=colour[1], b=colour[2], a=1.0),
                points=points,
            ))  # fmt: skip
    return make(ts, "visualization_msgs/msg/MarkerArray", markers=markers)


def _is_answers(path: Path) -> bool:
    """Whether ``path`` is an answers bag written before (only those are replaced)."""
    if path.is_file():
        try:
            from robloc.ros.bags import Bag

            with Bag(path) as bag:
                return "/robloc/mask" in bag.topics
        except InputError:
            return False
    meta = path / "metadata.yaml"
    if not meta.is_file():
        return False
    text = meta.read_text(errors="replace")
    return "/robloc/mask" in text and all(p.suffix in (".mcap", ".yaml", ".db3") for p in path.iterdir())


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def default_answer_path(bag: Path, out: Path) -> Path:
    """Where the answers to ``bag`` go in ``out``: a ROS 1 bag for a ROS 1 bag, a ROS 2 folder otherwise."""
    stem = bag.stem if bag.is_file() else bag.name
    if not stem:
        raise InputError(f"{bag} has no name to derive the answers' name from: give --bag-out")
    return out / (f"{stem}.robloc.bag" if bag.suffix.lower() == ".bag" else f"{stem}.robloc")
