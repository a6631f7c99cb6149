"""`robloc calibrate --suggest` (robloc.infer.suggest): the configurations it suggests keep the robot in view and
clear, and shrink the uncertainty that images of one arm shape leave."""

from __future__ import annotations

import numpy as np
import pytest

from robloc.camera import Intrinsics, look_at
from robloc.errors import InputError
from robloc.fit import pose_information
from robloc.infer.suggest import Suggestion, predicted_covariance, recordable, suggest, urscript
from robloc.robots import load_robot

ROBOT = load_robot("ur5")
K = Intrinsics.kinect_v2().scaled(512, 424)
T = look_at(np.array([2.4, -1.8, 1.2]), np.array([0.0, 0.0, 0.35]))
HOME = np.array([0.3, -1.2, 1.3, -1.6, -1.5, 0.2])


def test_only_configurations_in_view_and_above_the_mounting_plane_are_recordable():
    down = HOME.copy()
    down[1] = 0.6  # the upper arm lowered past the horizontal: the wrist below the mounting plane
    ok = recordable(ROBOT, np.stack([HOME, down]), T, K)
    assert ok.tolist() == [True, False]
    far = look_at(np.array([0.4, -0.3, 0.3]), np.array([3.0, -2.0, 0.3]))  # a camera looking away from the robot
    assert not recordable(ROBOT, HOME[None], far, K).any()


def test_suggested_configurations_shrink_what_one_arm_shape_leaves_free():
    rng = np.random.default_rng(0)
    recorded = HOME + rng.normal(0, 0.05, (4, 6))  # a user's first recording: the arm moved a little
    info = pose_information(ROBOT, recorded, T, K).sum(0)
    covariance = 4.0 * np.linalg.inv(info)  # as the calibration would report it
    s = suggest(ROBOT, T, covariance, recorded, K, 4, candidates=400)
    assert s.q.shape == (4, 6) and recordable(ROBOT, s.q, T, K).all()
    low, high = ROBOT.sampling_limits.T
    assert ((s.q >= low) & (s.q <= high)).all()
    rot_now, t_now = Suggestion.sigmas(s.covariance_now)
    rot_after, t_after = Suggestion.sigmas(s.covariance_after)
    assert rot_after < 0.6 * rot_now and t_after < t_now
    # better than as many random recordable ones, in the determinant the choice maximises
    random = rng.uniform(low, high, (2000, 6))
    random = random[recordable(ROBOT, random, T, K)][:4]
    chosen = np.linalg.slogdet(info + pose_information(ROBOT, s.q, T, K).sum(0))[1]
    other = np.linalg.slogdet(info + pose_information(ROBOT, random, T, K).sum(0))[1]
    assert chosen > other
    # with no new information the prediction is the calibration's own covariance
    np.testing.assert_allclose(predicted_covariance(covariance, info, np.zeros((6, 6))), covariance, rtol=1e-9)
    with pytest.raises(InputError, match="at least 1"):
        suggest(ROBOT, T, covariance, recorded, K, 0)


def test_the_urscript_program_moves_through_each_configuration():
    program = urscript(np.stack([HOME, HOME + 0.1]))
    assert program.startswith("def robloc_calibration_poses():") and program.rstrip().endswith("end")
    assert program.count("movej([") == 2 and "0.30000, -1.20000" in program


def test_suggestions_are_written_in_the_controllers_language_only_where_its_description_names_one(tmp_path):
    import yaml

    from robloc.infer.suggest import write_suggestions

    recorded = HOME + np.random.default_rng(1).normal(0, 0.05, (4, 6))
    covariance = 4.0 * np.linalg.inv(pose_information(ROBOT, recorded, T, K).sum(0))
    files = write_suggestions(ROBOT, T, covariance, recorded, K, 2, tmp_path / "calib-next.yaml")
    written = yaml.safe_load(files.yaml.read_text())
    assert written["joint_names"] == list(ROBOT.joint_names) and len(written["joint_angles_rad"]) == 2
    assert files.program == tmp_path / "calib-next.script" and files.program.read_text().count("movej([") == 2
    panda = load_robot("panda")  # its description names no controller language: the YAML alone
    q0 = np.mean(panda.sampling_limits, axis=1)
    recorded = q0 + np.random.default_rng(2).normal(0, 0.05, (4, panda.n_joints))
    T_panda = look_at(np.array([1.8, -1.2, 1.0]), np.array([0.0, 0.0, 0.4]))
    covariance = 4.0 * np.linalg.inv(pose_information(panda, recorded, T_panda, K).sum(0))
    files = write_suggestions(panda, T_panda, covariance, recorded, K, 2, tmp_path / "panda-next.yaml")
    assert files.program is None and files.yaml.is_file() and not (tmp_path / "panda-next.script").exists()
