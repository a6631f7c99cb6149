"""Evaluation: metrics on hand-made predictions, the report with its figures, comparison, bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.metrics import (
    add_auc,
    auc,
    confusion_matrix,
    line_of_sight_errors,
    line_of_sight_summary,
    mask_accuracy,
    mask_iou,
    pck_auc,
)
from robloc.train.config import TrainConfig
from robloc.train.loop import train


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("eval")
    data = generate(preset_config("tiny", frames=12, size=(128, 106)), root / "data", seed=8, progress=False)
    cfg = TrainConfig.from_dict(dict(model="mocnn_tiny", steps=12, batch_size=4, val_every=6, log_every=2))
    run = train(cfg, data, root / "run", progress=False)
    return data, run


def test_auc_and_add_on_known_errors():
    gt = np.zeros((4, 8, 3))
    assert add_auc(gt, gt) == pytest.approx(1.0, abs=1e-3)
    shifted = gt + [0.0, 0.03, 0.04]  # every keypoint 5 cm off: accuracy is 1 from 5 cm on
    assert add_auc(shifted, gt) == pytest.approx(0.5, abs=2e-3)
    assert add_auc(gt + [0.2, 0, 0], gt) == 0.0
    assert auc(np.array([0.0, 0.1]), 0.1) == pytest.approx(0.5, abs=2e-3)  # half the images are right at 0 cm


def test_errors_split_along_and_across_the_line_of_sight():
    gt = np.array([[[0.0, 0.0, 2.0], [0.0, 1.0, 0.0]]])  # (1 frame, 2 points, 3)
    pred = np.array([[[0.0, 0.0, 2.1], [0.03, 0.96, 0.0]]])  # 10 cm farther; 3 cm across and 4 cm nearer
    along, across = line_of_sight_errors(pred, gt)
    assert np.allclose(along, [[0.1, -0.04]]) and np.allclose(across, [[0.0, 0.03]])
    s = line_of_sight_summary(pred, gt)
    assert np.isclose(s["along_cm_mean"], 7.0) and np.isclose(s["across_cm_mean"], 1.5)
    assert np.isclose(s["along_signed_cm_median"], 3.0)  # the frame's mean signed error
    assert np.isclose(s["along_share"], (0.01 + 0.0016) / (0.01 + 0.0016 + 0.0009))
    assert np.isclose(s["distance_ratio_median"], (1.05 + np.hypot(0.03, 0.96)) / 2)
    nan = pred.copy()
    nan[0, 1] = np.nan  # a point not fitted is left out
    assert np.isclose(line_of_sight_summary(nan, gt)["along_cm_mean"], 10.0)


def test_pck_counts_only_keypoints_in_the_image():
    gt_px = np.zeros((1, 3, 2))
    pred = gt_px + [[[3.0, 4.0], [0.0, 0.0], [500.0, 0.0]]]
    in_image = np.array([[True, True, False]])  # the third is outside the image: not counted
    # errors 5 px and 0 px over 0-20 px: (0.75 + 1.0) / 2
    assert pck_auc(pred, gt_px, in_image) == pytest.approx(0.875, abs=2e-3)
    behind = pred.copy()
    behind[0, 0] = np.nan  # a prediction behind the camera counts as a miss
    assert pck_auc(behind, gt_px, in_image) == pytest.approx(0.5, abs=2e-3)


def test_mask_metrics_and_confusion():
    gt = np.zeros((2, 2, 2), bool)
    gt[0, 0, 0] = True
    empty = np.zeros_like(gt)
    assert mask_accuracy(empty, gt) == 7 / 8
    assert mask_iou(empty, gt) == pytest.approx(0.5)  # image 0: 0, image 1 (both empty): 1
    assert mask_iou(gt, gt) == 1.0
    m = confusion_matrix(np.array([0, 1, 1]), np.array([0, 0, 1]), 3)
    assert m.tolist() == [[1, 1, 0], [0, 1, 0], [0, 0, 0]]


@pytest.mark.slow
def test_failed_keypoints_are_told_apart_by_kind():
    """Five keypoints of a robot 100 px across (a failure: more than 10 px off): right, outside the crop, on
    another keypoint, on the arm elsewhere, off the robot."""
    from robloc.evaluate.failures import KINDS, classify, sheet_indices, summarise

    gt = np.array([[10.0, 10], [110, 10], [60, 10], [60, 60], [10, 80]])
    mask = np.zeros((120, 160), bool)
    mask[5:15, 5:115] = True  # the arm along the top
    mask[55:90, 55:65] = True  # and a link down the middle
    pred = np.array([[12.0, 11], [300, 300], [10, 10], [60, 85], [140, 110]])
    box = np.array([0.0, 0, 100, 100])  # the crop leaves out the second keypoint's true place
    kinds = classify(pred, gt, np.ones(5, bool), mask, box)
    assert kinds == [None, "outside the crop", "on another keypoint", "on the arm elsewhere", "off the robot"]
    assert classify(pred, gt, np.array([True, False, True, True, True]), mask, None)[1] is None  # out of view
    summary = summarise([kinds, [None] * 5], ["a", "b", "c", "d", "e"], 10)
    assert summary["failed"] == 4 and summary["kinds"] == dict.fromkeys(KINDS, 1)
    assert summary["by_keypoint"]["a"] == 0 and summary["frames_with_a_failure"] == 1
    many = [[None] * 5] * 40 + [kinds]
    shown = sheet_indices(many, limit=6)
    assert len(shown) == 6 and 40 in shown  # the worst frame is always shown


def test_report_with_every_file(trained, tmp_path):
    data, run = trained
    out = tmp_path / "report"
    result = run_cli("evaluate", "--model", str(run), "--data", str(data), "--out", str(out))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("mask_accuracy", "mask_iou", "type_accuracy", "joint_error_cm", "base_error_cm", "add_auc", "pck_auc"):
        assert isinstance(metrics[key], float), key
    assert set(metrics["per_keypoint_cm"]) >= {"base", "flange"} and metrics["per_robot"]
    assert {"all-background mask", "majority type", "mean positions"} <= set(metrics["baselines"])
    assert metrics["ms_per_image"] > 0 and metrics["context"]["hardware"]
    report = (out / "report.md").read_text()
    assert "MO-CNN (paper)" in report and "3.16 cm" in report and "protocol `frame`" in report
    fitted = metrics["fitted"]  # the kinematic fit, beside the raw output
    assert {"joint_error_cm", "base_error_cm", "add_auc", "base_rotation_error_deg", "joint_angle_error_deg"} <= set(
        fitted
    )
    angles = fitted["joint_angle_error_deg"]  # the gauge joints q1 and q6 are not scored
    assert angles["q1 (shoulder pan)"] is None and angles["q3 (elbow)"] and angles["q6 (wrist 3)"] is None
    assert fitted["gauge_joints"] == ["q1 (shoulder pan)", "q6 (wrist 3)"] and "q1 and q6 do not show" in report
    assert fitted["given_joint_angles"]["rotation_error_deg"]["median"] >= 0
    assert fitted["given_robot_type"]["joint_error_cm"] > 0 and "robot type given" in report
    los = fitted["given_robot_type"]["line_of_sight"]  # where the type-given fit's error lies
    assert 0 <= los["along_share"] <= 1 and los["along_cm_mean"] >= 0 and "line of sight" in report
    assert "Raw network output and the kinematic fit" in report
    fails = metrics["failures"]  # the failed keypoints by kind, counted over every keypoint in view
    assert sum(fails["kinds"].values()) == fails["failed"] <= fails["keypoints_in_view"]
    assert sum(fails["by_keypoint"].values()) == fails["failed"] and "failed keypoints" in report
    assert metrics["keypoint_error_px_image_median"] >= 0
    for name in ("fig6a_objectives.png", "fig6b_keypoints.png", "fig6c_training.png", "fig7_overlays.png",
                 "worst_frames.png", "failures.png"):  # fmt: skip
        with Image.open(out / name) as im:
            pixels = np.asarray(im.convert("RGB"))
        assert pixels.shape[0] > 100 and pixels.std() > 5, name
        assert name in report
    second = tmp_path / "report2"
    assert run_cli("evaluate", "--model", str(run / "best"), "--data", str(data), "--out", str(second),
                   "--part", "val").returncode == 0  # fmt: skip
    table = run_cli("compare", str(out), str(second), "--out", str(tmp_path / "table.md"))
    assert table.returncode == 0 and str(second) in table.stdout and "C-CNN (paper)" in table.stdout
    assert "| fitted |" in table.stdout and "| raw |" in table.stdout
    assert (tmp_path / "table.md").read_text().count("\n") >= 5


@pytest.mark.slow
def test_bad_input(trained, tmp_path):
    data, run = trained
    r = run_cli("evaluate", "--model", str(run), "--data", str(data), "--out", str(tmp_path / "a"), "--split", "nope")
    assert r.returncode == 2 and "no split 'nope'" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("evaluate", "--model", str(run), "--data", str(data), "--out", str(tmp_path / "b"), "--part", "nope")
    assert r.returncode == 2 and "no part 'nope'" in r.stderr
    # the spellings from before --part (evaluate --split PART, --protocol SPLIT) are read, with a note
    r = run_cli("evaluate", "--model", str(run), "--data", str(data), "--out", str(tmp_path / "a"), "--protocol", "no")
    note, error = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "--protocol no is now --split no" in note and "no split 'no'" in error
    empty = tmp_path / "empty"
    shutil.copytree(data, empty)
    splits = json.loads((empty / "splits.json").read_text())
    splits["frame"]["train"] += splits["frame"]["test"]
    splits["frame"]["test"] = []
    (empty / "splits.json").write_text(json.dumps(splits))
    r = run_cli("evaluate", "--model", str(run), "--data", str(empty), "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "no frames" in r.stderr
    other = tmp_path / "other_model"
    shutil.copytree(run / "model", other)
    meta = json.loads((other / "model.json").read_text())
    meta["config"]["keypoint_names"][-1] = "tool_tip"
    (other / "model.json").write_text(json.dumps(meta))
    r = run_cli("evaluate", "--model", str(other), "--data", str(data), "--out", str(tmp_path / "d"))
    assert r.returncode == 2 and "keypoints" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    for old in (False, True):  # never score a model on what it trained on (asked for as --part, or as before)
        r = run_cli("evaluate", "--model", str(run), "--data", str(data), "--out", str(tmp_path / "e"),
                    "--split" if old else "--part", "train")  # fmt: skip
        assert r.returncode == 2 and "frames of frame/train" in r.stderr
        assert ("--split train is now --part train" in r.stderr) == old
    r = run_cli("compare", str(tmp_path / "nothing"))
    assert r.returncode == 2 and "metrics.json" in r.stderr


@pytest.mark.slow
def test_model_card_is_written_from_the_records(trained, tmp_path):
    from robloc.evaluate import evaluate
    from robloc.infer import Localiser
    from robloc.pipeline.card import write_model_card

    _, run = trained
    test = generate(preset_config("tiny", frames=6, size=(128, 106)), tmp_path / "test", seed=99, progress=False)
    metrics = evaluate(run, test, tmp_path / "report", part="all", progress=False)
    photos = generate(preset_config("tiny", frames=4, size=(128, 106)), tmp_path / "photos", seed=98, progress=False)
    real = evaluate(run, photos, tmp_path / "real", part="all", progress=False)  # stands in for real photographs
    chain = ["robloc generate --preset tiny --out d", "robloc train --out r --data d"]
    out = write_model_card(
        run, tmp_path / "report", tmp_path / "shipped", "make model", real_report=tmp_path / "real", chain=chain
    )
    card = (out / "MODEL_CARD.md").read_text()
    assert "which runs these 2 commands in order" in card and f"  2. `{chain[1]}`" in card  # the chain, listed
    assert "## On real photographs" in card and f"| {real['joint_error_cm']:.2f} |" in card
    assert "`make model`" in card and "seed 8" in card and "seed 99" in card and "12 frames" in card
    assert f"{100 * metrics['type_accuracy']:.1f} %" in card and "Wall time:" in card and "not recorded" not in card
    meta = json.loads((out / "model.json").read_text())
    assert meta["card"]["evaluation"]["joint_error_cm"] == metrics["joint_error_cm"] and meta["card"]["chain"] == chain
    assert meta["card"]["test_data"]["seed"] == 99 and meta["card"]["trained"]["wall_s"] > 0
    assert Localiser.load(out).predict(np.zeros((106, 128, 3), np.uint8)).keypoints_cam.shape == (8, 3)
    again = generate(preset_config("tiny", frames=6, size=(128, 106)), tmp_path / "again", seed=8, progress=False)
    evaluate(run, again, tmp_path / "seen", part="all", progress=False)  # the training data's seed, regenerated
    r = run_cli("model-card", "--run", str(run), "--report", str(tmp_path / "seen"), "--out", str(tmp_path / "x"),
                "--command", "make model")  # fmt: skip
    assert r.returncode == 2 and "not unseen data" in r.stderr
