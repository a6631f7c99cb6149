"""Tracking on rendered video (robloc.infer.track) against reading every frame anew: time, accuracy, jitter.

Three rendered sequences of a UR5 at 512x424 (plain scene, the image's noise drawn anew each frame): the robot
moving along slow sines before a still camera, the same robot before a camera moving along an arc, and the robot
still before a still camera. Each is read frame by frame with ``Localiser.predict`` and with a ``Tracker``;
printed per sequence and way: the median milliseconds per frame, the fitted keypoints' mean error (cm), frames
where no robot was found, and the base's frame-to-frame jitter (the standard deviation of its successive
differences over sqrt 2, cm).

    .venv/bin/python benchmarks/track.py --frames 300 --out out/track.json
    .venv/bin/python benchmarks/track.py --motion 1 --no-anew --variants '{"30 steps": {}, "5": {"fit_iterations": 5}}'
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


def sequence(kind: str, frames: int, rng: np.random.Generator, motion: int = 0):
    """(rgb, truth keypoints (K, 3) in the camera frame) per frame. ``motion`` 0: the sequences the figures in
    docs/inference.md were measured on; another number draws another pose, motion and viewpoint from it (what
    tracking settings are chosen on)."""
    robot = load_robot("ur5")
    K = Intrinsics.kinect_v2().scaled(512, 424)
    t = np.arange(frames) / 30.0  # 30 frames a second
    home, freqs, phases, az0 = HOME.copy(), np.array([0.05, 0.07, 0.06, 0.09, 0.08, 0.11]), np.zeros(6), 0.6
    if motion:
        m = np.random.default_rng(motion)
        home += m.uniform(-0.25, 0.25, 6)
        freqs, phases, az0 = freqs * m.uniform(0.7, 1.4, 6), m.uniform(0, 2 * np.pi, 6), 0.6 + m.uniform(-0.6, 0.6)
    with Renderer(robot, K, SceneConfig()) as r:
        for i in range(frames):
            q = home.copy()
            if kind != "still":
                q += 0.5 * np.sin(2 * np.pi * freqs * t[i] + phases)
            az = az0 + (0.25 * np.sin(2 * np.pi * 0.03 * t[i]) if kind == "moving camera" else 0.0)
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
    ap.add_argument("--motion", type=int, default=0, help="0: the documented sequences; another: others drawn")
    ap.add_argument("--variants", help='JSON: name -> TrackSettings changes, e.g. {"5 steps": {"fit_iterations": 5}}')
    ap.add_argument("--no-anew", action="store_true", help="leave out reading every frame anew")
    ap.add_argument("--out")
    args = ap.parse_args()
    loc = Localiser.load(args.model, backend=args.backend)
    variants = json.loads(args.variants) if args.variants else {"tracked": {}}
    rows = {}
    for kind in ("moving robot", "moving camera", "still"):
        frames = list(sequence(kind, args.frames, np.random.default_rng(0), args.motion))
        rows[kind] = {} if args.no_anew else {"every frame anew": run(lambda rgb, K: loc.predict(rgb, K), frames)}
        still = kind == "still"
        for name, changes in variants.items():
            tracker = Tracker(loc, TrackSettings(still_camera=still, **changes))
            rows[kind][name] = run(tracker, frames) | {"refound_after_loss": tracker.lost}
        for way, r in rows[kind].items():
            print(f"{kind:14s} {way:17s} {r['ms']:6.1f} ms  joints {r['joints_cm']:5.2f} cm  lost {r['lost']:3d}  "
                  f"base jitter {r['jitter_cm']:.2f} cm")  # fmt: skip
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
