"""The report's pictures: the paper's Fig. 6 (box plots, loss curves) and Fig. 7 (overlays), and the worst frames."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from robloc.camera import Intrinsics
from robloc.evaluate.predict import Evaluated
from robloc.fileio import atomic_path, write_image
from robloc.metrics import base_errors, joint_errors
from robloc.visualize import draw_overlay


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def objectives_boxplot(ev: Evaluated, path: Path) -> None:
    """Fig. 6a: per-image errors of each objective."""
    joints = joint_errors(ev.pred.joints, ev.gt.joints).mean(1) * 100
    base = base_errors(ev.pred.base, ev.gt.base) * 100
    mask_err = 100 * (ev.pred.mask != ev.gt.mask).reshape(len(ev.ids), -1).mean(1)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.boxplot([mask_err, joints, base], showfliers=True)
    ax.set_xticks([1, 2, 3], ["mask error (% pixels)", "joints (cm)", "base (cm)"])
    ax.set_title("Errors per objective (cf. the paper's Fig. 6a)")
    ax.grid(axis="y", alpha=0.3)
    _save(fig, path)


def joints_boxplot(ev: Evaluated, keypoint_names: list[str], path: Path) -> None:
    """Fig. 6b: 3D error per keypoint."""
    pred = np.concatenate([ev.pred.base[:, None], ev.pred.joints], 1)
    gt = np.concatenate([ev.gt.base[:, None], ev.gt.joints], 1)
    errors = joint_errors(pred, gt) * 100
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.boxplot([errors[:, k] for k in range(errors.shape[1])])
    ax.set_xticks(range(1, len(keypoint_names) + 1), keypoint_names, rotation=30)
    ax.set_ylabel("3D error (cm)")
    ax.set_title("Error per keypoint (cf. the paper's Fig. 6b)")
    ax.grid(axis="y", alpha=0.3)
    _save(fig, path)


def loss_curves(train: list[dict], val: list[dict], path: Path) -> None:
    """Fig. 6c: the training loss and the validation errors over the iterations."""
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = [int(r["step"]) for r in train]
    ax.plot(steps, [float(r["total"]) for r in train], label="training loss (Eq. 8)", lw=1)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    if val:
        ax2 = ax.twinx()
        vs = [int(r["step"]) for r in val]
        ax2.plot(vs, [float(r["joint_error_cm"]) for r in val], "o-", color="tab:red", label="validation joints (cm)")
        ax2.plot(vs, [float(r["base_error_cm"]) for r in val], "s-", color="tab:purple", label="validation base (cm)")
        ax2.set_ylabel("validation error (cm)")
        ax2.legend(loc="upper right")
    ax.legend(loc="upper left")
    ax.set_title("Training (cf. the paper's Fig. 6c)")
    _save(fig, path)


def overlay_grid(ev: Evaluated, indices: list[int], intrinsics: Intrinsics, path: Path, cols: int = 4) -> None:
    """Fig. 7: ground truth as green crosses, predicted joints as red circles, predicted base magenta,
    predicted mask tinted; at the network's input size."""
    tiles = []
    for i in indices:
        image = np.asarray(ev.images.images[i])
        gt_px = intrinsics.project(np.concatenate([ev.gt.base[i][None], ev.gt.joints[i]]))
        pred_px = intrinsics.project(ev.pred.joints[i])
        base_px = intrinsics.project(ev.pred.base[i])
        tiles.append(draw_overlay(image, ev.pred.mask[i], gt_px, predicted_px=pred_px, base_px=base_px, tint=0.3))
    if not tiles:
        return
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.zeros((rows * h, min(cols, len(tiles)) * w, 3), np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = tile
    write_image(path, sheet)
