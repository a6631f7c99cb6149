"""The whole answer's time against its accuracy, per inference setting, on validation data sets: what the speed
issue's settings are chosen with (``robloc.infer.settings.InferenceSettings``).

    MUJOCO_GL=egl .venv/bin/python benchmarks/speed_settings.py --data VAL1 VAL2 --frames 120 \
        --variants '{"today": {}, "vote below 0.9": {"type_vote_below": 0.9}}' [--backend onnx] [--json out.json]

Each variant answers every frame as ``robloc predict`` does (the fit included, the type as voted), timed per
image; printed per data set and variant: frames found, type accuracy, fitted joints mean / median (cm), the mask's
IoU with the true mask (median), and the time per image (median, 90th percentile). Variants are settings changes
on the model's default preset. Nothing else should run beside it (two cores: every time would move); choose on
renders of several presets and seeds, real photographs only report.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.infer.api import Localiser
from robloc.metrics import mask_iou


def measure(loc: Localiser, data: Dataset, frames: int) -> dict[str, float]:
    """One variant on one data set: the figures printed (found share, type, joints, IoU, time)."""
    chosen = [f for f in data.frames if f.robot_visible][:frames]
    rows: dict[str, list] = {"found": [], "type": [], "joints": [], "iou": [], "ms": []}
    for image in [data.rgb(f) for f in chosen[:3]]:  # warm: sessions, caches
        loc.predict(image, data.intrinsics)
    for f in tqdm(chosen, desc=str(data.root), unit="frame", leave=False):
        rgb, K = data.rgb(f), data.frame_intrinsics(f)
        t0 = time.perf_counter()
        p = loc.predict(rgb, K)
        rows["ms"].append((time.perf_counter() - t0) * 1000)
        rows["found"].append(p.robot_found)
        if not p.robot_found:
            continue
        rows["type"].append(p.robot_type == f.robot)
        rows["joints"].append(float(np.linalg.norm(p.keypoints_cam[1:] - f.keypoints_cam[1:], axis=-1).mean() * 100))
        rows["iou"].append(mask_iou(p.mask[None], data.mask(f)[None]))
    return {
        "frames": len(chosen),
        "found": float(np.mean(rows["found"])),
        "type": float(np.mean(rows["type"])) if rows["type"] else float("nan"),
        "joints_cm_mean": float(np.mean(rows["joints"])) if rows["joints"] else float("nan"),
        "joints_cm_median": float(np.median(rows["joints"])) if rows["joints"] else float("nan"),
        "iou_median": float(np.median(rows["iou"])) if rows["iou"] else float("nan"),
        "ms_median": float(np.median(rows["ms"])),
        "ms_p90": float(np.percentile(rows["ms"], 90)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="validation data sets of whole frames")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--model", default="default")
    parser.add_argument("--backend", choices=["torch", "onnx"], default="onnx")
    parser.add_argument("--variants", default='{"default": {}}', help="JSON: name -> settings changes")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    variants = json.loads(args.variants)
    loc = Localiser.load(args.model, backend=args.backend)
    base = loc.settings
    results: dict[str, dict[str, dict[str, float]]] = {}
    for path in args.data:
        data = Dataset(path)
        for name, changes in variants.items():
            loc.settings = base.configured(**changes)
            r = measure(loc, data, args.frames)
            results.setdefault(path, {})[name] = r
            print(
                f"{path} | {name}: found {r['found']:.3f}, type {r['type']:.3f}, joints {r['joints_cm_mean']:.1f} / "
                f"{r['joints_cm_median']:.1f} cm, IoU {r['iou_median']:.3f}, {r['ms_median']:.1f} ms median "
                f"({r['ms_p90']:.1f} p90)",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
