"""Camera geometry: projection round trips, resizing, look-at, camera_info YAML in and out."""

import numpy as np
import pytest

from robloc.camera import Intrinsics, invert_transform, look_at, transform_points
from robloc.errors import InputError


def test_kinect_default_and_scaling():
    k = Intrinsics.kinect_v2()
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (365.456, 365.456, 254.878, 205.395, 512, 424)
    half = k.scaled(256, 212)
    assert half.fx == pytest.approx(182.728) and half.size == (256, 212)
    # the same ray lands on the same place in both images (edges stay edges)
    p = np.array([[0.3, -0.2, 2.0]])
    u_full, u_half = k.project(p)[0], half.project(p)[0]
    np.testing.assert_allclose((u_full + 0.5) / 2 - 0.5, u_half, atol=1e-9)
    np.testing.assert_allclose(half.scaled(512, 424).K, k.K, atol=1e-9)


def test_project_unproject_round_trip(rng):
    k = Intrinsics(fx=922.4, fy=921.7, cx=644.6, cy=374.0, width=1280, height=720)
    p = rng.uniform([-1, -1, 0.5], [1, 1, 4], size=(5, 7, 3))
    px = k.project(p)
    assert px.shape == (5, 7, 2)
    np.testing.assert_allclose(k.unproject(px, p[..., 2]), p, atol=1e-12)
    behind = k.project(np.array([0.0, 0.0, -1.0]))
    assert np.all(np.isnan(behind)) and not k.in_image(behind)
    assert k.in_image(np.array([0.0, 0.0])) and not k.in_image(np.array([1280.0, 10.0]))


def test_look_at_points_the_camera():
    eye, target = np.array([2.0, 1.0, 1.5]), np.array([0.0, 0.2, 0.4])
    T = look_at(eye, target)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(transform_points(T, eye[None])[0], 0.0, atol=1e-12)
    t_cam = transform_points(T, target[None])[0]
    np.testing.assert_allclose(t_cam[:2], 0.0, atol=1e-12)
    assert t_cam[2] == pytest.approx(np.linalg.norm(target - eye))
    # world up appears up in the image (negative y)
    above = transform_points(T, (target + [0, 0, 0.5])[None])[0]
    assert above[1] < 0
    np.testing.assert_allclose(invert_transform(invert_transform(T)), T, atol=1e-12)
    rolled = look_at(eye, target, roll=0.2)
    np.testing.assert_allclose(transform_points(rolled, target[None])[0][:2], 0.0, atol=1e-12)
    straight_down = look_at([0, 0, 3], [0, 0, 0])
    assert np.all(np.isfinite(straight_down))
    with pytest.raises(InputError):
        look_at(eye, eye)


def test_yaml_round_trip(tmp_path):
    k = Intrinsics(fx=922.387, fy=921.733, cx=644.608, cy=374.035, width=1280, height=720)
    path = tmp_path / "camera.yaml"
    k.to_yaml(path)
    assert Intrinsics.from_yaml(path) == k


def test_reads_ros_and_opencv_yaml(tmp_path):
    ros = tmp_path / "ros.yaml"
    ros.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: cam\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 320, 0, 501, 240, 0, 0, 1]\n"
        "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\n"
    )
    assert Intrinsics.from_yaml(ros) == Intrinsics(500, 501, 320, 240, 640, 480)
    ros2 = tmp_path / "ros2.yaml"
    ros2.write_text("width: 640\nheight: 480\nk: [500, 0, 320, 0, 501, 240, 0, 0, 1]\nd: []\n")
    assert Intrinsics.from_yaml(ros2) == Intrinsics(500, 501, 320, 240, 640, 480)
    cv = tmp_path / "cv.yaml"
    cv.write_text(
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 500., 0., 320., 0., 501., 240., 0., 0., 1. ]\n"
    )
    assert Intrinsics.from_yaml(cv) == Intrinsics(500, 501, 320, 240, 640, 480)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("image_width: 640\nimage_height: 480\n", "no camera matrix"),
        ("camera_matrix: {data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n", "no image size"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {data: [1, 2]}\n", "9 numbers"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {data: [0, 0, 320, 0, 500, 240, 0, 0, 1]}\n", "positive"),
        ("image_width: [\n", "not valid YAML"),
        ("- just a list\n", "no camera_info mapping"),
    ],
)
def test_bad_yaml(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        Intrinsics.from_yaml(path)


def test_bad_intrinsics():
    with pytest.raises(InputError, match="positive"):
        Intrinsics(fx=-1, fy=300, cx=10, cy=10, width=20, height=20)
    with pytest.raises(InputError, match="positive"):
        Intrinsics(fx=300, fy=0, cx=10, cy=10, width=20, height=20)
    with pytest.raises(InputError, match="width"):
        Intrinsics(fx=300, fy=300, cx=10, cy=10, width=0, height=20)
    with pytest.raises(InputError, match="cannot read"):
        Intrinsics.from_yaml("/nonexistent/camera.yaml")


def test_distorted_camera_info_uses_the_projection_matrix(tmp_path):
    path = tmp_path / "ros.yaml"
    path.write_text(
        "image_width: 640\nimage_height: 480\n"
        "camera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 501, 240, 0, 0, 1]}\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0.1, -0.05, 0, 0, 0]}\n"
        "projection_matrix: {rows: 3, cols: 4, data: [480, 0, 318, 0, 0, 482, 238, 0, 0, 0, 1, 0]}\n"
    )
    assert Intrinsics.from_yaml(path) == Intrinsics(480, 482, 318, 238, 640, 480)  # what rectified images follow
    path.write_text(path.read_text().replace("[0.1, -0.05", "[x, -0.05"))
    with pytest.raises(InputError, match="distortion coefficients must be numbers"):
        Intrinsics.from_yaml(path)
