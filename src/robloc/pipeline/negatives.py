"""Hard negatives for the close look: what a finder boxes in frames drawn without the robot, cut the way the close
look sees it.

The "no robot" gate reads the first close look on the finder's box (``robloc.infer.stages.Gate``), and what it
cannot refuse are boxes the close look itself reads as robot: a pedestal, a cylinder, an arm-like object in a
photo (docs/geometry.md). Crops rendered where a robot would stand (``robloc generate --crop --no-robot``) teach an
empty mask there, not on those. This writes a crop data set of exactly those boxes: a two-stage model's finder run
on robot-free frames, each box it finds cut through the crop camera its close look would use (``crop_camera``,
then ``warp_image``, as ``Localiser.read`` does), with an empty mask and the frame's labels (where the robot would
be) moved into the crop's camera, marked ``robot_visible`` False. Training takes it beside the other crop sets.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset, DatasetWriter, make_meta, meta_hash
from robloc.errors import InputError
from robloc.infer.api import Localiser
from robloc.infer.stages import crop_camera
from robloc.warp import warp_image
from robloc.weights import model_folder, stage_folders

JPEG_QUALITY = 95


def finder_negatives(
    model: str | Path, sources: list[str | Path], out: str | Path, overwrite: bool = False, progress: bool = True
) -> Path:
    """Write the crop data set of the boxes ``model``'s finder finds in the robot-free frames of ``sources`` (data
    sets made with ``--no-robot 1``) to ``out``; returns its folder. Deterministic: the same model and frames give
    the same bytes."""
    loc = Localiser.load(model)
    if not loc.two_stage:
        raise InputError(f"{model} is one network: hard negatives need a two-stage model (a finder and a close look)")
    datas = [Dataset(s) for s in sources]
    for d in datas:
        if d.is_crops:
            raise InputError(f"{d.root} holds crops: hard negatives are cut from whole frames")
        if any(f.robot_visible for f in d.frames):
            raise InputError(f"{d.root} has frames with the robot: make robot-free frames with --no-robot 1")
        if list(d.meta["robots"]) != loc.robots or list(d.keypoint_names) != loc.keypoint_names:
            raise InputError(f"{d.root} is for other robots or keypoints than {model}")
    size = loc.close.config.input_size[0]
    boxes = []  # (data set, frame, crop camera, square box) of every box the finder found
    for d in datas:
        for f in tqdm(d.frames, desc=f"finder on {d.root.name}", unit="frame", disable=not progress):
            user = d.frame_intrinsics(f)
            found, _ = loc.find(d.rgb(f), user)
            if found.robot_found:
                crop, square = crop_camera(found.box, user, size, loc.settings.box_scale,
                                           loc.settings.min_crop_side_px)  # fmt: skip
                boxes.append((d, f, crop, square))
    if not boxes:
        raise InputError("the finder found nothing in these frames: there are no hard negatives to write")
    first = datas[0]
    config = {
        **first.meta["config"],
        "crop": {"size": size, "from": "finder boxes on frames drawn without the robot"},
        "negatives": {
            "finder": _weights_id(model),
            "sources": [
                {"preset": d.meta["preset"], "seed": d.meta["seed"], "frames": len(d), "meta_hash": meta_hash(d.meta)}
                for d in datas
            ],
        },
    }
    meta = make_meta(preset=first.meta["preset"], seed=first.meta["seed"], robots=loc.robots,
                     keypoint_names=loc.keypoint_names, intrinsics=first.intrinsics, frames=len(boxes),
                     image_size=(size, size), recordings=[{"name": "negatives", "robot": r, "frames":
                     sum(f.robot == r for _, f, _, _ in boxes)} for r in loc.robots], config=config,
                     backgrounds=first.meta.get("backgrounds"))  # fmt: skip
    writer = DatasetWriter(out, meta, overwrite=overwrite)
    if writer.already_complete:  # the same command ran to the end before
        return writer.root
    empty = np.zeros((size, size), bool)
    for i, (d, f, crop, square) in enumerate(tqdm(boxes, desc="writing crops", unit="crop", disable=not progress)):
        if writer.is_done(i):
            continue
        rgb = warp_image(d.rgb(f), d.frame_intrinsics(f), crop)
        cam = f.keypoints_cam  # the crop camera's frame is the frame's camera's
        px = crop.project(cam)
        record = {
            "recording": "negatives", "robot": f.robot, "q": f.q.tolist(), "T_cam_base": f.T_cam_base.tolist(),
            "keypoints_cam": np.round(cam, 6).tolist(), "keypoints_px": np.round(px, 3).tolist(),
            "in_image": crop.in_image(px).tolist(), "occluded": [True] * len(px), "mask_fraction": 0.0,
            "intrinsics": crop.to_dict(), "box": np.round(square, 3).tolist(), "robot_visible": False,
            "source": {"data": d.meta["preset"], "seed": d.meta["seed"], "frame": f.id},
        }  # fmt: skip
        writer.write_frame(i, rgb, empty, record, JPEG_QUALITY)
    ids = list(range(len(boxes)))
    writer.finalize(ids, {"frame": {"train": ids, "val": [], "test": []}})
    return writer.root


def _weights_id(model: str | Path) -> dict[str, str]:
    """Which finder drew the boxes: its weights' SHA-256 (no path: saved files hold none)."""
    stages = stage_folders(model_folder(model))
    weights = stages[0] / "model.safetensors"
    return {"weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest()}
