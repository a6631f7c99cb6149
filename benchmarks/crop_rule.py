"""A crop that holds the robot: the close look started from boxes made to cut the robot, with and without the
grown crop (`Localiser.grow_tries`, `robloc.infer.stages.grown_box`).

For each frame, the true robot box is cut on one side (its top, bottom, left or right part of ``--cut`` of its
side kept away, the side drawn per frame): what a finder does to a tall upright arm or a robot half hidden. The
close look starts from that box (``Localiser.read(..., box=...)``), then its passes and, with the rule, the grown
looks. Printed: the 2D keypoint error (median over frames of the per-frame median, in the image's pixels), the
share of the true mask inside the last crop, and the fitted joints with the true type (mean / median cm), for
``grow_tries`` 0 and the model's own; also on the uncut true boxes, where the rule should change little.

    python benchmarks/crop_rule.py --data out/model/val-freecam out/model/val-lab --frames 150
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from robloc.camera import points_box
from robloc.dataset.format import Dataset
from robloc.infer.api import Localiser


def cut_box(box: np.ndarray, side: int, share: float) -> np.ndarray:
    """``box`` (u0, v0, u1, v1) with ``share`` of its extent taken off on ``side`` (0 left, 1 top, 2 right, 3
    bottom)."""
    b = np.asarray(box, dtype=np.float64).copy()
    extent = b[2] - b[0] if side in (0, 2) else b[3] - b[1]
    b[side] += share * extent * (1 if side < 2 else -1)
    return b


def measure(loc: Localiser, data: Dataset, frames: int, share: float, tries: int) -> dict[str, dict[str, float]]:
    rng = np.random.default_rng(0)
    chosen = [f for f in data.frames if f.robot_visible and f.mask_fraction > 0][:frames]
    out: dict[str, dict[str, list[float]]] = {}
    for f in tqdm(chosen, desc=str(data.root), unit="frame"):
        rgb, K, truth = data.rgb(f), data.frame_intrinsics(f), data.mask(f)
        true_box = points_box(np.argwhere(truth)[:, ::-1])
        side = int(rng.integers(4))
        for boxes, box in (("cut", cut_box(true_box, side, share)), ("true", true_box)):
            for grow in (0, tries):
                loc.configure(grow_tries=grow)
                r = loc.read(rgb, K, box=box)
                p = loc.answer(r, robot=f.robot)
                row = out.setdefault(f"{boxes} boxes, grow_tries {grow}", {"px": [], "held": [], "j": []})
                d = np.linalg.norm(r.keypoints_px - f.keypoints_px, axis=-1)[f.in_image]
                row["px"].append(float(np.nanmedian(d)))
                u0, v0, u1, v1 = np.round(r.box).astype(int)
                inside = truth[max(0, v0) : max(0, v1), max(0, u0) : max(0, u1)].sum()
                row["held"].append(float(inside / truth.sum()))
                row["j"].append(float(np.linalg.norm(p.keypoints_cam - f.keypoints_cam, axis=-1)[1:].mean() * 100))
    return {k: _summary(v) for k, v in out.items()}


def _summary(v: dict[str, list[float]]) -> dict[str, float]:
    held = np.array(v["held"])
    return {
        "frames": len(v["px"]),
        "px_median": float(np.median(v["px"])),
        "held_median": float(np.median(held)),
        "held_below_95": float(np.mean(held < 0.95)),
        "joints_mean": float(np.mean(v["j"])),
        "joints_median": float(np.median(v["j"])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--cut", type=float, default=0.4, help="the share of the true box's extent cut off one side")
    ap.add_argument("--tries", type=int, default=2, help="grow_tries to compare with 0")
    args = ap.parse_args()
    loc = Localiser.load(args.model, backend="onnx")
    for d in args.data:
        for name, m in measure(loc, Dataset(d), args.frames, args.cut, args.tries).items():
            print(f"{d} {name}: n={m['frames']} 2D median {m['px_median']:.1f} px, true mask in the crop "
                  f"{100 * m['held_median']:.0f} % (below 95 % in {100 * m['held_below_95']:.0f} % of frames), "
                  f"fitted joints (true type) {m['joints_mean']:.1f} / {m['joints_median']:.1f} cm")  # fmt: skip


if __name__ == "__main__":
    main()
