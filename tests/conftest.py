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
    if isinstance(value, float):
        return value * 1.5 if value else 0.25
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
