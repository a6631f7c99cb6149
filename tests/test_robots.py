"""Robot descriptions and forward kinematics: golden values against UR's DH tables, written here."""

import numpy as np
import pytest
import torch
from conftest import random_q

from robloc.errors import InputError
from robloc.robots import ROBOT_NAMES, available_descriptions, load_robot

# Universal Robots' published DH parameters of the CB3 arms (a, d in metres; alpha in radians).
UR_DH = {
    "ur3": dict(a=[0, -0.24365, -0.21325, 0, 0, 0], d=[0.1519, 0, 0, 0.11235, 0.08535, 0.0819]),
    "ur5": dict(a=[0, -0.42500, -0.39225, 0, 0, 0], d=[0.089159, 0, 0, 0.10915, 0.09465, 0.0823]),
    "ur10": dict(a=[0, -0.612, -0.5723, 0, 0, 0], d=[0.1273, 0, 0, 0.163941, 0.1157, 0.0922]),
}
UR_ALPHA = [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0]


def dh_flange(name: str, q: np.ndarray) -> np.ndarray:
    """Flange position by standard DH: T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
    a, d = UR_DH[name]["a"], UR_DH[name]["d"]
    T = np.eye(4)
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(UR_ALPHA[i]), np.sin(UR_ALPHA[i])
        A = np.array(
            [
                [ct, -st * ca, st * sa, a[i] * ct],
                [st, ct * ca, -ct * sa, a[i] * st],
                [0, sa, ca, d[i]],
                [0, 0, 0, 1],
            ]
        )
        T = T @ A
    return T[:3, 3]


def test_robot_names_and_descriptions():
    assert ROBOT_NAMES == ("ur3", "ur5", "ur10")
    assert set(ROBOT_NAMES) <= set(available_descriptions())
    for name in ROBOT_NAMES:
        robot = load_robot(name)
        assert robot.keypoint_names == [
            "base", "shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3", "flange",
        ]  # fmt: skip
        assert robot.n_joints == 6
        assert robot.joint_limits.shape == (6, 2)
        assert np.all(robot.joint_limits[:, 0] < robot.joint_limits[:, 1])


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_flange_matches_dh_tables(name, rng):
    robot = load_robot(name)
    qs = random_q(robot, rng, 200)
    kp = robot.keypoints(qs)
    assert kp.shape == (200, 8, 3)
    expected = np.stack([dh_flange(name, q) for q in qs])
    np.testing.assert_allclose(kp[:, -1], expected, atol=1e-6, rtol=0)
    np.testing.assert_allclose(kp[:, 0], 0.0, atol=1e-12)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_turning_one_joint_leaves_earlier_keypoints(name, rng):
    robot = load_robot(name)
    q = random_q(robot, rng)
    kp = robot.keypoints(q)
    for j in range(6):
        q2 = q.copy()
        q2[j] += 0.7
        kp2 = robot.keypoints(q2)
        # keypoint j+1 sits on joint j's axis: it and all before it stay where they are
        np.testing.assert_allclose(kp2[: j + 2], kp[: j + 2], atol=1e-12)
        if j < 5:  # ... and the flange moves (wrist_3 turns it about its own axis, so j = 5 does not)
            assert np.linalg.norm(kp2[-1] - kp[-1]) > 1e-3


def test_batched_equals_one_at_a_time(rng):
    robot = load_robot("ur5")
    qs = random_q(robot, rng, 12).reshape(3, 4, 6)
    kp = robot.keypoints(qs)
    assert kp.shape == (3, 4, 8, 3)
    for i in range(3):
        for k in range(4):
            np.testing.assert_allclose(kp[i, k], robot.keypoints(qs[i, k]), atol=1e-12)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_torch_equals_numpy_and_has_gradients(name, rng):
    robot = load_robot(name)
    qs = random_q(robot, rng, 50)
    q_t = torch.tensor(qs, dtype=torch.float64, requires_grad=True)
    kp_t = robot.keypoints(q_t)
    assert isinstance(kp_t, torch.Tensor) and kp_t.dtype == torch.float64
    np.testing.assert_allclose(kp_t.detach().numpy(), robot.keypoints(qs), atol=1e-9, rtol=0)
    kp_t[:, -1].norm(dim=-1).sum().backward()
    assert q_t.grad is not None and torch.isfinite(q_t.grad).all()
    assert q_t.grad[:, :5].abs().sum() > 0  # the flange moves with every joint but the last (on its axis)
    kp32 = robot.keypoints(torch.tensor(qs, dtype=torch.float32))
    assert kp32.dtype == torch.float32
    np.testing.assert_allclose(kp32.numpy(), robot.keypoints(qs), atol=1e-5)


def test_torch_gradient_matches_finite_differences():
    robot = load_robot("ur10")
    q = torch.tensor([0.3, -1.0, 1.2, -0.5, 0.8, 0.1], dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lambda x: robot.keypoints(x)[-1], q)
    eps = 1e-6
    for j in range(6):
        dq = torch.zeros(6, dtype=torch.float64)
        dq[j] = eps
        fd = (robot.keypoints(q.detach() + dq)[-1] - robot.keypoints(q.detach() - dq)[-1]) / (2 * eps)
        torch.testing.assert_close(jac[:, j], fd, atol=1e-7, rtol=0)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_the_keypoint_skeleton_joins_each_keypoint_to_its_neighbours_in_the_tree(name):
    robot = load_robot(name)
    assert robot.bones == [(k, k + 1) for k in range(robot.n_keypoints - 1)]  # a serial arm, base to flange


def test_bad_input():
    with pytest.raises(InputError, match="unknown robot 'ur7'"):
        load_robot("ur7")
    robot = load_robot("ur5")
    with pytest.raises(InputError, match="6 joints"):
        robot.check_q([0.1, 0.2])
    with pytest.raises(InputError, match="finite"):
        robot.check_q([0, 0, np.nan, 0, 0, 0])
