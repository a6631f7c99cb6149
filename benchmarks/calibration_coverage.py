"""Does `robloc calibrate`'s uncertainty hold? On rendered fixed-camera recordings (the paper preset's nine per
seed, each its own camera), calibrate from each recording's frames with their true joint angles and count how often
the true error lies within the reported 1-sigma (rotation and translation apart). A 1-sigma that holds covers the
truth in 60-75 % of recordings (a 3D error within the RMS radius of its own Gaussian: about 61 %).

    MUJOCO_GL=egl .venv/bin/python benchmarks/calibration_coverage.py --seeds 101 102 --frames 12 --out out/calcov

The data sets are generated into --out (kept; generated again only where missing). Prints a row per recording and
the coverage, and with --scales the coverage each uncertainty scale would give (the model's inference setting
``calibration_sigma_scale`` for the keypoints' pose, ``--keypoints-only``; ``calibration_silhouette_sigma_scale``
for the silhouettes', its depth part, ``calibration_silhouette_depth_sigma``, kept as it is).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from robloc.dataset.format import Dataset
from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.infer import Localiser
from robloc.infer.calibrate import calibrate_images, silhouette_depth_covariance


def recordings(data: Dataset) -> dict[str, list]:
    out: dict[str, list] = {}
    for f in data.frames:
        if f.robot_visible:
            out.setdefault(f.recording, []).append(f)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[101])
    ap.add_argument("--frames", type=int, default=12, help="frames per recording")
    ap.add_argument("--model", default="default")
    ap.add_argument("--out", default="out/calcov")
    ap.add_argument("--scales", type=float, nargs="*", default=[1.0, 2.0, 2.75, 4.0, 8.0, 11.0, 12.0, 13.0, 14.0, 16.0])
    ap.add_argument("--keypoints-only", action="store_true", help="calibrate without the silhouettes' step")
    args = ap.parse_args()
    loc = Localiser.load(args.model, backend="torch")
    rows = []
    for seed in args.seeds:
        root = Path(args.out) / f"paper-{seed}"
        if not (root / "labels.jsonl").is_file():
            cfg = preset_config("paper", frames=9 * args.frames, motion="sines")
            generate(cfg, root, seed=seed, progress=True)
        data = Dataset(root)
        K = data.intrinsics
        for name, frames in recordings(data).items():
            truth = frames[0].T_cam_base
            images = [(data.rgb(f), f.q, f"{name}/{f.id}") for f in frames]
            try:
                cal = calibrate_images(loc, images, K, robot=frames[0].robot, total=len(images),
                                       silhouettes=not args.keypoints_only)  # fmt: skip
            except Exception as e:  # a recording the localiser cannot calibrate from: counted apart
                print(f"seed {seed} {name}: no calibration ({e})")
                continue
            rot = np.degrees(Rotation.from_matrix(cal.T_cam_base[:3, :3] @ truth[:3, :3].T).magnitude())
            trans = float(np.linalg.norm(cal.T_cam_base[:3, 3] - truth[:3, 3]))
            # the estimate before the scale chosen with this script (the silhouettes', their depth part apart, where
            # they refined the pose)
            s = loc.settings
            depth = (silhouette_depth_covariance(cal.T_cam_base, s.calibration_silhouette_depth_sigma)
                     if cal.silhouette_images else np.zeros((6, 6)))  # fmt: skip
            scale = s.calibration_silhouette_sigma_scale if cal.silhouette_images else s.calibration_sigma_scale
            raw = (cal.covariance - depth) / scale**2
            rows.append((seed, name, cal.used, rot, trans, raw, depth, cal.rotation_sigma_deg, cal.translation_sigma_m))
            print(f"seed {seed} {name} ({frames[0].robot}): {cal.used} of {len(frames)} frames used; error "
                  f"{rot:.2f} deg / {100 * trans:.1f} cm; 1-sigma {cal.rotation_sigma_deg:.2f} deg / "
                  f"{100 * cal.translation_sigma_m:.1f} cm"
                  + ("" if cal.silhouette_iou is None else f"; silhouettes' IoU {cal.silhouette_iou:.2f}")
                  + (" (doubtful)" if cal.doubtful else ""))  # fmt: skip
    if not rows:
        return
    print(f"\n{len(rows)} recordings; median error {np.median([r[3] for r in rows]):.2f} deg / "
          f"{100 * np.median([r[4] for r in rows]):.1f} cm")  # fmt: skip
    n = len(rows)
    print(
        f"as written: the true error within its 1-sigma in {100 * np.mean([r[3] <= r[7] for r in rows]):.0f} % "
        f"(rotation), {100 * np.mean([r[4] <= r[8] for r in rows]):.0f} % (translation) of {n} recordings"
    )
    for scale in args.scales:
        inside_r = inside_t = 0
        for _, _, _, rot, trans, raw, depth, _, _ in rows:
            cov = scale**2 * raw + depth
            inside_r += rot <= np.degrees(np.sqrt(np.trace(cov[:3, :3])))
            inside_t += trans <= np.sqrt(np.trace(cov[3:, 3:]))
        print(f"scale {scale:g}: the true error within 1-sigma in {100 * inside_r / n:.0f} % (rotation), "
              f"{100 * inside_t / n:.0f} % (translation) of {n} recordings")  # fmt: skip


if __name__ == "__main__":
    main()
