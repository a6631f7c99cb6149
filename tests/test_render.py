"""Rendering: the mask, depth and occlusion flags agree with the geometry, frame after frame."""

import cv2
import numpy as np
import pytest
from conftest import random_q

from robloc.camera import Intrinsics, look_at, transform_points
from robloc.errors import InputError, RenderBackendError
from robloc.groundtruth import frame_labels
from robloc.render import Renderer, SceneConfig, gl
from robloc.render.sample import orbit_eye
from robloc.robots import ROBOT_NAMES, load_robot

SMALL = Intrinsics.kinect_v2().scaled(256, 212)
WIDE_NONSQUARE = Intrinsics(fx=230.0, fy=228.5, cx=161.0, cy=88.0, width=320, height=180)


def make_renderer(name, intrinsics=SMALL, **scene):
    try:
        return Renderer(load_robot(name), intrinsics, SceneConfig(**scene))
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")


@pytest.fixture(scope="module")
def alone():
    """One renderer per robot (and one with non-square pixels), robot alone: no floor."""
    renderers = {name: make_renderer(name, floor=False) for name in ROBOT_NAMES}
    renderers["ur5_nonsquare"] = make_renderer("ur5", WIDE_NONSQUARE, floor=False)
    yield renderers
    for r in renderers.values():
        r.close()


def random_camera(robot, rng):
    target = rng.uniform(-0.3, 0.3, 3) * robot.reach + [0, 0, 0.3 * robot.reach]
    eye = orbit_eye(target, rng.uniform(0, 360), rng.uniform(-10, 70), rng.uniform(1.0, 3.0))
    return look_at(eye, target, roll=rng.uniform(-0.2, 0.2))


def test_mujoco_kinematics_equal_robloc(alone, rng):
    import mujoco

    for name in ROBOT_NAMES:
        r = alone[name]
        q = random_q(r.robot, rng)
        r.set_pose(q)
        R, p = r.robot.frame_poses(q)
        for i, f in enumerate(r.robot.chain.frames):
            body = mujoco.mj_name2id(r.model, mujoco.mjtObj.mjOBJ_BODY, "robot/" + f.name)
            np.testing.assert_allclose(r.data.xpos[body], p[i], atol=1e-9)
            np.testing.assert_allclose(r.data.xmat[body].reshape(3, 3), R[i], atol=1e-9)


def test_keypoints_project_inside_mask(alone, rng):
    kernel = np.ones((5, 5), np.uint8)  # dilation by 2 px
    checked = 0
    for i in range(100):
        key = [*ROBOT_NAMES, "ur5_nonsquare"][i % 4]
        r = alone[key]
        q = random_q(r.robot, rng)
        T = random_camera(r.robot, rng)
        frame = r.render(q, T)
        assert frame.rgb.shape == (r.intrinsics.height, r.intrinsics.width, 3)
        labels = frame_labels(r.robot, q, T, r.intrinsics, frame)
        dilated = cv2.dilate(frame.mask.astype(np.uint8), kernel).astype(bool)
        for k in np.flatnonzero(labels.in_image):
            u, v = np.clip(
                np.round(labels.keypoints_px[k]).astype(int), 0, [r.intrinsics.width - 1, r.intrinsics.height - 1]
            )
            assert dilated[v, u], f"frame {i} ({key}): keypoint {labels.keypoint_names[k]} at {(u, v)} off the mask"
            checked += 1
        assert not labels.occluded.any() or frame.mask.any()
    assert checked > 400


def test_mask_empty_when_looking_away_and_changes_with_pose(alone):
    r = alone["ur5"]
    q = np.array([0.0, -1.2, 1.2, -1.0, -1.57, 0.0])
    away = look_at([1.5, 0.0, 0.8], [4.0, 0.0, 0.8])
    assert not r.render(q, away).mask.any()
    T = look_at([1.6, 1.0, 0.9], [0.0, 0.0, 0.35])
    a = r.render(q, T).mask
    b = r.render(q + [0.8, 0.3, 0, 0, 0, 0], T).mask
    assert a.any() and b.any()
    assert (a != b).sum() > 100


def test_occlusion_behind_own_upper_arm(alone):
    r = alone["ur5"]
    robot = r.robot
    q = np.array([0.0, -1.0, 1.6, 0.0, 0.0, 0.0])
    kp = robot.keypoints(q)
    names = robot.keypoint_names
    wrist = kp[names.index("wrist_1")]
    R, p = robot.frame_poses(q)
    link = robot.chain.index("upper_arm_link")
    upper_arm_mid = p[link] + R[link][:, 2] * 0.2125  # halfway along the tube, on its axis (link z)
    direction = (upper_arm_mid - wrist) / np.linalg.norm(upper_arm_mid - wrist)
    behind = look_at(upper_arm_mid + 2.0 * direction, wrist)  # the upper arm lies between camera and wrist
    labels = frame_labels(robot, q, behind, r.intrinsics, r.render(q, behind))
    assert labels.in_image[names.index("wrist_1")]
    assert labels.occluded[names.index("wrist_1")]
    front = look_at(wrist - 2.0 * direction, wrist)  # the other side: nothing between camera and wrist
    labels = frame_labels(robot, q, front, r.intrinsics, r.render(q, front))
    assert labels.in_image[names.index("wrist_1")]
    assert not labels.occluded[names.index("wrist_1")]


def test_depth_is_metric():
    r = make_renderer("ur3", SMALL)  # with the floor (its top face 1 mm below the base)
    try:
        T = look_at([2.0, 2.0, 1.5], [2.0, 2.0, 0.0], up=(0, 1, 0))
        frame = r.render(np.zeros(6), T)
        cy, cx = round(SMALL.cy), round(SMALL.cx)
        assert frame.depth[cy, cx] == pytest.approx(1.501, abs=2e-3)
        assert not frame.mask.any()
        # depth at the base keypoint equals the distance to the robot's surface, in front of the keypoint
        q = np.array([0.0, -1.2, 1.2, -1.0, -1.57, 0.0])
        T = look_at([1.0, 0.8, 0.9], [0.0, 0.0, 0.2])
        frame = r.render(q, T)
        kp_cam = transform_points(T, r.robot.keypoints(q))
        u, v = np.round(SMALL.project(kp_cam[1])).astype(int)
        assert kp_cam[1, 2] - 0.1 < frame.depth[v, u] < kp_cam[1, 2]
        assert np.isfinite(frame.depth[-1]).all()  # the floor at the bottom of the image
        assert np.isinf(frame.depth[0]).all()  # the sky at the top is no surface: infinitely far
    finally:
        r.close()


def test_bad_input(alone):
    r = alone["ur5"]
    T = look_at([1.5, 1.0, 0.9], [0.0, 0.0, 0.35])
    with pytest.raises(InputError, match="finite"):
        r.render([0, 0, np.nan, 0, 0, 0], T)
    with pytest.raises(InputError, match="6 joints"):
        r.render([0, 0, 0], T)
    with pytest.raises(InputError, match="inside the robot"):
        r.render(np.zeros(6), look_at([0.0, 0.0, 0.05], [1.0, 0.0, 0.05]))
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(InputError, match="rotation"):
        r.render(np.zeros(6), bad)


def test_backend_choice(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "bogus")
    with pytest.raises(RenderBackendError, match="egl or osmesa"):
        gl.configure_backend()
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    with pytest.raises(RenderBackendError, match="conflicts"):
        gl.configure_backend()


def test_props_moved_after_compiling_still_collide():
    """Randomisation moves props after the model is built; the contact check must see them where they are."""
    try:
        r = Renderer(load_robot("ur5"), SMALL, SceneConfig(collision=True, spare_props=2))
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")
    with r:
        import mujoco

        q = np.array([0.0, -1.2, 1.2, -1.0, -1.57, 0.0])
        r.set_pose(q)
        assert not r.robot_contacts()
        elbow = r.robot.keypoints(q)[r.robot.keypoint_names.index("elbow")]
        g = mujoco.mj_name2id(r.model, mujoco.mjtObj.mjOBJ_GEOM, "prop0")
        r.model.geom_pos[g] = elbow
        r.model.geom_size[g] = (0.1, 0.1, 0.1)
        r.model.geom_aabb[g] = (0, 0, 0, 0.1, 0.1, 0.1)
        r.model.geom_rbound[g] = 0.18
        assert any(other == "prop0" for _, other in r.robot_contacts())


def test_props_and_tool_parts_are_posed_from_their_own_position_and_turn():
    """MuJoCo's compiler marks a geom built at its body's frame so that its pose is copied from the body's; the
    randomiser moves and turns props and tool parts after compiling, so they must be posed from their own (a
    wall turned 90 degrees about z is drawn turned)."""
    import math

    import mujoco

    from robloc.dataset.presets import preset_config
    from robloc.render.randomise import Prop, SceneRandomiser, _yaw_quat

    rcfg = preset_config("workcell").randomisation
    renderer = Renderer(load_robot("ur5"), Intrinsics.kinect_v2().scaled(64, 53), rcfg.scene_config())
    randomiser = SceneRandomiser(renderer, rcfg)
    g = randomiser._place(Prop("box", (0.05, 3.0, 1.0), (2.0, 1.0, 0.5), _yaw_quat(math.pi / 2), "wall"))
    mujoco.mj_kinematics(renderer.model, renderer.data)
    R = renderer.data.geom_xmat[g].reshape(3, 3)
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(renderer.data.geom_xpos[g], (2.0, 1.0, 0.5))
    renderer.close()
