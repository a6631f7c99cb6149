"""Reading a ROS bag: the colour images of one topic, the camera's intrinsics from its ``camera_info``, and the
robot's joint angles at each image's time from ``joint_states``, matched to the robot description's joint names
(prefixed names such as ``ur_robot_driver``'s ``ur10_shoulder_pan_joint`` included).

Times are the messages' header stamps (the sensor's clock), the bag's receive time where a publisher left the
stamp unset. Images are taken as files are (``robloc.images``): 8-bit colour only; grey, 16-bit, float and
Bayer images are refused with a line that says what they are.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.images import read_image
from robloc.ros import JOINT_TOLERANCE_S, require_rosbags
from robloc.ros.messages import stamp_ns, typestore

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
JOINT_STATE = "sensor_msgs/msg/JointState"


@dataclass
class BagImage:
    """One image of the image topic."""

    index: int  # its number on the topic (0-based), counting every image, chosen or not
    stamp_ns: int  # its header stamp, or the bag's time where the header has none
    bag_time_ns: int  # when the bag recorded it
    frame_id: str  # the camera's optical frame, as the driver named it
    rgb: np.ndarray  # (H, W, 3) uint8


class BagTruncated(InputError):
    """The bag ends (or breaks) in the middle: the frames before it are done."""


class Bag:
    """An open ROS bag (``with Bag(path) as bag:``): its topics, images, camera intrinsics and joint states."""

    def __init__(self, path: str | Path):
        require_rosbags()
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        if not self.path.exists():
            raise InputError(f"{self.path} does not exist")
        self.ros1 = self.path.suffix.lower() == ".bag"
        try:
            self._reader = AnyReader([self.path], default_typestore=typestore(self.ros1))
            self._reader.open()
        except Exception as e:  # rosbags raises its own error types, and OSError/KeyError on broken files
            raise InputError(f"{self.path} is not a readable ROS bag ({_first_line(e)})") from None

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self._reader.close()

    @property
    def topics(self) -> dict[str, str]:
        """Topic -> message type (``sensor_msgs/msg/Image``) of every topic in the bag."""
        return {c.topic: c.msgtype for c in self._reader.connections}

    def topic(self, what: str, types: tuple[str, ...], given: str | None, option: str) -> str | None:
        """The topic of one of ``types``: ``given`` (checked), or the only one in the bag; None if there is none
        (the caller says whether that is an error); several: an error that lists them."""
        topics = self.topics
        if given is not None:
            if given not in topics:
                there = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
                raise InputError(f"{self.path} has no topic {given}; its topics: {there}")
            if topics[given] not in types:
                raise InputError(f"{given} in {self.path} holds {topics[given]}, not {what} ({', '.join(types)})")
            return given
        found = sorted(t for t, m in topics.items() if m in types)
        if len(found) > 1:
            raise InputError(f"{self.path} has several {what} topics ({', '.join(found)}): choose one with {option}")
        return found[0] if found else None

    def count_before(self, topic: str, start_ns: int | None) -> int:
        """How many messages of ``topic`` come before bag time ``start_ns`` (read, not decoded)."""
        if start_ns is None:
            return 0
        connections = [c for c in self._reader.connections if c.topic == topic]
        return sum(1 for _ in self._reader.messages(connections=connections, stop=start_ns))

    def count(self, topic: str) -> int:
        return sum(c.msgcount for c in self._reader.connections if c.topic == topic)

    def messages(
        self, topic: str, start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[tuple[int, Any, str]]:
        connections = [c for c in self._reader.connections if c.topic == topic]
        try:
            for connection, t, raw in self._reader.messages(connections=connections, start=start_ns, stop=stop_ns):
                yield t, self._reader.deserialize(raw, connection.msgtype), connection.msgtype
        except InputError:
            raise
        except Exception as e:
            raise BagTruncated(f"{self.path} breaks off in {topic} ({_first_line(e)})") from None

    def window(self, start_s: float | None, end_s: float | None) -> tuple[int | None, int | None]:
        """Bag times (ns) from ``start_s`` to ``end_s`` seconds after the bag's start (None: open)."""
        t0 = int(self._reader.start_time)
        start = None if start_s is None else t0 + int(start_s * 1e9)
        stop = None if end_s is None else t0 + int(end_s * 1e9)
        return start, stop

    def intrinsics(self, topic: str, rectified: bool = False) -> tuple[Intrinsics, bool]:
        """The camera's intrinsics from the first message of a ``camera_info`` topic, and whether the images it
        describes are distorted. ``rectified`` images (``image_rect*``) are described by the projection matrix P,
        raw ones by K with the distortion D (robloc takes images as a pinhole camera's: the rectified topic is
        then the one to use)."""
        for _, msg, _ in self.messages(topic):
            d = np.asarray(msg.d if hasattr(msg, "d") else msg.D, dtype=np.float64)
            k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(3, 3)
            p = np.asarray(msg.p if hasattr(msg, "p") else msg.P, dtype=np.float64).reshape(3, 4)[:, :3]
            if rectified and p[0, 0] > 0 and p[1, 1] > 0:
                k = p
            if not (k[0, 0] > 0 and k[1, 1] > 0 and msg.width > 0 and msg.height > 0):
                raise InputError(f"{topic} in {self.path} holds no calibration (K = {k.ravel().tolist()})")
            K = Intrinsics(
                fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]), cy=float(k[1, 2]),
                width=int(msg.width), height=int(msg.height),
            )  # fmt: skip
            return K, not rectified and bool(np.abs(d).max(initial=0.0) > 1e-6)
        raise InputError(f"{topic} in {self.path} has no messages: give the camera's intrinsics with --intrinsics")

    def joint_states(self, topic: str, joint_names: list[str], prefix: str | None = None) -> JointStates:
        """Every joint state of ``topic``, the robot's joints picked out by name and put in ``joint_names``' order."""
        times, rows, refusal = [], [], None
        matched: dict[tuple[str, ...], list[int] | None] = {}  # each publisher's names -> the arm's joints in them
        arm_names: list[str] = []
        for t, msg, _ in self.messages(topic):
            names = tuple(msg.name)
            if names not in matched:
                try:
                    matched[names] = match_joint_names(list(names), joint_names, prefix, f"{topic} in {self.path}")
                except InputError as e:  # another publisher's state (a gripper's, say): not the arm's
                    refusal, matched[names] = e, None
            indices = matched[names]
            positions = np.asarray(msg.position, dtype=np.float64)
            if indices is None or len(positions) != len(names):
                continue  # not the arm, or a state without positions (efforts only)
            times.append(message_time(msg, t))
            rows.append(positions[indices])
            arm_names = [names[i] for i in indices]
        if not times:
            raise refusal or InputError(f"{topic} in {self.path} has no joint positions")
        order = np.argsort(times, kind="stable")
        return JointStates(np.asarray(times, np.int64)[order], np.stack(rows)[order], arm_names)

    def chosen(
        self, topic: str, every: int = 1, start_s: float | None = None, end_s: float | None = None
    ) -> Iterator[tuple[int, int, Any, str]]:
        """(index on the topic, bag time, message, type) of each ``every``-th message of ``topic`` from ``start_s``
        to ``end_s`` seconds after the bag's start; the index counts every message of the topic."""
        start, stop = self.window(start_s, end_s)
        for index, (t, msg, msgtype) in enumerate(self.messages(topic, start, stop), self.count_before(topic, start)):
            if index % every == 0:
                yield index, t, msg, msgtype

    def images(
        self, topic: str, every: int = 1, start_s: float | None = None, end_s: float | None = None
    ) -> Iterator[BagImage]:
        """The topic's images, each ``every``-th from ``start_s`` to ``end_s`` seconds after the bag's start."""
        for index, t, msg, msgtype in self.chosen(topic, every, start_s, end_s):
            rgb = decode_image(msg, msgtype, f"image {index} of {topic}")
            yield BagImage(index, message_time(msg, t), t, str(msg.header.frame_id), rgb)


@dataclass
class JointStates:
    """A robot's joint angles over time: ``times`` (N,) ns, ``q`` (N, J) radians, and the bag's names for them."""

    times: np.ndarray
    q: np.ndarray
    names: list[str]

    def at(self, t_ns: int, tolerance_s: float = JOINT_TOLERANCE_S) -> np.ndarray | None:
        """The joint angles at ``t_ns``: interpolated between the states either side when both are within
        ``tolerance_s``, else the nearest one within it; None when there is none that close."""
        tol = int(tolerance_s * 1e9)
        i = int(np.searchsorted(self.times, t_ns))
        before = i - 1 if i > 0 else None
        after = i if i < len(self.times) else None
        if before is not None and after is not None:
            t_a, t_b = self.times[before], self.times[after]
            if t_ns - t_a <= tol and t_b - t_ns <= tol:
                w = 0.0 if t_b == t_a else (t_ns - t_a) / (t_b - t_a)
                return (1 - w) * self.q[before] + w * self.q[after]
        near = [j for j in (before, after) if j is not None and abs(int(self.times[j]) - t_ns) <= tol]
        if not near:
            return None
        return self.q[min(near, key=lambda j: abs(int(self.times[j]) - t_ns))].copy()


def message_time(msg: Any, bag_time_ns: int) -> int:
    """A message's time: its header stamp, or the bag's receive time where the publisher left it unset."""
    return stamp_ns(msg.header) or bag_time_ns


def match_joint_names(names: list[str], wanted: list[str], prefix: str | None, where: str) -> list[int]:
    """Indices into ``names`` of the robot's joints ``wanted``: the same name, or that name with a prefix
    (``ur10_shoulder_pan_joint``, ``arm/shoulder_pan_joint``); ``prefix`` chooses among several robots."""
    indices = []
    for w in wanted:
        if prefix is not None:
            hits = [i for i, n in enumerate(names) if n == prefix + w]
        else:
            hits = [i for i, n in enumerate(names) if n == w or n.endswith("_" + w) or n.endswith("/" + w)]
        if not hits:
            raise InputError(f"{where} has no joint {w!r} (its joints: {', '.join(names)})")
        if len(hits) > 1:
            raise InputError(
                f"{where} has several joints named like {w!r} ({', '.join(names[i] for i in hits)}): "
                "choose the robot with --joint-prefix"
            )
        indices.append(hits[0])
    return indices


_COLOUR = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}


def decode_image(msg: Any, msgtype: str, name: str) -> np.ndarray:
    """An ``Image`` or ``CompressedImage`` message -> (H, W, 3) uint8 RGB, or an ``InputError`` that says why not.
    An alpha channel is dropped where every pixel is opaque (drivers that publish bgra8), refused otherwise."""
    if msgtype == COMPRESSED:
        data = np.frombuffer(bytes(msg.data), np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if image is None:
            raise InputError(f"{name} is not a readable compressed image (format {msg.format!r})")
        if image.ndim == 2 or image.dtype != np.uint8:
            raise InputError(f"{name} is a grey or 16-bit image ({msg.format!r}): robloc needs 8-bit colour")
        channels, bgr = image.shape[2], True
    else:
        encoding = str(msg.encoding).lower()
        if encoding not in _COLOUR:
            raise InputError(
                f"{name} has encoding {msg.encoding!r}: robloc needs 8-bit colour (rgb8, bgr8, rgba8, bgra8); "
                "grey, depth, 16-bit and Bayer images are not colour photographs"
            )
        channels, bgr = _COLOUR[encoding]
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.asarray(msg.data, dtype=np.uint8)
        if step < w * channels or data.size < h * step:
            raise InputError(f"{name} is {w}x{h} {encoding} but holds {data.size} bytes (step {step})")
        image = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if channels == 4:
        if not (image[..., 3] == 255).all():
            raise InputError(f"{name} has a transparent alpha channel: what is behind a transparent pixel?")
        image = image[..., :3]
    rgb = image[..., ::-1] if bgr else image
    return read_image(np.ascontiguousarray(rgb))  # the size checks files get


def _first_line(e: Exception) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0]
