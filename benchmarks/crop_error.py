"""The close look's 2D error measured in its own crop's pixels: how much of a native-pixel error is the crop's zoom.

    .venv/bin/python benchmarks/crop_error.py --data out/model/realdev out/model/val-freecam [--model default]
        [--frames 60] [--out crop_error.json]

A native-pixel target means different things on a robot 500 px tall and on one 100 px tall: the close look sees
both at the same 160 px. Read from the true box (the finder's share left out), each set gives the median over
frames of the per-frame median keypoint error in the user's pixels and in the last crop's pixels (the same rays
projected with the crop's camera, so the zoom alone separates them), the crop's side in native pixels, and where
the keypoints fall inside the heatmap's cells: the share within a quarter cell of a cell's centre (0.25 if spread
evenly; near 1 if the soft-argmax only ever picked cells, so the cells would be the floor).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robloc.camera import points_box
from robloc.dataset.format import Dataset
from robloc.infer import Localiser


def measure(loc: Localiser, data: Dataset, frames: int, cell: float) -> dict:
    """The figures above for the first ``frames`` robot frames of ``data``."""
    native, crop, sides, within = [], [], [], []
    chosen = [f for f in data.frames if f.robot_visible][:frames]
    for f in tqdm(chosen, desc=data.root.name, leave=False):
        K = data.frame_intrinsics(f)
        r = loc.read(data.rgb(f), K, box=points_box(np.argwhere(data.mask(f))[:, ::-1]))
        if r.look is None:
            continue
        native.append(np.median(np.linalg.norm(r.keypoints_px - f.keypoints_px, axis=1)))
        got, true = r.look.crop.project(r.look.keypoints_cam), r.look.crop.project(f.keypoints_cam)
        crop.append(np.median(np.linalg.norm(got - true, axis=1)))
        sides.append(r.look.box[2] - r.look.box[0])
        offset = ((got + 0.5) / cell) % 1.0  # 0.5 at a cell's centre (the cells' centres at cell * (i + 0.5) - 0.5)
        within.extend((np.abs(offset - 0.5) < 0.125).ravel())
    if not native:
        raise SystemExit(f"{data.root}: no robot frame read")
    return {
        "frames": len(native),
        "native_px_median": float(np.median(native)),
        "crop_px_median": float(np.median(crop)),
        "crop_side_native_px_median": float(np.median(sides)),
        "crop_size_px": int(loc.close.config.input_size[0]),
        "share_within_quarter_cell_of_centre": float(np.mean(within)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, help="labelled robloc data sets")
    parser.add_argument("--model", default="default", help="a two-stage model")
    parser.add_argument("--frames", type=int, default=60, help="robot frames per set (the first ones)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args()
    loc = Localiser.load(args.model, backend="onnx")
    if not loc.two_stage:
        raise SystemExit(f"{args.model}: the crop's pixels need a two-stage model")
    grid = getattr(loc.close, "grid_u", None)  # the heatmap cells' centres (cropnet), in crop pixels
    if grid is None:
        raise SystemExit(f"{args.model}: its close look has no heatmap grid")
    cell = float(grid[1] - grid[0])
    rows = {}
    for path in args.data:
        rows[path] = measure(loc, Dataset(path), args.frames, cell)
        m = rows[path]
        print(f"{path}: {m['frames']} frames, 2D median {m['native_px_median']:.2f} native px = "
              f"{m['crop_px_median']:.2f} px of the {m['crop_size_px']} px crop (its side "
              f"{m['crop_side_native_px_median']:.0f} native px); within a quarter cell of a cell's centre "
              f"{m['share_within_quarter_cell_of_centre']:.2f} (0.25 spread evenly)")  # fmt: skip
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"model": args.model, "sets": rows}, indent=2))


if __name__ == "__main__":
    main()
