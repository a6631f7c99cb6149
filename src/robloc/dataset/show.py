"""A contact sheet of a data set's frames with their overlays: the quickest look at what a preset makes."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from robloc.dataset.format import Dataset
from robloc.errors import InputError
from robloc.fileio import write_image
from robloc.visualize import draw_overlay


def contact_sheet(root: str | Path, out: str | Path, n: int = 16, tile_width: int = 256, seed: int = 0) -> Path:
    """Write ``n`` frames (spread over the data set) as a grid of overlays to ``out`` (PNG)."""
    if n < 1:
        raise InputError(f"--n must be at least 1, got {n}")
    ds = Dataset(root)
    if not ds.frames:
        raise InputError(f"{root} has no frames")
    rng = np.random.default_rng(seed)
    picks = sorted(rng.choice(len(ds.frames), size=min(n, len(ds.frames)), replace=False))
    tiles = []
    for i in picks:
        frame = ds.frames[i]
        overlay = draw_overlay(
            ds.rgb(frame), ds.mask(frame), frame.keypoints_px, base_px=frame.keypoints_px[0], occluded=frame.occluded
        )
        scale = tile_width / overlay.shape[1]
        tile = cv2.resize(overlay, (tile_width, round(overlay.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        cv2.putText(tile, f"{frame.id} {frame.robot}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        tiles.append(tile)
    cols = math.ceil(math.sqrt(len(tiles)))
    rows = math.ceil(len(tiles) / cols)
    h = tiles[0].shape[0]
    sheet = np.zeros((rows * h, cols * tile_width, 3), np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * h : (r + 1) * h, c * tile_width : (c + 1) * tile_width] = tile
    out = Path(out)
    write_image(out, sheet)
    return out
