"""Tracking on rendered video (robloc.infer.track) against reading every frame anew: time, accuracy, jitter.

Three rendered sequences of a UR5 at 512x424 (plain scene, the image's noise drawn anew each frame): the robot
moving along slow sines before a still camera, the same robot before a camera moving along an arc, and the robot
still before a still camera. Each is read frame by frame with ``Localiser.predict`` and with a ``Tracker``;
printed per sequence and way: the median milliseconds per frame, the fitted keypoints' mean error (cm), frames
where no robot was found, and the base's frame-to-frame jitter (the standard deviation of its successive
differences over sqrt 2, cm).

    .venv/bin/python benchmarks/track.py --frames 300 --out out/track.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from robloc.camera import Intrinsics, look_at
from robloc.infer.api import Localiser
from robloc.infer.track import Tracker, TrackSettings
from robloc.render import Renderer, SceneConfig
from robloc.robots import load_robot

HOME = np.array([0.3, -1.3, 1.4, -1.6, -1.5, 0.3])


def sequence(kind: str, frames: int, rng: np.random.Generator):
    """(rgb, truth keypoints (K, 3) in the camera frame) per frame."""
    robot = load_robot("ur5")
    K = Intrinsics.kinect_v2().scaled(512, 424)
    t = np.arange(frames) / 30.0  # 30 frames a second
    with Renderer(robot, K, SceneConfig()) as r:
        for i in range(frames):
            q = HOME.copy()
            if kind != "still":
                q += 0.5 * np.sin(2 * np.pi * np.array([0.05, 0.07, 0.06, 0.09, 0.08, 0.11]) * t[i])
            az = 0.6 + (0.25 * np.sin(2 * np.pi * 0.03 * t[i]) if kind == "moving camera" else 0.0)
            eye = np.array([2.4 * np.cos(az), -2.4 * np.sin(az), 1.2])
            T = look_at(eye, np.array([0.0, 0.0, 0.35]))
            rgb = r.render(q, T).rgb.astype(np.float32)
            rgb = np.clip(rgb + rng.normal(0, 3.0, rgb.shape), 0, 255).astype(np.uint8)
            yield rgb, robot.keypoints(q) @ T[:3, :3].T + T[:3, 3], K


def run(answer, frames):
    times, errors, bases, lost = [], [], [], 0
    for rgb, truth, K in frames:
        t0 = time.perf_counter()
        p = answer(rgb, K)
        times.append(1000 * (time.perf_counter() - t0))
        if not p.robot_found:
            lost += 1
            continue
        errors.append(100 * np.linalg.norm(p.keypoints_cam - truth, axis=1).mean())
        bases.append(p.base_cam)
    steps = np.diff(np.array(bases), axis=0)
    jitter = 100 * float(np.linalg.norm(steps.std(0)) / np.sqrt(2)) if len(steps) > 1 else float("nan")
    return {"ms": float(np.median(times)), "joints_cm": float(np.mean(errors)), "lost": lost, "jitter_cm": jitter}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--backend", default="onnx", choices=("torch", "onnx"))
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out")
    args = ap.parse_args()
    loc = Localiser.load(args.model, backend=args.backend)
    rows = {}
    for kind in ("moving robot", "moving camera", "still"):
        frames = list(sequence(kind, args.frames, np.random.default_rng(0)))
        rows[kind] = {"every frame anew": run(lambda rgb, K: loc.predict(rgb, K), frames)}
        still = kind == "still"
        tracker = Tracker(loc, TrackSettings(still_camera=still))
        rows[kind]["tracked"] = run(tracker, frames) | {"refound_after_loss": tracker.lost}
        for way, r in rows[kind].items():
            print(f"{kind:14s} {way:17s} {r['ms']:6.1f} ms  joints {r['joints_cm']:5.2f} cm  lost {r['lost']:3d}  "
                  f"base jitter {r['jitter_cm']:.2f} cm")  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
