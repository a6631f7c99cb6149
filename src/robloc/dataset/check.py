"""Checking a data set: every frame whole, labels that agree with the masks and the robot model, splits that
partition the frames; and a summary a person can read (robots, recordings, mask sizes, visibility)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
from tqdm import tqdm

from robloc.camera import Intrinsics, transform_points
from robloc.dataset.format import SPLITS, read_labels, read_meta
from robloc.errors import InputError
from robloc.robots import load_robot

# Tolerances: a keypoint that is in view and not occluded lies on the robot's mask, give or take a few pixels
# (a flange keypoint sits on the flange's rim); stored numbers are rounded to 1e-6 m and 1e-3 px.
MASK_MARGIN_PX = 3
KEYPOINT_TOL_M = 1e-5
PIXEL_TOL = 0.01


@dataclass
class CheckReport:
    problems: list[str] = field(default_factory=list)
    summary: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _load(path: Path, mode: str) -> np.ndarray:
    with Image.open(path) as im:
        im.load()  # decodes it all: a truncated file fails here
        return np.asarray(im.convert(mode))


def check_dataset(root: str | Path, progress: bool = True) -> CheckReport:
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"data set folder {root} does not exist")
    meta = read_meta(root)
    report = CheckReport()
    problems = report.problems
    if not meta.get("complete"):
        problems.append("meta.json says the data set is not complete: run its generate command again")
    records = read_labels(root)
    default_intrinsics = Intrinsics.from_dict(meta["intrinsics"])
    size = tuple(meta.get("image_size") or default_intrinsics.size)
    ids = [int(r["id"]) for r in records]
    if len(set(ids)) != len(ids):
        problems.append("frame ids repeat in labels.jsonl")
    expected = meta["frames"] if meta.get("shard") is None else None
    if expected is not None and len(ids) != expected:
        problems.append(f"labels.jsonl has {len(ids)} frames, meta.json says {expected}")
    kernel = np.ones((2 * MASK_MARGIN_PX + 1,) * 2, np.uint8)
    fractions, in_view, occluded, visible_total = [], [], [], 0
    for r in tqdm(records, desc="checking", unit="frame", disable=not progress):
        fid = r["id"]
        # a close-look crop has its own camera; whole frames have the data set's
        intrinsics = Intrinsics.from_dict(r["intrinsics"]) if "intrinsics" in r else default_intrinsics
        try:
            rgb = _load(root / r["rgb"], "RGB")
            if (rgb.shape[1], rgb.shape[0]) != size:
                problems.append(f"frame {fid}: {r['rgb']} is {rgb.shape[1]}x{rgb.shape[0]}, not {size[0]}x{size[1]}")
        except (OSError, ValueError) as e:
            problems.append(f"frame {fid}: {r['rgb']} is missing or unreadable ({e})")
        try:
            mask = _load(root / r["mask"], "L") > 127
        except (OSError, ValueError) as e:
            problems.append(f"frame {fid}: {r['mask']} is missing or unreadable ({e})")
            continue
        if (mask.shape[1], mask.shape[0]) != size:
            problems.append(f"frame {fid}: mask is {mask.shape[1]}x{mask.shape[0]}, not {size[0]}x{size[1]}")
            continue
        problems.extend(f"frame {fid}: {p}" for p in _label_problems(r, mask, intrinsics, kernel))
        if not r.get("robot_visible", True):
            continue  # the robot's statistics are those of the frames that show it
        fractions.append(float(mask.mean()))
        inside = np.asarray(r["in_image"], bool)
        occ = np.asarray(r["occluded"], bool)
        in_view.append(inside.mean())
        occluded.append(occ[inside].sum())
        visible_total += inside.sum()
    problems.extend(_split_problems(root, set(ids)))
    report.summary = _summary(meta, records, fractions, in_view, occluded, visible_total)
    return report


def _label_problems(r: dict, mask: np.ndarray, intrinsics: Intrinsics, kernel: np.ndarray) -> list[str]:
    out = []
    if abs(float(r["mask_fraction"]) - float(mask.mean())) > 1e-4:
        out.append(f"mask_fraction {r['mask_fraction']:.4f} disagrees with its mask ({mask.mean():.4f})")
    if not r.get("robot_visible", True) and (mask.any() or not all(r["occluded"])):
        out.append("drawn without the robot, but its mask or occlusion flags show some of it")
    robot = load_robot(r["robot"])
    kp_cam = np.asarray(r["keypoints_cam"], dtype=np.float64)
    expected = transform_points(np.asarray(r["T_cam_base"]), robot.keypoints(np.asarray(r["q"])))
    if np.abs(kp_cam - expected).max() > KEYPOINT_TOL_M:
        out.append("keypoints_cam disagree with q and T_cam_base under the robot's kinematics")
    px = np.array([[np.nan if v is None else v for v in row] for row in r["keypoints_px"]], dtype=np.float64)
    proj = intrinsics.project(kp_cam)
    both = np.isfinite(px) & np.isfinite(proj)
    if np.any(np.abs(px[both] - proj[both]) > PIXEL_TOL) or np.any(np.isfinite(px) != np.isfinite(proj)):
        out.append("keypoints_px are not the projection of keypoints_cam")
    inside = np.asarray(r["in_image"], bool)
    if np.any(inside != intrinsics.in_image(proj)):
        out.append("in_image flags disagree with the keypoints' pixels")
    grown = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
    h, w = mask.shape
    for k in np.flatnonzero(inside & ~np.asarray(r["occluded"], bool)):
        u = min(max(round(proj[k, 0]), 0), w - 1)
        v = min(max(round(proj[k, 1]), 0), h - 1)
        if not grown[v, u]:
            out.append(f"keypoint {k} is visible at ({u}, {v}) but off the robot's mask")
            break
    return out


def _split_problems(root: Path, ids: set[int]) -> list[str]:
    import json

    path = root / SPLITS
    if not path.exists():
        return []
    try:
        splits = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        return [f"splits.json is unreadable ({e})"]
    out = []
    for name, parts in splits.items():
        seen: set[int] = set()
        for part, members in parts.items():
            members = set(members)
            if members & seen:
                out.append(f"split {name!r}: part {part!r} shares frames with another part")
            seen |= members
        if seen != ids:
            missing, extra = len(ids - seen), len(seen - ids)
            out.append(f"split {name!r} does not cover the frames exactly ({missing} missing, {extra} unknown)")
    return out


def _summary(meta, records, fractions, in_view, occluded, visible_total) -> list[str]:
    lines = [
        f"{meta['preset']} data set, seed {meta['seed']}, {len(records)} frames at "
        f"{meta['image_size'][0]}x{meta['image_size'][1]}, robots {', '.join(meta['robots'])}",
    ]
    if meta.get("backgrounds"):
        bg = meta["backgrounds"]
        lines.append(f"background photos: {bg['photos']} (sha256 {bg['sha256'][:12]})")
    by = Counter((r.get("recording", ""), r["robot"]) for r in records)
    lines.append("frames per recording: " + ", ".join(f"{rec} ({robot}) {n}" for (rec, robot), n in sorted(by.items())))
    robots = Counter(r["robot"] for r in records)
    lines.append("frames per robot: " + ", ".join(f"{k} {v}" for k, v in sorted(robots.items())))
    empty = sum(not r.get("robot_visible", True) for r in records)
    if empty:
        lines.append(f"frames drawn without the robot: {empty} ({100 * empty / len(records):.0f} %)")
    if fractions:
        f = np.asarray(fractions) * 100
        lines.append(
            f"mask fraction (% of the image): median {np.median(f):.1f}, 5-95 % {np.percentile(f, 5):.1f}-"
            f"{np.percentile(f, 95):.1f} (the paper's robots took 6-17 %)"
        )
        edges = [0, 1, 2, 4, 6, 10, 17, 25, 100]
        counts, _ = np.histogram(f, bins=edges)
        top = max(1, counts.max())
        for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True):
            lines.append(f"  {lo:>3}-{hi:<3} % | {'#' * round(30 * c / top):<30} {c}")
        lines.append(f"keypoints in the image: {100 * np.mean(in_view):.1f} %")
        lines.append(f"in-image keypoints occluded: {100 * np.sum(occluded) / max(1, visible_total):.1f} %")
    return lines
