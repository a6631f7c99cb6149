"""How often a model says "no robot" where there is none: robot-free windows of labelled frames.

Each frame of a data set (renders, or real photographs imported with their labels) gives its largest window that
the robot is not in: the image beyond the robot's mask (grown by a margin) on the left, right, top or bottom, at
least a third of the image each way. The window is its own camera (``Intrinsics.crop`` at scale 1: exactly its
pixels), so the model sees a robot-free image from the same camera, lab and light as the frames it finds robots
in. The background photos are used in training, so they cannot serve here. A frame drawn without the robot
(``robloc generate --no-robot``) is its own window, whole.

    .venv/bin/python benchmarks/no_robot.py --model default --data out/model/test out/model/realdev
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.infer import Localiser

MARGIN_PX = 12  # around the robot's mask, at the data's resolution
MIN_SHARE = 1 / 3  # of the image's width and height, for a window


def robot_free_window(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of the largest window beyond the grown mask's box, or None."""
    h, w = mask.shape
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * MARGIN_PX + 1,) * 2, np.uint8)) > 0
    ys, xs = np.nonzero(grown)
    if not len(xs):
        return (0, 0, w, h)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    windows = [(0, 0, x0, h), (x1, 0, w, h), (0, 0, w, y0), (0, y1, w, h)]
    windows = [b for b in windows if b[2] - b[0] >= MIN_SHARE * w and b[3] - b[1] >= MIN_SHARE * h]
    return max(windows, key=lambda b: (b[2] - b[0]) * (b[3] - b[1])) if windows else None


def run(model: str, data_dirs: list[str]) -> dict:
    loc = Localiser.load(model)
    results = {}
    for d in data_dirs:
        data = Dataset(d)
        found, total = 0, 0
        for f in tqdm(data.frames, desc=Path(d).name, unit="frame"):
            h, w = data.mask(f).shape  # a frame drawn without the robot is robot-free whole
            window = robot_free_window(data.mask(f)) if f.robot_visible else (0, 0, w, h)
            if window is None:
                continue
            x0, y0, x1, y1 = window
            K = data.frame_intrinsics(f).crop((x0 - 0.5, y0 - 0.5, x1 - 0.5, y1 - 0.5), (x1 - x0, y1 - y0))
            p = loc.predict(np.ascontiguousarray(data.rgb(f)[y0:y1, x0:x1]), K, fit=False)
            found += bool(p.robot_found)
            total += 1
        results[Path(d).name] = {"windows": total, "robot_found": found, "said_no_robot": total - found,
                                 "no_robot_rate": (total - found) / total if total else None}  # fmt: skip
    return results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="default")
    p.add_argument("--data", nargs="+", required=True, help="labelled data sets (renders or imported photos)")
    p.add_argument("--out", help="write the numbers as JSON here")
    args = p.parse_args()
    results = run(args.model, args.data)
    for name, r in results.items():
        rate = "-" if r["no_robot_rate"] is None else f"{100 * r['no_robot_rate']:.1f} %"
        print(f"{name}: {r['windows']} robot-free windows, 'no robot' in {r['said_no_robot']} ({rate})")
    if args.out:
        Path(args.out).write_text(json.dumps({"model": args.model, "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
