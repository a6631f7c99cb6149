"""What a robot is: its joints, limits, keypoints and visual meshes, its forward kinematics, and everything
else that is particular to it (which joints the keypoints cannot see, where the fit starts, the ranges data
sets draw from): read from its description, with a generic default for what a description leaves out.

>>> robot = load_robot("ur5")
>>> robot.keypoints(np.zeros(6)).shape
(8, 3)
>>> load_robot("/path/to/my_arm.yaml")  # a robot of one's own: its description file by path  # doctest: +SKIP
"""

from __future__ import annotations

import os
import warnings
from collections import deque
from collections.abc import Sequence
from functools import cache, cached_property
from pathlib import Path
from typing import Any

import numpy as np

from robloc.errors import InputError, RoblocWarning
from robloc.robots.description import Description, available_descriptions, read_description, rpy_matrix
from robloc.robots.kinematics import Frame, KinematicChain

ROBOT_NAMES: tuple[str, ...] = ("ur3", "ur5", "ur10")
"""The robots of the paper (Universal Robots CB3). ``available_descriptions()`` lists every description file."""
ROBOT_PATH_ENV = "ROBLOC_ROBOT_PATH"
"""Folders (or description files) of one's own robots, separated by ``os.pathsep``: ``load_robot(name)`` finds
``<name>.yaml`` there, so that a model or data set made for such a robot names it as it names a UR."""
_GENERIC_STARTS = 15  # spread starts of the fit beside zero, for a description that gives none

__all__ = [
    "ROBOT_NAMES",
    "Robot",
    "available_descriptions",
    "check_joint_angles",
    "common_joint_names",
    "load_robot",
    "remember_descriptions",
    "warn_if_degrees",
    "warn_if_radians",
]


def warn_if_degrees(q: Any, what: str) -> bool:
    """Warn (and say True) where joint angles a user gave look like degrees: any beyond one turn either way.
    robloc takes radians; a revolute joint past 2 pi is rare, so the angles are kept and only questioned."""
    values = np.abs(np.asarray(q, dtype=np.float64))
    if values.size and np.nanmax(values) > 2 * np.pi + 1e-6:
        warnings.warn(f"{what}: joint angles beyond 2 pi ({np.nanmax(values):.4g}): robloc takes radians, not "
                      "degrees", RoblocWarning, stacklevel=2)  # fmt: skip
        return True
    return False


def warn_if_radians(q: Any, what: str) -> bool:
    """Warn (and say True) where joint angles given as degrees look like radians: six or more of them, every one
    within 2 pi of zero (as radians are; as degrees, a robot within 6.3 degrees of its zero pose in every joint)."""
    values = np.abs(np.asarray(q, dtype=np.float64))
    if values.size >= 6 and np.nanmax(values) <= 2 * np.pi + 1e-6:
        warnings.warn(f"{what}: every joint angle within {2 * np.pi:.2f} of zero: degrees were said, but these "
                      "look like radians", RoblocWarning, stacklevel=2)  # fmt: skip
        return True
    return False


def common_joint_names(robots: Sequence[str]) -> list[str] | None:
    """The joint names every one of ``robots`` (names) shares, in order; None where they differ or none is named
    (the URs share theirs: a joints table's header can be read for any of them)."""
    names = {tuple(load_robot(r).joint_names) for r in robots}
    return list(names.pop()) if len(names) == 1 else None


def check_joint_angles(q: Any, robots: Sequence[str], what: str) -> None:
    """Joint angles a user gave (``(n,)`` or rows ``(N, n)``) for one of ``robots`` (names): refused, with every
    robot's joint names, where their count is none of theirs."""
    loaded = [load_robot(r) for r in robots]
    joints = {tuple(r.joint_names): r.name for r in loaded}  # each joint list once
    counts = {len(j) for j in joints}
    n = np.asarray(q).shape[-1]
    if n not in counts:
        raise InputError(f"{what}: {n} joint angles given, the robot has {' or '.join(map(str, sorted(counts)))} ("
                         + "; ".join(f"{name}: {', '.join(j)}" for j, name in joints.items()) + ")")  # fmt: skip


class Robot:
    """A robot arm built from its description: kinematics in the robot base frame and what to render.

    Frames are URDF links; the output frame of all kinematics is the description's ``base_frame`` (for the URs,
    the UR controller's base frame), so ``keypoints(q)[-1]`` is where the controller says the flange is.
    """

    def __init__(self, description: Description):
        self.description = description
        self.name = description.name
        self.display_name = description.display_name
        self.joint_names = list(description.joint_names)
        self.keypoint_names = list(description.keypoint_names)
        by_name = {j.name: j for j in description.joints}
        self.joint_limits = np.array([[by_name[n].lower, by_name[n].upper] for n in self.joint_names])
        self.chain = _build_chain(description)
        n = len(self.joint_names)
        self.keypoint_frames = [self.chain.index(f) for f in description.keypoint_frames]  # chain frame indices
        self.joint_frames = [next(i for i, f in enumerate(self.chain.frames) if f.joint == j) for j in range(n)]
        # moved_by_joint[j][k]: joint j turns keypoint k (its frame lies below joint j's frame)
        below = [self._descendants(f) for f in self.joint_frames]
        self.moved_by_joint = np.array([[k in b for k in self.keypoint_frames] for b in below])

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_keypoints(self) -> int:
        return len(self.keypoint_names)

    @property
    def elbow(self) -> int:
        """The joint whose turn separates the arm's near and far ends: the description's ``elbow_joint`` (default:
        the middle joint, n // 2 - 1, a six-joint arm's third)."""
        if self.description.elbow_joint is not None:
            return self.joint_names.index(self.description.elbow_joint)
        return max(0, self.n_joints // 2 - 1)

    @property
    def distal_keypoints(self) -> tuple[int, ...]:
        """The keypoints the elbow turns (a UR's wrists and flange): close together at the chain's far end, where
        a close look zooms in to tell them apart."""
        return tuple(int(k) for k in np.flatnonzero(self.moved_by_joint[self.elbow]))

    @property
    def tool_frame(self) -> int:
        """The chain frame tools are mounted on (the flange): the description's ``tool_frame``, by default the
        last keypoint's frame."""
        name = self.description.tool_frame
        return self.chain.index(name) if name is not None else self.keypoint_frames[-1]

    @property
    def flange_tools(self) -> bool:
        """Whether scenes may mount a tool on the tool frame (the ``workcell`` preset's grippers, cups, cameras): the
        description's ``flange_tools``, false for an arm that carries its own (the Panda's hand); by default true."""
        return self.description.flange_tools

    @cached_property
    def gauge_joints(self) -> tuple[int, ...]:
        """The joints the keypoints cannot see (``robloc.fit`` holds them at 0 without given angles): the
        description's ``gauge_joints``, else those found from the kinematics (``_unseen_joints``)."""
        names = self.description.gauge_joints
        return tuple(self.joint_names.index(n) for n in names) if names is not None else self._unseen_joints()

    @property
    def base_gauge_joint(self) -> int | None:
        """The gauge joint whose turn is one with the base's own turn about its axis (a UR's pan: only their sum
        shows), if any: the first gauge joint that no other joint moves. The fit puts its angle in ``T_cam_base``."""
        for j in self.gauge_joints:
            if not any(self.joint_frames[j] in self._descendants(self.joint_frames[i]) for i in range(self.n_joints)):
                return j
        return None

    def joint_axis(self, joint: int) -> tuple[np.ndarray, np.ndarray]:
        """A joint's axis in the base frame at q = 0: its unit direction (3,) and a point on it (3,); the
        forward kinematics' round-off (1e-16 where a frame is turned by pi) is taken off, so that an axis along
        the base's z is exactly z."""
        R, p = self.chain.poses(np.zeros(self.n_joints))
        f = self.joint_frames[joint]
        axis, point = R[f] @ self.chain.frames[f].axis, p[f]
        return np.where(np.abs(axis) < 1e-12, 0.0, axis), np.where(np.abs(point) < 1e-12, 0.0, point)

    @cached_property
    def sampling_limits(self) -> np.ndarray:
        """``(n_joints, 2)`` radians: the range data sets draw joint angles from; the description's
        ``sampling``, else the URDF's limits (a continuous joint's: one turn, -pi to pi)."""
        d = self.description
        low = d.sampling_low if d.sampling_low is not None else np.maximum(self.joint_limits[:, 0], -np.pi)
        high = d.sampling_high if d.sampling_high is not None else np.minimum(self.joint_limits[:, 1], np.pi)
        return np.stack([np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)], -1)

    @property
    def redraw_from(self) -> int:
        """Where a recording's sweep is blocked, the joints before this one are kept and the rest redrawn: the
        description's ``sampling.redraw_from``, by default the third joint (a serial arm's base and shoulder stay)."""
        name = self.description.redraw_from
        return self.joint_names.index(name) if name is not None else min(2, self.n_joints - 1)

    @cached_property
    def fit_starts(self) -> np.ndarray:
        """``(S, n_joints)``: the joint configurations the fit starts from (its gauge joints then set to 0): the
        description's ``fit``, else zero and a few configurations spread over the sampling limits."""
        if self.description.fit_starts is not None:
            return np.array(self.description.fit_starts, dtype=np.float64)
        low, high = self.sampling_limits.T
        mid, half = (low + high) / 2, 0.8 * (high - low) / 2  # inside the limits, not on them
        spread = mid + half * np.random.default_rng(0).uniform(-1.0, 1.0, (_GENERIC_STARTS, self.n_joints))
        return np.concatenate([np.clip(np.zeros((1, self.n_joints)), low, high), spread])

    @property
    def view_pose(self) -> np.ndarray:
        """A pose that shows every link (``robloc render`` without --q): the description's ``view_pose``, else
        the middle of the sampling limits."""
        if self.description.view_pose is not None:
            return np.array(self.description.view_pose, dtype=np.float64)
        return self.sampling_limits.mean(-1)

    def tripod_distance(self, preset: str) -> tuple[float, float]:
        """Metres from a fixed camera to the robot in a preset's recordings: the description's
        ``tripod_distance`` for the preset (or its ``default``), else a range in proportion to the robot's reach
        (a UR5's: 1.5 to 2.6 m for its 0.84 m)."""
        d = self.description.tripod_distance or {}
        if preset in d or "default" in d:
            return d.get(preset, d.get("default"))
        return (round(1.8 * self.reach, 3), round(3.1 * self.reach, 3))

    def _unseen_joints(self) -> tuple[int, ...]:
        """Joints the keypoints cannot see, found from the kinematics at a few poses: a joint that moves no
        keypoint off its own axis, and a joint no other joint moves whose unmoved keypoints all lie on its axis
        (its turn and the base's turn about that axis are one)."""
        qs = np.random.default_rng(1).uniform(*self.sampling_limits.T, (4, self.n_joints))
        R, p = self.chain.poses(qs)
        kp = p[:, self.keypoint_frames]  # (4, K, 3)
        unseen = []
        for j in range(self.n_joints):
            f = self.joint_frames[j]
            axis = np.einsum("sij,j->si", R[:, f], self.chain.frames[f].axis)[:, None]  # (4, 1, 3)
            off = np.linalg.norm(np.cross(axis, kp - p[:, f, None]), axis=-1) > 1e-9  # (4, K) off the axis
            moved = self.moved_by_joint[j]
            first = not any(f in self._descendants(self.joint_frames[i]) for i in range(self.n_joints))
            if not (off[:, moved]).any() or (first and not (off[:, ~moved]).any()):
                unseen.append(j)
        return tuple(unseen)

    @property
    def bones(self) -> list[tuple[int, int]]:
        """The keypoint skeleton: pairs of keypoint indices (i < j) whose frames the kinematic tree joins with no
        other keypoint's frame between them (a serial arm: a chain from the base to the flange)."""
        frames = self.chain.frames
        near: dict[int, set[int]] = {i: set() for i in range(len(frames))}
        for i, f in enumerate(frames):
            if f.parent >= 0:
                near[i].add(f.parent)
                near[f.parent].add(i)
        owner = {f: k for k, f in enumerate(self.keypoint_frames)}
        out = set()
        for k, start in enumerate(self.keypoint_frames):
            seen, todo = {start}, [start]
            while todo:
                for n in near[todo.pop()] - seen:
                    seen.add(n)
                    if n in owner:
                        out.add((min(k, owner[n]), max(k, owner[n])))
                    else:
                        todo.append(n)
        return sorted(out)

    @property
    def reach(self) -> float:
        """Metres from the base to the farthest keypoint with the arm stretched out (q = 0 for the URs)."""
        return float(np.linalg.norm(self.keypoints(np.zeros(self.n_joints)), axis=-1).max())

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, joints={self.n_joints}, keypoints={self.n_keypoints})"

    def check_q(self, q: Any) -> np.ndarray:
        """Validate joint angles (radians) given by a user; returns them as a float64 array."""
        try:
            q = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"joint angles must be numbers, got {q!r}") from None
        if q.ndim == 0 or q.shape[-1] != self.n_joints:
            raise InputError(f"{self.name} has {self.n_joints} joints ({', '.join(self.joint_names)}); got joint "
                             f"angles of shape {q.shape}")  # fmt: skip
        if not np.all(np.isfinite(q)):
            raise InputError(f"joint angles must be finite, got {q.tolist()}")
        return q

    def frame_poses(self, q: Any) -> tuple[Any, Any]:
        """Poses of every URDF frame in the base frame: ``R`` ``(..., F, 3, 3)``, ``p`` ``(..., F, 3)``."""
        return self.chain.poses(q)

    def keypoints(self, q: Any) -> Any:
        """Keypoints ``(..., K, 3)`` in metres, base frame, for joint angles ``q`` ``(..., n_joints)``.

        Works on numpy arrays and torch tensors alike (batched, differentiable, any float dtype).
        """
        _, p = self.chain.poses(q)
        return p[..., self.keypoint_frames, :]

    def frames_moved_by(self, joint: int) -> set[int]:
        """The chain frames that joint ``joint`` turns: its own frame and every frame below it."""
        return self._descendants(self.joint_frames[joint]) | {self.joint_frames[joint]}

    def _descendants(self, frame: int) -> set[int]:
        out: set[int] = set()
        for i, f in enumerate(self.chain.frames):  # parents come before their children
            if f.parent == frame or f.parent in out:
                out.add(i)
        return out


def load_robot(name: str | Path) -> Robot:
    """The robot called ``name``: one robloc ships (``"ur3"``, ``"ur5"``, ``"ur10"``: ``available_descriptions()``),
    one of one's own by its description file's path (``"/path/to/my_arm.yaml"``), or by the name of a robot
    already loaded by path in this process or found in ``$ROBLOC_ROBOT_PATH`` (``ROBOT_PATH_ENV``)."""
    if not isinstance(name, (str, Path)):
        raise InputError(f"robot name must be a string, got {name!r}")
    text = str(name)
    if text.endswith((".yaml", ".yml")):
        return _load_path(str(Path(text).expanduser().resolve()))
    key = text.lower()
    if key in _BY_PATH:
        return _BY_PATH[key]
    if key in _DESCRIBED_AT:
        return _load_path(_DESCRIBED_AT[key])
    if key not in available_descriptions():
        for path in _robot_path_files():
            if path.stem.lower() == key:
                return _load_path(str(path.resolve()))
    return _load_shipped(key)


_BY_PATH: dict[str, Robot] = {}  # robots loaded from a description file's path, by their names
_DESCRIBED_AT: dict[str, str] = {}  # names of robots whose description files were named (``remember_descriptions``)


def remember_descriptions(entries: list[str]) -> None:
    """Let ``load_robot`` find by name the robots whose description files ``entries`` name (a data set's config
    lists the robots it was made with, names or paths): read only when one is asked for. Names of robots robloc
    ships and files that are gone are passed over."""
    import yaml  # only where a data set was made with a robot of one's own

    for entry in entries:
        path = Path(str(entry)).expanduser()
        if path.suffix in (".yaml", ".yml") and path.is_file():
            try:
                name = str(yaml.safe_load(path.read_text())["name"]).lower()
            except (OSError, yaml.YAMLError, KeyError, TypeError):
                continue  # load_robot(path) says what is wrong with it, should it be asked for
            _DESCRIBED_AT.setdefault(name, str(path.resolve()))


@cache
def _load_shipped(name: str) -> Robot:
    return Robot(read_description(name))


@cache
def _load_path(path: str) -> Robot:
    robot = Robot(read_description(path))
    shipped = robot.name.lower() in available_descriptions()
    if shipped or _BY_PATH.get(robot.name.lower(), robot) is not robot:
        what = "a robot robloc ships" if shipped else "another description's"
        raise InputError(f"robot description {path} is named {robot.name!r}, {what}: give it a name of its own")
    _BY_PATH[robot.name.lower()] = robot
    return robot


def _robot_path_files() -> list[Path]:
    files = []
    for entry in filter(None, os.environ.get(ROBOT_PATH_ENV, "").split(os.pathsep)):
        p = Path(entry).expanduser()
        files += sorted(p.glob("*.y*ml")) if p.is_dir() else [p]
    return files


def _turn(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about unit ``axis`` (Rodrigues, as ``KinematicChain.poses`` turns a joint)."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _build_chain(desc: Description) -> KinematicChain:
    children: dict[str, list] = {}
    for j in desc.joints:
        children.setdefault(j.parent, []).append(j)
    joint_index = {n: i for i, n in enumerate(desc.joint_names)}

    def frames_with_root(R_root: np.ndarray, p_root: np.ndarray) -> list[Frame]:
        frames = [Frame(desc.root_link, -1, R_root, p_root)]
        queue = deque([(desc.root_link, 0)])
        while queue:
            link, idx = queue.popleft()
            for j in children.get(link, []):
                R_o, p_o = rpy_matrix(j.rpy), j.xyz.astype(np.float64)
                if j.name in desc.held_joints:  # a fixed joint at the value described (a gripper's fingers)
                    ji, axis, v = -1, None, desc.held_joints[j.name]
                    if j.type == "prismatic":
                        p_o = p_o + R_o @ (j.axis * v)
                    elif j.type in ("revolute", "continuous"):
                        R_o = R_o @ _turn(j.axis, v)
                elif j.type in ("revolute", "continuous"):
                    if j.name not in joint_index:
                        raise InputError(
                            f"{desc.name}: revolute joint {j.name!r} is neither in the description's joints nor held"
                        )
                    ji, axis = joint_index[j.name], j.axis
                elif j.type == "fixed":
                    ji, axis = -1, None
                else:  # prismatic, floating, planar: not in the kinematics, the renderer or the fit
                    raise InputError(
                        f"{desc.name}: joint {j.name!r} is {j.type}; robloc moves revolute and continuous joints "
                        f"only: hold it at a value in the description (held_joints: {{{j.name}: 0.0}})"
                    )
                frames.append(Frame(j.child, idx, R_o, p_o, ji, axis))
                queue.append((j.child, len(frames) - 1))
        return frames

    n = len(desc.joint_names)
    rooted = KinematicChain(frames_with_root(np.eye(3), np.zeros(3)), n)
    b = rooted.index(desc.base_frame)
    R0, p0 = rooted.poses(np.zeros(n))
    R1, p1 = rooted.poses(np.full(n, 0.7))
    if not (np.allclose(R0[b], R1[b]) and np.allclose(p0[b], p1[b])):
        raise InputError(f"{desc.name}: base frame {desc.base_frame!r} must not move with the joints")
    R_root_base, p_root_base = R0[b], p0[b]
    # Re-root so that every pose comes out in the base frame: root pose = inverse of the base's pose in the root.
    R_base_root = R_root_base.T
    return KinematicChain(frames_with_root(R_base_root, -R_base_root @ p_root_base), n)
