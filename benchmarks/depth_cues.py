"""Where the fitted 3D error comes from: the close look's depths split into the image's scale and the robot's shape.

Per frame where a robot is found (as ``robloc predict`` reads it; ``--true-boxes``: from the box around the true
mask), each keypoint's predicted depth over its true depth, as a log ratio. Its median over the keypoints is the
image's depth scale (the whole robot read too near or too far); what is left per keypoint is the shape error
(which way the links point in depth); for a close look whose depths are in robot sizes, in the true type's metres
(and apart, in the metres of the type predict settles on). Then the kinematic fit as predict runs it alone, and
with the true robot type four ways:

- as predict runs it (``Localiser.answer``, the depths at the fit's own weight);
- the depths' scale put right (each keypoint's depth divided by its image's scale, its pixel kept): what an exact
  distance would give with the network's shape, at the fit's weight and at 0.5;
- the true depths with the network's pixels, at weight 0.5: what perfect depth cues would give.

All of it by camera distance. On validation data, never a test set one tunes on.

    .venv/bin/python benchmarks/depth_cues.py --model default --data out/model/val-freecam --out depth.json
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robloc.camera import points_box
from robloc.dataset.format import Dataset
from robloc.evaluate.report import DISTANCE_BINS
from robloc.fit import DEPTH_WEIGHT, Observation, TooFewKeypoints, fit_robot
from robloc.infer import Localiser
from robloc.robots import load_robot

TRUSTED_DEPTH_WEIGHT = 0.5  # the fit's weight for depths whose scale is known to be right


def _errors_cm(fitted: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(joints, base) in cm: the mean over the keypoints after the base, and the base's."""
    e = np.linalg.norm(fitted - truth, axis=-1) * 100
    return float(e[1:].mean()), float(e[0])


def _fit(robot: str, kp_cam: np.ndarray, reading, weight: float) -> np.ndarray | None:
    try:
        obs = Observation.from_network(kp_cam, reading.user, reading.confidence)
        return fit_robot(load_robot(robot), obs, reading.user, depth_weight=weight).keypoints_cam
    except TooFewKeypoints:
        return None


def run(model: str, data_dir: str, frames: int, true_boxes: bool, seed: int = 0) -> dict:
    loc = Localiser.load(model)
    data = Dataset(data_dir)
    robots = [f for f in data.frames if f.robot_visible]
    rng = np.random.default_rng(seed)
    picked = [robots[i] for i in sorted(rng.choice(len(robots), size=min(frames, len(robots)), replace=False))]
    ways = ("own_type", "as_predict", "scale_right", "scale_right_trusted", "true_depths")
    rows = []
    for f in tqdm(picked, unit="frame"):
        box = points_box(np.argwhere(data.mask(f))[:, ::-1]) if true_boxes else None
        r = loc.read(data.rgb(f), data.frame_intrinsics(f), box=box)
        if not r.robot_found:
            continue
        truth = f.keypoints_cam
        seen = r.keypoints_as(loc.robots.index(f.robot))  # in the true type's metres (as robot= would read it)
        log_ratio = np.log(seen[:, 2] / truth[:, 2])
        scale = float(np.median(log_ratio))
        own = loc.answer(r)  # as predict, with the type it settles on
        fitted = {
            "own_type": own.keypoints_cam,
            "as_predict": loc.answer(r, robot=f.robot).keypoints_cam,
            "scale_right": _fit(f.robot, seen / np.exp(scale), r, DEPTH_WEIGHT),
            "scale_right_trusted": _fit(f.robot, seen / np.exp(scale), r, TRUSTED_DEPTH_WEIGHT),
            "true_depths": _fit(f.robot, seen * (truth[:, 2] / seen[:, 2])[:, None], r, TRUSTED_DEPTH_WEIGHT),
        }
        row = {"distance_m": float(np.linalg.norm(truth[0])), "scale": scale,
               "scale_own": float(np.median(np.log(own.raw_keypoints_cam[:, 2] / truth[:, 2]))),
               "shape": float(np.median(np.abs(log_ratio - scale))),
               "type_right": loc.robots[int(np.argmax(r.type_logits))] == f.robot}  # fmt: skip
        for way in ways:
            row[way] = _errors_cm(fitted[way], truth) if fitted[way] is not None else (np.nan, np.nan)
        rows.append(row)
    return summarise(rows, ways, model, data_dir, len(picked), true_boxes)


def _figures(rows: list[dict], ways: tuple[str, ...]) -> dict:
    scale = np.array([r["scale"] for r in rows])
    out = {
        "frames": len(rows),
        "scale_abs_pct_mean": float(np.abs(np.expm1(scale)).mean() * 100),
        "scale_abs_pct_median": float(np.median(np.abs(np.expm1(scale))) * 100),
        "scale_median_pct": float(np.expm1(np.median(scale)) * 100),  # the sign: read too near (<0) or far (>0)
        "shape_pct_median": float(np.median([r["shape"] for r in rows]) * 100),
        "scale_own_abs_pct_median": float(np.median(np.abs(np.expm1([r["scale_own"] for r in rows]))) * 100),
        "scale_own_median_pct": float(np.expm1(np.median([r["scale_own"] for r in rows])) * 100),
    }
    for way in ways:
        j = np.array([r[way][0] for r in rows])
        b = np.array([r[way][1] for r in rows])
        out[way] = {"joints_cm_mean": float(np.nanmean(j)), "joints_cm_median": float(np.nanmedian(j)),
                    "base_cm_mean": float(np.nanmean(b)), "base_cm_median": float(np.nanmedian(b))}  # fmt: skip
    return out


def summarise(rows: list[dict], ways, model: str, data_dir: str, picked: int, true_boxes: bool) -> dict:
    summary = {"model": str(model), "data": str(data_dir), "picked": picked, "true_boxes": true_boxes,
               "all": _figures(rows, ways), "by_camera_distance": []}  # fmt: skip
    for name, right in (("type_right", True), ("type_wrong", False)):
        keep = [r for r in rows if r["type_right"] == right]
        if keep:
            summary[name] = _figures(keep, ways)
    dist = np.array([r["distance_m"] for r in rows])
    for lo, hi in itertools.pairwise(DISTANCE_BINS):
        keep = [r for r, d in zip(rows, dist, strict=True) if lo <= d < hi]
        if len(keep) >= 5:
            summary["by_camera_distance"].append({"from_m": lo, "to_m": hi, **_figures(keep, ways)})
    return summary


def print_table(s: dict) -> None:
    a = s["all"]
    print(f"{s['model']} on {s['data']} ({a['frames']} of {s['picked']} frames found; true boxes: {s['true_boxes']})")
    print(f"  depth scale off by {a['scale_abs_pct_mean']:.1f} / {a['scale_abs_pct_median']:.1f} % (mean / median; "
          f"median signed {a['scale_median_pct']:+.1f} %), shape {a['shape_pct_median']:.1f} % (median)")  # fmt: skip
    print(f"  with the type predict settles on: depth scale off by {a['scale_own_abs_pct_median']:.1f} % (median; "
          f"signed {a['scale_own_median_pct']:+.1f} %)")  # fmt: skip
    print("  fitted joints / base cm (mean / median), own_type as predict alone, the rest with the true type:")
    for way in ("own_type", "as_predict", "scale_right", "scale_right_trusted", "true_depths"):
        w = a[way]
        print(f"    {way:20s} {w['joints_cm_mean']:6.1f} / {w['joints_cm_median']:5.1f}   "
              f"{w['base_cm_mean']:6.1f} / {w['base_cm_median']:5.1f}")  # fmt: skip
    for name in ("type_right", "type_wrong"):
        if name in s:
            t = s[name]
            print(f"  {name} ({t['frames']} frames): depth scale off by {t['scale_abs_pct_median']:.1f} % (median), "
                  f"signed {t['scale_median_pct']:+.1f} %; joints as predict / scale right "
                  f"{t['as_predict']['joints_cm_mean']:.1f} / {t['scale_right']['joints_cm_mean']:.1f} cm")  # fmt: skip
    print("  by camera distance: frames, |scale| % median, shape % median, joints cm mean as predict / scale right")
    for b in s["by_camera_distance"]:
        print(f"    {b['from_m']:.1f}-{b['to_m']:.1f} m: {b['frames']:4d}, {b['scale_abs_pct_median']:5.1f}, "
              f"{b['shape_pct_median']:5.1f}, {b['as_predict']['joints_cm_mean']:5.1f} / "
              f"{b['scale_right']['joints_cm_mean']:5.1f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--data", required=True, help="a labelled data set (validation renders, or real photos)")
    parser.add_argument("--frames", type=int, default=300, help="at most this many frames with a robot, at random")
    parser.add_argument("--true-boxes", action="store_true", help="the close look from the true mask's box")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args()
    summary = run(args.model, args.data, args.frames, args.true_boxes)
    print_table(summary)
    if args.out is not None:
        args.out.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
