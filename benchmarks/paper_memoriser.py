"""What a memoriser gets on the paper's protocol: how near each test pose is to a training pose, and what looking
up the training frame with the nearest robot silhouette would score.

With one fixed camera per recording, a random 80/20 split of a recording leaves each test frame's neighbours in
training; how near they are depends on how the robot moved (``robloc generate --preset paper --motion``). Two
bounds on the random split's joint error, per test frame, using the data's own labels (no network):

- the nearest pose: the training frame of the same recording whose joints are nearest in 3D (mean over the
  joints after the base): what a perfect lookup could score;
- the nearest silhouette: the training frame of the same recording whose robot mask (downsampled, blurred) is
  nearest, its joints taken as the answer: what a network that memorises the masks it was trained on scores.

Both also per keypoint (the random split's), to set beside a network's per-keypoint errors.
With ``--model``, the network's joint error on the random split's test frames split by whether they have a twin
in training (a training frame of the same recording with every keypoint within ``TWIN_CM``): how much of the
network's number is recall of frames it saw.
For held-out recordings the nearest pose of the same robot in any training recording is measured in the base
frame (the camera never seen).

    .venv/bin/python benchmarks/paper_memoriser.py --data out/paper-stepped/data --out memoriser.json
    .venv/bin/python benchmarks/paper_memoriser.py --data out/paper-near/data --model paper --out memoriser.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from robloc.dataset.format import Dataset
from robloc.fileio import write_json

MASK_SIZE = (128, 106)  # the silhouettes are compared at this size ...
MASK_BLUR_PX = 1.5  # ... blurred, so that a mask one pixel off is near
TWIN_CM = 0.1  # a training frame with every keypoint this near is a test frame's twin


def _joints_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean distance (cm) over the joints after the base, for every pair of (N, J, 3) and (M, J, 3): (N, M)."""
    return np.linalg.norm(a[:, None] - b[None], axis=-1).mean(-1) * 100


def _silhouette(data: Dataset, frame) -> np.ndarray:
    m = cv2.resize(data.mask(frame).astype(np.float32), MASK_SIZE, interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(m, (0, 0), MASK_BLUR_PX).ravel()


def _summary(errors: list[np.ndarray]) -> dict[str, float]:
    e = np.concatenate(errors)
    return {"frames": len(e), "mean_cm": float(e.mean()), "median_cm": float(np.median(e)),
            "p90_cm": float(np.percentile(e, 90))}  # fmt: skip


def run(data_dir: str) -> tuple[dict, dict[int, bool]]:
    """The figures, and for each random-split test frame (by id) whether it has a twin in training."""
    data = Dataset(data_dir)
    out = {"data": str(data_dir), "motion": data.meta.get("config", {}).get("motion") or "sines"}
    twins: dict[int, bool] = {}
    frames = {f.id: f for f in data.frames}
    for split in ("random", "recording"):
        train = [frames[f.id] for f in data.split(split, "train")]
        test = [frames[f.id] for f in data.split(split, "test")]
        pose, silhouette = [], []
        per_kp = {"nearest_pose": [], "nearest_silhouette": []}  # (test frames, keypoints) cm, same-camera only
        for rec in sorted({f.recording for f in test}):
            tr = [f for f in train if f.recording == rec]
            te = [f for f in test if f.recording == rec]
            if tr:  # the same camera: compare in its frame
                a = np.stack([f.keypoints_cam[1:] for f in tr])
                b = np.stack([f.keypoints_cam[1:] for f in te])
                each = np.linalg.norm(b[:, None] - a[None], axis=-1) * 100  # (te, tr, keypoints), cm
                d = each.mean(-1)  # _joints_cm(b, a), from the distances kept per keypoint
                pose.append(d.min(1))
                if split == "random":
                    twins.update(zip((f.id for f in te), (each.max(-1).min(1) < TWIN_CM).tolist(), strict=True))
                per_kp["nearest_pose"].append(each[np.arange(len(te)), d.argmin(1)])
                sa = np.stack([_silhouette(data, f) for f in tr])
                sb = np.stack([_silhouette(data, f) for f in te])
                dist = (sb**2).sum(1)[:, None] - 2 * sb @ sa.T + (sa**2).sum(1)[None]
                silhouette.append(d[np.arange(len(te)), dist.argmin(1)])
                per_kp["nearest_silhouette"].append(each[np.arange(len(te)), dist.argmin(1)])
            else:  # a recording never seen: the nearest pose of the same robot, in the base frame
                robot = te[0].robot
                same = [f for f in train if f.robot == robot]
                a = np.stack([_in_base(f) for f in same])
                b = np.stack([_in_base(f) for f in te])
                pose.append(_joints_cm(b, a).min(1))
        out[split] = {"nearest_pose": _summary(pose)}
        if silhouette:
            out[split]["nearest_silhouette"] = _summary(silhouette)
            names = data.keypoint_names[1:]
            out[split]["per_keypoint_mean_cm"] = {
                way: dict(zip(names, np.concatenate(e).mean(0).round(2).tolist(), strict=True))
                for way, e in per_kp.items()
            }
    out["twins"] = {"twin_cm": TWIN_CM, "test_frames": len(twins), "with_twin": sum(twins.values())}
    return out, twins


def score_twins(model: str, data_dir: str, twins: dict) -> dict:
    """The model's joint error (mean over the keypoints after the base, cm) on the random split's test frames
    with a twin in training and on those without, as ``robloc evaluate`` scores them (raw, not fitted)."""
    from robloc.evaluate.predict import run_localiser
    from robloc.infer.api import Localiser
    from robloc.metrics import joint_errors

    ev, _ = run_localiser(Localiser.load(model), Dataset(data_dir), "random", "test", fit=False)
    err = joint_errors(ev.pred.joints, ev.gt.joints).mean(-1) * 100
    has = np.array([twins[i] for i in ev.ids.tolist()])
    return {
        "model": model,
        "all": _summary([err]),
        "with_twin": _summary([err[has]]) if has.any() else None,
        "without_twin": _summary([err[~has]]) if (~has).any() else None,
    }


def _in_base(frame) -> np.ndarray:
    T = np.asarray(frame.T_cam_base)
    return (np.asarray(frame.keypoints_cam[1:]) - T[:3, 3]) @ T[:3, :3]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a `paper` preset data set")
    parser.add_argument("--model", help="also score this model (a run/model folder or a shipped name) on the "
                        "random split's test frames with and without a twin in training")  # fmt: skip
    parser.add_argument("--out", help="write the figures here (JSON)")
    args = parser.parse_args()
    result, twins = run(args.data)
    print(f"{args.data}, random: {sum(twins.values())} of {len(twins)} test frames have a twin in training "
          f"(every keypoint within {TWIN_CM * 10:.0f} mm)")  # fmt: skip
    if args.model:
        result["model"] = score_twins(args.model, args.data, twins)
        for part in ("all", "with_twin", "without_twin"):
            s = result["model"][part]
            if s:
                print(f"{args.model} on {part.replace('_', ' ')}: joints {s['mean_cm']:.2f} / {s['median_cm']:.2f}"
                      f" cm mean / median, p90 {s['p90_cm']:.2f} ({s['frames']} frames)")  # fmt: skip
    for split in ("random", "recording"):
        for way, s in result[split].items():
            if way == "per_keypoint_mean_cm":
                for w, kp in s.items():
                    print(f"{args.data}, {split}: {w}, per keypoint (cm, mean): "
                          + ", ".join(f"{k} {v:.2f}" for k, v in kp.items()))  # fmt: skip
                continue
            print(f"{args.data} ({result['motion']}), {split}: {way}: joints {s['mean_cm']:.2f} / {s['median_cm']:.2f}"
                  f" cm mean / median, p90 {s['p90_cm']:.2f} ({s['frames']} test frames)")  # fmt: skip
    if args.out:
        write_json(Path(args.out), result)


if __name__ == "__main__":
    main()
