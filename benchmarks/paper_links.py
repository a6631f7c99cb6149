"""Where a network's joint error lies along the arm: for each keypoint after the base, the error split into depth
(the camera's z) and the image plane, how much of it points back along the link to the keypoint before, and
the length of each predicted link against the true one.

A network that cannot tell which way the last links point (the wrist's and the flange's few pixels) regresses
to their average direction: its links come out short and its error at the chain's end is about a link's
length, pointing back along it. The mean over the six joints alone (the flange left out) is printed too, for
the paper's "positions of each of the robot joints" (a UR has six).

    .venv/bin/python benchmarks/paper_links.py --model paper --data out/paper/data --split random
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from robloc.dataset.format import Dataset
from robloc.evaluate.predict import run_localiser
from robloc.fileio import write_json
from robloc.infer.api import Localiser


def run(model: str, data_dir: str, protocol: str) -> dict:
    loc = Localiser.load(model)
    data = Dataset(data_dir)
    ev, _ = run_localiser(loc, data, protocol, "test", fit=False)
    pred = np.concatenate([ev.pred.base[:, None], ev.pred.joints], 1)
    true = np.concatenate([ev.gt.base[:, None], ev.gt.joints], 1)
    err = pred - true
    rows = {}
    for k, name in enumerate(data.keypoint_names[1:], start=1):
        link = true[:, k] - true[:, k - 1]
        length = np.linalg.norm(link, axis=1)
        back = -(err[:, k] * link).sum(1) / np.maximum(length, 1e-9)  # the error's part pointing back along it
        rows[name] = {
            "error_cm": float(np.linalg.norm(err[:, k], axis=1).mean() * 100),
            "depth_cm": float(np.abs(err[:, k, 2]).mean() * 100),
            "image_plane_cm": float(np.linalg.norm(err[:, k, :2], axis=1).mean() * 100),
            "back_along_link_cm": float(back.mean() * 100),
            "link_true_cm": float(length.mean() * 100),
            "link_predicted_cm": float(np.linalg.norm(pred[:, k] - pred[:, k - 1], axis=1).mean() * 100),
        }
    errors = np.linalg.norm(err[:, 1:], axis=-1).mean(0) * 100
    return {
        "model": model, "data": str(data_dir), "protocol": protocol, "frames": len(ev.ids), "keypoints": rows,
        "joints_mean_cm": float(errors.mean()),
        "joints_mean_without_last_cm": float(errors[:-1].mean()),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a model folder, run folder or shipped name")
    parser.add_argument("--data", required=True, help="a `paper` preset data set")
    parser.add_argument("--split", "--protocol", dest="split", default="random", help="the split (--protocol: before)")
    parser.add_argument("--out", help="write the figures here (JSON)")
    args = parser.parse_args()
    r = run(args.model, args.data, args.split)
    print(f"{r['frames']} test frames; cm: error, depth, image plane, back along the link; link true / predicted")
    for name, v in r["keypoints"].items():
        print(f"{name:14s} {v['error_cm']:6.2f} {v['depth_cm']:6.2f} {v['image_plane_cm']:6.2f} "
              f"{v['back_along_link_cm']:6.2f}   {v['link_true_cm']:6.2f} / {v['link_predicted_cm']:6.2f}")  # fmt: skip
    print(f"joints mean {r['joints_mean_cm']:.2f} cm; without the last keypoint "
          f"({list(r['keypoints'])[-1]}) {r['joints_mean_without_last_cm']:.2f} cm")  # fmt: skip
    if args.out:
        write_json(Path(args.out), r)


if __name__ == "__main__":
    main()
