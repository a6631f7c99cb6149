"""The sim-to-real gap, cue by cue: a model on labelled photographs and on their digital twins.

    .venv/bin/python benchmarks/twin_gap.py --data out/model/realdev [--model default] [--every 2] [--out twin.json]

Each labelled photo's robot is rendered again with the photo's own camera, intrinsics and joint angles, in a plain
scene (``SceneConfig()``): the same geometry, the renders' looks. The model reads both from the true box around
the robot (so the finder's share is left out; a whole-frame model reads the whole image) and the raw readings are
compared, per cue: 2D keypoint error (in the finder camera's pixels, as `robloc evaluate` gives it), the
predicted depth over the true depth (median over the keypoints), the robot type. Where the twin is read right
and the photo is not, the gap is the photo's look, not the scene's geometry. Also writes a picture of the first
photo beside its twin.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from robloc.camera import points_box
from robloc.dataset.format import Dataset
from robloc.infer import Localiser
from robloc.render import Renderer, SceneConfig
from robloc.robots import load_robot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a robloc data set with labels (e.g. imported real photos)")
    parser.add_argument("--model", default="default")
    parser.add_argument("--every", type=int, default=1, help="take every n-th frame")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    loc = Localiser.load(args.model)
    data = Dataset(args.data)
    frames = data.frames[:: args.every]
    rows: dict[str, list[dict[str, float]]] = {"photo": [], "twin": []}
    renderers: dict[tuple, Renderer] = {}
    try:
        for n, f in enumerate(tqdm(frames, unit="frame")):
            K = data.frame_intrinsics(f)
            key = (f.robot, K.width, K.height, K.fx, K.fy, K.cx, K.cy)
            if key not in renderers:
                renderers[key] = Renderer(load_robot(f.robot), K, SceneConfig())
            twin = renderers[key].render(f.q, f.T_cam_base)
            photo = data.rgb(f)
            for name, rgb, mask in (("photo", photo, data.mask(f)), ("twin", twin.rgb, twin.mask)):
                box = points_box(np.argwhere(mask)[:, ::-1]) if loc.two_stage else None
                r = loc.read(rgb, K, box=box)
                if not r.robot_found:
                    rows[name].append({"found": 0.0})
                    continue
                seen = f.in_image & np.isfinite(f.keypoints_px).all(1)
                px = np.linalg.norm(r.keypoints_px - f.keypoints_px, axis=1)[seen] * loc.canonical.fx / K.fx
                rows[name].append({
                    "found": 1.0,
                    "px_median": float(np.median(px)),
                    "px_mean": float(px.mean()),
                    "depth_ratio": float(np.median(r.keypoints_cam[:, 2] / f.keypoints_cam[:, 2])),
                    "type_right": float(loc.robots[int(np.argmax(r.type_logits))] == f.robot),
                })  # fmt: skip
            if n == 0 and args.out is not None:
                both = np.concatenate([photo, twin.rgb], axis=1)
                picture = cv2.resize(both, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
                cv2.imwrite(str(args.out.with_suffix(".png")), picture[..., ::-1])
    finally:
        for r in renderers.values():
            r.close()
    summary = {}
    for name, rs in rows.items():
        found = [r for r in rs if r["found"]]
        summary[name] = {"frames": len(rs), "found": len(found)}
        if found:
            for k in ("px_median", "px_mean", "depth_ratio", "type_right"):
                summary[name][k] = float(np.median([r[k] for r in found]) if k != "type_right" else
                                         np.mean([r[k] for r in found]))  # fmt: skip
    print(f"{args.model} on {args.data} ({len(frames)} frames), medians over frames; type: share right")
    for name, s in summary.items():
        figures = ", ".join(f"{k} {v:.3f}" for k, v in s.items() if k not in ("frames", "found"))
        print(f"  {name}: found {s['found']} of {s['frames']}; {figures}")
    if args.out is not None:
        args.out.write_text(json.dumps({"model": str(args.model), "data": str(args.data), **summary}, indent=2) + "\n")


if __name__ == "__main__":
    main()
