"""Training configuration: a dataclass with the paper's schedule as defaults, read from a TOML, YAML or JSON
file, with command-line flags over it; the resolved config is written into the run folder."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from robloc.errors import InputError
from robloc.fileio import read_text
from robloc.train.losses import MASK_WEIGHTINGS, LossWeights

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


LR_DECAYS = ("exponential", "cosine")


@dataclass
class TrainConfig:
    """Defaults are the paper's (Section IV): batch 64, Adam, learning rate 1e-3 decaying to 1e-6, 8000 steps,
    loss weights 1.0, 1.5, 1.5, 0.3."""

    model: str = "mocnn"  # a named model config (robloc.model.MODELS)
    model_overrides: dict[str, Any] = field(default_factory=dict)  # fields of ModelConfig to change
    steps: int = 8000
    batch_size: int = 64  # the global batch, split over processes
    lr: float = 1e-3
    lr_end: float = 1e-6  # the learning rate at the last step
    # how it falls from lr to lr_end: "exponential" (a constant ratio per step: half the steps run below
    # sqrt(lr * lr_end)) or "cosine" (half a cosine wave: it stays near lr for longer); the seed says only
    # "gradually decreased"
    lr_decay: str = "exponential"
    weight_decay: float = 0.0
    loss_weights: LossWeights = field(default_factory=LossWeights)
    split: str | None = None  # the data set's split to use (None: its first)
    train_part: str = "train"
    val_part: str = "val"  # if the split has no such part, val_fraction of train is held out instead
    val_fraction: float = 0.05
    val_every: int = 500
    val_max_frames: int = 512
    checkpoint_every: int = 500
    log_every: int = 10
    augment: float = 1.0  # strength of the photometric augmentation (0: off)
    camera_effects: float = 0.0  # share of images given each of train.data.sensor_and_lens's effects
    fov_bands: float = 0.0  # share of images given grey bands, as other cameras' images get (robloc.infer)
    robot_look: float = 0.0  # share of images whose robot pixels get train.data.robot_look's own brightness and tint
    backdrop: float = 0.0  # share of images given train.data.backdrop's window or coloured block behind the robot
    # share of images given train.data.fourier_style's low-frequency amplitudes of a real photo from
    # style_photos (a folder; a data set drawn from one side of the held-out scene families takes that side's
    # photos only)
    fourier_style: float = 0.0
    style_photos: str = ""
    # images without the robot: their mask loss over this share of their most robot-like pixels (0: all pixels)
    no_robot_pixels: float = 0.0
    # the mask's loss (train.losses.mask_loss): "balanced" (the paper's class weights) or "plain"; extra weight on
    # the pixels at the true outline; a soft IoU term's weight
    mask_weighting: str = "balanced"
    mask_edge_weight: float = 0.0
    mask_iou: float = 0.0
    precision: str = "auto"  # auto, fp32, bf16, fp16 (auto: bf16 on CPUs with native bf16 and on CUDA)
    seed: int = 0
    deterministic: bool = False  # torch.use_deterministic_algorithms, for bit-exact resumes
    backbone_lr: float = 1.0  # a pretrained backbone's encoder's learning rate as a share of lr (less than 1)
    # names (or name prefixes) of the only parameters to train, say ["depths"] for a close look's depth head; the
    # rest kept as they are, batch statistics included (empty: train everything)
    train_only: list[str] = field(default_factory=list)
    # [until_step, steps]: the steps before until_step took their learning rate from a schedule of that many steps
    # (a run cut short and continued on this one, as the shipped close look's third run was), the rest from this
    # one's; empty: one schedule throughout
    early_schedule: list[int] = field(default_factory=list)

    def mask_options(self) -> dict[str, Any]:
        """The mask loss's settings, as train.losses.mask_loss takes them."""
        return {"weighting": self.mask_weighting, "edge_weight": self.mask_edge_weight, "iou": self.mask_iou}

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key, off in (("backbone_lr", 1.0), ("robot_look", 0.0), ("backdrop", 0.0), ("no_robot_pixels", 0.0),
                         ("train_only", []), ("lr_decay", "exponential"), ("early_schedule", []),
                         ("fourier_style", 0.0), ("style_photos", ""), ("mask_weighting", "balanced"),
                         ("mask_edge_weight", 0.0), ("mask_iou", 0.0)):  # fmt: skip
            # runs recorded before these knobs resume as they were
            if d[key] == off:
                del d[key]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(f"unknown training option(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        d = dict(d)
        if isinstance(d.get("loss_weights"), dict):
            try:
                d["loss_weights"] = LossWeights(**d["loss_weights"])
            except TypeError as e:
                raise InputError(f"loss_weights: {e}") from None
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise InputError(f"steps and batch_size must be at least 1 (got {self.steps}, {self.batch_size})")
        if not (self.lr > 0 and self.lr_end > 0):
            raise InputError("lr and lr_end must be positive")
        if self.lr_decay not in LR_DECAYS:
            raise InputError(f"lr_decay must be one of {', '.join(LR_DECAYS)}, got {self.lr_decay!r}")
        for name in ("camera_effects", "fov_bands", "robot_look", "backdrop", "no_robot_pixels", "fourier_style"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"{name} is a share of images: between 0 and 1, got {getattr(self, name)}")
        if self.mask_weighting not in MASK_WEIGHTINGS:
            raise InputError(f"mask_weighting must be one of {', '.join(MASK_WEIGHTINGS)}, got {self.mask_weighting!r}")
        if self.mask_edge_weight < 0 or self.mask_iou < 0:
            raise InputError("mask_edge_weight and mask_iou are weights: 0 or more")
        if self.fourier_style > 0 and not self.style_photos:
            raise InputError("fourier_style takes its statistics from real photos: give style_photos, a folder")
        early = self.early_schedule
        if early and not (len(early) == 2 and all(isinstance(v, int) and v >= 1 for v in early)):
            raise InputError(f"early_schedule is [until_step, steps], two whole numbers of at least 1, got {early}")
        if self.precision not in ("auto", "fp32", "bf16", "fp16"):
            raise InputError(f"precision must be auto, fp32, bf16 or fp16, got {self.precision!r}")

    @classmethod
    def from_file(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
        path = Path(path)
        text = read_text(path, "config")
        try:
            if path.suffix == ".toml":
                d = tomllib.loads(text)
            elif path.suffix == ".json":
                d = json.loads(text)
            else:
                d = yaml.safe_load(text) or {}
        except (tomllib.TOMLDecodeError, json.JSONDecodeError, yaml.YAMLError) as e:
            raise InputError(f"config {path} is malformed: {str(e).splitlines()[0]}") from None
        if not isinstance(d, dict):
            raise InputError(f"config {path} must hold a table of options")
        d = d.get("train", d)  # a file may keep its training options under [train]
        return cls.from_dict({**d, **(overrides or {})})
