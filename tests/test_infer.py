"""Inference: any calibrated camera, the torch and ONNX back ends, the predict command and its bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from robloc.camera import Intrinsics, look_at, transform_points
from robloc.errors import InputError, RoblocError
from robloc.infer import Localiser, Prediction, export_onnx, read_image
from robloc.model import create_model, save_model
from robloc.render import Renderer
from robloc.robots import load_robot
from robloc.warp import canonical_warp
from robloc.weights import record_weights

CANONICAL = Intrinsics.kinect_v2().scaled(256, 212)
# a 1280x720 camera with fx = 922, at a quarter of its resolution (the same field of view, a faster test)
WIDE = Intrinsics(fx=922 / 4, fy=922 / 4, cx=640 / 4 - 0.375, cy=360 / 4 - 0.375, width=320, height=180)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("model") / "m"
    save_model(create_model("mocnn_tiny"), folder)
    export_onnx(create_model("mocnn_tiny"), folder / "unused.onnx")  # exporting twice is harmless
    return folder


def test_onnx_equals_torch(model_dir):
    loc = Localiser.load(model_dir)
    export_onnx(loc.model, model_dir / "model.onnx")
    onx = Localiser.load(model_dir, backend="onnx")
    x = np.random.default_rng(0).random((3, 3, 212, 256), dtype=np.float32)
    a, b = loc.forward(x), onx.forward(x)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-3, err_msg=k)
    image = np.random.default_rng(1).integers(0, 255, (180, 320, 3), dtype=np.uint8)
    # the network's output, not the fit's: on an untrained net's keypoints a 1e-4 difference may pick another start
    pa, pb = loc.predict(image, WIDE), onx.predict(image, WIDE)
    np.testing.assert_allclose(pa.raw_keypoints_cam, pb.raw_keypoints_cam, atol=1e-3)
    assert pa.mask.shape == (180, 320)


def test_other_camera_is_warped_into_the_canonical_one(model_dir):
    """The same scene seen by another lens, warped into the canonical camera, looks like the canonical render."""
    robot = load_robot("ur5")
    q = np.array([0.3, -1.2, 1.4, -1.2, -1.57, 0.0])
    T = look_at([1.8, 1.1, 1.0], [0.0, 0.0, 0.35])
    with Renderer(robot, CANONICAL) as r:
        canonical = r.render(q, T)
    with Renderer(robot, WIDE) as r:
        wide = r.render(q, T)
    loc = Localiser.load(model_dir)
    x, user, assumed = loc.preprocess(wide.rgb, WIDE)
    assert user == WIDE and not assumed
    warped = (x.transpose(1, 2, 0) * 255).astype(np.float64)
    # the wide camera sees less vertically: the rows it covers in the canonical image match the canonical render
    A = canonical_warp(WIDE, CANONICAL)
    rows = np.arange(CANONICAL.height)
    source_row = A[1, 1] * rows + A[1, 2]
    covered = (source_row >= 2) & (source_row <= WIDE.height - 3)
    diff = np.abs(warped[covered] - canonical.rgb[covered].astype(np.float64)).mean()
    assert diff < 12, diff
    outside = (source_row < -1) | (source_row > WIDE.height)
    assert outside.sum() > 40 and np.allclose(warped[outside], 128, atol=1)  # grey where the lens sees nothing
    # keypoints: the canonical pixel of a point maps to the user's pixel of the same point
    kp = transform_points(T, robot.keypoints(q))
    c_px, u_px = CANONICAL.project(kp), WIDE.project(kp)
    mapped = c_px @ A[:, :2].T + A[:, 2]
    np.testing.assert_allclose(mapped, u_px, atol=1e-9)


def test_prediction_fields_and_json(model_dir, tmp_path):
    loc = Localiser.load(model_dir)
    image = np.random.default_rng(2).integers(0, 255, (106, 128, 3), dtype=np.uint8)
    p = loc.predict(image)
    assert p.intrinsics_assumed and p.intrinsics.size == (128, 106)
    assert p.robot_type in ("ur3", "ur5", "ur10") and abs(sum(p.type_probs.values()) - 1) < 1e-5
    assert p.keypoints_cam.shape == (8, 3) and p.keypoints_px.shape == (8, 2) and p.mask.shape == (106, 128)
    np.testing.assert_allclose(p.base_cam, p.keypoints_cam[0])
    d = p.to_json()
    assert set(d) >= {"robot_type", "type_probs", "base_cam", "keypoints_cam", "keypoints_px", "keypoint_names"}
    json.dumps(d)
    batch = loc.predict([image, Image.fromarray(image)])
    assert len(batch) == 2
    with pytest.raises(InputError, match="not one this model knows"):
        loc.predict(image, robot="ur7")


def _network_saying(loc: Localiser, keypoints_cam: np.ndarray):
    """A stand-in for the network's forward pass whose keypoints are these (canonical camera frame)."""
    forward = loc.forward

    def fixed(batch):
        out = forward(batch)
        out["base"][:] = keypoints_cam[0]
        out["joints"][:] = keypoints_cam[1:]
        return out

    return fixed


def test_a_given_robot_type_is_fitted_with_its_own_kinematics(model_dir, monkeypatch):
    loc = Localiser.load(model_dir)
    ur5 = load_robot("ur5")
    seen = transform_points(
        look_at([1.6, -1.2, 1.0], [0.0, 0.0, 0.4]), ur5.keypoints(np.array([0.3, -1.2, 1.4, -1.0, 1.2, 0.0]))
    )
    monkeypatch.setattr(loc, "forward", _network_saying(loc, seen))
    image = np.full((212, 256, 3), 90, np.uint8)
    guessed = loc.predict(image, loc.canonical)
    distance = {}
    for robot in ("ur3", "ur10"):
        given = loc.predict(image, loc.canonical, robot=robot)
        distance[robot] = np.linalg.norm(given.base_cam)
        assert given.robot_type == robot and given.robot_type_given and not guessed.robot_type_given
        assert given.type_probs == guessed.type_probs and given.to_json()["robot_type_given"] is True
        np.testing.assert_allclose(
            given.keypoints_cam,
            transform_points(given.T_cam_base, load_robot(robot).keypoints(given.joint_angles)),
            atol=1e-9,
        )
    assert distance["ur10"] > distance["ur3"]  # the same image, a bigger robot: farther away


def test_keypoints_too_few_to_fit_leave_the_raw_output_marked_unfitted(model_dir, monkeypatch):
    loc = Localiser.load(model_dir)
    monkeypatch.setattr(loc, "forward", _network_saying(loc, np.tile([0.1, 0.2, -1.0], (8, 1))))
    p = loc.predict(np.full((106, 128, 3), 90, np.uint8))
    assert p.joint_angles is None and p.T_cam_base is None and p.fit_residual_px is None
    np.testing.assert_allclose(p.keypoints_cam, p.raw_keypoints_cam)


@pytest.mark.slow
def test_predict_command_and_bad_input(model_dir, tmp_path):
    good = tmp_path / "good.png"
    Image.fromarray(np.random.default_rng(3).integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(good)
    not_image = tmp_path / "notes.jpg"
    not_image.write_text("hello")
    (tmp_path / "empty.png").write_bytes(b"")
    Image.fromarray(np.zeros((200, 200, 3), np.uint8) + 90).save(tmp_path / "full.jpg")
    (tmp_path / "truncated.jpg").write_bytes((tmp_path / "full.jpg").read_bytes()[:300])
    Image.fromarray(np.zeros((1, 1, 3), np.uint8)).save(tmp_path / "tiny.png")
    Image.fromarray(np.full((120, 160), 100, np.uint8)).save(tmp_path / "grey.png")
    Image.fromarray(np.full((120, 160, 4), 100, np.uint8)).save(tmp_path / "rgba.png")
    Image.fromarray(np.full((120, 160), 40000, np.uint16)).save(tmp_path / "deep.png")
    expected = {
        "notes.jpg": "not a readable image",
        "empty.png": "not a readable image",
        "truncated.jpg": "not a readable image",
        "tiny.png": "too small",
        "grey.png": "grayscale",
        "rgba.png": "alpha",
        "deep.png": "16-bit",
    }
    inputs = [str(tmp_path / n) for n in expected]
    out = tmp_path / "out"
    r = run_cli("predict", str(good), *inputs, "--model", str(model_dir), "--out", str(out))
    assert r.returncode == 2
    assert (out / "good.json").is_file() and (out / "good.overlay.png").is_file()  # the good one is done
    assert r.stdout.startswith("good.png: ")
    errors = r.stderr.strip().splitlines()
    assert "Traceback" not in r.stderr and len(errors) == len(expected), r.stderr
    for line, (name, words) in zip(errors, expected.items(), strict=True):
        assert line.startswith("robloc: error: ") and name in line and words in line, line
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("image_width: [\n")
    r = run_cli("predict", str(good), "--model", str(model_dir), "--out", str(out), "--intrinsics", str(bad_yaml))
    assert r.returncode == 2 and "not valid YAML" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("predict", str(good), "--model", str(model_dir), "--out", str(out), "--intrinsics", "missing.yaml")
    assert r.returncode == 2 and "missing.yaml" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("predict", str(good), "--model", str(model_dir), "--out", str(out), "--robot", "ur7")
    assert r.returncode == 2 and "--robot 'ur7'" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("predict", str(good), "--model", str(tmp_path / "nomodel"), "--out", str(out))
    assert r.returncode == 2 and "model.json" in r.stderr
    wrong = tmp_path / "cam.yaml"
    Intrinsics(fx=100, fy=100, cx=50, cy=40, width=100, height=80).to_yaml(wrong)
    r = run_cli("predict", str(good), "--model", str(model_dir), "--out", str(out), "--intrinsics", str(wrong))
    assert r.returncode == 2 and "160x120" in r.stderr
    corrupt = tmp_path / "corrupt"
    shutil.copytree(model_dir, corrupt)
    (corrupt / "model.safetensors").write_bytes(b"\x00" * 64)
    record_weights(corrupt)  # its model.json says so: past the sha256 check, to the reading
    other_arch = tmp_path / "other_arch"
    shutil.copytree(model_dir, other_arch)
    meta = json.loads((other_arch / "model.json").read_text())
    meta["config"]["arch"] = "transformer"
    (other_arch / "model.json").write_text(json.dumps(meta))
    other_widths = tmp_path / "other_widths"
    save_model(create_model("mocnn"), other_widths)
    (other_widths / "model.safetensors").write_bytes((model_dir / "model.safetensors").read_bytes())
    record_weights(other_widths)
    for folder, words in ((corrupt, "corrupt"), (other_arch, "unknown architecture"), (other_widths, "do not fit")):
        r = run_cli("predict", str(good), "--model", str(folder), "--out", str(out))
        assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_api_refuses_what_the_network_never_saw_and_a_batch_goes_on(model_dir):
    loc = Localiser.load(model_dir)
    colour = np.random.default_rng(4).integers(0, 255, (106, 128, 3), dtype=np.uint8)
    refused = {
        "grayscale": Image.fromarray(colour[..., 0]),
        "alpha": Image.fromarray(np.dstack([colour, colour[..., :1]])),
        "16-bit": Image.fromarray(colour[..., 0].astype(np.uint16) * 200),
        "uint8": colour.astype(np.float32),
    }
    for words, image in refused.items():
        with pytest.raises(InputError, match=words):
            loc.predict(image)
    assert read_image(Image.fromarray(colour).convert("P")).shape == colour.shape  # palette: colour, converted
    results = loc.predict([colour, refused["grayscale"], Image.fromarray(colour)])
    assert isinstance(results[0], Prediction) and isinstance(results[2], Prediction)
    assert isinstance(results[1], RoblocError) and "grayscale" in str(results[1])


@pytest.mark.slow
def test_bench_command(model_dir):
    r = run_cli("bench", "--model", str(model_dir), "--repeats", "5")
    assert r.returncode == 0, r.stderr
    assert "torch" in r.stdout and "onnx" in r.stdout and "ms median" in r.stdout and "cores" in r.stdout


@pytest.mark.parametrize("name", ["kpnet_tiny", "cropnet_tiny", "cropnet_efflite0", "mocnn_tiny"])
def test_batch_norms_folded_for_inference_compute_the_same_function(name):
    import torch

    from robloc.model import model_config
    from robloc.model.fold import fold_batch_norms

    cfg = model_config(name)
    if cfg.widths.get("backbone") == "efflite0":  # no ImageNet weights needed: the function is what is checked
        cfg.widths["backbone_widths"] = {**cfg.widths["backbone_widths"], "pretrained": False}
    model = create_model(cfg)
    generator = torch.Generator().manual_seed(0)
    for m in model.modules():  # batch statistics that are not the identity, so folding them changes the weights
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=generator) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=generator) + 0.5)
    model.eval()
    w, h = model.config.input_size
    args = [torch.rand(2, 3, h, w, generator=generator)]
    if getattr(model, "takes_camera", False):
        args.append(torch.tensor([[2.0 * w, 2.0 * w, w / 2, h / 2]] * 2))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    folded = fold_batch_norms(model)
    with torch.no_grad():
        want, got = model(*args), folded(*args)
    for key in want:
        assert torch.allclose(want[key], got[key], atol=1e-4, rtol=1e-4), key
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # the model given is untouched
    left = sum(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert left < sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    if cfg.arch != "mocnn":  # the two-stage networks' every batch norm follows a convolution
        assert left == 0


def test_a_photo_too_large_to_look_at_whole_is_answered_reduced_in_its_own_pixels(monkeypatch):
    """Over MAX_IMAGE_PIXELS a photo is looked at reduced by an integer factor, the intrinsics with it, and the
    answer given in the photo's own pixels: the same as looking at the reduced photo, mapped back."""
    import robloc.images as images

    monkeypatch.setattr(images, "MAX_IMAGE_PIXELS", 100_000)  # a 640x480 photo stands for a 9000x6000 one
    assert images.reduction(640, 480) == 2 and images.reduction(300, 300) == 1
    rng = np.random.default_rng(5)
    big = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    K = Intrinsics(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)
    loc = Localiser.from_pretrained()
    p = loc.predict(big, K)
    small = images.reduced(big, 2)
    q = loc.predict(small, K.scaled(320, 240))
    assert p.extra["reduced_to"] == [320, 240] and p.intrinsics == K and p.mask.shape == (480, 640)
    np.testing.assert_allclose(p.keypoints_px, (q.keypoints_px + 0.5) * 2 - 0.5)
    np.testing.assert_allclose(p.keypoints_cam, q.keypoints_cam)


def test_crops_of_one_zoom_share_one_area_filter_and_are_the_same_pixels():
    """``warp_image(..., shrunk=)``: crops that shrink the image alike (the type vote's shifted views) filter it
    once; every crop is the pixels it is without the sharing."""
    from robloc.infer.stages import crop_camera, shifted_boxes
    from robloc.warp import warp_image

    rng = np.random.default_rng(2)
    image = rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    K = Intrinsics(fx=920.0, fy=920.0, cx=639.5, cy=359.5, width=1280, height=720)
    box = np.array([300.0, 100.0, 800.0, 650.0])  # 550 px: a 160 px crop shrinks it more than twice
    shrunk: dict = {}
    for b in [box, *shifted_boxes(box, (0.06,))]:
        crop, _ = crop_camera(b, K, 160, 1.4, 24.0)
        np.testing.assert_array_equal(warp_image(image, K, crop, shrunk=shrunk), warp_image(image, K, crop))
    assert len(shrunk) == 1


def test_an_exported_same_padding_is_folded_into_its_convolution(tmp_path):
    """TensorFlow's "same" padding of a strided convolution exports as a Pad before it; the export folds it into
    the convolution's own pads (``robloc.infer.onnx._fold_pads``): no Pad is left, the answers are the same."""
    import onnx
    import onnxruntime as ort
    import torch

    from robloc.infer.onnx import _fold_pads
    from robloc.model.backbone import SameConv2d

    torch.manual_seed(0)
    net = torch.nn.Sequential(SameConv2d(4, 4, 3, stride=2, groups=4), torch.nn.ReLU(), SameConv2d(4, 2, 5, stride=2))
    x = torch.rand(1, 4, 21, 16)
    path = tmp_path / "net.onnx"
    torch.onnx.export(net.eval(), (x,), str(path), input_names=["x"], opset_version=17, dynamo=False)
    assert any(n.op_type == "Pad" for n in onnx.load(str(path)).graph.node)  # what the tracer writes
    _fold_pads(path)
    graph = onnx.load(str(path)).graph
    assert not any(n.op_type == "Pad" for n in graph.node)
    pads = [list(a.ints) for n in graph.node if n.op_type == "Conv" for a in n.attribute if a.name == "pads"]
    assert pads == [[1, 0, 1, 1], [2, 1, 2, 2]]  # (top, left, bottom, right): an odd extra row or column after
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})[0]
    np.testing.assert_allclose(got, net(x).detach().numpy(), atol=1e-5)
