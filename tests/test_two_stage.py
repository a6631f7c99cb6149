"""The two-stage localiser end to end: the finder -> close look path and its settings (passes, the type vote, the
wrist pass, the search inside the finder's box, a crop grown where it cut the robot, render and compare), "no
robot" said not invented, ONNX equal to torch, and evaluation scoring exactly what predict returns."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from robloc.camera import points_box, transform_points
from robloc.dataset.format import Dataset
from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.errors import InputError
from robloc.evaluate import evaluate
from robloc.infer import Localiser
from robloc.infer.settings import InferenceSettings
from robloc.model import load_model, save_model, save_two_stage
from robloc.robots import load_robot
from robloc.train.config import TrainConfig
from robloc.train.loop import train

S = InferenceSettings()  # today's defaults, for the stage functions called alone


def test_a_tiny_two_stage_model_trains_and_predicts(two_stage, frames):
    loc = Localiser.load(two_stage)
    assert loc.two_stage
    data = Dataset(frames)
    f = data.frames[0]
    p = loc.predict(data.rgb(f), data.intrinsics)
    assert p.robot_found and p.box is not None and p.box[2] - p.box[0] == pytest.approx(p.box[3] - p.box[1])
    assert p.keypoints_px.shape == (8, 2) and p.mask.shape == (data.intrinsics.height, data.intrinsics.width)
    json.dumps(p.to_json())


@pytest.mark.slow
def test_the_speed_setting_looks_only_through_the_passes_and_says_so_in_its_report(two_stage, frames, tmp_path):
    data = Dataset(frames)
    f = data.frames[0]
    loc = Localiser.load(two_stage)
    assert not loc.fast
    fast = Localiser.load(two_stage, fast=True)
    s = fast.settings
    assert fast.fast and s.close_view_scales == s.close_view_shifts == () and s.search_below == 0.0
    assert fast.preset == "fast" and loc.preset == "default"
    crops_seen = []
    run = fast.forward_close
    fast.forward_close = lambda crops, cameras, type_needed=True: crops_seen.append(len(crops)) or run(crops, cameras)
    fast.close_types = lambda crops, cameras: crops_seen.append(len(crops)) or run(crops, cameras)["type_logits"]
    p = fast.predict(data.rgb(f), data.intrinsics)
    # the passes' looks, one crop each: no search's batch, no type vote's views
    assert p.robot_found and 1 <= len(crops_seen) <= s.close_passes and set(crops_seen) == {1}
    assert p.keypoints_px.shape == (8, 2) and p.T_cam_base is not None
    m = evaluate(two_stage, frames, tmp_path / "fast", part="all", progress=False, fit=False, fast=True)
    assert m["fast"] is True and "speed setting" in (tmp_path / "fast" / "report.md").read_text()
    out = subprocess.run([sys.executable, "-m", "robloc.cli", "predict", str(data.root / f.rgb),
                          "--model", str(two_stage), "--fast", "--out", str(tmp_path / "pred")],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr


def test_the_last_box_is_looked_at_again_at_other_sizes_and_the_looks_vote_on_the_type(two_stage, frames):
    from robloc.infer.stages import look_at_views, look_closely, together

    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = data.frames[0]
    rgb, K = data.rgb(f), data.intrinsics
    box = points_box(np.argwhere(data.mask(f))[:, ::-1])
    size = loc.close.config.input_size[0]
    views = look_at_views(loc.forward_close, rgb, K, box, size, (1.1, 1.4, 1.8), S.min_crop_side_px)
    one = look_closely(
        loc.forward_close, rgb, K, box, size, 1.4, S.min_crop_side_px
    )  # a batch answers as its crops alone
    np.testing.assert_allclose(views[1].keypoints_px, one.keypoints_px, atol=1e-3)
    np.testing.assert_allclose(views[1].box, one.box)
    assert views[2].box[2] - views[2].box[0] > views[1].box[2] - views[1].box[0] > views[0].box[2] - views[0].box[0]
    both = together(views)  # the type voted on, the rest the first look's
    np.testing.assert_allclose(both.type_logits, np.mean([v.type_logits for v in views], axis=0))
    np.testing.assert_array_equal(both.keypoints_px, views[0].keypoints_px)
    assert both.crop_mask is views[0].crop_mask and together(views[:1]) is views[0]
    # the shifted views: the box moved by its shares of its longer side each way, its size kept
    from robloc.infer.stages import shifted_boxes

    moved = np.array(shifted_boxes(box, (0.05, 0.1)))
    side = max(box[2] - box[0], box[3] - box[1])
    assert moved.shape == (8, 4) and np.allclose(moved[:, 2] - moved[:, 0], box[2] - box[0])
    shift = (moved - box)[:, :2] / side
    assert {tuple(np.round(d, 6)) for d in shift} == {(0.05, 0), (-0.05, 0), (0.1, 0), (-0.1, 0), (0, 0.05),
                                                      (0, -0.05), (0, 0.1), (0, -0.1)}  # fmt: skip
    voted = loc.read(rgb, K)  # predict's path: the vote changes the type, nothing else
    loc.configure(close_view_scales=(), close_view_shifts=())
    alone = loc.read(rgb, K)
    np.testing.assert_array_equal(voted.keypoints_px, alone.keypoints_px)
    np.testing.assert_array_equal(voted.mask, alone.mask)


def test_the_type_vote_looks_again_only_where_the_last_pass_is_unsure_of_the_type(two_stage, frames):
    """``type_vote_below``: the vote's views are looked at only where the last pass's surest type is less probable
    than that (None: always); skipped, the type is the last pass's, and nothing else changes."""
    from robloc.infer.api import softmax

    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    rgb, K = data.rgb(data.frames[0]), data.intrinsics
    votes = []
    run = loc.close_types
    loc.close_types = lambda crops, cameras: votes.append(len(crops)) or run(crops, cameras)
    always = loc.configure(type_vote_below=None).read(rgb, K)
    assert len(votes) == 1 and always.type_views == len(S.close_view_scales) + 4 * len(S.close_view_shifts)
    unvoted = loc.configure(close_view_scales=(), close_view_shifts=()).read(rgb, K)
    sure = float(softmax(unvoted.type_logits).max())
    loc.configure(close_view_scales=S.close_view_scales, close_view_shifts=S.close_view_shifts)
    skipped = loc.configure(type_vote_below=sure * 0.999).read(rgb, K)  # surer than asked: no vote
    assert len(votes) == 1 and skipped.type_views == 0
    np.testing.assert_array_equal(skipped.type_logits, unvoted.type_logits)
    np.testing.assert_array_equal(skipped.keypoints_px, always.keypoints_px)
    np.testing.assert_array_equal(skipped.mask, always.mask)
    voted = loc.configure(type_vote_below=min(1.0, sure * 1.001 + 1e-6)).read(rgb, K)  # less sure: the vote
    assert len(votes) == 2
    np.testing.assert_array_equal(voted.type_logits, always.type_logits)
    # no look reading the type at all (a tracked frame): no vote, no type, and an answer only for a robot named
    blind = loc.read(rgb, K, type_branch=False)
    assert len(votes) == 2 and blind.type_views == 0 and np.isnan(blind.type_logits).all()
    np.testing.assert_allclose(blind.keypoints_px, always.keypoints_px, atol=1e-3)
    with pytest.raises(InputError, match="read no type"):
        loc.answer(blind)
    assert loc.answer(blind, robot=loc.robots[0]).robot_type == loc.robots[0]


def test_the_wrist_pass_looks_at_the_distal_keypoints_and_takes_only_those_it_is_surer_of(two_stage, frames, tmp_path):
    from robloc.camera import focus_box
    from robloc.infer.stages import look_closely, with_distal

    distal = load_robot("ur5").distal_keypoints
    assert distal == (4, 5, 6, 7)  # a six-joint arm's: what its elbow turns (the wrist's and the flange's)
    px = np.array([[0, 0], [0, 100], [50, 200], [100, 300], [300, 300], [310, 305], [320, 300], [330, 310.0]])
    box = focus_box(px, distal, 0.3)  # the wrist's pixel-edge box (31 x 11), grown to 0.3 of the 331-px extent
    half = 0.3 * 331 / 2
    np.testing.assert_allclose(box, [315 - half, 305 - half, 315 + half, 305 + half])
    assert focus_box(np.full((8, 2), np.nan), distal, 0.3) is None

    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = data.frames[0]
    rgb, K = data.rgb(f), data.intrinsics
    size = loc.close.config.input_size[0]
    true_box = points_box(np.argwhere(data.mask(f))[:, ::-1])
    look = look_closely(loc.forward_close, rgb, K, true_box, size, S.box_scale, S.min_crop_side_px)
    wrist_box = focus_box(look.keypoints_px, distal)
    wrist = look_closely(loc.forward_close, rgb, K, wrist_box, size, S.distal_view_scale, S.min_crop_side_px)
    wrist = replace(wrist, confidence=np.where(np.arange(8) % 2 == 0, 1.0, 0.0))  # surer of 0, 2, 4, 6
    both = with_distal(look, wrist, distal)
    taken = np.array([4, 6])
    kept = np.setdiff1d(np.arange(8), taken)
    np.testing.assert_array_equal(both.keypoints_px[taken], wrist.keypoints_px[taken])
    np.testing.assert_array_equal(both.keypoints_cam[taken], wrist.keypoints_cam[taken])
    np.testing.assert_array_equal(both.keypoints_px[kept], look.keypoints_px[kept])
    np.testing.assert_array_equal(both.confidence[kept], look.confidence[kept])
    assert both.crop_mask is look.crop_mask and both.box is look.box  # the mask and the box stay the robot's

    # predict's path: only a two-stage folder that says so makes the wrist pass, and it moves distal keypoints only
    plain = loc.read(rgb, K)
    out = tmp_path / "distal"
    run = subprocess.run([sys.executable, "-m", "robloc.cli", "stack", "--finder", str(two_stage), "--close",
                          str(two_stage), "--out", str(out), "--distal"], capture_output=True, text=True)  # fmt: skip
    assert run.returncode == 0, run.stderr
    with_wrist = Localiser.load(out)
    assert Localiser.load(two_stage).distal == () and with_wrist.distal == distal
    r = with_wrist.read(rgb, K)
    np.testing.assert_array_equal(r.keypoints_px[:4], plain.keypoints_px[:4])
    np.testing.assert_array_equal(r.mask, plain.mask)


def test_distal_crops_are_cut_around_the_wrist(tmp_path):
    from robloc.camera import focus_box

    assert "focus" not in preset_config("lab", crop=160).to_dict()["crop"]  # crops made before the knob
    cfg = preset_config("tiny", frames=6, size=(256, 212), crop=48, focus="distal")
    assert cfg.to_dict()["crop"]["focus"] == "distal"
    with pytest.raises(InputError, match="crop-focus"):
        preset_config("tiny", focus="distal")  # a focus is for crops
    generate(cfg, tmp_path / "d", seed=4, progress=False)
    data = Dataset(tmp_path / "d")
    source = data.intrinsics
    for f in data.frames:
        K = data.frame_intrinsics(f)
        robot = load_robot(f.robot)
        kp = source.project(transform_points(f.T_cam_base, robot.keypoints(f.q)))
        wrist = focus_box(kp, robot.distal_keypoints)
        side = K.width * source.fx / K.fx  # the crop's side in the frame's pixels
        longer = max(wrist[2] - wrist[0], wrist[3] - wrist[1])
        assert 1.3 * longer - 1e-6 <= side <= 2.2 * longer + 1e-6  # DISTAL_SCALE times the wrist's box
        # its centre moved by at most the shift: the wrist's keypoints are in the crop
        inside = K.in_image(f.keypoints_px[list(robot.distal_keypoints)])
        assert inside.mean() >= 0.5


def test_the_tiles_searched_inside_a_box_lie_in_it_at_their_shares_of_its_side():
    from robloc.infer.stages import search_boxes

    box = np.array([10.0, 20.0, 110.0, 220.0])  # 100 wide, 200 tall
    tiles = search_boxes(box, ((0.5, 3), (0.85, 2)))
    assert len(tiles) == 3 + 2  # a 100-wide box holds a square 100 px or wider only centred across
    sides = [t[2] - t[0] for t in tiles]
    np.testing.assert_allclose(sides, [100.0] * 3 + [170.0] * 2)
    np.testing.assert_allclose([t[3] - t[1] for t in tiles], sides)  # squares
    np.testing.assert_allclose([t[1] for t in tiles[:3]], [20.0, 70.0, 120.0])  # edge to edge down the box
    np.testing.assert_allclose(tiles[0][[0, 2]], [10.0, 110.0])
    for t in tiles:
        assert box[1] <= t[1] and t[3] <= box[3]
    np.testing.assert_allclose([(t[0] + t[2]) / 2 for t in tiles], 60.0)


def test_the_surest_look_is_taken_unless_its_mask_runs_into_its_crops_edge(two_stage, frames):
    from robloc.infer.stages import edge_share, look_at_boxes, surest

    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = data.frames[0]
    box = points_box(np.argwhere(data.mask(f))[:, ::-1])
    size = loc.close.config.input_size[0]
    looks = look_at_boxes(loc.forward_close, data.rgb(f), data.intrinsics, [box] * 3, size, (1.1,) * 3, 24.0)
    inside = np.zeros_like(looks[0].crop_mask)
    inside[10:-10, 10:-10] = True  # a robot well inside its crop
    looks = [replace(look, crop_mask=inside) for look in looks]
    assert edge_share(looks[0]) == 0.0
    sure = [looks[0], replace(looks[1], confidence=looks[1].confidence + 1.0), looks[2]]
    assert surest(sure, S.search_max_edge) == 1
    mask = np.zeros_like(looks[1].crop_mask)
    mask[:, :3] = True  # runs along the whole left edge: its column and three pixels of the top and bottom rows
    n = mask.shape[0]
    assert edge_share(replace(looks[1], crop_mask=mask)) == pytest.approx((n - 2 + 6) / (4 * n - 4))
    cut = [looks[0], replace(sure[1], crop_mask=mask), looks[2]]
    assert surest(cut, S.search_max_edge) in (0, 2)  # a look that cut the robot is not taken ...
    assert (
        surest([replace(sure[1], crop_mask=mask), looks[0]], S.search_max_edge) == 0
    )  # ... though the first always may be


def test_an_unsure_first_look_searches_inside_the_finders_box_and_never_elsewhere(two_stage, frames):
    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = data.frames[0]
    rgb, K = data.rgb(f), data.intrinsics
    plain = loc.configure(search_below=0.0).read(rgb, K)  # never searches
    searched = loc.configure(search_below=2.0).read(rgb, K)  # always searches: every confidence is below 1
    assert plain.robot_found == searched.robot_found
    true_box = points_box(np.argwhere(data.mask(f))[:, ::-1])
    given = [loc.configure(search_below=b).read(rgb, K, box=true_box) for b in (0.0, 2.0)]  # a given box: no search
    np.testing.assert_array_equal(given[0].keypoints_px, given[1].keypoints_px)
    loc.configure(search_tiles=())  # nothing to search: as if it never did
    if plain.robot_found:
        np.testing.assert_array_equal(loc.read(rgb, K).keypoints_px, plain.keypoints_px)


def test_the_close_looks_per_image_are_a_setting(two_stage, frames):
    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = next(f for f in data.frames if f.robot_visible)
    true_box = points_box(np.argwhere(data.mask(f))[:, ::-1])
    batches = []
    forward_close = loc.forward_close
    loc.forward_close = lambda crops, cameras: batches.append(len(crops)) or forward_close(crops, cameras)
    loc.configure(grow_tries=0)  # this close look's mask covers every crop: a grown crop's look is tested apart
    calls = []
    for passes, views, shifts in ((1, (), ()), (2, (), ()), (2, (1.4,), ()), (2, (1.4,), (0.06,))):
        batches.clear()
        loc.configure(close_passes=passes, close_view_scales=views, close_view_shifts=shifts)
        loc.read(data.rgb(f), data.intrinsics, box=true_box)
        calls.append(list(batches))
    assert calls[0] == [1]  # one look, one crop
    assert calls[1] in ([1], [1, 1])  # a second pass unless the first found no box to look at again
    assert calls[2] == [*calls[1], 1]  # then the other crop size, once
    assert calls[3] == [*calls[1], 5]  # ... and four shifted crops, in the same batch


def test_bench_times_each_stage_and_a_first_look_that_searches(two_stage):
    from robloc.infer import benchmark

    loc = Localiser.load(two_stage)
    r = benchmark(loc, repeats=2, batch=2)
    assert r["finder_ms"] > 0 and r["close_look_ms"] > 0 and r["searching_fit_median_ms"] > 0
    assert isinstance(r["searches"], bool) and isinstance(r["votes"], bool)
    assert loc.settings == loc.presets["default"]  # the setting is given back


def test_a_close_look_alone_reads_each_crop_whole_with_its_own_camera(two_stage, crops, tmp_path):
    loc = Localiser.load(two_stage / "close")
    assert loc.close_alone and not loc.two_stage
    data = Dataset(crops)
    f = data.frames[0]
    K = data.frame_intrinsics(f)
    p = loc.predict(data.rgb(f), K, fit=False)
    x = data.rgb(f).transpose(2, 0, 1)[None].astype(np.float32) / 255.0
    direct = loc.model(torch.from_numpy(x), torch.tensor([[K.fx, K.fy, K.cx, K.cy]], dtype=torch.float32))
    np.testing.assert_allclose(p.raw_keypoints_px, direct["keypoints_px"][0].detach().numpy(), atol=1e-3)
    np.testing.assert_allclose(p.box, [-0.5, -0.5, K.width - 0.5, K.height - 0.5])
    with pytest.raises(InputError, match="needs the image's intrinsics"):
        loc.predict(data.rgb(f))
    with pytest.raises(InputError, match="close look alone"):
        evaluate(two_stage / "close", crops, tmp_path / "report", part="all", progress=False)


def test_no_robot_is_said_not_invented(two_stage, tmp_path):
    loc = Localiser.load(two_stage)
    with torch.no_grad():  # a finder whose mask is empty everywhere: nothing found
        loc.model.mask_out.bias.fill_(-50.0)
    p = loc.predict(np.full((212, 256, 3), 128, np.uint8))
    assert not p.robot_found and p.robot_type is None and not p.mask.any() and np.isnan(p.keypoints_cam).all()
    d = p.to_json()
    assert d["robot_found"] is False and d["robot_type"] is None and "keypoints_cam" not in d
    json.dumps(d)


def test_the_predict_command_says_no_robot_found_and_goes_on(two_stage, tmp_path):
    from PIL import Image

    finder = load_model(two_stage / "finder")
    with torch.no_grad():
        finder.mask_out.bias.fill_(-50.0)
    save_model(finder, tmp_path / "blind")
    blind = save_two_stage(tmp_path / "blind", two_stage / "close", tmp_path / "model")
    Image.fromarray(np.full((212, 256, 3), 128, np.uint8)).save(tmp_path / "empty.png")
    args = ["predict", str(tmp_path / "empty.png"), "--model", str(blind), "--out", str(tmp_path / "out")]
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "empty.png: no robot found" in out.stdout
    assert json.loads((tmp_path / "out" / "empty.json").read_text())["robot_found"] is False


def test_evaluate_scores_exactly_what_predict_returns(two_stage, frames, tmp_path):
    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    metrics = evaluate(two_stage, frames, tmp_path / "report", part="all", progress=False, fit=False)
    assert metrics["robot_found"]["frames"] == len(data)
    # the report's raw 2D error, recomputed from predict's own answers
    errors = []
    for f in data.frames:
        p = loc.predict(data.rgb(f), data.intrinsics, fit=False)
        if p.robot_found:
            d = np.linalg.norm(p.raw_keypoints_px - f.keypoints_px, axis=-1)[f.in_image]
            errors.append(d[np.isfinite(d)])
    if metrics["robot_found"]["found"]:
        assert metrics["keypoint_error_px"] == pytest.approx(float(np.concatenate(errors).mean()), rel=1e-9)
    assert (tmp_path / "report" / "report.md").is_file()


def test_a_close_look_in_robot_sizes_takes_the_metres_of_the_type_predict_settles_on(
    two_stage, crops, frames, tmp_path
):
    """The same weights trained on with depths in robot sizes (``--init`` with ``model_overrides``): predict's
    raw depths are those of the type it answers, the user's ``robot=`` included, and the fit starts from them."""
    cfg = TrainConfig.from_dict({"model": "cropnet_tiny", "steps": 2, "batch_size": 2, "val_every": 2,
                                 "checkpoint_every": 2, "augment": 0.0, "model_overrides": {"depth_units": "robot"},
                                 "loss_weights": {"heatmap": 0.1, "depth": 1.0}})  # fmt: skip
    train(cfg, crops, tmp_path / "close", init=two_stage / "close", progress=False)
    close = load_model(tmp_path / "close")
    assert close.config.depth_units == "robot"
    with torch.no_grad():
        close.mask_out.bias.fill_(50.0)
    save_model(close, tmp_path / "close_sure")
    loc = Localiser.load(save_two_stage(two_stage / "finder", tmp_path / "close_sure", tmp_path / "model"))
    data = Dataset(frames)
    f = data.frames[0]
    reading = loc.read(data.rgb(f), data.intrinsics)
    assert reading.robot_found and reading.keypoints_cam_by_type.shape == (len(loc.robots), 8, 3)
    small, big = (loc.answer(reading, fit=False, robot=r) for r in ("ur3", "ur10"))
    ratio = load_robot("ur10").reach / load_robot("ur3").reach
    np.testing.assert_allclose(big.raw_keypoints_cam, small.raw_keypoints_cam * ratio, rtol=1e-4)
    np.testing.assert_allclose(big.raw_keypoints_px, small.raw_keypoints_px)  # the same pixels, farther
    own = loc.answer(reading, fit=False)
    np.testing.assert_allclose(own.raw_keypoints_cam, reading.keypoints_as(loc.robots.index(own.robot_type)))
    side = reading.box[2] - reading.box[0]  # the fit discounts outliers from a share of the crop it saw
    assert loc.observation(reading, 0).scale_px == pytest.approx(loc.settings.fit_scale_of_crop * side)
    fitted = loc.answer(reading, robot="ur10")
    if fitted.T_cam_base is not None:  # started from the UR10's metres: the base as far as the reading says
        assert np.linalg.norm(fitted.base_cam) > 0.5 * np.linalg.norm(big.raw_keypoints_cam[0])


def test_two_stage_onnx_export_equals_torch(two_stage, frames):
    out = subprocess.run([sys.executable, "-m", "robloc.cli", "export", "--model", str(two_stage)],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert (two_stage / "finder" / "model.onnx").is_file() and (two_stage / "close" / "model.onnx").is_file()
    torch_loc, onnx_loc = Localiser.load(two_stage), Localiser.load(two_stage, backend="onnx")
    crops = np.random.default_rng(0).random((2, 3, 64, 64), dtype=np.float32)
    cams = np.array([[200.0, 200.0, 30.0, 33.0]] * 2, np.float32)
    a, b = torch_loc.forward_close(crops, cams), onnx_loc.forward_close(crops, cams)
    for k in ("keypoints_px", "keypoint_depth", "mask_logits", "type_logits"):
        np.testing.assert_allclose(a[k], b[k], atol=2e-3, rtol=1e-3)


def test_a_whole_frame_network_refuses_crops_and_the_close_look_whole_frames(crops, frames, tmp_path):
    cfg = TrainConfig.from_dict(dict(model="kpnet_tiny", steps=1, batch_size=2))
    with pytest.raises(InputError, match="close-look crops"):
        train(cfg, crops, tmp_path / "a", progress=False)
    cfg = TrainConfig.from_dict(dict(model="cropnet_tiny", steps=1, batch_size=2))
    with pytest.raises(InputError, match="whole frames"):
        train(cfg, frames, tmp_path / "b", progress=False)


def test_a_two_stage_folder_given_as_a_stage_gives_that_stage(two_stage, tmp_path):
    from safetensors.torch import load_file

    from robloc.model import save_two_stage

    out = save_two_stage(two_stage, two_stage, tmp_path / "again")  # as `robloc stack --finder default` does
    for name in ("finder", "close"):
        again, before = (load_file(str(d / name / "model.safetensors")) for d in (out, two_stage))
        assert again.keys() == before.keys() and all(torch.equal(again[k], before[k]) for k in before)


# -- render and compare, and a crop that holds the robot ---------------------------------------------------------
def test_a_crop_is_grown_on_the_sides_its_mask_runs_into_and_not_at_the_images_border(two_stage, frames):
    from robloc.infer.stages import cut_share, cut_sides, grown_box, look_at_boxes

    share, edge, kp_edge = S.grow_share, S.grow_edge, S.grow_keypoint_edge

    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = data.frames[0]
    K = data.intrinsics
    box = np.array([40.0, 30.0, 100.0, 90.0])  # well inside the image
    look = look_at_boxes(loc.forward_close, data.rgb(f), K, [box], loc.close.config.input_size[0], (1.1,), 24.0)[0]
    n = look.crop_mask.shape[0]
    inside = np.zeros((n, n), bool)
    inside[10:-10, 10:-10] = True
    held = replace(look, crop_mask=inside)
    assert grown_box(held, K, share, edge, kp_edge) is None and cut_share(held, K, kp_edge) == 0
    upright = inside.copy()
    upright[: n // 2, n // 2 - 4 : n // 2 + 4] = True  # an arm straight up, out of the crop's top
    cut = replace(look, crop_mask=upright)
    assert cut_sides(cut, K, edge, kp_edge).tolist() == [False, True, False, False]
    side = look.box[2] - look.box[0]
    np.testing.assert_allclose(grown_box(cut, K, share, edge, kp_edge), look.box + [0, -share * side, 0, 0])
    # the same mask in a crop at the image's top edge: the image cut the robot, not the crop
    top = replace(cut, box=np.array([40.0, -0.5, 40.0 + side, -0.5 + side]))
    assert not cut_sides(top, K, edge, kp_edge).any() and grown_box(top, K, share, edge, kp_edge) is None


def test_the_close_look_looks_again_at_a_grown_crop_only_where_it_cut_the_robot_less(two_stage, frames):
    loc = Localiser.load(two_stage)  # its close look's mask covers every crop: every crop cuts it
    data = Dataset(frames)
    f = data.frames[0]
    true_box = points_box(np.argwhere(data.mask(f))[:, ::-1])
    batches = []
    forward_close = loc.forward_close
    loc.forward_close = lambda crops, cameras: batches.append(len(crops)) or forward_close(crops, cameras)
    loc.configure(close_passes=1, close_view_scales=(), close_view_shifts=(), grow_tries=0)
    kept = loc.read(data.rgb(f), data.intrinsics, box=true_box)
    assert batches == [1]
    batches.clear()
    loc.configure(grow_tries=2)
    grown = loc.read(data.rgb(f), data.intrinsics, box=true_box)
    # one look at the grown crop; it cuts as much (its mask is everywhere), so the first look stays
    assert batches == [1, 1] and np.array_equal(grown.box, kept.box)


@pytest.mark.slow
def test_render_and_compare_answers_with_a_quality_a_silhouette_and_the_trusted_keypoints(two_stage, frames, tmp_path):
    loc = Localiser.load(two_stage, refine=True)
    data = Dataset(frames)
    f = data.frames[0]
    p = loc.predict(data.rgb(f), data.intrinsics, robot=f.robot)
    if p.T_cam_base is None:
        pytest.skip("the tiny close look gave too few keypoints to fit")
    assert 0 < p.quality <= 1 and p.trusted_keypoints.shape == (8,) and p.trusted_keypoints.dtype == bool
    assert p.silhouette.shape == p.mask.shape and p.silhouette.any()
    d = p.to_json()
    assert d["quality"] == pytest.approx(p.quality, abs=1e-4) and len(d["trusted_keypoints"]) == 8
    plain = Localiser.load(two_stage).predict(data.rgb(f), data.intrinsics, robot=f.robot)
    assert plain.quality is None and plain.silhouette is None and plain.to_json()["quality"] is None
    with pytest.raises(InputError, match="two-stage"):
        Localiser(load_model(Path(two_stage) / "finder")).make_refined()
    # evaluate with --refine scores exactly what predict returns, and reports the quality and the silhouette
    metrics = evaluate(two_stage, frames, tmp_path / "report", part="all", progress=False, refine=True)
    assert metrics["refine"]["local_step"] == "both"
    # the command line: --refine writes the silhouette beside the overlay, and the JSON and the line say the quality
    from PIL import Image

    Image.fromarray(data.rgb(f)).save(tmp_path / "frame.png")
    K_yaml = tmp_path / "camera.yaml"
    data.intrinsics.to_yaml(K_yaml)
    args = ["predict", str(tmp_path / "frame.png"), "--model", str(two_stage), "--intrinsics", str(K_yaml),
            "--robot", f.robot, "--refine", "--out", str(tmp_path / "out")]  # fmt: skip
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "quality" in out.stdout and (tmp_path / "out" / "frame.silhouette.png").is_file()
    assert json.loads((tmp_path / "out" / "frame.json").read_text())["quality"] > 0
    if "refined" in metrics["fitted"]:
        r = metrics["fitted"]["refined"]
        assert 0 < r["silhouette_iou"]["median"] <= 1 and 0 < r["quality"]["median"] <= 1
        assert "Render and compare" in (tmp_path / "report" / "report.md").read_text()


def test_the_fit_takes_the_settings_steps_where_the_angles_are_unknown_and_its_own_where_they_are_given(
    two_stage, frames, monkeypatch
):
    """``fit_iterations``: the fit from its starts takes at most the settings' steps with the joint angles unknown;
    with them given (the camera pose wants every step) the fit's own; a caller's ``iterations`` wins."""
    import robloc.infer.api as api
    from robloc.fit import FIT_ITERATIONS

    steps = []
    fit = api.fit_candidates
    monkeypatch.setattr(api, "fit_candidates", lambda *a, **k: steps.append(k["iterations"]) or fit(*a, **k))
    loc = Localiser.load(two_stage).configure(fit_iterations=4)
    data = Dataset(frames)
    f = data.frames[0]
    reading = loc.read(data.rgb(f), data.intrinsics)
    assert reading.robot_found
    free = loc.answer(reading)
    assert steps == [4] and free.joint_angles is not None
    loc.answer(reading, joint_angles=f.q)
    loc.answer(reading, iterations=7)
    assert steps == [4, FIT_ITERATIONS, 7]
    with pytest.raises(InputError, match="fit_iterations must be >= 1"):
        loc.configure(fit_iterations=0)


def test_the_fine_mask_looks_at_tiles_of_the_last_crop_in_one_batch(two_stage, frames):
    """``fine_mask``: without tiles the last look's pixels above the calibration threshold; with tiles one batch of
    the close look on squares of the last crop (their shares of its side, inside it), their mean logits."""
    loc = Localiser.load(two_stage)
    data = Dataset(frames)
    f = next(f for f in data.frames if f.robot_visible)
    rgb = data.rgb(f)
    reading = loc.read(rgb, data.intrinsics)
    assert reading.robot_found
    loc.configure(calibration_mask_logit=0.5)
    np.testing.assert_array_equal(loc.fine_mask(rgb, reading), reading.look.mask(reading.user, 0.5))
    batches = []
    forward_close = loc.forward_close
    loc.forward_close = lambda crops, cameras, **kw: batches.append(cameras) or forward_close(crops, cameras, **kw)
    loc.configure(calibration_mask_tiles=((0.6, 2),))
    fine = loc.fine_mask(rgb, reading)
    assert len(batches) == 1 and len(batches[0]) == 4
    u0, v0, u1, v1 = reading.look.box
    side = u1 - u0
    zoom = loc.close.config.input_size[0] / (0.6 * side)  # each tile's crop camera: 0.6 of the last crop's side
    np.testing.assert_allclose(batches[0][:, 0], data.intrinsics.fx * zoom, rtol=1e-4)
    assert fine.shape == reading.mask.shape and fine.any()
    outside = np.ones_like(fine)
    outside[max(0, int(np.ceil(v0))) : int(np.ceil(v1)), max(0, int(np.ceil(u0))) : int(np.ceil(u1))] = False
    assert not fine[outside].any()  # the tiles lie inside the last crop
    with pytest.raises(InputError, match="calibration_mask_tiles"):
        loc.configure(calibration_mask_tiles=((1.5, 2),))
