"""How the fitted 3D error depends on the 2D error and on the depth cues: the kinematic fit (true robot type) on
the TRUE keypoints of labelled frames, with Gaussian pixel noise (in the finder camera's pixels, 256x212 for the
shipped models, so the figures compare with the reports) and relative depth noise.

"no depth" gives every keypoint the base's true depth at a weight that lets pixels decide (what a fit from 2D
keypoints alone can do); the other rows give each keypoint its own depth with that much relative noise.

    .venv/bin/python benchmarks/fit_noise.py --data out/model/test --frames 300
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.fit import Observation, TooFewKeypoints, fit_robot
from robloc.model import NETWORK_SIZE
from robloc.robots import load_robot

PIXEL_NOISE = (0.5, 1.0, 2.0, 4.0)  # px in the finder's camera
DEPTH_NOISE = (None, 0.05, 0.02)  # relative; None: no depth cues


def run(data_dir: str, frames: int, seed: int = 0) -> list[dict]:
    data = Dataset(data_dir)
    rng = np.random.default_rng(seed)
    picked = [data.frames[i] for i in sorted(rng.choice(len(data), size=min(frames, len(data)), replace=False))]
    canonical_fx = data.intrinsics.scaled(*NETWORK_SIZE).fx
    rows = []
    for sigma in PIXEL_NOISE:
        for depth_noise in DEPTH_NOISE:
            joints, base = [], []
            for f in tqdm(picked, desc=f"{sigma} px, depth {depth_noise}", unit="frame", leave=False):
                K = data.frame_intrinsics(f)
                robot = load_robot(f.robot)
                kp = f.keypoints_cam
                px = K.project(kp) + rng.normal(0, sigma * K.fx / canonical_fx, (len(kp), 2))
                if depth_noise is None:
                    z, weight = np.full(len(kp), kp[0, 2]), 1e-3
                else:
                    z, weight = kp[:, 2] * (1 + rng.normal(0, depth_noise, len(kp))), 0.5
                try:
                    fit = fit_robot(robot, Observation(px, z, np.ones(len(kp))), K, depth_weight=weight)
                except TooFewKeypoints:
                    continue
                err = np.linalg.norm(fit.keypoints_cam - kp, axis=-1) * 100
                joints.append(err[1:].mean())
                base.append(err[0])
            j, b = np.array(joints), np.array(base)
            rows.append({"pixel_noise_px": sigma, "depth_noise": depth_noise, "frames": len(j),
                         "joints_cm_mean": float(j.mean()), "joints_cm_median": float(np.median(j)),
                         "base_cm_mean": float(b.mean()), "base_cm_median": float(np.median(b))})  # fmt: skip
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--out", help="write the rows as JSON here")
    args = p.parse_args()
    rows = run(args.data, args.frames)
    print("| 2D noise (px) | depth cues | joints cm mean / median | base cm mean / median |")
    print("|---|---|---|---|")
    for r in rows:
        depth = "none" if r["depth_noise"] is None else f"{100 * r['depth_noise']:.0f} % noise"
        print(f"| {r['pixel_noise_px']} | {depth} | {r['joints_cm_mean']:.1f} / {r['joints_cm_median']:.1f} | "
              f"{r['base_cm_mean']:.1f} / {r['base_cm_median']:.1f} |")  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
