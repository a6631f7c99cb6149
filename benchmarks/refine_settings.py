"""Render and compare's settings, side by side on validation data sets: what `robloc.refine` chooses with.

Each data set's frames are read once by the model (``Localiser.read``), then answered with the true robot type
by the plain fit and by the refinement under each setting, and with the true joint angles (the camera pose
alone). Printed per data set and setting: fitted joints mean / median and base (cm), the camera from given
angles (median deg / cm), the answer's silhouette IoU with the true mask (median), the quality score's rank
correlation with the joints' error, and the median time of one answer (read apart).

    python benchmarks/refine_settings.py --data out/model/val-freecam out/model/val-lab --frames 100 \
        --variants '{"chosen": {}, "contour": {"local_step": "contour"}}'

Settings are ``RefineSettings`` fields; the first row, "fit", is the keypoint fit alone. Choose on renders
(several presets and seeds); real photographs only report.

``--true-mask`` puts the TRUE mask (the renderer's, sampled into the same crop camera at the evidence's size) in
place of the close look's mask probabilities, the keypoints and edges kept: what the solver reaches with perfect
mask evidence, so the gap between the two runs says how much of the error is the mask and how much the solver.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.fit import TooFewKeypoints, fit_robot
from robloc.infer.api import Localiser
from robloc.metrics import mask_iou, rank_correlation, rotation_errors_deg
from robloc.refine import Evidence, RefineSettings, refine
from robloc.render.silhouette import silhouette_renderer
from robloc.robots import load_robot
from robloc.warp import warp_image


def measure(
    loc: Localiser, data: Dataset, frames: int, variants: dict[str, dict], true_mask: bool = False
) -> dict[str, dict[str, float]]:
    settings = {name: RefineSettings(**v) for name, v in variants.items()}
    rows: dict[str, dict[str, list]] = {
        k: {m: [] for m in ["j", "b", "cr", "ct", "iou", "q", "t"]} for k in ["fit", *settings]
    }
    chosen = [f for f in data.frames if f.robot_visible][:frames]
    for f in tqdm(chosen, desc=str(data.root), unit="frame"):
        rgb = data.rgb(f)
        r = loc.read(rgb, data.frame_intrinsics(f))
        if not r.robot_found:
            continue
        truth = data.mask(f)
        robot = load_robot(f.robot)
        kind = loc.robots.index(f.robot)
        for name, row in rows.items():
            t0 = time.perf_counter()
            try:
                if name == "fit":
                    obs = loc.observation(r, kind)
                    fit = fit_robot(robot, obs, r.user)
                    quality = -fit.residual_px  # the fit's own say: a small residual
                    t = time.perf_counter() - t0
                    camera = fit_robot(robot, obs, r.user, q=f.q)
                else:
                    s = settings[name]
                    obs = loc.observation(r, kind, with_mask=True)
                    ev = Evidence.from_crop(r.look.crop, r.look.crop_logits, rgb, r.user, s)
                    if true_mask:  # the renderer's mask in the evidence's own camera (0 outside the image)
                        drawn = warp_image(truth.astype(np.uint8), r.user, ev.camera, nearest=True)
                        ev = Evidence(ev.camera, drawn.astype(np.float32), ev.edges)
                    out = refine(robot, obs, r.user, ev, settings=s)
                    t = time.perf_counter() - t0
                    fit, quality = out.fit, out.quality
                    camera = refine(robot, obs, r.user, ev, q=f.q, settings=s).fit
            except TooFewKeypoints:
                continue
            e = np.linalg.norm(fit.keypoints_cam - f.keypoints_cam, axis=-1)
            sil = silhouette_renderer(f.robot).render(fit.q, fit.T_cam_base, r.user)
            row["j"].append(e[1:].mean() * 100)
            row["b"].append(e[0] * 100)
            row["cr"].append(rotation_errors_deg(camera.T_cam_base[:3, :3], f.T_cam_base[:3, :3]))
            row["ct"].append(np.linalg.norm(camera.T_cam_base[:3, 3] - f.T_cam_base[:3, 3]) * 100)
            row["iou"].append(mask_iou(sil[None], truth[None]))
            row["q"].append(quality)
            row["t"].append(t * 1000)
    return {
        name: {
            "frames": len(v["j"]),
            "joints_cm_mean": float(np.mean(v["j"])),
            "joints_cm_median": float(np.median(v["j"])),
            "base_cm_mean": float(np.mean(v["b"])),
            "camera_deg_median": float(np.median(v["cr"])),
            "camera_cm_median": float(np.median(v["ct"])),
            "silhouette_iou_median": float(np.median(v["iou"])),
            "quality_rank_correlation": rank_correlation(np.array(v["q"]), np.array(v["j"])),
            "ms_median": float(np.median(v["t"])),
        }
        for name, v in rows.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--variants", default='{"chosen": {}}', help="JSON: name -> RefineSettings fields")
    ap.add_argument("--backend", default="onnx", choices=["torch", "onnx"])
    ap.add_argument("--true-mask", action="store_true", help="the true mask as the evidence (the solver's floor)")
    args = ap.parse_args()
    loc = Localiser.load(args.model, backend=args.backend)
    variants = json.loads(args.variants)
    for d in args.data:
        for name, m in measure(loc, Dataset(d), args.frames, variants, args.true_mask).items():
            print(f"{d} {name:12s} n={m['frames']} joints {m['joints_cm_mean']:.1f} / {m['joints_cm_median']:.1f} cm, "
                  f"base {m['base_cm_mean']:.1f}, camera from given angles {m['camera_deg_median']:.1f} deg / "
                  f"{m['camera_cm_median']:.1f} cm, silhouette IoU {m['silhouette_iou_median']:.3f}, quality rank "
                  f"correlation {m['quality_rank_correlation']:.2f}, {m['ms_median']:.0f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
