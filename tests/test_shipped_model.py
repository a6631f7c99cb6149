"""The shipped default model: two stages that load from the package, say how they were made, serve other
cameras, and say so when there is no robot."""

import json

import numpy as np
import pytest

from robloc.camera import Intrinsics, look_at
from robloc.infer import Localiser
from robloc.render import Renderer
from robloc.robots import load_robot
from robloc.weights import shipped_model_dir

# The thresholds on what the shipped models answer come from their cards' figures (model.json "card" ->
# "evaluation"), each with its tolerance stated where it is used, so a re-ship with its new card moves them along.


def card_figures(name: str = "default") -> dict[str, float]:
    """The shipped model ``name``'s headline figures on its card's unseen test set."""
    return json.loads((shipped_model_dir(name) / "model.json").read_text())["card"]["evaluation"]


# the camera of the real photographs robloc is judged on: 1280x720, fx about 922
HD = Intrinsics(fx=922.0, fy=922.0, cx=639.5, cy=359.5, width=1280, height=720)
KINECT = Intrinsics.kinect_v2()


@pytest.fixture(scope="module")
def loc() -> Localiser:
    return Localiser.from_pretrained()


def test_it_ships_small_and_documented(loc):
    folder = shipped_model_dir()
    assert loc.two_stage
    size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
    assert size <= 30e6, size  # the sim-to-real issue's limit (20.2 MB: the type branch in float16)
    for f in folder.rglob("*"):
        assert f.stat().st_size < 20e6, f  # the repository's limit for one tracked file
    card = (folder / "MODEL_CARD.md").read_text()
    meta = json.loads((folder / "model.json").read_text())["card"]
    assert meta["command"] in card and f"seed {meta['test_data']['seed']}" in card
    assert meta["test_data"]["seed"] != meta["close_train_data"]["seed"] and meta["close_trained"]["wall_s"] > 0
    assert f"{meta['evaluation']['joint_error_cm']:.2f} cm" in card
    for stage in ("finder", "close"):  # no machine's absolute paths in what ships
        record = json.loads((folder / stage / "model.json").read_text())
        for data in [record["data"], *record.get("more_data", [])]:
            assert not data["path"].startswith("/"), data


def test_another_lens_gives_the_same_3d_answers_within_the_models_error(loc):
    """The same scene seen by the Kinect V2 and by a 1280x720 lens with fx = 922: the 3D answers agree to within
    the model's own error. The robot type is given: the lens's geometry is what is tested (the first scene's 1280x720
    view is a close call between UR10 and UR5, whose metres differ by their size ratio)."""
    error_m = card_figures()["joint_error_cm"] / 100  # tolerance: the model's own mean joint error
    robot = load_robot("ur10")
    differences = []
    for q, eye in (
        ([0.4, -1.3, 1.5, -1.4, -1.57, 0.0], [2.0, 1.2, 1.1]),
        ([-0.8, -1.9, 1.2, -0.6, 1.2, 0.5], [-1.6, 1.8, 1.4]),
    ):
        T = look_at(eye, [0.0, 0.0, 0.5])
        with Renderer(robot, KINECT) as r:
            a = r.render(np.array(q), T).rgb
        with Renderer(robot, HD) as r:
            b = r.render(np.array(q), T).rgb
        pa, pb = loc.predict(a, KINECT, fit=False, robot="ur10"), loc.predict(b, HD, fit=False, robot="ur10")
        assert pa.robot_found and pb.robot_found
        assert pb.mask.shape == (720, 1280) and np.isfinite(pb.keypoints_px).all()
        differences.append(np.linalg.norm(pa.keypoints_cam - pb.keypoints_cam, axis=1).mean())
        fitted = loc.predict(b, HD, joint_angles=np.array(q))  # the controller's angles: only the camera pose
        assert fitted.joint_angles_given and fitted.T_cam_base.shape == (4, 4)
    assert np.mean(differences) < error_m, (differences, error_m)


def test_no_robot_in_view_is_said(loc):
    """The robot's own scene with the camera turned away from it: no robot found, nothing invented."""
    with Renderer(load_robot("ur5"), KINECT) as r:
        rgb = r.render(np.array([0.4, -1.3, 1.5, -1.4, -1.57, 0.0]), look_at([1.5, 0.8, 1.0], [4.0, 3.0, 0.6])).rgb
    p = loc.predict(rgb, KINECT)
    assert not p.robot_found and p.robot_type is None and not p.mask.any()


@pytest.mark.slow
def test_the_onnx_back_end_of_the_shipped_model_is_exported_once_into_the_cache(loc, tmp_path, monkeypatch):
    monkeypatch.setenv("ROBLOC_CACHE", str(tmp_path))
    onnx = Localiser.from_pretrained(backend="onnx")
    exported = sorted((tmp_path / "onnx").glob("*.onnx"))
    assert len(exported) == 4  # a graph per stage, and the close look's two parts (robloc.infer.onnx.CLOSE_PARTS)
    x = np.random.default_rng(0).random((2, 3, 212, 256), dtype=np.float32)
    a, b = loc.forward(x), onnx.forward(x)
    for name in a:
        np.testing.assert_allclose(a[name], b[name], atol=1e-3, err_msg=name)
    crops = np.random.default_rng(1).random((2, 3, 160, 160), dtype=np.float32)
    cams = np.array([[700.0, 700.0, 80.0, 80.0]] * 2, np.float32)
    a, b = loc.forward_close(crops, cams), onnx.forward_close(crops, cams)
    for name in ("keypoints_px", "keypoint_depth", "mask_logits", "type_logits", "keypoint_confidence"):
        np.testing.assert_allclose(a[name], b[name], atol=2e-3, rtol=1e-3, err_msg=name)
    # the looks that read less run graphs that compute less, and read what the whole graph reads
    assert set(onnx._close_parts) == {"untyped", "type"} and onnx._skips_type
    np.testing.assert_allclose(loc.close_types(crops, cams), onnx.close_types(crops, cams), atol=2e-3, rtol=1e-3)
    a, b = loc._untyped_close(crops, cams), onnx._untyped_close(crops, cams)
    for name in ("keypoints_px", "keypoint_depth", "mask_logits", "type_logits", "keypoint_confidence"):
        np.testing.assert_allclose(a[name], b[name], atol=2e-3, rtol=1e-3, err_msg=name)
    again = Localiser.from_pretrained(backend="onnx")  # the cached files are used, not written again
    assert again.backend == "onnx" and sorted((tmp_path / "onnx").glob("*.onnx")) == exported


@pytest.mark.slow
def test_the_paper_model_ships_small_with_its_card_and_reads_the_papers_recordings(tmp_path):
    """The MO-CNN of the paper's reproduction (`make paper PAPER_MOTION=stepped`): under 10 MB, its card says how
    it was made and scored, and on a few frames of the paper's recordings (the same tripods, seed 0, coarser
    sweeps than it trained on) it finds the robot, its type and its base."""
    from robloc.dataset.generate import generate
    from robloc.dataset.presets import preset_config
    from robloc.evaluate import evaluate

    folder = shipped_model_dir("paper")
    assert (folder / "model.safetensors").stat().st_size < 10e6
    meta = json.loads((folder / "model.json").read_text())
    card = (folder / "MODEL_CARD.md").read_text()
    assert meta["config"]["arch"] == "mocnn" and meta["card"]["command"] in card
    assert meta["card"]["test_data"]["held_out_of_split"] == "random" and "the paper's protocol" in card
    assert f"{meta['card']['evaluation']['joint_error_cm']:.2f} cm" in card
    assert not json.dumps(meta).count('"/')  # no machine's absolute paths
    data = tmp_path / "paper"
    generate(preset_config("paper", frames=45, motion="stepped"), data, seed=0, progress=False)
    m = evaluate("paper", data, tmp_path / "report", part="all", progress=False, fit=False)
    # The recordings' tripods and programs are the ones it trained on, their labs not: its training data were
    # rendered with every prop unturned (docs/datasets.md, "Props and tool parts are posed from their own turn"),
    # these with the walls and furniture turned as meant: type 100 %, base 5.85 cm, IoU 0.82 (on the unturned
    # labs it memorised: base 1.96 cm, IoU 0.86; its joints, 25.7 cm on poses it never saw, are the random
    # split's near-copies at work: docs/paper-reproduction.md). Against its card's figures on its random split's
    # test part (type 100 %, base 0.30 cm, IoU 0.92) the turned labs cost type 0, base +5.5 cm, IoU -0.10: the
    # tolerances below are those with room
    card = card_figures("paper")
    assert m["type_accuracy"] >= card["type_accuracy"] - 0.05, (m, card)
    assert m["base_error_cm"] < card["base_error_cm"] + 7.5 and m["mask_iou"] > card["mask_iou"] - 0.3, (m, card)


def test_a_crop_that_cut_an_upright_arm_is_grown_to_hold_it_and_render_and_compare_checks_the_answer(loc):
    """A UR3 straight up, the close look started from a box that holds only its lower half (what a finder does to a
    tall arm): the grown crop takes in the rest of it, and render and compare answers with a silhouette on the
    robot and a quality score."""
    robot = load_robot("ur3")
    q = np.array([0.3, -1.5708, 0.0, -1.5708, 0.0, 0.0])  # the upper arm and forearm straight up
    T = look_at([1.3, 0.6, 0.5], [0.0, 0.0, 0.35])
    with Renderer(robot, KINECT) as r:
        frame = r.render(q, T)
    v, u = np.nonzero(frame.mask)
    half = np.array([u.min(), (v.min() + v.max()) / 2, u.max(), v.max()], dtype=np.float64)  # the lower half
    held = {}
    for tries in (0, 2):
        loc.configure(grow_tries=tries)
        reading = loc.read(frame.rgb, KINECT, box=half)
        u0, v0, u1, v1 = reading.box
        held[tries] = frame.mask[max(0, int(v0)) : int(v1), max(0, int(u0)) : int(u1)].sum() / frame.mask.sum()
    loc.use("default")  # as loaded: the crop grows with render and compare
    assert held[0] < 0.9 and held[2] > 0.97, held
    refined = Localiser.from_pretrained(refine=True)
    p = refined.predict(frame.rgb, KINECT, robot="ur3")
    iou = (p.silhouette & frame.mask).sum() / (p.silhouette | frame.mask).sum()
    # tolerance: within 0.25 of the card's mean mask IoU on its test set (0.76 as shipped; this arm: 0.79)
    assert iou > card_figures()["mask_iou"] - 0.25, iou
    assert 0 < p.quality <= 1 and p.trusted_keypoints.sum() >= 4, p.quality


def test_the_shipped_models_answer_from_their_own_saved_settings_whatever_the_codes_defaults(request):
    """Every shipped model.json holds its inference settings whole, each preset (``robloc.infer.settings``), and
    its card describes them; a default retuned in code then changes no shipped answer."""
    from dataclasses import fields

    from robloc.infer.settings import PRESETS, InferenceSettings

    every = {f.name for f in fields(InferenceSettings)}
    for name in ("default", "paper"):
        top = json.loads((shipped_model_dir(name) / "model.json").read_text())
        assert set(top["inference"]) == set(PRESETS)
        assert all(set(top["inference"][p]) == every for p in PRESETS), name
        assert top["card"]["inference"] == top["inference"]["default"]
    robot = load_robot("ur5")
    with Renderer(robot, KINECT) as r:
        rgb = r.render(np.array([0.4, -1.3, 1.5, -1.4, -1.57, 0.0]), look_at([1.6, 1.0, 1.0], [0.0, 0.0, 0.4])).rgb

    def answers() -> dict:
        out = {}
        for name, preset in (("default", "default"), ("default", "fast"), ("default", "refined"), ("paper", "default")):
            loc = Localiser.from_pretrained(name).use(preset)
            out[name, preset] = {k: v for k, v in loc.predict(rgb, KINECT).to_json().items() if k != "time_ms"}
        return out

    before = answers()
    changed = request.getfixturevalue("other_inference_defaults")
    assert changed.close_passes == 3 and changed.close_view_scales == (1.4,)
    after = answers()
    assert after == before


def test_a_shipped_models_stage_is_named_by_its_model_and_stage():
    """`--init default/close` (carrying the shipped close look over to another robot: docs/robots.md) names the
    stage inside the package; a stage it lacks is refused in one line."""
    from robloc.errors import InputError
    from robloc.weights import model_folder

    assert model_folder("default/close") == shipped_model_dir() / "close"
    assert model_folder("default/finder") == shipped_model_dir() / "finder"
    with pytest.raises(InputError, match="no stage 'wrist'"):
        model_folder("default/wrist")
    with pytest.raises(InputError, match="one network"):
        model_folder("paper/close")


def test_with_the_type_given_the_type_votes_views_are_skipped_and_the_answer_is_the_same(loc):
    """`predict(robot=...)`: the type vote's views change the type's logits alone, so with the type known they are
    not looked at (`read(typed=False)`): the same keypoints, mask and fitted answer, in fewer close looks."""
    robot = load_robot("ur5")
    q = np.array([0.4, -1.3, 1.5, -1.4, -1.57, 0.0])
    with Renderer(robot, KINECT) as r:
        rgb = r.render(q, look_at([1.6, 1.0, 1.0], [0.0, 0.0, 0.4])).rgb
    voted, known = loc.read(rgb, KINECT), loc.read(rgb, KINECT, typed=False)
    np.testing.assert_array_equal(voted.keypoints_cam, known.keypoints_cam)
    np.testing.assert_array_equal(voted.mask, known.mask)
    given = loc.predict(rgb, KINECT, robot="ur5")
    np.testing.assert_allclose(given.joint_angles, loc.answer(voted, robot="ur5").joint_angles)
    np.testing.assert_allclose(given.T_cam_base, loc.answer(voted, robot="ur5").T_cam_base)


def test_the_default_says_how_far_off_its_fitted_answer_is_likely_to_be(loc):
    """The shipped default's error model (fitted on its validation renders: docs/geometry.md, "How far off an
    answer is") gives every fitted answer an expected error; without the fit there is none to give."""
    from robloc.infer.files import summary_line
    from robloc.render.sample import render_view

    frame, _ = render_view(load_robot("ur5"), intrinsics=KINECT)
    p = loc.predict(frame.rgb, KINECT)
    assert p.expected_error_m is not None and 0.01 < p.expected_error_m < 1.0, p.expected_error_m
    assert p.to_json()["expected_error_m"] == round(p.expected_error_m, 4)
    assert "likely off by" in summary_line("x", p)
    assert loc.predict(frame.rgb, KINECT, fit=False).expected_error_m is None
