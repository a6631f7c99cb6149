"""Does `robloc calibrate --suggest` shrink the calibration's uncertainty? Suggested poses against as many random ones.

Each trial: a fixed camera beside a robot (its distance and height drawn), a first recording of a few images of
the arm moving a little around one pose (what a user records first), calibrated; then N more images at the
suggested configurations (``robloc.infer.suggest``), and, apart, at N random configurations that are as
recordable (in view, clear of the robot itself), each set calibrated with the first images. The images are plain
renders (``robloc.render.Renderer``'s default scene): the comparison is about which poses, not about the photos.
Printed: the median true error and reported 1-sigma of the three calibrations.

    .venv/bin/python benchmarks/calibration_suggest.py --trials 8 --first 4 --more 4 --out out/suggest.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from robloc.camera import Intrinsics, look_at
from robloc.infer.api import Localiser
from robloc.infer.calibrate import calibrate_images
from robloc.infer.suggest import clear_of_itself, recordable, suggest
from robloc.render import Renderer, SceneConfig
from robloc.robots import load_robot


def errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    rot = float(np.degrees(Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).magnitude()))
    return rot, float(np.linalg.norm(T[:3, 3] - truth[:3, 3]))


def recordable_draws(robot, T, K, rng, n, around=None, spread=0.2):
    """``n`` recordable, collision-free configurations: uniform in the limits, or within ``spread`` of ``around``."""
    low, high = robot.sampling_limits.T
    found = []
    while len(found) < n:
        q = rng.uniform(low, high, (200, robot.n_joints)) if around is None else np.clip(
            around + rng.normal(0, spread, (200, robot.n_joints)), low, high)  # fmt: skip
        q = q[recordable(robot, q, T, K)]
        q = q[clear_of_itself(robot, q, K)] if len(q) else q
        found.extend(q[: n - len(found)])
    return np.stack(found)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--first", type=int, default=4, help="images of the first recording")
    ap.add_argument("--more", type=int, default=4, help="images added: suggested, or random")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="JSON of every trial")
    args = ap.parse_args()
    loc = Localiser.load(args.model)
    K = Intrinsics.kinect_v2().scaled(512, 424)
    rng = np.random.default_rng(args.seed)
    rows = []
    for trial in range(args.trials):
        robot = load_robot(("ur5", "ur10")[trial % 2])
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(10, 35))
        d = rng.uniform(2.0, 3.0) * robot.reach
        eye = np.array([d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az), 0.3 + d * np.sin(el)])
        truth = look_at(eye, np.array([0.0, 0.0, 0.4 * robot.reach]))
        home = recordable_draws(robot, truth, K, rng, 1)[0]
        first = recordable_draws(robot, truth, K, rng, args.first, around=home)
        with Renderer(robot, K, SceneConfig()) as renderer:

            def shots(qs, tag, camera=truth):
                return [(renderer.render(q, camera).rgb, q, f"{tag}{i}") for i, q in enumerate(qs)]

            first_shots = shots(first, "first")
            cal = calibrate_images(loc, first_shots, K, robot.name)
            s = suggest(robot, cal.T_cam_base, cal.covariance, np.stack([f.q for f in cal.frames if f.used]), K,
                        args.more, seed=trial)  # fmt: skip
            random = recordable_draws(robot, truth, K, rng, args.more)
            row = {"trial": trial, "robot": robot.name, "first": [*errors(cal.T_cam_base, truth),
                   cal.rotation_sigma_deg, cal.translation_sigma_m],
                   "predicted_after": list(s.sigmas(s.covariance_after))}  # fmt: skip
            for name, qs in (("suggested", s.q), ("random", random)):
                c = calibrate_images(loc, first_shots + shots(qs, name), K, robot.name)
                row[name] = [*errors(c.T_cam_base, truth), c.rotation_sigma_deg, c.translation_sigma_m]
        rows.append(row)
        print(json.dumps(row))
    print("median over trials: rotation error deg, translation error cm, reported 1-sigma deg / cm")
    for name in ("first", "suggested", "random"):
        m = np.median(np.array([r[name] for r in rows]), axis=0)
        print(f"  {name:10s} {m[0]:6.2f} deg {100 * m[1]:6.2f} cm   1-sigma {m[2]:6.2f} deg {100 * m[3]:6.2f} cm")
    p = np.median(np.array([r["predicted_after"] for r in rows]), axis=0)
    print(f"  predicted after the suggested: 1-sigma {p[0]:.2f} deg {100 * p[1]:.2f} cm")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
