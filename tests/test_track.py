"""Tracking video (robloc.infer.track): after the first frame read whole, each frame's close look starts from the
previous answer's box, the finder looks again when the track is lost or its time comes, and a still camera's
answers do not jitter."""

from __future__ import annotations

import numpy as np
import pytest

from robloc.camera import Intrinsics, look_at
from robloc.errors import InputError
from robloc.infer.api import Localiser
from robloc.infer.track import Tracker, TrackSettings
from robloc.render import Renderer, SceneConfig
from robloc.robots import load_robot


@pytest.fixture(scope="module")
def still_frames():
    """Eight renders of a still UR5 before a still camera, the image's noise drawn anew each frame."""
    robot = load_robot("ur5")
    K = Intrinsics.kinect_v2().scaled(512, 424)
    T = look_at(np.array([1.8, -1.4, 1.0]), np.array([0.0, 0.0, 0.35]))
    q = np.array([0.3, -1.3, 1.4, -1.6, -1.5, 0.3])
    rng = np.random.default_rng(0)
    with Renderer(robot, K, SceneConfig()) as r:
        clean = r.render(q, T).rgb.astype(np.float32)
    frames = [np.clip(clean + rng.normal(0, 3.0, clean.shape), 0, 255).astype(np.uint8) for _ in range(8)]
    return frames, K, robot.keypoints(q) @ T[:3, :3].T + T[:3, 3]


@pytest.mark.slow
def test_a_tracked_still_robot_is_found_in_every_frame_and_does_not_jitter(still_frames):
    frames, K, truth = still_frames
    loc = Localiser.load("default")
    calls = []
    read = loc.read
    branches = []  # whether a read's looks read the type

    def counted(rgb, k=None, box=None, type_branch=True):
        calls.append(box is not None)
        branches.append(type_branch)
        return read(rgb, k, box, type_branch=type_branch)

    loc.read = counted
    tracker = Tracker(loc, TrackSettings(still_camera=True, refind_every=5))
    answers = [tracker(rgb, K) for rgb in frames]
    assert all(p.robot_found for p in answers) and tracker.lost == 0
    # the finder on frames 1 and 6 (refind_every), the previous box on the others; the type held from the start
    assert calls == [False, True, True, True, True, False, True, True]
    assert {p.robot_type for p in answers} == {"ur5"}
    # a tracked frame's looks skip the type branch; its type probabilities are the frames read whole's
    assert branches == [not c for c in calls]
    probs = np.array([list(p.type_probs.values()) for p in answers])
    assert np.isfinite(probs).all() and np.allclose(probs.sum(1), 1)
    np.testing.assert_allclose(probs[1], probs[0], atol=1e-6)
    bases = np.array([p.base_cam for p in answers])
    assert np.linalg.norm(bases - truth[0], axis=1).max() < 0.15
    jitter = np.linalg.norm(np.diff(bases, axis=0), axis=1)
    # the still camera's base position averaged: once a few frames are in, under a centimetre a frame on average
    # (each frame read alone: about 1.7 cm, benchmarks/track.py)
    assert jitter[3:].mean() < 0.01
    # the settings that make a track: one-line errors
    with pytest.raises(InputError, match="two-stage"):
        Tracker(Localiser.load("paper"))
    with pytest.raises(InputError, match="smooth_joints"):
        TrackSettings(smooth_joints=1.0)
    with pytest.raises(InputError, match="fit_iterations"):
        TrackSettings(fit_iterations=0)
    with pytest.raises(InputError, match="not one this model knows"):
        Tracker(loc, robot="panda")


@pytest.mark.slow
def test_predict_tracks_a_video_from_the_command_line(still_frames, tmp_path):
    import json
    import os
    import subprocess
    import sys

    import cv2

    frames, K, _ = still_frames
    video = tmp_path / "still.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (K.width, K.height))
    for rgb in frames[:5]:
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    K.to_yaml(tmp_path / "camera.yaml")
    args = ["predict", str(video), "--intrinsics", str(tmp_path / "camera.yaml"), "--track", "--still-camera",
            "--out", str(tmp_path / "out")]  # fmt: skip
    r = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "MUJOCO_GL": "egl"})  # fmt: skip
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in (tmp_path / "out" / "still.jsonl").read_text().splitlines()]
    assert len(rows) == 5 and all(row["robot_found"] for row in rows)
    assert (tmp_path / "out" / "still.annotated.mp4").stat().st_size > 0
