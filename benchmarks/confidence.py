"""How far a model's keypoint confidence can be trusted as a quality flag: its spread on a data set and how it
tracks the 2D keypoint error there.

    .venv/bin/python benchmarks/confidence.py --data out/model/test [--model default] [--every 10]
    .venv/bin/python benchmarks/confidence.py --data out/model/realdev --every 1

Prints the mean confidence's percentiles over the frames, its correlation with the log of the median 2D error,
and the median 2D error (in the data set's own pixels) in bands of confidence. Raw network output (no fit).
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.infer import Localiser

BANDS = [(0.0, 0.02), (0.02, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 1.01)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a robloc data set with labels")
    parser.add_argument("--model", default="default")
    parser.add_argument("--every", type=int, default=10, help="take every n-th frame")
    args = parser.parse_args()
    loc = Localiser.load(args.model)
    data = Dataset(args.data)
    confidence, error = [], []
    for i in tqdm(range(0, len(data), args.every), unit="frame"):
        frame = data.frame(i)
        p = loc.predict(data.rgb(frame), data.intrinsics, fit=False)
        confidence.append(p.keypoint_confidence.mean())
        error.append(np.median(np.linalg.norm(p.raw_keypoints_px - frame.keypoints_px, axis=1)))
    c, e = np.array(confidence), np.array(error)
    p5, p50, p95 = np.percentile(c, [5, 50, 95])
    print(
        f"{len(c)} frames of {args.data}: mean keypoint confidence p5 / median / p95 {p5:.3f} / {p50:.3f} / {p95:.3f}"
    )
    if len(c) > 2 and c.std() > 0:
        print(f"correlation with log(median 2D error): {np.corrcoef(c, np.log(e + 1e-6))[0, 1]:+.2f}")
    for lo, hi in BANDS:
        m = (c >= lo) & (c < hi)
        if m.any():
            median = np.median(e[m])
            print(f"confidence {lo:.2f}-{min(hi, 1):.2f}: {m.sum():4d} frames, median 2D error {median:.1f} px")


if __name__ == "__main__":
    main()
