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
