"""The shipped default model: it loads from the package, says how it was made, and serves other cameras."""

import json

import numpy as np
import pytest

from robloc.camera import Intrinsics, look_at
from robloc.infer import Localiser
from robloc.model import shipped_model_dir
from robloc.render import Renderer
from robloc.robots import load_robot

# the camera of the real photographs robloc is judged on: 1280x720, fx about 922
HD = Intrinsics(fx=922.0, fy=922.0, cx=639.5, cy=359.5, width=1280, height=720)


@pytest.fixture(scope="module")
def loc() -> Localiser:
    return Localiser.from_pretrained()


def test_it_ships_small_and_documented(loc):
    folder = shipped_model_dir()
    size = sum(f.stat().st_size for f in folder.iterdir())
    assert size <= 20e6, size
    card = (folder / "MODEL_CARD.md").read_text()
    meta = json.loads((folder / "model.json").read_text())["card"]
    assert meta["command"] in card and f"seed {meta['test_data']['seed']}" in card
    assert meta["test_data"]["seed"] != meta["train_data"]["seed"] and meta["trained"]["wall_s"] > 0
    assert f"{meta['evaluation']['joint_error_cm']:.2f} cm" in card


def test_another_lens_gives_the_same_3d_answers_within_the_models_error(loc):
    """The same scene seen by the canonical camera and by a 1280x720 lens with fx = 922 (its image warped into
    the canonical camera, grey bands and all): the 3D answers agree to within the model's own error."""
    error_m = json.loads((shipped_model_dir() / "model.json").read_text())["card"]["evaluation"]["joint_error_cm"]
    error_m /= 100
    canonical = loc.canonical
    robot = load_robot("ur10")
    differences = []
    for q, eye in (
        ([0.4, -1.3, 1.5, -1.4, -1.57, 0.0], [2.0, 1.2, 1.1]),
        ([-0.8, -1.9, 1.2, -0.6, 1.2, 0.5], [-1.6, 1.8, 1.4]),
    ):
        T = look_at(eye, [0.0, 0.0, 0.5])
        with Renderer(robot, canonical) as r:
            a = r.render(np.array(q), T).rgb
        with Renderer(robot, HD) as r:
            b = r.render(np.array(q), T).rgb
        pa, pb = loc.predict(a, canonical, fit=False), loc.predict(b, HD, fit=False)
        assert pb.mask.shape == (720, 1280) and np.isfinite(pb.keypoints_px).all()
        differences.append(np.linalg.norm(pa.keypoints_cam - pb.keypoints_cam, axis=1).mean())
        fitted = loc.predict(b, HD, joint_angles=np.array(q))  # the controller's angles: only the camera pose
        assert fitted.joint_angles_given and fitted.T_cam_base.shape == (4, 4)
    assert np.mean(differences) < error_m, (differences, error_m)


def test_the_onnx_back_end_of_the_shipped_model_is_exported_once_into_the_cache(loc, tmp_path, monkeypatch):
    monkeypatch.setenv("ROBLOC_CACHE", str(tmp_path))
    onnx = Localiser.from_pretrained(backend="onnx")
    exported = list((tmp_path / "onnx").glob("*.onnx"))
    assert len(exported) == 1
    x = np.random.default_rng(0).random((2, 3, 212, 256), dtype=np.float32)
    a, b = loc.forward(x), onnx.forward(x)
    for name in a:
        np.testing.assert_allclose(a[name], b[name], atol=1e-3, err_msg=name)
    again = Localiser.from_pretrained(backend="onnx")  # the cached file is used, not written again
    assert again.backend == "onnx" and list((tmp_path / "onnx").glob("*.onnx")) == exported
