import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def random_q(robot, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Joint angles spread over the limits (the URs' +-2 pi wrap to the same poses, so +-pi covers them)."""
    lo = np.maximum(robot.joint_limits[:, 0], -np.pi)
    hi = np.minimum(robot.joint_limits[:, 1], np.pi)
    shape = (robot.n_joints,) if n is None else (n, robot.n_joints)
    return rng.uniform(lo, hi, size=shape)


def _changed(value):
    """A default changed the way a retune would: numbers moved, tuples shortened, flags flipped."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):  # a share (0, 1) stays one
        return value * 1.5 if value >= 1 else value / 2 if value else 0.25
    if isinstance(value, tuple):
        return value[:1] if len(value) > 1 else ()
    return value  # None, and a default factory's marker (the gate: the model's own is always saved)


@pytest.fixture
def other_inference_defaults(monkeypatch):
    """Every default of ``InferenceSettings`` changed (as a retune in code would), for the test's duration:
    models whose settings are saved must answer as before. Returns the changed defaults."""
    from robloc.infer.settings import InferenceSettings

    changed = tuple(_changed(v) for v in InferenceSettings.__init__.__defaults__)
    monkeypatch.setattr(InferenceSettings.__init__, "__defaults__", changed)
    return InferenceSettings()


# -- tiny data and a tiny two-stage model, made once per test run (several test files read them, none changes them)
@pytest.fixture(scope="session")
def crops(tmp_path_factory):
    """16 close-look crops (64 px) of the tiny preset, rendered with the crop camera."""
    from robloc.dataset.generate import generate
    from robloc.dataset.presets import preset_config

    root = tmp_path_factory.mktemp("crops") / "crops"
    generate(preset_config("tiny", frames=16, size=(256, 212), crop=64), root, seed=5, progress=False)
    return root


@pytest.fixture(scope="session")
def frames(tmp_path_factory):
    """12 whole frames (256x212) of the tiny preset."""
    from robloc.dataset.generate import generate
    from robloc.dataset.presets import preset_config

    root = tmp_path_factory.mktemp("frames") / "frames"
    generate(preset_config("tiny", frames=12, size=(256, 212)), root, seed=6, progress=False)
    return root


@pytest.fixture(scope="session")
def two_stage(tmp_path_factory, crops, frames):
    """A tiny two-stage model folder: a kpnet finder and a cropnet close look, 30 steps each, their mask biases
    raised so that the finder sees a robot everywhere and the close look confirms it (the path runs to the end)."""
    from robloc.train.config import TrainConfig
    from robloc.train.loop import train

    root = tmp_path_factory.mktemp("two_stage")
    base = dict(steps=30, batch_size=4, val_every=30, checkpoint_every=30, log_every=5, augment=0.0)
    train(TrainConfig.from_dict({**base, "model": "kpnet_tiny"}), frames, root / "finder", progress=False)
    close_cfg = {**base, "model": "cropnet_tiny", "camera_effects": 0.2,
                 "loss_weights": {"heatmap": 0.1, "depth": 1.0, "confidence": 0.1}}  # fmt: skip
    train(TrainConfig.from_dict(close_cfg), crops, root / "close", progress=False)
    return sure_two_stage(root / "finder", root / "close", root / "model")


def sure_two_stage(finder_run, close_run, out):
    """A two-stage folder ``out`` of a finder and a close-look run, their mask biases raised so that the finder sees
    a robot everywhere and the close look confirms it: tiny runs find none, and with these the whole path runs."""
    import torch

    from robloc.model import load_model, save_model, save_two_stage

    sure = []
    for run in (finder_run, close_run):
        model = load_model(run)
        with torch.no_grad():
            model.mask_out.bias.fill_(50.0)
        sure.append(save_model(model, out.parent / f"{run.name}_sure"))
    return save_two_stage(*sure, out)


@pytest.fixture(scope="session")
def empty_frames(tmp_path_factory):
    """8 small frames of the tiny preset, half of them drawn without the robot."""
    from robloc.dataset.generate import generate
    from robloc.dataset.presets import preset_config

    root = tmp_path_factory.mktemp("empty") / "frames"
    return generate(preset_config("tiny", frames=8, size=(128, 106), no_robot=0.5), root, seed=3, progress=False)
