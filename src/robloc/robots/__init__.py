"""What a robot is: its joints, limits, keypoints and visual meshes, and its forward kinematics.

>>> robot = load_robot("ur5")
>>> robot.keypoints(np.zeros(6)).shape
(8, 3)
"""

from __future__ import annotations

import warnings
from collections import deque
from functools import cache
from typing import Any

import numpy as np

from robloc.errors import InputError, RoblocWarning
from robloc.robots.description import Description, available_descriptions, read_description, rpy_matrix
from robloc.robots.kinematics import Frame, KinematicChain

ROBOT_NAMES: tuple[str, ...] = ("ur3", "ur5", "ur10")
"""The robots of the paper (Universal Robots CB3). ``available_descriptions()`` lists every description file."""

__all__ = ["ROBOT_NAMES", "Robot", "available_descriptions", "load_robot", "warn_if_degrees"]


def warn_if_degrees(q: Any, what: str) -> bool:
    """Warn (and say True) where joint angles a user gave look like degrees: any beyond one turn either way.
    robloc takes radians; a revolute joint past 2 pi is rare, so the angles are kept and only questioned."""
    values = np.abs(np.asarray(q, dtype=np.float64))
    if values.size and np.nanmax(values) > 2 * np.pi + 1e-6:
        warnings.warn(f"{what}: joint angles beyond 2 pi ({np.nanmax(values):.4g}): robloc takes radians, not "
                      "degrees", RoblocWarning, stacklevel=2)  # fmt: skip
        return True
    return False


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
    def distal_keypoints(self) -> tuple[int, ...]:
        """The keypoints the arm's middle joint turns (a six-joint arm's elbow: the wrist's and the flange's): close
        together at the chain's far end, where a close look zooms in to tell them apart."""
        return tuple(int(k) for k in np.flatnonzero(self.moved_by_joint[self.n_joints // 2 - 1]))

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
            raise InputError(f"{self.name} has {self.n_joints} joints; got joint angles of shape {q.shape}")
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


@cache
def load_robot(name: str) -> Robot:
    """The robot called ``name`` (``"ur3"``, ``"ur5"``, ``"ur10"``, or any file in ``descriptions/``)."""
    if not isinstance(name, str):
        raise InputError(f"robot name must be a string, got {name!r}")
    return Robot(read_description(name.lower()))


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
                if j.type in ("revolute", "continuous"):
                    if j.name not in joint_index:
                        raise InputError(f"{desc.name}: revolute joint {j.name!r} is not listed in the description")
                    ji, axis = joint_index[j.name], j.axis
                elif j.type == "fixed":
                    ji, axis = -1, None
                else:
                    raise InputError(f"{desc.name}: joint type {j.type!r} of {j.name!r} is not supported")
                frames.append(Frame(j.child, idx, rpy_matrix(j.rpy), j.xyz.astype(np.float64), ji, axis))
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
