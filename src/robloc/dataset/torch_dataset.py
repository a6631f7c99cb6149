"""The data set as network inputs: the paper's preprocessing (resize to 256x212, intensities to [0, 1]) and
augmentation that keeps the labels true.

Photometric changes never touch labels. A geometric change (a random crop and zoom) is a different camera:
it updates the intrinsics and the 2D labels with it and leaves the 3D labels, which live in the camera frame,
as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from robloc.camera import Intrinsics
from robloc.dataset.format import Dataset, Frame
from robloc.errors import InputError
from robloc.robots import ROBOT_NAMES
from robloc.warp import same_camera, warp_image

NETWORK_SIZE = (256, 212)  # the paper's input: the Kinect V2's 512x424, halved


@dataclass
class Augment:
    """Label-preserving augmentation. Defaults are photometric only; set ``crop`` > 0 for geometric."""

    brightness: float = 0.25  # +- additive, in [0, 1] intensity units
    contrast: float = 0.25  # x (1 +- c)
    saturation: float = 0.3  # x (1 +- s)
    hue: float = 0.03  # +- turn of the colour wheel
    noise: float = 0.02  # up to this standard deviation
    blur_probability: float = 0.2
    crop: float = 0.0  # up to this share of the image cut away (then zoomed back to full size)


class RobotImageDataset(torch.utils.data.Dataset):
    """Frames of one split part; ``ds[i]`` is a dict of tensors ready for a model."""

    def __init__(
        self,
        data: Dataset | str | Path,
        split: str | None = None,
        part: str = "train",
        size: tuple[int, int] = NETWORK_SIZE,
        augment: Augment | None = None,
        robots: list[str] | None = None,
        camera: Intrinsics | None = None,
    ):
        self.data = data if isinstance(data, Dataset) else Dataset(data)
        self.frames: list[Frame] = self.data.split(split, part)
        self.size = size
        self.augment = augment
        self.robots = list(robots or ROBOT_NAMES)  # class index of each robot type
        self.intrinsics = self.data.intrinsics.scaled(*size)
        self.crops = self.data.is_crops  # close-look crops: each frame has a camera of its own
        if self.crops and camera is not None:
            raise InputError(f"{self.data.root} holds close-look crops: a whole-frame network cannot learn from them")
        # another camera than the network's: warp into the network's camera instead of resizing (robloc.warp)
        self.camera = camera if camera is not None and not same_camera(camera, self.intrinsics) else None
        if self.camera is not None:
            if self.camera.size != tuple(size):
                raise InputError(f"the network camera is {self.camera.size}, the network size {tuple(size)}")
            self.intrinsics = self.camera

    def __len__(self) -> int:
        return len(self.frames)

    def resized(self, index: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
        """The paper's preprocessing of frame ``index``: (rgb uint8 (h, w, 3), mask uint8 (h, w), intrinsics),
        resized to the network size (after a random crop if ``rng`` is given and cropping is on), or warped into
        the network's camera if the data came from another one."""
        frame = self.frames[index]
        rgb = self.data.rgb(frame)
        mask = self.data.mask(frame)
        K = self.data.frame_intrinsics(frame)
        if self.camera is not None:
            return warp_image(rgb, K, self.camera), warp_image(mask.astype(np.uint8), K, self.camera, True), self.camera
        if rng is not None and self.augment is not None and self.augment.crop > 0:
            rgb, mask, K = _random_crop(rgb, mask, K, rng, self.augment.crop)
        w, h = self.size
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        return rgb, mask, K.scaled(w, h)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        frame = self.frames[index]
        rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,)).item())) if self.augment else None
        rgb, mask, K = self.resized(index, rng)
        image = rgb.astype(np.float32) / 255.0
        if rng is not None:
            image = _photometric(image, rng, self.augment)
        kp_px = K.project(frame.keypoints_cam)
        return {
            "id": torch.tensor(frame.id),
            "image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))),
            "mask": torch.from_numpy(mask.astype(np.float32)),
            "robot_type": torch.tensor(self.robots.index(frame.robot)),
            "base_cam": torch.from_numpy(frame.base_cam.astype(np.float32)),
            "keypoints_cam": torch.from_numpy(frame.keypoints_cam.astype(np.float32)),
            "keypoints_px": torch.from_numpy(kp_px.astype(np.float32)),
            "in_image": torch.from_numpy(K.in_image(kp_px)),
            "occluded": torch.from_numpy(frame.occluded),
            "K": torch.from_numpy(K.K.astype(np.float32)),
        }


def _random_crop(
    rgb: np.ndarray, mask: np.ndarray, K: Intrinsics, rng: np.random.Generator, max_cut: float
) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
    """Cut a window of the same aspect ratio and treat it as the whole image of a new camera."""
    h, w = mask.shape
    keep = rng.uniform(1 - max_cut, 1.0)
    cw, ch = max(8, round(w * keep)), max(8, round(h * keep))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    cropped = Intrinsics(fx=K.fx, fy=K.fy, cx=K.cx - x0, cy=K.cy - y0, width=cw, height=ch)
    return rgb[y0 : y0 + ch, x0 : x0 + cw], mask[y0 : y0 + ch, x0 : x0 + cw], cropped


def _photometric(image: np.ndarray, rng: np.random.Generator, a: Augment) -> np.ndarray:
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)  # float32: H in degrees, S and V in [0, 1]
    hsv[..., 0] = (hsv[..., 0] + 360 * rng.uniform(-a.hue, a.hue)) % 360
    hsv[..., 1] = np.clip(hsv[..., 1] * (1 + rng.uniform(-a.saturation, a.saturation)), 0, 1)
    image = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    mean = image.mean()
    image = (
        (image - mean) * (1 + rng.uniform(-a.contrast, a.contrast)) + mean + rng.uniform(-a.brightness, a.brightness)
    )
    if rng.uniform() < a.blur_probability:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.2))
    image = image + rng.normal(0, rng.uniform(0, a.noise), image.shape).astype(np.float32)
    return np.clip(image, 0, 1).astype(np.float32)
