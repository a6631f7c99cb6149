"""Model, losses and training: hand-computed losses, gradients, overfitting, resume, torchrun, guards."""

import json
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.errors import InputError
from robloc.metrics import Predictions, Targets, mask_false_missed, paper_metrics
from robloc.model import ModelConfig, create_model, load_model, model_config, save_model
from robloc.train.config import TrainConfig
from robloc.train.loop import TrainingError, overridden, pick_precision, train
from robloc.train.losses import (
    LossWeights,
    base_loss,
    joints_loss,
    mask_loss,
    outline_band,
    total_loss,
    type_loss,
)


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train") / "tiny"
    generate(preset_config("tiny", frames=12, size=(128, 106)), root, seed=5, progress=False)
    return root


def test_overrides_change_only_the_fields_they_name_tables_field_by_field():
    settings = {"arch": "cropnet", "widths": {"backbone": "efflite1", "backbone_widths": {"decoder": 48}}, "n": 1}
    out = overridden(settings, {"widths": {"type_branch": True, "backbone_widths": {"decoder": 32}}, "n": 2})
    widths = {"backbone": "efflite1", "backbone_widths": {"decoder": 32}, "type_branch": True}
    assert out == {"arch": "cropnet", "n": 2, "widths": widths}
    assert settings["widths"] == {"backbone": "efflite1", "backbone_widths": {"decoder": 48}}  # not changed in place
    assert overridden(settings, {"widths": None})["widths"] is None  # a value that is not a table replaces


def tiny_cfg(**kw) -> TrainConfig:
    base = dict(model="mocnn_tiny", steps=20, batch_size=4, val_every=10, checkpoint_every=10, log_every=1, augment=0.0)
    return TrainConfig.from_dict({**base, **kw})


def test_the_mask_loss_settings_are_checked_and_left_out_of_old_records_at_their_defaults():
    cfg = tiny_cfg(mask_weighting="plain", mask_edge_weight=2.0, mask_iou=0.5)
    assert cfg.mask_options() == {"weighting": "plain", "edge_weight": 2.0, "iou": 0.5}
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert "mask_weighting" not in tiny_cfg().to_dict()  # a run recorded before them resumes as it was
    with pytest.raises(InputError, match="mask_weighting"):
        tiny_cfg(mask_weighting="focal")
    with pytest.raises(InputError, match="0 or more"):
        tiny_cfg(mask_iou=-1.0)


# -- losses ---------------------------------------------------------------------------------------------------
def test_mask_loss_hand_computed():
    gt = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    # p = 0.5 everywhere: w_fg = 4, w_bg = 4/3; (4 ln 2 + 3 * 4/3 ln 2) / 4 = 2 ln 2
    assert mask_loss(torch.zeros(1, 1, 2, 2), gt).item() == pytest.approx(2 * math.log(2), rel=1e-6)
    # p = 0.75 on the robot, 0.25 elsewhere: the weights make it mean_fg(-ln .75) + mean_bg(-ln .75)
    logits = torch.tensor([[[math.log(3), -math.log(3)], [-math.log(3), -math.log(3)]]])
    assert mask_loss(logits, gt).item() == pytest.approx(-2 * math.log(0.75), rel=1e-6)
    # an image without robot: only the background term, clipped weight of the empty class harmless
    assert mask_loss(torch.zeros(1, 2, 2), torch.zeros(1, 2, 2)).item() == pytest.approx(math.log(2), rel=1e-6)


def test_mask_loss_plain_edges_and_iou_hand_computed():
    gt = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    # no class weights: ln 2 on every pixel
    assert mask_loss(torch.zeros(1, 1, 2, 2), gt, weighting="plain").item() == pytest.approx(math.log(2), rel=1e-6)
    # a fat mask (every pixel robot at p = 0.75) costs more without the class weights than a thin miss does
    fat = torch.full((1, 1, 2, 2), math.log(3))
    thin = torch.full((1, 1, 2, 2), -math.log(3))
    assert mask_loss(fat, gt, weighting="plain") > mask_loss(thin, gt, weighting="plain")
    # the paper's weights make the one robot pixel weigh as much as the three others: the two cost the same
    assert mask_loss(fat, gt).item() == pytest.approx(mask_loss(thin, gt).item(), rel=1e-6)
    # a 2x2 robot in an 8x8 image: its outline band is the 6x6 square around it, less nothing (all within 2 px)
    big = torch.zeros(1, 1, 8, 8)
    big[..., 3:5, 3:5] = 1
    band = outline_band(big)
    assert band.sum().item() == 36 and band[0, 0, 1:7, 1:7].min().item() == 1
    # the band weighs 1 + w on its pixels: at p = 0.5 everywhere, ln 2 * (64 + 36 w) / 64
    half = torch.zeros(1, 1, 8, 8)
    got = mask_loss(half, big, weighting="plain", edge_weight=2.0).item()
    assert got == pytest.approx(math.log(2) * (64 + 72) / 64, rel=1e-6)
    # soft IoU at p = 0.5 everywhere: intersection 2, union 4 + 32 - 2 = 34; the term 1 - 2/34, on robot images only
    got = mask_loss(half, big, weighting="plain", iou=1.0).item()
    assert got == pytest.approx(math.log(2) + 1 - 2 / 34, rel=1e-6)
    empty = torch.zeros(1, 1, 8, 8)
    assert mask_loss(half, empty, weighting="plain", iou=1.0).item() == pytest.approx(math.log(2), rel=1e-6)
    with pytest.raises(ValueError, match="weighting"):
        mask_loss(half, big, weighting="focal")


def test_regression_and_type_losses_hand_computed():
    gt = torch.tensor([[[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]]])
    assert joints_loss(torch.zeros(1, 2, 3), gt).item() == pytest.approx(3.0, rel=1e-6)  # (5 + 1) / 2
    assert base_loss(torch.zeros(2, 3), torch.tensor([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]])).item() == pytest.approx(1.5)
    assert type_loss(torch.zeros(1, 3), torch.tensor([2])).item() == pytest.approx(math.log(3), rel=1e-6)


def test_total_loss_weights():
    outputs = {
        "mask_logits": torch.zeros(1, 1, 2, 2),
        "joints": torch.zeros(1, 2, 3),
        "base": torch.zeros(1, 3),
        "type_logits": torch.zeros(1, 3),
    }
    batch = {
        "mask": torch.tensor([[[1.0, 0.0], [0.0, 0.0]]]),
        "keypoints_cam": torch.tensor([[[1.0, 2.0, 2.0], [3.0, 4.0, 0.0], [0.0, 0.0, 1.0]]]),
        "base_cam": torch.tensor([[1.0, 2.0, 2.0]]),
        "robot_type": torch.tensor([0]),
    }
    t = total_loss(outputs, batch)
    expected = 1.0 * 2 * math.log(2) + 1.5 * 3.0 + 1.5 * 3.0 + 0.3 * math.log(3)
    assert t["total"].item() == pytest.approx(expected, rel=1e-6)
    t2 = total_loss(outputs, batch, LossWeights(mask=0, joints=1, base=0, type=0))
    assert t2["total"].item() == pytest.approx(3.0, rel=1e-6)


def test_perfect_prediction_has_finite_gradients():
    pred = torch.zeros(2, 7, 3, requires_grad=True)
    joints_loss(pred, torch.zeros(2, 7, 3)).backward()
    assert torch.isfinite(pred.grad).all()


# -- the model ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["mocnn_tiny", "mocnn"])
def test_shapes_and_every_parameter_gets_a_gradient(name):
    torch.manual_seed(0)
    model = create_model(name)
    x = torch.rand(2, 3, 212, 256)
    out = model(x)
    assert out["mask_logits"].shape == (2, 1, 212, 256)
    assert out["base"].shape == (2, 3) and out["joints"].shape == (2, 7, 3) and out["type_logits"].shape == (2, 3)
    batch = {
        "mask": (torch.rand(2, 212, 256) > 0.9).float(),
        "keypoints_cam": torch.randn(2, 8, 3),
        "base_cam": torch.randn(2, 3),
        "robot_type": torch.tensor([0, 2]),
    }
    total_loss(out, batch)["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing


def test_default_model_size():
    n = sum(p.numel() for p in create_model("mocnn").parameters())
    assert n * 4 < 20e6  # ships under 20 MB in float32


def test_save_load_round_trip(tmp_path):
    model = create_model("mocnn_tiny").eval()
    save_model(model, tmp_path / "m")
    again = load_model(tmp_path / "m").eval()
    x = torch.rand(1, 3, 212, 256)
    with torch.no_grad():
        a, b = model(x), again(x)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    assert again.config == model.config
    (tmp_path / "m" / "model.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(InputError, match="damaged"):
        load_model(tmp_path / "m")
    with pytest.raises(InputError, match="unknown architecture"):
        create_model(ModelConfig(arch="resnet9000"))
    with pytest.raises(InputError, match="unknown model"):
        model_config("nope")


def test_metrics_on_known_predictions():
    gt = Targets(
        mask=np.array([[[True, False], [False, False]]]),
        robot_type=np.array([1]),
        base=np.zeros((1, 3)),
        joints=np.zeros((1, 7, 3)),
    )
    perfect = paper_metrics(Predictions(gt.mask.copy(), gt.robot_type.copy(), gt.base.copy(), gt.joints.copy()), gt)
    assert perfect == {"mask_accuracy": 1.0, "mask_iou": 1.0, "type_accuracy": 1.0, "joint_error_cm": 0.0,
                       "base_error_cm": 0.0}  # fmt: skip
    shifted = Predictions(np.zeros_like(gt.mask), np.array([0]), gt.base + [0.03, 0.04, 0], gt.joints + [0, 0, 0.02])
    m = paper_metrics(shifted, gt)
    assert m["mask_accuracy"] == 0.75 and m["mask_iou"] == 0.0 and m["type_accuracy"] == 0.0
    assert m["base_error_cm"] == pytest.approx(5.0) and m["joint_error_cm"] == pytest.approx(2.0)
    # a fat mask: the robot's pixel and two false ones; a thin one: half of a two-pixel robot
    fat = np.array([[[True, True], [True, False]]])
    assert mask_false_missed(fat, gt.mask) == pytest.approx((2 / 3, 0.0))
    two = np.array([[[True, True], [False, False]]])
    assert mask_false_missed(gt.mask, two) == pytest.approx((0.0, 0.5))
    assert mask_false_missed(np.zeros((1, 2, 2), bool), np.zeros((1, 2, 2), bool)) == (0.0, 0.0)


def test_precision_choice():
    assert pick_precision("fp32", torch.device("cpu")) == "fp32"
    assert pick_precision("auto", torch.device("cpu")) in ("fp32", "bf16")


# -- training -------------------------------------------------------------------------------------------------
def test_the_learning_rate_falls_from_lr_to_lr_end_as_the_decay_says():
    """Exponential (the default, a constant ratio per step) and cosine (near lr for longer) both start at lr and
    end at lr_end; half way the exponential is at the geometric mean, the cosine at the arithmetic one."""
    from robloc.train.loop import _lr

    exp = tiny_cfg(steps=101, lr=1e-3, lr_end=1e-6)
    cos = tiny_cfg(steps=101, lr=1e-3, lr_end=1e-6, lr_decay="cosine")
    for cfg in (exp, cos):
        assert _lr(cfg, 0) == pytest.approx(1e-3) and _lr(cfg, 100) == pytest.approx(1e-6)
        assert all(_lr(cfg, s + 1) < _lr(cfg, s) for s in range(100))
    assert _lr(exp, 50) == pytest.approx(1e-3 * 1e-3**0.5)
    assert _lr(cos, 50) == pytest.approx((1e-3 + 1e-6) / 2)
    assert "lr_decay" not in exp.to_dict() and cos.to_dict()["lr_decay"] == "cosine"  # old runs resume as they were
    with pytest.raises(InputError, match="lr_decay"):
        tiny_cfg(lr_decay="linear")


def test_a_run_cut_short_and_continued_on_another_schedule_is_one_config():
    """``early_schedule``: before its step the learning rate follows the longer schedule the run was started on,
    from there the run's own (the shipped close look's third run: 1500 steps of an 8000-step schedule, then 6000)."""
    from robloc.train.loop import _lr

    cut = tiny_cfg(steps=6000, lr=3e-4, lr_end=1e-5, early_schedule=[1500, 8000])
    started, continued = tiny_cfg(steps=8000, lr=3e-4, lr_end=1e-5), tiny_cfg(steps=6000, lr=3e-4, lr_end=1e-5)
    assert all(_lr(cut, s) == _lr(started, s) for s in (0, 700, 1499))
    assert all(_lr(cut, s) == _lr(continued, s) for s in (1500, 4000, 5999))
    assert _lr(cut, 1499) > _lr(cut, 1500) * 1.1  # the cut: the rate drops onto the shorter schedule
    assert "early_schedule" not in continued.to_dict() and cut.to_dict()["early_schedule"] == [1500, 8000]
    with pytest.raises(InputError, match="early_schedule"):
        tiny_cfg(early_schedule=[1500])


@pytest.mark.slow
def test_tiny_model_overfits_a_handful_of_frames(data, tmp_path):
    cfg = tiny_cfg(steps=150, lr=3e-3, lr_end=3e-3, batch_size=4, log_every=5, val_every=150, checkpoint_every=150)
    run = train(cfg, data, tmp_path / "run", progress=False)
    rows = (run / "log.csv").read_text().splitlines()[1:]
    totals = [float(r.split(",")[2]) for r in rows]
    assert np.mean(totals[-3:]) < 0.5 * np.mean(totals[:3])
    for name in ("config.json", "log.csv", "val.csv", "checkpoint.safetensors", "model/model.json", "best/model.json"):
        assert (run / name).exists(), name
    record = json.loads((run / "config.json").read_text())
    assert record["data"]["meta_hash"] and record["train"]["steps"] == 150
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert load_model(run).config.arch == "mocnn"


def _weights(path: Path) -> dict[str, torch.Tensor]:
    with safe_open(str(path / "model" / "model.safetensors"), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118


def test_training_only_some_parameters_keeps_the_rest_and_its_batch_statistics(data, tmp_path):
    first = train(tiny_cfg(steps=4, val_every=4, checkpoint_every=4), data, tmp_path / "a", progress=False)
    cfg = tiny_cfg(steps=4, val_every=2, checkpoint_every=4, lr=1e-2, train_only=["type_head", "base_head"])
    again = train(cfg, data, tmp_path / "b", init=first, progress=False)
    before, after = _weights(first), _weights(again)
    changed = sorted({k.split(".")[0] for k in before if not torch.equal(before[k], after[k])})
    assert changed == ["base_head", "type_head"]  # the shared layers' running means included: all kept
    with pytest.raises(InputError, match="train_only"):
        train(tiny_cfg(steps=2, train_only=["no_such_layer"]), data, tmp_path / "c", init=first, progress=False)


@pytest.mark.slow
def test_killed_and_resumed_equals_uninterrupted(data, tmp_path):
    args = ["--model", "mocnn_tiny", "--steps", "60", "--batch-size", "8", "--seed", "3"]
    config = tmp_path / "train.toml"
    config.write_text("checkpoint_every = 10\nval_every = 30\naugment = 0.5\ndeterministic = true\n")
    clean = tmp_path / "clean"
    result = run_cli("train", "--data", str(data), "--out", str(clean), "--config", str(config), *args)
    assert result.returncode == 0, result.stderr
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "robloc.cli", "train", "--data", str(data), "--out", str(killed), "--config",
           str(config), *args]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (killed / "checkpoint.safetensors").exists():
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with safe_open(str(killed / "checkpoint.safetensors"), framework="pt") as f:
        kept = json.loads(f.metadata()["robloc"])
    step, wall_kept = kept["step"], kept["extra"]["wall_s"]
    assert step < 60 and not (killed / "model").exists() and wall_kept > 0
    result = run_cli("train", "--data", str(data), "--out", str(killed), "--config", str(config), *args, "--resume")
    assert result.returncode == 0, result.stderr
    a, b = _weights(clean), _weights(killed)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (killed / "log.csv").read_text().count("\n60,") == 1
    trained = json.loads((killed / "model" / "model.json").read_text())["trained"]
    assert trained["wall_s"] > wall_kept and trained["resumed_at"] == step and "wall_s_from_step" not in trained


def test_a_run_folder_records_relative_paths_and_resumes_from_an_old_absolute_record(data, tmp_path):
    first = train(tiny_cfg(steps=2, val_every=2, checkpoint_every=2), data, tmp_path / "a", progress=False)
    cfg = tiny_cfg(steps=2, val_every=2, checkpoint_every=2)
    run = train(cfg, data, tmp_path / "b", init=first / "model", progress=False)
    for name in ("config.json", "model/model.json", "best/model.json"):
        path = json.loads((run / name).read_text())["data"]["path"]
        assert not Path(path).is_absolute() and Path(path).resolve() == data.resolve(), (name, path)
    record = json.loads((run / "config.json").read_text())
    assert not Path(record["init"]).is_absolute() and Path(record["init"]).resolve() == (first / "model").resolve()
    # a run recorded before its paths were relative (absolute ones) resumes as it did
    record["data"]["path"], record["init"] = str(data.resolve()), str((first / "model").resolve())
    (run / "config.json").write_text(json.dumps(record))
    train(cfg, data, run, resume=True, init=first / "model", progress=False)
    # a run that started from a pretrained backbone records it; resumed, it starts from its checkpoint instead
    (run / "config.json").write_text(json.dumps({**record, "pretrained": "ImageNet weights"}))
    train(cfg, data, run, resume=True, init=first / "model", progress=False)
    assert json.loads((run / "config.json").read_text())["pretrained"] == "ImageNet weights"
    record["data"]["path"] = str(tmp_path)
    (run / "config.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match="another config or other data"):
        train(cfg, data, run, resume=True, init=first / "model", progress=False)


@pytest.mark.slow
def test_two_process_torchrun(data, tmp_path):
    torchrun = Path(sys.executable).parent / "torchrun"
    if not torchrun.exists():
        pytest.skip("torchrun is not installed beside this Python")
    out = tmp_path / "ddp"
    result = subprocess.run(
        [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "robloc.cli", "train", "--data", str(data),
         "--out", str(out), "--model", "mocnn_tiny", "--steps", "6", "--batch-size", "4"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert (out / "model" / "model.safetensors").exists()
    rows = (out / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,") and [r.split(",")[0] for r in rows[1:]] == ["6"]  # rank 0 logs, once


def test_nan_stops_the_run_and_keeps_the_checkpoint(data, tmp_path):
    cfg = tiny_cfg(steps=200, lr=1e9, lr_end=1e9, checkpoint_every=1, val_every=1000)
    with pytest.raises(TrainingError, match="became") as e:
        train(cfg, data, tmp_path / "nan", progress=False)
    assert "checkpoint" in str(e.value)
    with safe_open(str(tmp_path / "nan" / "checkpoint.safetensors"), framework="pt") as f:
        assert all(torch.isfinite(f.get_tensor(k)).all() for k in f.keys() if k.startswith("model/"))  # noqa: SIM118


@pytest.mark.slow
def test_bad_input(data, tmp_path):
    r = run_cli("train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "not a folder" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("train", "--data", str(data), "--out", str(tmp_path / "o"), "--model", "nope")
    assert r.returncode == 2 and "unknown model" in r.stderr
    other = tmp_path / "other"
    shutil.copytree(data, other)
    meta = json.loads((other / "meta.json").read_text())
    meta["keypoint_names"] = meta["keypoint_names"][:-1] + ["tool_tip"]
    (other / "meta.json").write_text(json.dumps(meta))
    r = run_cli("train", "--data", str(other), "--out", str(tmp_path / "o2"), "--model", "mocnn_tiny")
    assert r.returncode == 2 and "keypoints" in r.stderr
    run = tmp_path / "run"
    r = run_cli("train", "--data", str(data), "--out", str(run), "--model", "mocnn_tiny", "--steps", "2")
    assert r.returncode == 0, r.stderr
    (run / "checkpoint.safetensors").write_bytes(b"\x00" * 100)
    r = run_cli("train", "--data", str(data), "--out", str(run), "--model", "mocnn_tiny", "--steps", "2", "--resume")
    assert r.returncode == 2 and "corrupt" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli("train", "--data", str(data), "--out", str(run), "--model", "mocnn_tiny", "--steps", "2")
    assert r.returncode == 2 and "--resume" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("stepz = 3\n")
    r = run_cli("train", "--data", str(data), "--out", str(tmp_path / "o3"), "--config", str(bad))
    assert r.returncode == 2 and "unknown training option" in r.stderr


def test_field_of_view_bands_are_the_grey_of_the_canonical_warp():
    from robloc.train.data import field_of_view_bands
    from robloc.warp import PAD_GREY

    images = torch.rand(64, 3, 53, 64) * 0.2  # dark: never the pad grey
    same = field_of_view_bands(images, torch.Generator().manual_seed(0), 0.0)
    assert torch.equal(same, images)
    banded = field_of_view_bands(images, torch.Generator().manual_seed(0), 0.5)
    grey = (banded - PAD_GREY / 255).abs().lt(1e-6).all(1)  # (B, H, W): every channel grey
    share = grey.float().mean((1, 2))
    touched = share > 0
    assert 16 < touched.sum() < 48 and share.max() <= 0.56  # about half the images; at least 45 % kept
    for g in grey[touched]:  # whole rows or whole columns: a narrower lens, not holes
        rows, cols = g.all(1), g.all(0)
        assert torch.equal(g, rows[:, None].expand_as(g)) or torch.equal(g, cols[None, :].expand_as(g))
    assert torch.equal(banded[~touched], images[~touched])


def test_a_backdrop_goes_behind_the_robot_and_only_a_windows_glare_reaches_it():
    from robloc.train.data import backdrop

    images = 0.2 + 0.3 * torch.rand(256, 3, 40, 48)
    masks = torch.zeros(256, 40, 48)
    masks[:, 10:30, 16:32] = 1  # the robot
    assert backdrop(images, masks, torch.Generator().manual_seed(0), 0.0) is images
    out = backdrop(images, masks, torch.Generator().manual_seed(0), 0.5)
    assert torch.equal(out, backdrop(images, masks, torch.Generator().manual_seed(0), 0.5))  # the generator's alone
    changed = (out - images).abs().amax((1, 2, 3)) > 1e-3
    assert 96 < changed.sum() < 160 and float(out.min()) >= 0 and float(out.max()) <= 1
    robot = masks[:, None].expand_as(images) > 0
    assert (out[robot] >= images[robot] - 1e-6).all()  # on the robot only glare: brighter, never covered
    burnt = (out > 0.91).all(1) & (masks == 0)  # window pixels beside the robot: near white
    coloured = ((out - images).abs().amax(1) > 1e-3) & (masks == 0) & ~burnt
    assert burnt.any((1, 2)).sum() > 30 and coloured.any((1, 2)).sum() > 30  # both kinds, on about half each
    veiled = (out[robot].view(-1) - images[robot].view(-1)).abs() > 1e-3
    assert 0 < veiled.float().mean() < 0.5  # glare on some robots' pixels, not all


def test_robot_look_changes_only_the_robots_pixels_of_about_its_share_of_images():
    from robloc.train.data import robot_look

    images = 0.2 + 0.6 * torch.rand(64, 3, 20, 24)
    masks = torch.zeros(64, 20, 24)
    masks[:, 5:15, 8:16] = 1  # the robot
    assert robot_look(images, masks, torch.Generator().manual_seed(0), 0.0) is images
    looked = robot_look(images, masks, torch.Generator().manual_seed(0), 0.5)
    again = robot_look(images, masks, torch.Generator().manual_seed(0), 0.5)
    assert torch.equal(looked, again)  # from the generator alone: resumed runs see the same batches
    off = masks[:, None].expand_as(images) == 0
    assert torch.equal(looked[off], images[off])  # the scene is as it was
    changed = (looked - images).abs().amax((1, 2, 3)) > 1e-3
    assert 16 < changed.sum() < 48
    ratio = looked[changed][:, :, 5:15, 8:16].mean((1, 2, 3)) / images[changed][:, :, 5:15, 8:16].mean((1, 2, 3))
    assert ratio.min() < 0.7 and ratio.max() > 1.05 and float(looked.min()) >= 0 and float(looked.max()) <= 1


def test_kpnet_lifts_its_pixels_with_the_camera_model_and_trains(tmp_path):
    from robloc.camera import Intrinsics
    from robloc.infer import Localiser, export_onnx

    model = create_model("kpnet_tiny").eval()
    k = Intrinsics.from_dict(model.config.intrinsics)
    x = torch.rand(2, 3, 212, 256)
    with torch.no_grad():
        out = model(x)
    assert out["mask_logits"].shape == (2, 1, 212, 256) and out["joints"].shape == (2, 7, 3)
    points = torch.cat([out["base"][:, None], out["joints"]], 1).numpy()
    np.testing.assert_allclose(k.project(points), out["keypoints_px"].numpy(), atol=1e-3)  # lifted, not regressed
    np.testing.assert_allclose(points[..., 2], out["keypoint_depth"].numpy(), rtol=1e-6)
    c = out["keypoint_confidence"].numpy()
    assert c.shape == (2, 8) and (c > 0).all() and (c <= 1).all()
    save_model(model, tmp_path / "m")
    export_onnx(model, tmp_path / "m" / "model.onnx")
    a = Localiser.load(tmp_path / "m").forward(x.numpy())
    b = Localiser.load(tmp_path / "m", backend="onnx").forward(x.numpy())
    for name in a:
        np.testing.assert_allclose(a[name], b[name], atol=1e-3, err_msg=name)
    # the pixel term trains: a batch's loss falls
    target = {"keypoints_cam": torch.tensor(points[:1]).repeat(4, 1, 1) * 0 + torch.tensor([0.1, 0.05, 2.0])}
    cam = torch.tensor([k.fx, k.fy, k.cx, k.cy, k.width, k.height])
    from robloc.train.losses import pixel_loss

    model.train()
    opt = torch.optim.Adam(model.parameters(), 1e-2)
    img = torch.rand(4, 3, 212, 256)
    first = None
    for _ in range(15):
        loss = pixel_loss(model(img)["keypoints_px"], target["keypoints_cam"], cam)
        first = first if first is not None else float(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.5 * first


def test_heatmap_loss_is_least_with_the_peak_on_the_true_pixel():
    from robloc.train.losses import heatmap_loss

    cam = torch.tensor([182.7, 182.7, 127.2, 102.4, 256.0, 212.0])
    kp = torch.tensor([[[0.1, 0.05, 2.0], [5.0, 0.0, 1.0]]])  # the second is far outside the image
    u, v = 182.7 * 0.1 / 2.0 + 127.2, 182.7 * 0.05 / 2.0 + 102.4
    cells_u, cells_v = torch.arange(64.0), torch.arange(53.0)

    def peak(at_u: float, at_v: float) -> torch.Tensor:
        cu, cv = (at_u + 0.5) / 4.0 - 0.5, (at_v + 0.5) / 4.0 - 0.5
        d2 = (cells_v[:, None] - cv) ** 2 + (cells_u[None, :] - cu) ** 2
        return (-d2 / 2.0)[None, None].repeat(1, 2, 1, 1)

    right = heatmap_loss(peak(u, v), kp, cam)
    off = heatmap_loss(peak(u + 12, v), kp, cam)
    assert right < off
    garbage = peak(u, v)
    garbage[0, 1] = torch.randn(53, 64) * 50  # the keypoint outside the image does not count
    assert torch.isclose(heatmap_loss(garbage, kp, cam), right)


def test_train_input_size_joins_the_configs_model_overrides(crops, tmp_path):
    """`robloc train --input-size 96` trains the close look at 96 px a side, the config file's other model
    overrides kept; with --init, the init model's weights at the new size."""
    from robloc.cli import main

    config = tmp_path / "close.json"
    config.write_text(json.dumps({"model": "cropnet_tiny", "batch_size": 2, "val_every": 1, "checkpoint_every": 1,
                                  "augment": 0.0, "model_overrides": {"depth_units": "type"}}))  # fmt: skip
    args = ["train", "--data", str(crops), "--config", str(config), "--steps", "1", "--input-size", "96"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    cfg = load_model(tmp_path / "a").config
    assert tuple(cfg.input_size) == (96, 96) and cfg.depth_units == "type"
    args[-1] = "128"
    assert main([*args, "--out", str(tmp_path / "b"), "--init", str(tmp_path / "a")]) == 0
    assert tuple(load_model(tmp_path / "b").config.input_size) == (128, 128)
    assert main([*args[:-1], "100", "--out", str(tmp_path / "c")]) == 2  # not a multiple of 16: refused
