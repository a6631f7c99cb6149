"""Where an answer's time goes: each stage of `Localiser.predict`, per image, at several image sizes.

    .venv/bin/python benchmarks/time_budget.py --data out/r39/test [--frames 40] [--backend onnx] [--scales 1 2.5]

Runs the model on the first frames of a data set (each frame resampled by every ``--scale``, its camera with it)
under cProfile and prints, per scale, the mean milliseconds per image of: the finder (its network and the warp
into its camera), the close look's passes, the search inside the finder's box, the type vote's views, the
kinematic fit, and the rest. Nothing else should run beside it (two cores: every figure would move).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time

import cv2

from robloc.dataset.format import Dataset
from robloc.infer import Localiser

# stage -> the functions whose cumulative time it is (file suffix, function name); measured apart, so a stage
# named later is not inside one named earlier
STAGES = {
    "finder (warp + network)": [("infer/api.py", "preprocess"), ("infer/api.py", "forward")],
    "search inside the finder's box": [("infer/api.py", "_search")],
    "type vote's views": [("infer/stages.py", "types_at_boxes")],
    "kinematic fit": [("infer/api.py", "answer")],
}


def _cumulative(stats: pstats.Stats, suffix: str, name: str) -> float:
    return sum(v[3] for (path, _, func), v in stats.stats.items() if path.endswith(suffix) and func == name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a data set of whole frames (robloc generate)")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--model", default="default")
    parser.add_argument("--backend", choices=["torch", "onnx"], default="onnx")
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 2.5])
    args = parser.parse_args()
    loc = Localiser.load(args.model, backend=args.backend)
    data = Dataset(args.data)
    frames = [f for f in data.frames if f.robot_visible][: args.frames]
    print(f"{args.model} ({args.backend}), {len(frames)} frames of {args.data}, {os.cpu_count()} cores")
    for scale in args.scales:
        w, h = round(data.intrinsics.width * scale), round(data.intrinsics.height * scale)
        K = data.intrinsics.scaled(w, h)
        images = [cv2.resize(data.rgb(f), (w, h), interpolation=cv2.INTER_LINEAR) for f in frames]
        for image in images[:3]:  # warm: sessions, caches
            loc.predict(image, K)
        t0 = time.perf_counter()
        for image in images:
            loc.predict(image, K)
        wall = (time.perf_counter() - t0) / len(images) * 1000
        profile = cProfile.Profile()
        profile.enable()
        for image in images:
            loc.predict(image, K)
        profile.disable()
        stats = pstats.Stats(profile)
        total = _cumulative(stats, "infer/api.py", "predict")
        per = {stage: sum(_cumulative(stats, *f) for f in funcs) for stage, funcs in STAGES.items()}
        look = _cumulative(stats, "infer/api.py", "_read") - per["finder (warp + network)"]
        look -= per["search inside the finder's box"] + per["type vote's views"]
        rows = {"finder (warp + network)": per["finder (warp + network)"], "close look's passes (and the rest of "
                "reading)": look, **{k: per[k] for k in list(STAGES)[1:]}}  # fmt: skip
        rows["the rest (reading the image, the answer's JSON fields)"] = total - sum(rows.values())
        print(f"\n{w}x{h}: {wall:.1f} ms per image without the profiler (with it: {1000 * total / len(images):.1f})")
        for stage, seconds in rows.items():
            print(f"  {stage:55s} {1000 * seconds / len(images):6.1f} ms  {100 * seconds / total:4.0f} %")


if __name__ == "__main__":
    main()
