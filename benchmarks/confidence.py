"""How far a model's keypoint confidence can be trusted as a quality flag: its spread on a data set and how it
tracks the 2D keypoint error there.

    .venv/bin/python benchmarks/confidence.py --data out/model/test [--model default] [--every 10]
    .venv/bin/python benchmarks/confidence.py --data out/model/realdev --every 1

Prints the mean confidence's percentiles over the frames, its correlation with the log of the median 2D error,
and the median 2D error (in the data set's own pixels) in bands of confidence. Raw network output (no fit).
For a two-stage model, whose close look's confidence is trained to say whether a keypoint is within
``CONFIDENT_SHARE`` of the crop's side of the truth, also per keypoint: in bands of confidence, the share of
keypoints that are (a calibrated confidence has the share inside its band). Frames without a robot found are
left out and counted.
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.infer import Localiser
from robloc.model.cropnet import CONFIDENT_SHARE

BANDS = [(0.0, 0.02), (0.02, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 1.01)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a robloc data set with labels")
    parser.add_argument("--model", default="default")
    parser.add_argument("--every", type=int, default=10, help="take every n-th frame")
    args = parser.parse_args()
    loc = Localiser.load(args.model)
    data = Dataset(args.data)
    confidence, error, per_keypoint, missed = [], [], [], 0
    for i in tqdm(range(0, len(data), args.every), unit="frame"):
        frame = data.frames[i]
        p = loc.predict(data.rgb(frame), data.frame_intrinsics(frame), fit=False)
        if not p.robot_found:
            missed += 1
            continue
        d = np.linalg.norm(p.raw_keypoints_px - frame.keypoints_px, axis=1)
        confidence.append(p.keypoint_confidence.mean())
        error.append(np.median(d))
        if p.box is not None:
            right = d < CONFIDENT_SHARE * (p.box[2] - p.box[0])
            per_keypoint += list(zip(p.keypoint_confidence[frame.in_image], right[frame.in_image], strict=True))
    if missed:
        print(f"{missed} frames without a robot found, left out")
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
    if per_keypoint:
        kc, kr = np.array([k[0] for k in per_keypoint]), np.array([k[1] for k in per_keypoint])
        print(f"per keypoint ({len(kc)} in the image): share within {100 * CONFIDENT_SHARE:.0f} % of the crop's side")
        for lo, hi in ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.01)):
            m = (kc >= lo) & (kc < hi)
            if m.any():
                print(
                    f"  confidence {lo:.1f}-{min(hi, 1):.1f}: {m.sum():5d} keypoints, {100 * kr[m].mean():.0f} % right"
                )


if __name__ == "__main__":
    main()
