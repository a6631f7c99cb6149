"""Frames without the robot: drawn, learned and scored; the "no robot" gate and the mask's threshold chosen on
validation data are what predict applies; hard negatives cut as the close look sees them."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from robloc.camera import Intrinsics
from robloc.dataset.format import Dataset
from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.errors import InputError
from robloc.evaluate import evaluate
from robloc.infer import Localiser
from robloc.infer.settings import InferenceSettings
from robloc.infer.stages import GATE_FEATURES, Gate
from robloc.metrics import mask_iou
from robloc.model import load_model, save_model, save_two_stage
from robloc.pipeline.gate import MASK_LOGITS
from robloc.train.config import TrainConfig
from robloc.train.loop import train
from robloc.train.losses import LossWeights, total_loss
from robloc.warp import warp_image

S = InferenceSettings()  # today's defaults, for the stage functions called alone


def test_frames_drawn_without_the_robot_are_the_same_scenes_with_nothing_of_it(empty_frames, tmp_path):
    from robloc.dataset.check import check_dataset

    data = Dataset(empty_frames)
    plain = Dataset(generate(preset_config("tiny", frames=8, size=(128, 106)), tmp_path / "plain", seed=3,
                             progress=False))  # fmt: skip
    hidden = [f for f in data.frames if not f.robot_visible]
    assert 0 < len(hidden) < len(data)
    for f, g in zip(data.frames, plain.frames, strict=True):
        np.testing.assert_allclose(f.keypoints_cam, g.keypoints_cam)  # the same robot, camera and scene drawn
        if f.robot_visible:  # the other frames are exactly those of the data set made without the option
            np.testing.assert_array_equal(data.rgb(f), plain.rgb(g))
        else:
            assert not data.mask(f).any() and f.mask_fraction == 0.0 and f.occluded.all()
            robot = plain.mask(g)
            diff = np.abs(data.rgb(f).astype(int) - plain.rgb(g)).max(-1)
            # where the robot was the image changed; elsewhere only by the camera's noise and JPEG
            assert diff[robot].mean() > 3 * diff[~robot].mean()
    checked = check_dataset(empty_frames, progress=False)
    assert checked.ok and any(line.startswith("frames drawn without the robot: ") for line in checked.summary)
    assert "no_robot" not in json.loads((tmp_path / "plain" / "meta.json").read_text())["config"]


def test_images_without_the_robot_teach_an_empty_mask_and_no_confidence_only():
    torch.manual_seed(0)
    b, k = 4, 8
    cam = torch.tensor([[100.0, 100.0, 32.0, 32.0, 64.0, 64.0]]).repeat(b, 1)
    kp = torch.cat([torch.rand(b, k, 2) - 0.5, torch.full((b, k, 1), 2.0)], -1)
    batch = {"mask": torch.zeros(b, 64, 64), "keypoints_cam": kp, "base_cam": kp[:, 0],
             "robot_type": torch.zeros(b, dtype=torch.long), "robot": torch.tensor([1.0, 1.0, 0.0, 0.0])}  # fmt: skip
    out = {"mask_logits": torch.randn(b, 1, 64, 64), "joints": torch.randn(b, k - 1, 3), "base": torch.randn(b, 3),
           "type_logits": torch.randn(b, 3), "keypoints_px": torch.rand(b, k, 2) * 64,
           "keypoint_depth": torch.rand(b, k) + 1, "confidence_logits": torch.randn(b, k)}  # fmt: skip
    w = LossWeights(depth=1.0, confidence=1.0)
    terms = total_loss(out, batch, w, cam)
    # the robot's terms are those of its images alone, whatever the others' outputs
    alone = total_loss({n: v[:2] for n, v in out.items()}, {n: v[:2] for n, v in batch.items()}, w, cam[:2])
    for name in ("joints", "base", "type", "pixels", "depth"):
        assert terms[name].item() == pytest.approx(alone[name].item(), rel=1e-5), name
    # confidence: every keypoint of an image without the robot is wrong
    out["confidence_logits"][2:] = -20.0
    low = total_loss(out, batch, w, cam)["confidence"]
    out["confidence_logits"][2:] = 20.0
    assert total_loss(out, batch, w, cam)["confidence"] > low + 1.0


def test_training_on_two_data_sets_and_evaluate_says_how_often_no_robot_was_said(empty_frames, frames, tmp_path):
    cfg = TrainConfig.from_dict(dict(model="kpnet_tiny", steps=6, batch_size=4, val_every=6, checkpoint_every=6,
                                     log_every=1, augment=0.0))  # fmt: skip
    run = train(cfg, [frames, empty_frames], tmp_path / "run", progress=False)
    record = json.loads((run / "config.json").read_text())
    assert [Path(d["path"]).name for d in [record["data"], *record["more_data"]]] == ["frames", "frames"]
    assert json.loads((run / "model" / "model.json").read_text())["more_data"]
    with pytest.raises(InputError, match="resume it with the same ones"):  # the data sets are the run's
        train(cfg, [frames], tmp_path / "run", resume=True, progress=False)
    loc_dir = tmp_path / "model"
    finder = load_model(run)
    with torch.no_grad():  # a finder that sees a robot everywhere: it never says "no robot"
        finder.mask_out.bias.fill_(50.0)
    save_model(finder, loc_dir)
    m = evaluate(loc_dir, empty_frames, tmp_path / "report", part="all", progress=False, fit=False)
    hidden = sum(not f.robot_visible for f in Dataset(empty_frames).frames)
    assert m["no_robot"] == {"frames": hidden, "said_no_robot": 0, "rate": 0.0}
    assert m["robot_found"]["frames"] == len(Dataset(empty_frames)) - hidden
    assert "drawn without the robot" in (tmp_path / "report" / "report.md").read_text()


@pytest.mark.slow
def test_the_no_robot_gate_is_chosen_on_validation_data_and_kept_with_the_model(two_stage, frames, empty_frames,
                                                                               tmp_path):  # fmt: skip
    args = ["stack", "--finder", str(two_stage / "finder"), "--close", str(two_stage / "close"), "--out",
            str(tmp_path / "m"), "--gate-data", str(frames), str(empty_frames)]  # fmt: skip
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    gate = json.loads((tmp_path / "m" / "model.json").read_text())["gate"]
    assert [g["data"] for g in gate["chosen_on"]] == ["frames", "frames"]  # names, never paths
    loc = Localiser.load(tmp_path / "m")
    assert gate["features"] == ["confidence"]  # too few frames without a robot to weigh more features against
    assert loc.settings.gate == Gate.from_json(gate)
    scores = []
    for d in (frames, empty_frames):
        data = Dataset(d)
        for f in data.frames:
            first = loc.first_look(data.rgb(f), data.frame_intrinsics(f))
            if f.robot_visible and first is not None and first[1].crop_mask.mean() >= 0.01:
                scores.append(first[1].confidence.mean())
    assert gate["found_by_finder"] == len(scores) > 0
    assert gate["threshold"] == pytest.approx(np.quantile(scores, 0.01), abs=1e-6)
    assert gate["frames_without_robot"] == sum(not f.robot_visible for f in Dataset(empty_frames).frames)
    # the mask's threshold is chosen with it (this close look's logits are alike everywhere: every threshold ties,
    # and the built-in one is kept; test_the_mask_threshold_chosen_... below has one to find)
    mask = json.loads((tmp_path / "m" / "model.json").read_text())["mask"]
    assert [g["data"] for g in mask["chosen_on"]] == ["frames", "frames"]
    assert mask["logit"] == loc.settings.mask_logit == 0.0 and set(mask["mean_iou"]) == {f"{t:g}" for t in MASK_LOGITS}
    assert mask["robot_frames"] == sum(f.robot_visible for d in (frames, empty_frames) for f in Dataset(d).frames)
    bad = subprocess.run([sys.executable, "-m", "robloc.cli", *args[:-2], str(tmp_path / "nowhere")],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert bad.returncode == 2 and "not a folder" in bad.stderr and "Traceback" not in bad.stderr


def test_a_gate_fitted_against_robot_free_frames_keeps_its_share_and_scores_as_its_regression():
    from robloc.pipeline.gate import fit_gate

    rng = np.random.default_rng(0)
    # two features: the first tells robots from robot-free frames only a little, the second much better
    robots = np.stack([rng.normal(1.0, 1.0, 400), rng.normal(3.0, 1.0, 400)], 1)
    empties = np.stack([rng.normal(0.0, 1.0, 300), rng.normal(-1.0, 1.0, 300)], 1)
    names = ("confidence_log_odds", "sure_share_log_odds")
    gate = fit_gate(robots, empties, names, keep=0.95)
    z = (robots - gate.mean) / np.asarray(gate.scale)
    scores = z @ np.asarray(gate.weights) + gate.bias  # the score is the standardised features' weighted sum
    assert np.allclose(gate.scores(robots), scores)
    assert (scores >= gate.threshold).mean() == pytest.approx(0.95, abs=0.005)
    assert abs(gate.weights[1]) > 2 * abs(gate.weights[0]) and gate.weights[1] > 0  # the telling feature weighs
    rejected = (gate.scores(empties) < gate.threshold).mean()
    alone = (empties[:, 0] < np.quantile(robots[:, 0], 0.05)).mean()
    assert rejected > 0.9 > alone  # better than the weaker feature alone
    assert Gate.from_json(gate.to_json()) == Gate.from_json(json.loads(json.dumps(gate.to_json())))
    assert Gate.from_json({"close_min_confidence": 0.2}) == Gate(threshold=0.2)  # a model.json from before
    assert Gate.from_json(None) == Gate()
    with pytest.raises(InputError, match="does not know"):
        Gate(features=("nonsense",))


def test_the_gate_chosen_on_validation_data_is_the_gate_predict_applies(two_stage, frames, empty_frames, tmp_path,
                                                                        monkeypatch):  # fmt: skip
    """With frames drawn without the robot among the gate data, the gate weighs several features; what
    choose_gate counts as confirmed is what the loaded model's read confirms."""
    import robloc.pipeline.gate as gate_module
    from robloc.pipeline.gate import FITTED_FEATURES, choose_gate

    monkeypatch.setattr(gate_module, "MIN_EMPTY", 1)  # the tiny data have a few robot-free frames
    folder = save_two_stage(two_stage / "finder", two_stage / "close", tmp_path / "m")
    gate = choose_gate(Localiser.load(folder), [frames, empty_frames], progress=False)
    assert tuple(gate["features"]) == FITTED_FEATURES and "confidence_alone" in gate
    save_two_stage(two_stage / "finder", two_stage / "close", folder, extra={"gate": gate})
    loc = Localiser.load(folder)
    assert loc.settings.gate == Gate.from_json(gate) and loc.settings.gate.features == FITTED_FEATURES
    confirmed = said_no = empty = 0
    for d in (frames, empty_frames):
        data = Dataset(d)
        for f in data.frames:
            found = loc.read(data.rgb(f), data.frame_intrinsics(f)).robot_found
            first = loc.first_look(data.rgb(f), data.frame_intrinsics(f))
            seen = first is not None and first[1].crop_mask.mean() >= 0.01
            if f.robot_visible:
                confirmed += seen and found
            else:
                empty += 1
                said_no += not found
    assert (confirmed, said_no, empty) == (gate["confirmed"], gate["said_no_robot"], gate["frames_without_robot"])
    loc.configure(gate=Gate(threshold=-np.inf))  # no score: every first look whose mask covers 1 % of its crop
    data = Dataset(empty_frames)
    for f in data.frames:
        first = loc.first_look(data.rgb(f), data.frame_intrinsics(f))
        seen = first is not None and first[1].crop_mask.mean() >= 0.01
        assert loc.read(data.rgb(f), data.frame_intrinsics(f)).robot_found == seen


def test_a_gate_that_reads_the_last_pass_decides_once_the_passes_are_done(two_stage, frames):
    """The gate's evidence is the first look on the finder's box and the last pass's look, the one whose
    keypoints ``read`` answers with; a gate reading that look confirms or refuses there, and the first look's mask
    share still rules first."""
    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = next(f for f in data.frames if f.robot_visible)
    rgb, K = data.rgb(f), data.frame_intrinsics(f)
    evidence = loc.gate_evidence(rgb, K)
    assert evidence is not None
    found, first, last = evidence
    reading = loc.read(rgb, K)
    assert np.allclose(last.keypoints_px, reading.keypoints_px) and np.allclose(last.confidence, reading.confidence)
    seen = first.crop_mask.mean() >= 0.01
    assert seen  # the tiny model's first look has a mask: the gate, not the mask's share, decides below
    value = GATE_FEATURES["last_confidence_log_odds"](found, first, last)
    assert value == GATE_FEATURES["confidence_log_odds"](found, last, first)  # the first look's feature, of the last
    for threshold, said in ((value - 1e-6, True), (value + 1e-6, False)):
        gate = Gate(threshold=threshold, features=("last_confidence_log_odds",))
        loc.configure(gate=gate)
        assert gate.reads_last and gate.sees_robot(found, first) == seen  # the first look's part alone
        assert gate.sees_robot(found, first, last) == (seen and said)
        assert loc.read(rgb, K).robot_found == (seen and said)
    with pytest.raises(ValueError, match="last pass"):
        gate.features_of(found, first)
    assert not Gate().reads_last and Gate().sees_robot(found, first) == Gate().sees_robot(found, first, last)


def test_a_robot_sized_false_blob_costs_an_image_without_the_robot_what_its_hardest_pixels_say():
    from robloc.train.losses import mask_loss

    logits = torch.full((2, 1, 50, 50), -6.0)
    logits[:, :, 10:20, 10:20] = 4.0  # a confident blob on 4 % of the image
    mask = torch.zeros(2, 50, 50)
    mask[0, 10:20, 10:20] = 1  # the first image's robot is there; the second has none
    present = torch.tensor([1.0, 0.0])
    plain = mask_loss(logits, mask, present)
    hard = mask_loss(logits, mask, present, hardest=0.02)
    alone = mask_loss(logits[:1], mask[:1])
    assert plain.item() == pytest.approx(mask_loss(logits, mask).item())  # off: the paper's weighting for all
    # on: the image with the robot keeps its loss, the one without pays for its blob's pixels alone
    blob = torch.nn.functional.softplus(torch.tensor(4.0)).item()
    assert hard.item() == pytest.approx((alone.item() + blob) / 2, rel=1e-5)
    assert hard > 2 * plain
    cfg = TrainConfig.from_dict({"no_robot_pixels": 0.02})
    assert cfg.to_dict()["no_robot_pixels"] == 0.02 and "no_robot_pixels" not in TrainConfig().to_dict()
    with pytest.raises(InputError, match="no_robot_pixels"):
        TrainConfig.from_dict({"no_robot_pixels": 1.5})


def _close_look_knowing_the_truth(loc: Localiser, data: Dataset, inside: float, outside: float) -> None:
    """Make ``loc``'s close look answer mask logits ``inside`` on the true robot's pixels of each crop and
    ``outside`` elsewhere (its other outputs its own): a close look whose best mask threshold is known."""
    from robloc.warp import warp_image

    truth = {hash(data.rgb(f).tobytes()): f for f in data.frames}
    read, forward_close, state = loc.read, loc.forward_close, {}

    def reading(rgb, intrinsics=None, box=None):
        state["frame"] = truth[hash(np.asarray(rgb).tobytes())]
        return read(rgb, intrinsics, box)

    def close(crops, cameras):
        out = dict(forward_close(crops, cameras))
        f, s = state["frame"], crops.shape[-1]
        robot = [warp_image(data.mask(f).astype(np.uint8), data.frame_intrinsics(f),
                            Intrinsics(*map(float, c), s, s), nearest=True) > 0 for c in cameras]  # fmt: skip
        out["mask_logits"] = np.where(np.stack(robot)[:, None], inside, outside).astype(np.float32)
        return out

    loc.read, loc.forward_close = reading, close


def test_the_mask_threshold_chosen_is_the_one_that_gives_the_true_masks(two_stage, frames):
    from robloc.pipeline.gate import choose_mask_logit

    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    _close_look_knowing_the_truth(loc, data, inside=1.2, outside=0.8)  # above 0.8, below 1.2: the robot exactly
    chosen = choose_mask_logit(loc, [frames], progress=False)
    assert chosen["logit"] == 1.0 and chosen["robot_frames"] == sum(f.robot_visible for f in data.frames)
    iou = chosen["mean_iou"]
    # the robot's pixels inside the crops beat the whole crops (below 0.8), which beat nothing (1.2 and above)
    assert iou["1"] > iou["0"] == iou["0.5"] == iou["-1"] > iou["1.5"] == iou["3"] == 0.0
    with pytest.raises(InputError, match="two-stage"):
        choose_mask_logit(Localiser.load(two_stage / "finder"), [frames], progress=False)


def test_the_mask_answered_is_the_crops_pixels_above_the_models_mask_logit(two_stage, frames):
    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = next(f for f in data.frames if f.robot_visible)
    rgb, K = data.rgb(f), data.frame_intrinsics(f)
    assert loc.settings.mask_logit == 0.0  # where the model.json holds none
    _close_look_knowing_the_truth(loc, data, inside=1.2, outside=0.8)
    at = {}
    for logit in (0.0, 1.0, 2.0):
        at[logit] = loc.configure(mask_logit=logit).read(rgb, K)
    whole, robot, none = (at[t].mask for t in (0.0, 1.0, 2.0))
    np.testing.assert_array_equal(whole, at[0.0].look.mask(at[0.0].user, 0.0))  # the whole crop is above 0
    assert whole.sum() > robot.sum() > 0 == none.sum() and not (robot & ~whole).any()
    assert mask_iou(robot[None], data.mask(f)[None]) > mask_iou(whole[None], data.mask(f)[None])
    for logit in (1.0, 2.0):  # the threshold moves the mask answered, nothing else
        np.testing.assert_array_equal(at[logit].box, at[0.0].box)
        np.testing.assert_array_equal(at[logit].keypoints_px, at[0.0].keypoints_px)
        assert at[logit].robot_found
    assert loc.answer(at[1.0], fit=False).mask.sum() == robot.sum()


def test_hard_negatives_are_the_finders_boxes_cut_as_the_close_look_sees_them(two_stage, crops, frames, tmp_path):
    from robloc.infer.stages import crop_camera
    from robloc.pipeline.negatives import finder_negatives

    empty = generate(preset_config("tiny", frames=4, size=(256, 212), no_robot=1.0), tmp_path / "empty", seed=9,
                     progress=False)  # fmt: skip
    out = finder_negatives(two_stage, [empty], tmp_path / "neg", progress=False)
    neg, source, loc = Dataset(out), Dataset(empty), Localiser.load(two_stage)
    size = loc.close.config.input_size[0]
    assert neg.is_crops and len(neg) == len(source)  # this finder sees a robot everywhere: a box per frame
    for f, g in zip(neg.frames, source.frames, strict=True):
        found, user = loc.find(source.rgb(g), source.intrinsics)
        crop, square = crop_camera(found.box, user, size, S.box_scale, S.min_crop_side_px)
        assert not f.robot_visible and not neg.mask(f).any() and neg.frame_intrinsics(f) == crop
        np.testing.assert_allclose(f.box, square, atol=1e-3)
        np.testing.assert_allclose(f.keypoints_cam, g.keypoints_cam, atol=1e-6)  # the crop's camera frame is the same
        cut = warp_image(source.rgb(g), user, crop).astype(int)
        assert np.abs(neg.rgb(f).astype(int) - cut).mean() < 3.0  # the close look's own crop, but for JPEG
    # the same model and frames give the same data set; a close look trains on it beside its crops
    again = finder_negatives(two_stage, [empty], tmp_path / "again", progress=False)
    for name in ("meta.json", "labels.jsonl", "splits.json"):
        assert (out / name).read_bytes() == (again / name).read_bytes(), name
    assert str(tmp_path) not in (out / "meta.json").read_text()  # no paths in saved files
    cfg = TrainConfig.from_dict(dict(model="cropnet_tiny", steps=2, batch_size=4, val_every=2, checkpoint_every=2,
                                     log_every=1, augment=0.0))  # fmt: skip
    train(cfg, [crops, out], tmp_path / "run", progress=False)
    with pytest.raises(InputError, match="frames with the robot"):
        finder_negatives(two_stage, [frames], tmp_path / "bad", progress=False)
