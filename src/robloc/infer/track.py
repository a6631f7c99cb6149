"""Video: follow the robot from frame to frame instead of finding it in every frame anew.

A camera's frames change little from one to the next, so the previous answer says where to look: after a frame
read whole (the finder, the close look's passes, the type vote), each frame's close look starts from the box the
previous one found (``robloc.infer.stages.box_of``: what a second pass would look at), with fewer passes and no
type vote. The finder looks again on the first frame, every ``refind_every`` frames, and whenever the track is
lost (no robot, or a look less sure of its keypoints than ``min_confidence``). The robot's type is voted over
the first frames read whole, then held; a tracked frame's fit follows one solution from the previous frame's
(``Localiser.answer``'s ``start``) instead of its many starts, and a frame read whole fits from them all again.
A temporal filter smooths the fitted joint angles, and for a still camera (``still_camera``) the base's position
in the camera, so that an answer does not jitter where the robot does not move.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.fit import FitResult
from robloc.infer.api import Localiser, Prediction, Reading, softmax
from robloc.infer.stages import box_of
from robloc.robots import load_robot


@dataclass(frozen=True)
class TrackSettings:
    refind_every: int = 30  # the finder looks again every this many frames (0: only when the track is lost)
    passes: int = 1  # close-look passes on a tracked frame
    min_confidence: float = 0.35  # a tracked look less sure of its keypoints (their mean) is a lost track
    type_frames: int = 3  # the type is voted over this many frames read whole, then held
    smooth_joints: float = 0.5  # share of the previous smoothed joint angles kept each frame (0: no smoothing)
    still_camera: bool = False  # the camera does not move: the base's position averaged over the frames tracked
    still_window: int = 30  # ... over the last this many frames
    # at most this many steps of a tracked frame's fit from the previous frame's (chosen on benchmarks/track.py
    # --motion 1 and 2: 3 to 30 alike or better; docs/inference.md)
    fit_iterations: int = 3

    def __post_init__(self) -> None:
        if min(self.passes, self.type_frames, self.still_window, self.fit_iterations) < 1 or self.refind_every < 0:
            raise InputError(
                "tracking: passes, type_frames, still_window and fit_iterations must be at least 1, refind_every 0 "
                "or more"
            )
        if not 0.0 <= self.smooth_joints < 1.0:
            raise InputError(f"tracking: smooth_joints is a share kept, from 0 up to 1, got {self.smooth_joints}")


class Tracker:
    """``Localiser.predict`` for the frames of one video, in order: ``tracker(rgb, intrinsics)`` per frame."""

    def __init__(self, loc: Localiser, settings: TrackSettings | None = None, robot: str | None = None):
        if not loc.two_stage:
            raise InputError("tracking follows the close look's box: it needs a two-stage model")
        if robot is not None and robot not in loc.robots:
            raise InputError(f"robot {robot!r} is not one this model knows ({', '.join(loc.robots)})")
        self.loc = loc
        self.settings = settings or TrackSettings()
        self.given_robot = robot
        self._whole = loc.settings
        # a tracked frame: its passes, no search, no type vote
        self._tracked = loc.settings.configured(close_passes=self.settings.passes, close_view_scales=(),
                                                close_view_shifts=())  # fmt: skip
        self.reset()

    def reset(self) -> None:
        """Forget the track (a new video, or a cut)."""
        self.box: np.ndarray | None = None
        self.frame = 0
        self.whole_reads = 0
        self.type_votes: np.ndarray | None = None
        self.held_type: str | None = None
        self._q: np.ndarray | None = None
        self._fit: FitResult | None = None  # the previous frame's fit, unsmoothed
        self._fit_type: str | None = None
        self._bases: list[np.ndarray] = []
        self.lost = 0  # tracked frames that had to be read whole again

    def _read(self, rgb: np.ndarray, intrinsics: Intrinsics | None) -> tuple[Reading, bool]:
        s = self.settings
        due = self.box is None or (s.refind_every and self.frame % s.refind_every == 0)
        if not due:
            self.loc.settings = self._tracked
            try:
                # the type is held from frames read whole: no look reads it (the type branch skipped)
                reading = self.loc.read(rgb, intrinsics, box=self.box, type_branch=False)
            finally:
                self.loc.settings = self._whole
            if reading.robot_found and float(np.mean(reading.confidence)) >= s.min_confidence:
                return reading, True
            self.lost += 1
        return self.loc.read(rgb, intrinsics), False

    def __call__(
        self, rgb: np.ndarray, intrinsics: Intrinsics | None = None, joint_angles: np.ndarray | None = None
    ) -> Prediction:
        """The answer for the next frame of the video, ``time_ms`` the whole of it (reading, fit, filter)."""
        t0 = time.perf_counter()
        p = self._answer(rgb, intrinsics, joint_angles)
        p.time_ms = 1000 * (time.perf_counter() - t0)
        return p

    def _answer(self, rgb: np.ndarray, intrinsics: Intrinsics | None, joint_angles: np.ndarray | None) -> Prediction:
        reading, tracked = self._read(rgb, intrinsics)
        self.frame += 1
        if not reading.robot_found:
            self.box = None
            self._q, self._bases, self._fit = None, [], None
            return self.loc.answer(reading, joint_angles, robot=self.given_robot)
        if not tracked and self.held_type is None:  # the type: voted over the first frames read whole
            probs = softmax(reading.type_logits)
            self.type_votes = probs if self.type_votes is None else self.type_votes + probs
            self.whole_reads += 1
            if self.whole_reads >= self.settings.type_frames:
                self.held_type = self.loc.robots[int(np.argmax(self.type_votes))]
        robot = self.given_robot or self.held_type
        if robot is None and self.type_votes is not None:
            robot = self.loc.robots[int(np.argmax(self.type_votes))]
        start = self._fit if tracked and self._fit is not None and self._fit_type == robot else None
        steps = {"iterations": self.settings.fit_iterations} if start is not None else {}
        answer = self.loc.answer(reading, joint_angles, robot=robot, start=start, **steps)
        if tracked:  # its type is the whole reads': their probabilities, not a look's of its own
            answer.type_probs = {n: float(p) for n, p in zip(self.loc.robots, self._type_probs(), strict=True)}
        self._fit, self._fit_type = None, robot
        if answer.joint_angles is not None and answer.T_cam_base is not None:
            self._fit = FitResult(answer.joint_angles, answer.T_cam_base, answer.keypoints_cam, answer.keypoints_px,
                                  float(answer.fit_residual_px), joint_angles is not None, 0)  # fmt: skip
        s = self.loc.settings
        self.box = box_of(reading.look, reading.user, self.loc.bones, s.skeleton_band) if reading.look else None
        return self._smoothed(answer, joint_angles is not None)

    def _type_probs(self) -> np.ndarray:
        """The type's probabilities as voted over the frames read whole so far (their mean)."""
        if self.type_votes is None:
            return np.full(len(self.loc.robots), 1.0 / len(self.loc.robots))
        return self.type_votes / self.type_votes.sum()

    def _smoothed(self, p: Prediction, given: bool) -> Prediction:
        """The answer with its joint angles smoothed over the frames (and, for a still camera, the base's
        position averaged), its keypoints moved to match."""
        if p.joint_angles is None or p.T_cam_base is None:
            self._q = None
            return p
        q, T = np.asarray(p.joint_angles, np.float64), np.array(p.T_cam_base, np.float64)
        a = self.settings.smooth_joints
        smoothed = not given and self._q is not None and a > 0
        if smoothed:  # angles the fit read, smoothed (the wrap taken short)
            step = (q - self._q + np.pi) % (2 * np.pi) - np.pi
            q = self._q + (1 - a) * step
        self._q = q
        if self.settings.still_camera:
            self._bases = [*self._bases, T[:3, 3]][-self.settings.still_window :]
            T[:3, 3] = np.mean(self._bases, axis=0)
        elif not smoothed:
            return p
        robot = load_robot(p.robot_type)
        kp = robot.keypoints(q) @ T[:3, :3].T + T[:3, 3]
        return replace(p, joint_angles=q, T_cam_base=T, keypoints_cam=kp, base_cam=kp[0],
                       keypoints_px=p.intrinsics.project(kp))  # fmt: skip
