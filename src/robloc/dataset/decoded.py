"""Training and evaluation data that keeps the cores working rather than decoding.

Each split part is decoded once, at the network size, into uint8 arrays in memory-mapped ``.npy`` files (20,000
frames at 256x212 are about 3.3 GB of images and 1.1 GB of masks), kept in a cache folder keyed by the data
set's hash, so the next run starts at once. A batch is then a fancy index into those arrays (training's
augmentation, a few vectorised tensor operations on the batch, is ``robloc.train.data``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from robloc.camera import Intrinsics
from robloc.dataset.format import Dataset, meta_hash
from robloc.dataset.torch_dataset import RobotImageDataset
from robloc.fileio import cache_root


class DecodedSplit:
    """One split part of a data set at the network size: ``images`` (N, H, W, 3) uint8, ``masks`` (N, H, W)
    uint8, ``keypoints`` (N, K, 3) float32, ``types`` (N,) int64, ``ids`` (N,) int64, ``robot`` (N,) float32
    (1: the robot is in the image, 0: drawn without it)."""

    def __init__(
        self,
        data: Dataset,
        split: str | None,
        part: str,
        size: tuple[int, int],
        robots: list[str],
        frame_ids: list[int] | None = None,
        cache_dir: Path | None = None,
        progress: bool = True,
        camera: Intrinsics | None = None,
    ):
        source = RobotImageDataset(data, split, part, size=size, robots=robots, camera=camera)
        if frame_ids is not None:
            wanted = set(frame_ids)
            source.frames = [f for f in source.frames if f.id in wanted]
        ids = [f.id for f in source.frames]
        warped = source.camera.to_dict() if source.camera is not None else None
        key_text = [meta_hash(data.meta), str(data.root.resolve()), ids, list(size), robots, "cameras"]
        key_text = json.dumps(key_text + ([warped] if warped else []))  # as before for the network's own camera
        key = f"{meta_hash(data.meta)}-{hashlib.sha256(key_text.encode()).hexdigest()[:12]}-{size[0]}x{size[1]}"
        folder = (cache_dir or cache_root() / "decoded") / key
        if not (folder / "done.json").is_file():
            _decode(source, folder, progress)
        self.folder = folder
        self.intrinsics = source.intrinsics  # the camera of the decoded images (the network's)
        self.images = np.load(folder / "images.npy", mmap_mode="r")
        self.masks = np.load(folder / "masks.npy", mmap_mode="r")
        self.keypoints = np.load(folder / "keypoints.npy")
        self.types = np.load(folder / "types.npy")
        self.ids = np.load(folder / "ids.npy")
        # each image's camera (N, 6): fx, fy, cx, cy, width, height (one camera for whole frames, one per crop)
        self.cameras = np.load(folder / "cameras.npy")
        # whether each image shows the robot (False: drawn without it); caches made before this: all do
        shown = folder / "robot.npy"
        self.robot = np.load(shown) if shown.is_file() else np.ones(len(self.ids), np.float32)

    def __len__(self) -> int:
        return len(self.ids)

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        """Tensors of the frames at ``indices`` (sorted first: memory maps read faster in order)."""
        indices = np.asarray(indices)
        kp = torch.from_numpy(self.keypoints[indices])
        images = torch.from_numpy(np.ascontiguousarray(self.images[indices])).permute(0, 3, 1, 2)
        return {
            "camera": torch.from_numpy(self.cameras[indices]),
            "image": images.float().div_(255.0).contiguous(memory_format=torch.channels_last),
            "mask": torch.from_numpy(np.ascontiguousarray(self.masks[indices])).float(),
            "keypoints_cam": kp,
            "base_cam": kp[:, 0],
            "robot_type": torch.from_numpy(self.types[indices]),
            "robot": torch.from_numpy(self.robot[indices]),
            "id": torch.from_numpy(self.ids[indices]),
        }


class JoinedSplits:
    """Several decoded data sets as one (``--data A B``): index ``i`` runs through the first, then the next."""

    def __init__(self, splits: list[DecodedSplit]):
        self.splits = splits
        self.starts = np.cumsum([0] + [len(s) for s in splits])
        self.intrinsics = splits[0].intrinsics

    def __len__(self) -> int:
        return int(self.starts[-1])

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        indices = np.sort(np.asarray(indices))
        parts = []
        for k, s in enumerate(self.splits):
            mine = indices[(indices >= self.starts[k]) & (indices < self.starts[k + 1])] - self.starts[k]
            if len(mine):
                parts.append(s.batch(mine))
        if len(parts) == 1:
            return parts[0]
        out = {key: torch.cat([p[key] for p in parts]) for key in parts[0]}
        out["image"] = out["image"].contiguous(memory_format=torch.channels_last)
        return out


def _decode(source: RobotImageDataset, folder: Path, progress: bool) -> None:
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    try:
        n = len(source)
        w, h = source.size
        images = np.lib.format.open_memmap(tmp / "images.npy", mode="w+", dtype=np.uint8, shape=(n, h, w, 3))
        masks = np.lib.format.open_memmap(tmp / "masks.npy", mode="w+", dtype=np.uint8, shape=(n, h, w))
        keypoints = np.zeros((n, len(source.data.keypoint_names), 3), np.float32)
        types = np.zeros(n, np.int64)
        cameras = np.zeros((n, 6), np.float32)
        robot = np.ones(n, np.float32)
        for i in tqdm(range(n), desc="decoding", unit="frame", disable=not progress):
            rgb, mask, K = source.resized(i)
            images[i], masks[i] = rgb, mask
            cameras[i] = (K.fx, K.fy, K.cx, K.cy, K.width, K.height)
            frame = source.frames[i]
            keypoints[i] = frame.keypoints_cam
            types[i] = source.robots.index(frame.robot)
            robot[i] = float(frame.robot_visible)
        images.flush()
        masks.flush()
        del images, masks
        np.save(tmp / "keypoints.npy", keypoints)
        np.save(tmp / "types.npy", types)
        np.save(tmp / "cameras.npy", cameras)
        np.save(tmp / "robot.npy", robot)
        np.save(tmp / "ids.npy", np.array([f.id for f in source.frames], np.int64))
        (tmp / "done.json").write_text(json.dumps({"frames": n, "size": [w, h]}))
        try:
            os.replace(tmp, folder)
        except OSError:  # another process decoded the same split first
            if not (folder / "done.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
