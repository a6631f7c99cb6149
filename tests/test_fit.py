"""The kinematic fit: exact keypoints give back the robot, noise degrades it smoothly, given angles give the camera."""

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import random_q

from robloc.camera import Intrinsics, look_at, transform_points
from robloc.errors import InputError
from robloc.fit import NETWORK_CONFIDENCE_FLOOR, Observation, fit_camera, fit_robot, gauge_fixed
from robloc.robots import load_robot

K = Intrinsics.kinect_v2().scaled(256, 212)


def _scene(robot, rng):
    q = random_q(robot, rng)
    q[1] = rng.uniform(-np.pi, 0.0)  # the upper arm above the mounting plane, as the generator keeps it
    eye = rng.normal(size=3)
    eye = eye / np.linalg.norm(eye) * rng.uniform(1.5, 3.0) * robot.reach
    eye[2] = abs(eye[2]) + 0.3
    T = look_at(eye, [0.0, 0.0, 0.3 * robot.reach])
    return q, T, transform_points(T, robot.keypoints(q))


def _angle_deg(Ra, Rb):
    return np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("name", ["ur3", "ur5", "ur10"])
def test_exact_keypoints_give_back_the_angles_and_the_pose(name, rng):
    robot = load_robot(name)
    for _ in range(15):
        q, T, kp = _scene(robot, rng)
        fit = fit_robot(robot, Observation.from_points(kp, K), K)
        q_gauge, T_gauge = gauge_fixed(robot, q, T)
        np.testing.assert_allclose(np.angle(np.exp(1j * (fit.q - q_gauge))), 0, atol=1e-4)
        np.testing.assert_allclose(fit.T_cam_base, T_gauge, atol=1e-4)
        np.testing.assert_allclose(fit.keypoints_cam, kp, atol=1e-5)
        assert fit.residual_px < 1e-3 and not fit.q_given


def test_error_grows_smoothly_with_noise(rng):
    robot = load_robot("ur5")
    scenes = [_scene(robot, rng) for _ in range(12)]
    errors = []
    for sigma in (0.0, 0.005, 0.01, 0.02, 0.04):
        noise = np.random.default_rng(7)
        e = []
        for _, _, kp in scenes:
            noisy = kp + noise.normal(0, sigma, kp.shape)  # as sure in depth as sideways: depth weighs as much
            fit = fit_robot(robot, Observation.from_points(noisy, K), K, depth_weight=1.0)
            e.append(np.linalg.norm(fit.keypoints_cam - kp, axis=1).mean())
        errors.append(np.median(e))
    assert errors[0] < 1e-6
    assert all(a < b for a, b in itertools.pairwise(errors)), errors  # monotone ...
    assert errors[-1] < 2.5 * 0.04, errors  # ... and of the noise's order: no jumps to another solution
    # a fitted robot is at least as close as the raw noisy points (the chain's constraints remove noise)
    assert errors[2] < 0.01 * np.sqrt(3)


def test_given_joint_angles_give_the_camera_from_one_image_or_several(rng):
    robot = load_robot("ur10")
    _, T, _ = _scene(robot, rng)
    qs = [random_q(robot, rng) for _ in range(6)]
    for q in qs:
        q[1] = rng.uniform(-np.pi, 0.0)
    exact = [Observation.from_points(transform_points(T, robot.keypoints(q)), K) for q in qs]
    one = fit_robot(robot, exact[0], K, q=qs[0])
    assert one.q_given and np.allclose(one.q, qs[0])
    np.testing.assert_allclose(one.T_cam_base, T, atol=1e-6)  # with the angles, the yaw is observable too
    noise = np.random.default_rng(3)
    noisy = [
        Observation.from_points(transform_points(T, robot.keypoints(q)) + noise.normal(0, 0.02, (8, 3)), K) for q in qs
    ]
    single = [fit_robot(robot, o, K, q=q) for o, q in zip(noisy, qs, strict=True)]
    many = fit_camera(robot, noisy, K, qs)
    single_t = np.median([np.linalg.norm(f.T_cam_base[:3, 3] - T[:3, 3]) for f in single])
    single_r = np.median([_angle_deg(f.T_cam_base[:3, :3], T[:3, :3]) for f in single])
    assert np.linalg.norm(many.T_cam_base[:3, 3] - T[:3, 3]) < single_t
    assert _angle_deg(many.T_cam_base[:3, :3], T[:3, :3]) < single_r


def test_the_stacked_camera_fit_starts_from_each_images_pose_not_the_first_images_alone(rng):
    """``fit_camera(starts=)``: the stacked fit follows each given pose (calibrate passes the images' own) and keeps
    the one that explains every image best, so a first image whose depths are wild (its rigid start far off) does
    not decide the basin; without starts it starts from the first image alone."""
    robot = load_robot("ur5")
    _, T, _ = _scene(robot, rng)
    qs = [random_q(robot, rng) for _ in range(8)]
    obs = [Observation.from_points(transform_points(T, robot.keypoints(q)), K) for q in qs]
    obs[0] = Observation(obs[0].keypoints_px, obs[0].depth[::-1] * 4.0, obs[0].confidence)  # depths scrambled
    turned = T.copy()
    turned[:3, :3] = T[:3, :3] @ np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])  # a start on the far side
    near = T.copy()
    near[:3, 3] += [0.05, -0.03, 0.1]
    fit = fit_camera(robot, obs, K, qs, depth_weight=0.0, starts=[turned, near])
    np.testing.assert_allclose(fit.T_cam_base, T, atol=1e-5)
    alone = fit_camera(robot, obs, K, qs, depth_weight=0.0, starts=[turned])  # one bad start: the fit follows it
    assert not np.allclose(alone.T_cam_base, T, atol=1e-3)


def test_calibrate_starts_the_stacked_fit_from_a_few_images_poses_spread_over_the_recording(rng, monkeypatch):
    """``calibrate``: at most ``JOINT_STARTS`` of the kept images' own poses start the stacked fit (each start is
    the whole problem again), spread from the first image to the last; the answer is the true pose."""
    import robloc.infer.calibrate as cal

    robot = load_robot("ur5")
    _, T, _ = _scene(robot, rng)
    qs = [random_q(robot, rng) for _ in range(20)]
    obs = [Observation.from_points(transform_points(T, robot.keypoints(q)), K) for q in qs]
    seen = []
    fit = cal.fit_camera
    monkeypatch.setattr(cal, "fit_camera", lambda *a, **k: seen.append(k.get("starts")) or fit(*a, **k))
    result = cal.calibrate(robot, obs, qs, K, [f"image {i}" for i in range(20)])
    joint = seen[-1]
    assert joint is not None and len(joint) == cal.JOINT_STARTS
    assert joint[0] is result.frames[0].T_cam_base and joint[-1] is result.frames[-1].T_cam_base
    np.testing.assert_allclose(result.T_cam_base, T, atol=1e-5)


def test_the_stacked_camera_fits_covariance_is_the_scatter_of_its_answer_under_noise(rng):
    """``fit_camera``'s covariance (images as the independent draws) against the scatter of its answers over
    many noise draws of the same scene: the same size (the sandwich is an estimate from one draw, and a little too
    sure with few images: within 2x), and fewer images less sure. Whether the scaled 1-sigma holds the truth on real
    readings is benchmarks/calibration_coverage.py's to say."""
    from scipy.spatial.transform import Rotation

    robot = load_robot("ur5")
    _, T, _ = _scene(robot, rng)
    qs = [random_q(robot, rng) for _ in range(20)]
    for q in qs:
        q[1] = rng.uniform(-np.pi, 0.0)
    noise = np.random.default_rng(4)
    errors, sigmas = [], []
    for _ in range(40):
        noisy = [Observation.from_points(transform_points(T, robot.keypoints(q)) + noise.normal(0, 0.01, (8, 3)), K)
                 for q in qs]  # fmt: skip
        fit = fit_camera(robot, noisy, K, qs, with_covariance=True)
        w = Rotation.from_matrix(fit.T_cam_base[:3, :3] @ T[:3, :3].T).as_rotvec()
        errors.append(np.concatenate([w, fit.T_cam_base[:3, 3] - T[:3, 3]]))
        sigmas.append(np.sqrt([np.trace(fit.covariance[:3, :3]), np.trace(fit.covariance[3:, 3:])]))
    errors, sigmas = np.array(errors), np.array(sigmas)
    scatter = np.sqrt([np.mean((errors[:, :3] ** 2).sum(1)), np.mean((errors[:, 3:] ** 2).sum(1))])
    ratio = np.median(sigmas, axis=0) / scatter
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    fewer = fit_camera(robot, noisy[:5], K, qs[:5], with_covariance=True)  # five images: less sure than twenty
    assert np.trace(fewer.covariance[3:, 3:]) > np.trace(fit.covariance[3:, 3:])


def test_low_confidence_outliers_are_ignored_and_bad_input_refused(rng):
    robot = load_robot("ur5")
    _, _, kp = _scene(robot, rng)
    wrong = kp.copy()
    wrong[6] += [0.5, 0.0, 0.0]  # one keypoint half a metre off ...
    c = np.ones(8)
    c[6] = 0.0  # ... that the network was not sure of
    fit = fit_robot(robot, Observation.from_points(wrong, K, c), K)
    others = [0, 1, 2, 3, 4, 5, 7]  # wrist 3 itself may turn about the line from wrist 2 to the flange
    np.testing.assert_allclose(fit.keypoints_cam[others], kp[others], atol=1e-4)
    robust = fit_robot(robot, Observation.from_points(wrong, K), K)  # sure of it: the robust loss still copes
    assert np.linalg.norm(robust.keypoints_cam - kp, axis=1)[[0, 1, 2, 3, 4]].max() < 0.02
    with pytest.raises(InputError, match="at least 3"):
        fit_robot(robot, Observation.from_points(kp, K, np.zeros(8)), K)
    with pytest.raises(InputError, match=r"\(8, 2\)"):
        fit_robot(robot, Observation(kp[:5, :2], kp[:5, 2], np.ones(5)), K)
    with pytest.raises(InputError, match="joint angles"):
        fit_robot(robot, Observation.from_points(kp, K), K, q=np.zeros(5))


def test_an_observations_own_robust_scale_makes_the_fit_independent_of_the_resolution(rng):
    """The same noisy keypoints seen by a camera of 4x the resolution, their robust scale 4x too (as the close
    look's share of its crop gives), fit to the same robot; a fixed scale in pixels does not."""
    robot = load_robot("ur5")
    big = K.scaled(4 * K.width, 4 * K.height)
    for _ in range(3):
        _, _, kp = _scene(robot, rng)
        noisy = kp + rng.normal(scale=0.01, size=kp.shape)
        noisy[6] += [0.3, 0.0, 0.0]  # one wild keypoint, which the robust loss discounts
        small = fit_robot(robot, Observation.from_points(noisy, K, scale_px=3.0), K)
        same = fit_robot(robot, Observation.from_points(noisy, big, scale_px=12.0), big)
        fixed = fit_robot(robot, Observation.from_points(noisy, big), big)  # 3 px in the bigger image
        np.testing.assert_allclose(same.keypoints_cam, small.keypoints_cam, atol=1e-6)
        assert np.abs(fixed.keypoints_cam - small.keypoints_cam).max() > 1e-4
    with pytest.raises(InputError, match="scale_px"):
        fit_robot(robot, Observation.from_points(kp, K, scale_px=0.0), K)


def test_a_network_keypoint_the_network_is_unsure_of_still_counts(rng):
    """A network's confidence is floored (kpnet's base and shoulder heatmaps are broad though their centres are
    right): the base, exact but said to be unsure, still anchors the fit against noise on the rest."""
    robot = load_robot("ur5")
    errors = {"from_points": [], "from_network": []}
    for _ in range(10):
        *_, kp = _scene(robot, rng)
        noisy = kp.copy()
        noisy[3:] += rng.normal(scale=0.03, size=noisy[3:].shape)
        confidence = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0])
        for make in errors:
            obs = getattr(Observation, make)(noisy, K, confidence)
            errors[make].append(np.linalg.norm(fit_robot(robot, obs, K).keypoints_cam[0] - kp[0]))
    assert Observation.from_network(kp, K, np.zeros(8)).confidence.min() == NETWORK_CONFIDENCE_FLOOR
    assert np.mean(errors["from_network"]) < np.mean(errors["from_points"]), errors


def _silhouette(robot, q, T, K):
    """The robot's mask from its surface: every visual vertex projected, closed into solid links."""
    import cv2

    from robloc.robots.meshes import link_vertices

    R, p = robot.frame_poses(q)
    points = []
    for link, v in link_vertices(robot).items():
        i = robot.chain.index(link)
        points.append(p[i] + v @ R[i].T)
    px = np.round(K.project(transform_points(T, np.concatenate(points)))).astype(int)
    px = px[K.in_image(px)]
    mask = np.zeros((K.height, K.width), np.uint8)
    mask[px[:, 1], px[:, 0]] = 1
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)


def test_the_robots_outline_sharpens_the_camera_pose_from_given_angles(rng):
    robot, K_big = load_robot("ur5"), Intrinsics.kinect_v2()
    noise = np.random.default_rng(3)
    errors = {0.0: [], 3.0: []}
    for _ in range(8):
        q, T, kp = _scene(robot, rng)
        px = K_big.project(kp) + noise.normal(0, 4.0, (len(kp), 2))  # a network's keypoints, a few px off
        mask = _silhouette(robot, q, T, K_big)
        obs = Observation(px, kp[:, 2] * noise.uniform(0.9, 1.1, len(kp)), np.ones(len(kp)), mask=mask)
        for w in errors:
            fit = fit_robot(robot, obs, K_big, q=q, outline_weight=w)
            errors[w].append(
                (np.linalg.norm(fit.T_cam_base[:3, 3] - T[:3, 3]), _angle_deg(fit.T_cam_base[:3, :3], T[:3, :3]))
            )
    alone, outlined = np.median(errors[0.0], 0), np.median(errors[3.0], 0)
    assert outlined[0] < 0.7 * alone[0] and outlined[1] < 0.6 * alone[1], (alone, outlined)  # 0.5, 0.33


def test_the_outline_needs_a_mask_the_images_size():
    robot = load_robot("ur5")
    q = np.zeros(6)
    kp = transform_points(look_at([2.0, 0.0, 1.0], [0.0, 0.0, 0.3]), robot.keypoints(q))
    obs = Observation.from_points(kp, K, mask=np.ones((10, 10), bool))
    with pytest.raises(InputError, match="mask must be the image's size"):
        fit_robot(robot, obs, K, q=q, outline_weight=1.0)
    # a mask with nothing in it leaves the fit to the keypoints
    empty = Observation.from_points(kp, K, mask=np.zeros((K.height, K.width), bool))
    fit = fit_robot(robot, empty, K, q=q, outline_weight=1.0)
    np.testing.assert_allclose(fit.keypoints_cam, kp, atol=1e-5)


# -- the same answers as before the fit was made faster ----------------------------------------------------------
ANSWERS = Path(__file__).parent / "data" / "fit_answers.json"


def fixed_problems():
    """Noisy keypoints with outliers and uneven confidences of a UR5 and a Panda (fixed seeds): one fit each with
    the angles free, one with them given, and one fixed camera over four images. tests/data/fit_answers.json holds
    what the fit answered to them before it was rewritten for speed (``python tests/test_fit.py``)."""
    out = {}
    for name in ("ur5", "panda"):
        robot = load_robot(name)
        rng = np.random.default_rng(1234)
        for i in range(6):
            q, T, kp = _scene(robot, rng)
            noisy = kp + rng.normal(0, 0.015, kp.shape)
            noisy[rng.integers(len(kp))] += rng.normal(0, 0.3, 3)  # an outlier
            c = rng.uniform(0.1, 1.0, len(kp))
            obs = Observation.from_network(noisy, K, c, scale_px=rng.uniform(2.0, 6.0))
            out[f"{name}/{i}/free"] = fit_robot(robot, obs, K)
            out[f"{name}/{i}/given"] = fit_robot(robot, obs, K, q=q)
        q, T, _ = _scene(robot, rng)
        qs = [q + rng.normal(0, 0.4, q.shape) for _ in range(4)]
        noise = [rng.normal(0, 0.01, (robot.n_keypoints, 3)) for _ in qs]
        points = [transform_points(T, robot.keypoints(qi)) + n for qi, n in zip(qs, noise, strict=True)]
        obs = [Observation.from_points(p, K) for p in points]
        out[f"{name}/camera"] = fit_camera(robot, obs, K, qs, with_covariance=True)
    return out


def _as_json(fit) -> dict:
    d = {"q": fit.q.tolist(), "T": fit.T_cam_base.tolist(), "residual_px": fit.residual_px,
         "keypoints_px": fit.keypoints_px.tolist()}  # fmt: skip
    if fit.covariance is not None:
        d["covariance"] = fit.covariance.tolist()
    return d


def test_the_fit_answers_as_it_did_before_it_was_made_faster():
    expected = json.loads(ANSWERS.read_text())
    got = {k: _as_json(v) for k, v in fixed_problems().items()}
    assert sorted(got) == sorted(expected)
    for key, want in expected.items():
        for field, value in want.items():
            np.testing.assert_allclose(got[key][field], value, rtol=1e-7, atol=1e-8, err_msg=f"{key} {field}")


if __name__ == "__main__":  # writes the answers the test compares with (run with the fit they should come from)
    ANSWERS.write_text(json.dumps({k: _as_json(v) for k, v in fixed_problems().items()}, indent=0))
