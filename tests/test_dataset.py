"""Data sets: presets and splits, reproducible and resumable generation, shards, checks, import, torch Dataset."""

import itertools
import json
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from robloc.camera import Intrinsics, look_at
from robloc.dataset.check import check_dataset
from robloc.dataset.format import Dataset, meta_differences
from robloc.dataset.generate import FrameMaker, generate, merge_shards
from robloc.dataset.presets import PAPER_RECORDINGS, GeneratorConfig, frame_plan, make_splits, preset_config
from robloc.dataset.torch_dataset import Augment, RobotImageDataset
from robloc.errors import InputError, RenderBackendError
from robloc.render import Renderer, SceneConfig
from robloc.robots import load_robot

TINY_ARGS = ["--preset", "tiny", "--frames", "9", "--size", "96x80", "--seed", "11"]


def tiny_config():
    return preset_config("tiny", frames=9, size=(96, 80))


def run_cli(*args, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300, **kwargs
    )


def files_of(root: Path) -> dict[str, bytes]:
    """Every file that defines a data set's content, by relative path."""
    names = ["meta.json", "labels.jsonl", "splits.json"]
    names += [str(p.relative_to(root)) for p in sorted((root / "mask").glob("*.png"))]
    names += [str(p.relative_to(root)) for p in sorted((root / "rgb").glob("*.jpg"))]
    return {n: (root / n).read_bytes() for n in names if (root / n).exists()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny") / "ds"
    generate(tiny_config(), root, seed=11, workers=1, progress=False)
    return root


def test_paper_preset_counts_and_splits():
    cfg = preset_config("paper")
    plan = frame_plan(cfg)
    counts = {}
    for f in plan:
        counts[f.recording] = counts.get(f.recording, 0) + 1
    assert counts == {name: n for name, _, n in PAPER_RECORDINGS}
    assert [f.id for f in plan] == list(range(4350))
    splits = make_splits(cfg, seed=0)
    assert set(splits) == {"random", "recording"}
    random = splits["random"]
    assert len(random["train"]) == 3480 and len(random["test"]) == 870
    assert set(random["train"]).isdisjoint(random["test"])
    held = {plan[i].recording for i in splits["recording"]["test"]}
    robots_of = {name: robot for name, robot, _ in PAPER_RECORDINGS}
    assert sorted(robots_of[r] for r in held) == ["ur10", "ur3", "ur5"]  # one whole recording per robot
    assert set(splits["recording"]["train"]) | set(splits["recording"]["test"]) == set(range(4350))
    assert make_splits(cfg, seed=0) == splits and make_splits(cfg, seed=1) != splits


def test_freecam_preset_balanced():
    cfg = preset_config("freecam")
    assert cfg.frames == 20_000 and cfg.image_size == (512, 424)
    plan = frame_plan(cfg)
    robots = [f.robot for f in plan]
    assert {r: robots.count(r) for r in set(robots)} == {"ur3": 6667, "ur5": 6667, "ur10": 6666}
    parts = make_splits(cfg, seed=3)["frame"]
    assert sum(len(p) for p in parts.values()) == 20_000
    with pytest.raises(InputError, match="unknown preset"):
        preset_config("nope")


def test_a_free_cameras_elevation_and_roll_can_leave_the_presets_ranges(tmp_path):
    cfg = preset_config("tiny", frames=3, size=(64, 53), camera={"elevation": (80.0, 88.0), "roll": (30.0, 40.0)})
    assert cfg.camera.elevation == (80.0, 88.0) and cfg.camera.roll == (30.0, 40.0)
    assert GeneratorConfig.from_dict(cfg.to_dict()).camera == cfg.camera  # meta.json says what was drawn
    try:
        out = generate(cfg, tmp_path / "overhead", progress=False)
    except RuntimeError as e:  # no OpenGL here
        pytest.skip(str(e))
    for frame in Dataset(out).frames:
        R_base_cam = np.linalg.inv(frame.T_cam_base)[:3, :3]
        forward, right = R_base_cam[:, 2], R_base_cam[:, 0]
        assert 80.0 - 1e-6 <= np.degrees(np.arcsin(-forward[2])) <= 88.0 + 1e-6  # looking down from above
        level = np.cross(forward, [0.0, 0.0, 1.0])
        level /= np.linalg.norm(level)
        roll = np.degrees(np.arctan2(right @ np.cross(forward, level), right @ level))
        assert 30.0 - 1e-6 <= roll <= 40.0 + 1e-6
    bad_ranges = (({"elevation": (70.0, 95.0)}, "--elevation must be"), ({"roll": (20.0, 10.0)}, "--roll must be"))
    for bad, words in bad_ranges:
        with pytest.raises(InputError, match=words):
            preset_config("workcell", camera=bad)
    with pytest.raises(InputError, match="stand on tripods"):
        preset_config("recording", camera={"elevation": (10.0, 20.0)})


def test_tiny_dataset_is_complete_and_checks(tiny):
    ds = Dataset(tiny)
    assert len(ds) == 9 and ds.meta["complete"] and ds.meta["image_size"] == [96, 80]
    assert ds.keypoint_names[0] == "base" and len(ds.keypoint_names) == 8
    frame = ds.frames[0]
    assert ds.rgb(frame).shape == (80, 96, 3) and ds.mask(frame).shape == (80, 96)
    assert frame.mask_fraction == pytest.approx(ds.mask(frame).mean(), abs=1e-6)
    report = check_dataset(tiny, progress=False)
    assert report.ok, report.problems
    assert any("frames per robot" in line for line in report.summary)
    assert not (tiny / ".parts").exists()


def test_same_seed_same_bytes_for_one_and_two_workers(tiny, tmp_path):
    two = tmp_path / "two"
    generate(tiny_config(), two, seed=11, workers=2, progress=False)
    a, b = files_of(tiny), files_of(two)
    assert a.keys() == b.keys() and len(a) == 3 + 2 * 9
    assert a == b


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_data_set(tiny, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "robloc.cli", "generate", *TINY_ARGS, "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / ".parts").glob("*.json"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list((out / ".parts").glob("*.json")))
    assert 3 <= done < 9, "the run should have been killed part-way"
    with pytest.raises(InputError, match="not complete"):
        Dataset(out)
    result = run_cli("generate", *TINY_ARGS, "--workers", "1", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert files_of(out) == files_of(tiny)
    stamp = (out / "rgb" / "000000.jpg").stat().st_mtime_ns
    assert run_cli("generate", *TINY_ARGS, "--workers", "1", "--out", str(out)).returncode == 0
    assert (out / "rgb" / "000000.jpg").stat().st_mtime_ns == stamp  # a finished data set: nothing redone


def test_shards_merge_into_the_single_run(tiny, tmp_path):
    shards = []
    for k in range(2):
        shard = tmp_path / f"shard{k}"
        generate(tiny_config(), shard, seed=11, workers=1, shard=(k, 2), progress=False)
        shards.append(shard)
    merged = merge_shards(shards, tmp_path / "merged")
    assert files_of(merged) == files_of(tiny)
    with pytest.raises(InputError, match="missing"):
        merge_shards(shards[:1], tmp_path / "half")


def test_check_finds_broken_frames(tiny, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(tiny, broken)
    (broken / "rgb" / "000001.jpg").unlink()
    jpg = broken / "rgb" / "000002.jpg"
    jpg.write_bytes(jpg.read_bytes()[: len(jpg.read_bytes()) // 3])
    lines = (broken / "labels.jsonl").read_text().splitlines()
    record = json.loads(lines[3])
    record["mask_fraction"] = record["mask_fraction"] + 0.05
    lines[3] = json.dumps(record)
    (broken / "labels.jsonl").write_text("\n".join(lines) + "\n")
    report = check_dataset(broken, progress=False)
    text = "\n".join(report.problems)
    assert "frame 1: rgb/000001.jpg is missing" in text
    assert "frame 2: rgb/000002.jpg is missing or unreadable" in text
    assert "frame 3: mask_fraction" in text
    result = run_cli("dataset", "check", str(broken))
    assert result.returncode == 1 and "3 problem(s)" in result.stdout


def test_meta_differences_names_changed_and_new_settings():
    old = {"seed": 1, "complete": True, "config": {"randomisation": {"walls": [0, 3]}}}
    new = {"seed": 1, "config": {"randomisation": {"walls": [0, 2], "racks": [0, 0]}}}
    assert meta_differences(old, new) == ["config.randomisation.racks", "config.randomisation.walls"]
    assert meta_differences(old, old) == []


def test_refuses_another_config_and_loses_nothing(tiny, tmp_path):
    out = tmp_path / "kept"
    shutil.copytree(tiny, out)
    before = files_of(out)
    other = [a if a != "11" else "12" for a in TINY_ARGS]
    result = run_cli("generate", *other, "--out", str(out))
    assert result.returncode == 2 and "another config" in result.stderr
    assert "differs in seed" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert files_of(out) == before
    (out / "meta.json").write_text("{ not json")
    result = run_cli("generate", *TINY_ARGS, "--out", str(out))
    assert result.returncode == 2 and "corrupt" in result.stderr
    assert all((out / n).read_bytes() == b for n, b in before.items() if n != "meta.json")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--preset", "nope"], "unknown preset"),
        (["--preset", "tiny", "--frames", "0"], "at least 1"),
        (["--preset", "tiny", "--workers", "0"], "at least 1"),
        (["--preset", "tiny", "--shard", "3/2"], "0 <= K < N"),
        (["--preset", "tiny", "--backgrounds", "/nonexistent"], "not a folder"),
    ],
)
def test_generate_bad_input(tmp_path, args, message):
    result = run_cli("generate", *args, "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and message in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_unwritable_output(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = run_cli("generate", *TINY_ARGS, "--out", str(blocker))
    assert result.returncode == 2 and "not a folder" in result.stderr
    assert blocker.read_text() == "x"
    result = run_cli("generate", *TINY_ARGS, "--out", str(blocker / "sub"))
    assert result.returncode == 2 and "cannot write" in result.stderr


def test_backgrounds_recorded(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)).save(photos / f"p{i}.jpg")
    out = generate(preset_config("tiny", frames=3, size=(64, 53)), tmp_path / "bg", photos_dir=photos, progress=False)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["backgrounds"]["photos"] == 3 and len(meta["backgrounds"]["sha256"]) == 64


def test_contact_sheet(tiny, tmp_path):
    result = run_cli("dataset", "show", str(tiny), "--n", "4", "--out", str(tmp_path / "sheet.png"))
    assert result.returncode == 0, result.stderr
    sheet = np.asarray(Image.open(tmp_path / "sheet.png"))
    assert sheet.shape[1] == 2 * 256 and sheet.std() > 10


@pytest.mark.slow
def test_import_real_recording(tmp_path):
    """A recording made the real way (images + joint states + calibration) imports with consistent labels."""
    robot = load_robot("ur5")
    K = Intrinsics(fx=160.0, fy=159.5, cx=80.0, cy=60.0, width=160, height=120)
    T = look_at([1.6, 1.1, 1.0], [0.0, 0.0, 0.3])
    images = tmp_path / "images"
    images.mkdir()
    rows = ["image,shoulder_pan,shoulder_lift,elbow,wrist_1,wrist_2,wrist_3"]
    qs = [np.array([0.1 * i, -1.2, 1.3, -1.0, -1.57, 0.2]) for i in range(3)]
    with Renderer(robot, K, SceneConfig()) as r:
        for i, q in enumerate(qs):
            Image.fromarray(r.render(q, T).rgb).save(images / f"frame{i}.png")
            rows.append(f"frame{i}.png," + ",".join(f"{v:.6f}" for v in q))
    (tmp_path / "joints.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "T_cam_base.yaml").write_text(yaml.safe_dump({"T_cam_base": T.tolist()}))
    K.to_yaml(tmp_path / "camera.yaml")
    out = tmp_path / "real"
    result = run_cli(
        "dataset", "import", "--robot", "ur5", "--images", str(images), "--joints", str(tmp_path / "joints.csv"),
        "--extrinsics", str(tmp_path / "T_cam_base.yaml"), "--intrinsics", str(tmp_path / "camera.yaml"),
        "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert check_dataset(out, progress=False).ok
    ds = Dataset(out)
    assert len(ds) == 3 and ds.meta["preset"] == "import"
    np.testing.assert_allclose(ds.frames[2].q, qs[2], atol=1e-6)
    assert ds.frames[0].mask_fraction > 0.005
    (tmp_path / "bad.csv").write_text("image,a,b\nframe0.png,1,2\n")
    result = run_cli(
        "dataset", "import", "--robot", "ur5", "--images", str(images), "--joints", str(tmp_path / "bad.csv"),
        "--extrinsics", str(tmp_path / "T_cam_base.yaml"), "--intrinsics", str(tmp_path / "camera.yaml"),
        "--out", str(tmp_path / "bad"),
    )  # fmt: skip
    assert result.returncode == 2 and "columns" in result.stderr
    # the same recording as a labels file, the camera pose per frame (a camera that moves between frames)
    Ts = [T, look_at([1.5, -1.2, 1.1], [0.0, 0.0, 0.3]), T]
    frames = [{"image": f"frame{i}.png", "robot_type": "ur5", "q": q.tolist(), "T_cam_base": Ts[i].tolist()}
              for i, q in enumerate(qs)]  # fmt: skip
    (tmp_path / "labels.json").write_text(json.dumps({"frames": frames}))
    labelled = tmp_path / "labelled"
    result = run_cli("dataset", "import", "--labels", str(tmp_path / "labels.json"), "--images", str(images),
                     "--intrinsics", str(tmp_path / "camera.yaml"), "--out", str(labelled))  # fmt: skip
    assert result.returncode == 0, result.stderr
    ds2 = Dataset(labelled)
    np.testing.assert_allclose(ds2.frames[0].keypoints_cam, ds.frames[0].keypoints_cam, atol=1e-6)
    np.testing.assert_allclose(ds2.frames[1].T_cam_base, Ts[1], atol=1e-6)
    frames[1]["robot_type"] = "ur10"
    (tmp_path / "mixed.json").write_text(json.dumps({"frames": frames}))
    result = run_cli("dataset", "import", "--labels", str(tmp_path / "mixed.json"), "--images", str(images),
                     "--intrinsics", str(tmp_path / "camera.yaml"), "--out", str(tmp_path / "mixed"))  # fmt: skip
    assert result.returncode == 2 and "same robot_type" in result.stderr


def test_torch_dataset_shapes_and_label_preserving_crop(tiny):
    plain = RobotImageDataset(tiny, part="train")
    item = plain[0]
    assert item["image"].shape == (3, 212, 256) and item["image"].dtype == torch.float32
    assert float(item["image"].min()) >= 0.0 and float(item["image"].max()) <= 1.0
    assert item["mask"].shape == (212, 256) and item["keypoints_cam"].shape == (8, 3)
    assert item["robot_type"].item() in (0, 1, 2)
    torch.manual_seed(0)
    cropped = RobotImageDataset(tiny, part="train", augment=Augment(crop=0.3))
    for i in range(len(cropped)):
        a, b = plain[i], cropped[i]
        torch.testing.assert_close(a["keypoints_cam"], b["keypoints_cam"])  # 3D stays in the camera frame
        K = b["K"].double().numpy()
        proj = (K @ b["keypoints_cam"].double().numpy().T).T
        np.testing.assert_allclose(proj[:, :2] / proj[:, 2:], b["keypoints_px"].numpy(), atol=1e-3)
    loader = torch.utils.data.DataLoader(plain, batch_size=3)
    batch = next(iter(loader))
    assert batch["image"].shape == (3, 3, 212, 256)


def test_scenes_vary(tiny):
    ds = Dataset(tiny)
    means = [ds.rgb(f).reshape(-1, 3).mean(0) for f in ds.frames]
    assert np.std(means, axis=0).max() > 5  # backgrounds and light differ from frame to frame


def test_data_from_another_camera_is_warped_into_the_network_camera(tiny):
    from robloc.warp import PAD_GREY, warp_image

    network = Intrinsics.kinect_v2().scaled(256, 212)
    same = RobotImageDataset(tiny, part="all", size=(256, 212), camera=network)
    assert same.camera is None  # the data's own camera, scaled: a plain resize, as in training
    data = Dataset(tiny)
    narrow = Intrinsics(fx=100.0, fy=100.0, cx=47.5, cy=39.5, width=96, height=80)  # a longer lens than the Kinect
    data.intrinsics = narrow  # what another camera's data set would say
    warped = RobotImageDataset(data, part="all", size=(256, 212), camera=network)
    rgb, mask, camera = warped.resized(0)
    assert camera == network and rgb.shape == (212, 256, 3) and mask.shape == (212, 256)
    np.testing.assert_array_equal(rgb, warp_image(data.rgb(warped.frames[0]), narrow, network))
    assert (rgb[0] == PAD_GREY).all() and (rgb[:, 0] == PAD_GREY).all()  # grey where the narrow lens saw nothing
    assert mask[0].max() == 0


def test_windows_lie_behind_the_robot_and_off_costs_no_draw():
    from robloc.render.randomise import RandomisationConfig, bright_windows, window_light

    h, w = 60, 80
    depth = np.full((h, w), np.inf)
    depth[:, :40] = 6.0  # a far wall
    depth[20:50, 30:50] = 2.0  # the robot
    depth[40:60, 0:20] = 1.0  # furniture in front of the robot
    mask = depth == 2.0
    lit = 0
    for seed in range(20):
        light = window_light(depth, mask, np.random.default_rng(seed))
        assert light[mask].max() == 0 and light[depth == 1.0].max() == 0
        lit += light.max() > 0.8
    assert lit >= 10
    rgb = np.full((h, w, 3), 90, np.uint8)
    rng = np.random.default_rng(3)
    assert bright_windows(rgb, depth, mask, rng, RandomisationConfig()) is rgb
    assert rng.uniform() == np.random.default_rng(3).uniform()  # no draw when off: other presets' data unchanged
    out = bright_windows(rgb, depth, mask, np.random.default_rng(3), RandomisationConfig(window_probability=1.0))
    assert out.dtype == np.uint8 and out.shape == rgb.shape and out.max() > 220 and out.min() < 90


def test_lab_preset_places_metal_racks():
    from robloc.render.randomise import SceneRandomiser, sample_room

    cfg = preset_config("lab", frames=4, size=(96, 80))
    assert cfg.randomisation.window_probability > 0 and cfg.randomisation.racks[1] > 0
    rcfg = cfg.randomisation
    robot = load_robot("ur5")
    q = np.array([0.0, -1.2, 1.2, -1.0, -1.57, 0.0])
    T = look_at(np.array([2.5, 0.5, 1.0]), np.array([0.0, 0.0, 0.4]))
    try:
        r = Renderer(robot, cfg.intrinsics, rcfg.scene_config())
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")
    with r:
        randomiser = SceneRandomiser(r, rcfg)
        racks = 0
        for seed in range(6):
            rng = np.random.default_rng(seed)
            room = sample_room(rng, rcfg)
            randomiser.set_room(room)
            r.set_pose(q)
            randomiser.place_surroundings(rng, room, T, robot.keypoints(q), robot.reach)
            metal = [g for g, p in randomiser._used if p.metal and r.model.geom_rgba[g, 3] > 0]
            racks += len(metal) >= 4
        assert racks >= 2


def test_stepped_recordings_move_one_joint_one_step_at_a_time_and_sines_keep_their_meta(tmp_path):
    from robloc.dataset.presets import stepped_counts, stepped_pose

    for _, _, n in PAPER_RECORDINGS:  # every recording's program has its frames, every joint moves
        counts = stepped_counts(n, 6)
        assert np.prod(counts) >= n and min(counts) >= 2 and np.prod(counts) // min(counts) * (min(counts) - 1) < n
    counts, low, high = (3, 2, 4), np.zeros(3), np.ones(3)
    poses = np.stack([stepped_pose(i, counts, np.full(3, 0.5), low, high) for i in range(24)])
    assert len({tuple(p) for p in poses}) == 24  # the whole grid, each pose once
    steps = np.abs(np.diff(poses, axis=0)) * np.array(counts)  # in grid steps
    np.testing.assert_allclose(np.sort(steps, axis=1)[:, :2], 0.0)  # one joint moves at a time ...
    np.testing.assert_allclose(steps.max(axis=1), 1.0)  # ... by one step
    sines = preset_config("paper", motion="sines")
    assert "motion" not in sines.to_dict()  # sine recordings made before keep their meta ...
    assert GeneratorConfig.from_dict(sines.to_dict()).motion == "sines"  # ... and read back as sines
    assert preset_config("paper").motion == "stepped"  # the seed's words are the preset's default
    cfg = preset_config("paper", frames=18, size=(128, 106))
    assert cfg.to_dict()["motion"] == "stepped"
    with pytest.raises(InputError, match="paper and recording presets"):
        preset_config("freecam", motion="stepped")
    try:
        root = generate(cfg, tmp_path / "stepped", seed=0, progress=False)
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")
    data = Dataset(root)
    by_recording: dict[str, list] = {}
    for f in data.frames:
        by_recording.setdefault(f.recording, []).append(f)
    assert len(by_recording) == 9 and sum(len(v) for v in by_recording.values()) == len(data.frames)
    # the program steps over the moves it cannot make (the preset's blocked_moves): every frame is one of its
    # recording's grid poses, in the program's order, the same as a fresh process works them out
    assert cfg.blocked_moves == "skip" and cfg.to_dict()["blocked_moves"] == "skip"
    maker = FrameMaker(cfg, 0)  # a fresh process works the same programs out
    low, high = np.asarray(cfg.q_low), np.asarray(cfg.q_high)
    try:
        for index, rec in enumerate(cfg.recordings):
            setup = maker._recording(index, load_robot(rec.robot))
            frames = by_recording[rec.name]
            np.testing.assert_allclose(np.stack([f.q for f in frames]), setup.program[: len(frames)], atol=1e-6)
            grid = (np.stack([f.q for f in frames]) - low) / (high - low) * np.asarray(setup.counts) - setup.offsets
            np.testing.assert_allclose(grid, np.round(grid), atol=1e-5)  # on the grid: no joint drawn at random
            assert all(maker._reachable(load_robot(rec.robot), f.q, f.T_cam_base) for f in frames)
    finally:
        maker.close()
    redraw = replace(cfg, blocked_moves="redraw")  # data sets made before the knob keep their meta.json
    assert "blocked_moves" not in redraw.to_dict()
    assert GeneratorConfig.from_dict(redraw.to_dict()).blocked_moves == "redraw"
    assert preset_config("paper", motion="sines").blocked_moves == "redraw"  # a sine recording has no program


def test_a_stepped_program_steps_over_blocked_moves_on_the_smallest_grid_that_has_its_frames(monkeypatch):
    """FrameMaker._stepped_program with a stand-in for what the tripod can show (``_reachable_many``: the elbow
    turned positive): the recording is the first reachable grid poses in the program's order, the grid grown past
    ``stepped_counts``'s until it has them; a program that reaches too little is the preset's error, soon."""
    from types import SimpleNamespace

    from robloc.dataset.generate import GenerationError
    from robloc.dataset.presets import stepped_counts, stepped_pose

    cfg = preset_config("paper")
    low, high = np.asarray(cfg.q_low), np.asarray(cfg.q_high)
    maker = FrameMaker(cfg, 0)
    monkeypatch.setattr(maker, "_scene", lambda robot: (None, SimpleNamespace(set_room=lambda room: None), None))
    calls = []
    monkeypatch.setattr(maker, "_reachable_many", lambda robot, qs, T: calls.extend(qs) or qs[:, 2] > 0.1)
    rec = SimpleNamespace(room=None, offsets=np.full(6, 0.5), T_cam_base=np.eye(4))
    counts, program = maker._stepped_program(rec, 100, load_robot("ur3"))
    first = stepped_counts(100, 6)
    assert np.prod(counts) > np.prod(first)  # a third of the first grid is reachable: it had to grow
    grid = np.stack([stepped_pose(i, counts, rec.offsets, low, high) for i in range(int(np.prod(counts)))])
    np.testing.assert_allclose(program, grid[grid[:, 2] > 0.1][:100])  # in order, none skipped but the blocked
    assert (np.diff(program, axis=0) != 0).any(axis=1).all()  # every frame a new pose
    calls.clear()
    monkeypatch.setattr(maker, "_reachable_many", lambda robot, qs, T: calls.extend(qs) or np.zeros(len(qs), bool))
    with pytest.raises(GenerationError, match="loosen"):
        maker._stepped_program(rec, 5, load_robot("ur3"))
    assert len(calls) < int(np.prod(stepped_counts(5, 6))) * 64 * 10  # it gives up within a few grids of its limit
    with pytest.raises(InputError, match="blocked_moves"):
        replace(cfg, blocked_moves="Skip")


@pytest.mark.slow
def test_a_recordings_looks_stay_when_asked_and_data_sets_made_before_keep_their_meta(tmp_path):
    """GeneratorConfig.looks: "per_recording" (the paper preset's) draws surfaces, lights and camera effects once
    per recording (a real lab's frames differ by the robot's pose), "per_frame" (left out of meta.json) anew each
    frame."""
    assert preset_config("paper").looks == "per_recording"
    old = preset_config("paper", looks="per_frame").to_dict()
    assert "looks" not in old and GeneratorConfig.from_dict(old).looks == "per_frame"  # data made before keep theirs
    with pytest.raises(InputError, match="paper and recording presets"):
        preset_config("lab", looks="per_recording")
    with pytest.raises(InputError, match="--looks"):
        preset_config("paper", looks="sometimes")
    cfg = preset_config("paper", frames=18, size=(96, 80), looks="per_recording")
    assert GeneratorConfig.from_dict(cfg.to_dict()).looks == "per_recording"
    try:
        steady = Dataset(generate(cfg, tmp_path / "steady", seed=0, progress=False))
        changing = Dataset(generate(replace(cfg, looks="per_frame"), tmp_path / "changing", seed=0, progress=False))
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")

    def difference(data: Dataset) -> float:  # between neighbouring frames of one recording, off the robot
        recordings = [[f for f in data.frames if f.recording == r] for r in {f.recording for f in data.frames}]
        a, b = max(recordings, key=len)[:2]
        off = ~(data.mask(a) | data.mask(b))
        return float(np.abs(data.rgb(a).astype(int) - data.rgb(b).astype(int))[off].mean())

    assert difference(steady) < 0.5 * difference(changing)  # what is left: the moving arm's shadows and edges
    # a lab recording's room shows a backdrop photo through its open sides and daylight through its windows: those
    # stay too (photos of very different brightness: one drawn per frame would show)
    photos = tmp_path / "photos"
    photos.mkdir()
    for i, grey in enumerate((20, 90, 160, 230)):
        Image.fromarray(np.full((60, 80, 3), grey, np.uint8)).save(photos / f"p{i}.png")
    cfg = preset_config("recording", frames=12, size=(128, 96), robots=("ur5",))
    quiet = replace(cfg.randomisation, light_drift=0.0, people_passing=0.0)  # what changes: the next test's
    lab = Dataset(generate(replace(cfg, randomisation=quiet), tmp_path / "lab", seed=3, photos_dir=photos,
                           progress=False))  # fmt: skip
    largest = 0.0
    for r in {f.recording for f in lab.frames}:
        frames = [f for f in lab.frames if f.recording == r]
        for a, b in itertools.pairwise(frames):
            off = ~(lab.mask(a) | lab.mask(b))
            largest = max(largest, float(np.abs(lab.rgb(a).astype(int) - lab.rgb(b).astype(int))[off].mean()))
    assert largest < 5.0  # the backdrop and the daylight drawn per frame made 34-47 grey levels here


def test_walks_and_light_drift_are_drawn_per_recording():
    """``sample_walks``: about the asked share of a recording's frames shows a person, each walk inside the
    recording; ``light_drift``: a slow swing within the asked share, none at 0."""
    from robloc.render.randomise import PeopleShapes, light_drift, sample_walks

    rng = np.random.default_rng(0)
    shares = []
    for _ in range(50):
        walks = sample_walks(rng, PeopleShapes(), 0.2, 60)
        assert walks and all(w.start >= 0 and w.start + w.frames <= 60 and w.direction in (-1, 1) for w in walks)
        shares.append(sum(w.frames for w in walks) / 60)
    assert 0.1 < np.mean(shares) < 0.3
    assert sample_walks(rng, PeopleShapes(), 0.0, 60) == []
    light = light_drift(rng, 0.3, 30)
    assert light.shape == (30,) and np.all(np.abs(light - 1) <= 0.3) and np.ptp(light) > 0
    assert np.all(np.abs(np.diff(light)) < 0.3 * 2 * np.pi * 1.5 / 30 + 1e-9)  # slow: at most 1.5 cycles
    assert np.array_equal(light_drift(rng, 0.0, 5), np.ones(5))
    # the people's shapes enter meta.json and its hash where people walk (and are left out where none do)
    from robloc.dataset.format import meta_hash
    from robloc.dataset.generate import dataset_meta

    cfg = preset_config("recording", frames=6, size=(64, 53), robots=("ur5",), recordings=1)
    taller = replace(cfg, randomisation=replace(cfg.randomisation, people=PeopleShapes(height=(1.6, 2.0))))
    assert meta_hash(dataset_meta(cfg, 1, None, None)) != meta_hash(dataset_meta(taller, 1, None, None))
    assert "people" in dataset_meta(cfg, 1, None, None)["config"]["randomisation"]


@pytest.mark.slow
def test_people_walk_through_a_recording_in_front_of_the_robot_and_its_light_drifts(tmp_path):
    """The recording preset's people (``people_passing``) and drifting light (``light_drift``): a frame with a
    person differs from the same frame without one where the person stands, and hides the robot where it walks in
    front; the drift changes frames' brightness while their robot and room stay. Both left out of meta.json while
    off, so data sets made before keep theirs."""
    from robloc.render.randomise import RandomisationConfig

    assert {"light_drift", "people_passing", "people"}.isdisjoint(RandomisationConfig().to_dict())
    cfg = preset_config("recording", frames=10, size=(128, 96), robots=("ur5",), recordings=1)
    assert cfg.randomisation.people_passing > 0 and cfg.randomisation.light_drift > 0
    d = cfg.randomisation.to_dict()
    assert {"light_drift", "people_passing", "people"} <= set(d)
    assert RandomisationConfig.from_dict(d) == cfg.randomisation
    walking = replace(cfg.randomisation, people_passing=1.0, light_drift=0.0, people=replace(
        cfg.randomisation.people, in_front=1.0, clearance=(0.3, 0.3), walk_frames=(10, 10)))  # fmt: skip
    alone = replace(walking, people_passing=0.0)
    try:
        with_people = Dataset(generate(replace(cfg, randomisation=walking), tmp_path / "p", seed=5, progress=False))
        without = Dataset(generate(replace(cfg, randomisation=alone), tmp_path / "n", seed=5, progress=False))
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")
    changed = [float(np.abs(with_people.rgb(a).astype(int) - without.rgb(b).astype(int)).max(-1).__gt__(40).mean())
               for a, b in zip(with_people.frames, without.frames, strict=True)]  # fmt: skip
    assert max(changed) > 0.02  # a person covers part of the view in some frames
    hidden = [without.mask(b).sum() - with_people.mask(a).sum() for a, b in
              zip(with_people.frames, without.frames, strict=True)]  # fmt: skip
    assert min(hidden) >= 0 and max(hidden) > 0  # in front of the robot: it hides some of the robot, never adds
    drifting = replace(alone, light_drift=0.5)
    try:
        drift = Dataset(generate(replace(cfg, randomisation=drifting), tmp_path / "d", seed=5, progress=False))
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")
    means = [drift.rgb(f).mean() / without.rgb(g).mean() for f, g in zip(drift.frames, without.frames, strict=True)]
    assert np.ptp(means) > 0.05  # brighter and darker than the recording's own light
    assert all(np.array_equal(drift.mask(f), without.mask(g)) for f, g in zip(drift.frames, without.frames,
                                                                              strict=True))  # fmt: skip


def test_the_recording_preset_makes_as_many_recordings_as_asked_the_robots_taking_turns():
    cfg = preset_config("recording", frames=300, recordings=10)
    assert [r.name for r in cfg.recordings] == ["ur3-1", "ur3-2", "ur3-3", "ur3-4", "ur5-1", "ur5-2", "ur5-3",
                                                "ur10-1", "ur10-2", "ur10-3"]  # fmt: skip
    assert all(r.frames == 30 for r in cfg.recordings)
    assert [r.name for r in preset_config("recording", frames=9).recordings][:3] == ["ur3-1", "ur3-2", "ur3-3"]
    for bad, message in (({"recordings": 0}, "at least 1"), ({"recordings": 3, "name": "lab"}, "recording preset")):
        with pytest.raises(InputError, match=message):
            preset_config(bad.pop("name", "recording"), frames=30, **bad)


@pytest.mark.slow
def test_a_frame_no_draw_shows_is_drawn_on_without_surroundings_never_given_up(monkeypatch):
    """Where every draw of a frame hides the robot (here the surroundings always put a ball in front of the
    camera), it is drawn on through RELAXATIONS, deterministically, and made with the bare room."""
    from robloc.camera import invert_transform
    from robloc.render.randomise import Prop, SceneRandomiser

    real = SceneRandomiser.place_surroundings

    def blinded(self, rng, room, T, interest, reach, bare=False):
        real(self, rng, room, T, interest, reach, bare)
        if not bare:  # a ball between the camera and the robot, filling the view
            eye = invert_transform(T)[:3, 3]
            self._place(Prop("sphere", (0.45 * np.linalg.norm(eye), 0.0, 0.0), tuple(eye / 2), (1, 0, 0, 0)))

    monkeypatch.setattr(SceneRandomiser, "place_surroundings", blinded)
    cfg = preset_config("tiny", frames=2)
    made = []
    for _ in range(2):
        maker = FrameMaker(cfg, 0)
        made.append(maker.make(frame_plan(cfg)[0]))
        maker.close()
        assert maker.relaxed == {"no surroundings": 1}
    assert made[0][1].any() and np.array_equal(made[0][0], made[1][0])  # the robot seen; the same both times


def test_the_batched_reachability_checks_say_what_the_single_ones_say():
    """FrameMaker._reachable_many (a stepped program's chunks) against _reachable pose by pose, and
    Renderer.in_contact against robot_contacts."""
    from robloc.render.randomise import sample_room

    cfg = preset_config("paper")
    maker = FrameMaker(cfg, 3)
    robot = load_robot("ur3")
    rec = maker._recording(0, robot)
    renderer, randomiser, _ = maker._scene(robot)
    randomiser.set_room(rec.room)
    rng = np.random.default_rng(0)
    qs = rng.uniform(cfg.q_low, cfg.q_high, (300, 6))
    many = maker._reachable_many(robot, qs, rec.T_cam_base)
    assert many.tolist() == [maker._reachable(robot, q, rec.T_cam_base) for q in qs] and 0 < many.sum() < 300
    contacts = 0
    for q in qs[:100]:
        randomiser.set_room(sample_room(rng, cfg.randomisation))
        renderer.set_pose(q)
        said = bool(renderer.robot_contacts())
        assert renderer.in_contact() == said
        contacts += said
    assert 0 < contacts < 100
    maker.close()


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper", "freecam", "lab", "workcell", "tiny"])
def test_every_preset_makes_its_hard_places_for_several_seeds(preset):
    """A few seeds of each preset's hard places (the paper's recordings' first frames: a tripod, a lab and a
    stepped program drawn for each), small; never an error (the 200-seed sweep is benchmarks/generator_seeds.py)."""
    cfg = preset_config(preset, size=(96, 80), frames=None if preset == "paper" else 3)
    plan = frame_plan(cfg)
    firsts = [f for f in plan if f.index == 0][:3] if preset == "paper" else plan[:2]
    for seed in (101, 4242, 90001):
        maker = FrameMaker(cfg, seed)
        for f in firsts:
            rgb, mask, record, _ = maker.make(f)
            assert rgb.shape == (80, 96, 3) and mask.any() and record["mask_fraction"] > 0
        maker.close()


def test_a_data_set_of_another_generator_version_is_not_continued(tmp_path):
    """meta.json's ``generator`` (GENERATOR_VERSION) enters the data set's hash: an unfinished data set rendered
    by another version of the generator is refused rather than continued with frames of another look."""
    from robloc.dataset.format import meta_hash, read_meta
    from robloc.dataset.generate import GENERATOR_VERSION
    from robloc.fileio import write_json

    cfg = preset_config("tiny", frames=2, size=(64, 53))
    out = generate(cfg, tmp_path / "d", seed=1, progress=False)
    meta = read_meta(out)
    assert meta["generator"] == GENERATOR_VERSION
    older = {k: v for k, v in meta.items() if k != "generator"} | {"complete": False}
    assert meta_hash(older) != meta_hash(meta) == meta_hash(meta | {"complete": False})
    assert meta_hash(older) == meta_hash(meta, leave_out=("generator",))
    write_json(out / "meta.json", older)
    with pytest.raises(InputError, match="differs in generator"):
        generate(cfg, out, seed=1, progress=False)


def test_a_data_set_is_the_same_under_another_release_of_robloc(tmp_path):
    """meta.json records the package's version; a release with the same settings makes the same frames: an
    unfinished data set of 0.1.0 is continued, and a run's record of it (its meta_hash) still names these frames."""
    from robloc import __version__
    from robloc.dataset.format import DatasetWriter, meta_hash, read_meta, same_frames_hashes
    from robloc.fileio import write_json

    out = generate(preset_config("tiny", frames=2, size=(64, 53)), tmp_path / "d", seed=1, progress=False)
    meta = read_meta(out)
    assert meta["robloc_version"] == __version__
    older = meta | {"robloc_version": "0.1.0", "complete": False}
    assert meta_hash(older) != meta_hash(meta) and meta_hash(older) in same_frames_hashes(meta)
    assert meta_hash(meta | {"seed": 2}) not in same_frames_hashes(meta)
    write_json(out / "meta.json", older)
    DatasetWriter(out, meta)  # continued, not refused


# The randomisation config's keys in meta.json before its shape groups (GENERATOR_VERSION 2's data sets).
RANDOMISATION_KEYS_BEFORE_SHAPE_GROUPS = {
    "support_kinds", "support_weights", "pedestal_height", "table_height", "cart_height", "walls", "wall_distance",
    "furniture", "racks", "window_probability", "distractors", "occluder_probability", "occluders", "textured_share",
    "photo_share", "lights", "light_intensity", "light_tint", "ambient", "headlight", "robot_brightness",
    "robot_tint", "robot_specular", "robot_shininess", "exposure", "gamma", "white_balance", "glare_probability",
    "overexposure_probability", "blur_probability", "blur_sigma", "noise_sigma", "jpeg_quality", "max_props",
    "max_lights", "texture_slots",
}  # fmt: skip


def _changed(value):
    """Another value of a config field's kind: a range, a tuple of ranges, a number."""
    if isinstance(value, tuple):
        return (_changed(value[0]), *value[1:])
    return value + 1 if isinstance(value, int) else round(value + 0.25, 6)  # as meta.json keeps it (json_safe)


def test_every_randomisation_range_enters_meta_json_and_its_hash():
    """Every range of the randomiser's shape groups (the draws' ranges, once literals in render/randomise.py) enters
    meta.json and so meta_hash, which decode caches and resumed runs trust: one changed range, another hash. While
    they are as they were literals, meta.json leaves them out, so data sets made before keep their hash."""
    from dataclasses import fields

    from robloc.dataset.format import meta_hash
    from robloc.dataset.generate import dataset_meta
    from robloc.render.randomise import _SHAPE_GROUPS, RandomisationConfig

    cfg = preset_config("tiny", frames=2, size=(64, 53))
    meta = dataset_meta(cfg, 1, None, None)
    assert set(meta["config"]["randomisation"]) == RANDOMISATION_KEYS_BEFORE_SHAPE_GROUPS  # as data sets before
    assert RandomisationConfig.from_dict(meta["config"]["randomisation"]) == cfg.randomisation
    hashes = {meta_hash(meta)}
    r = cfg.randomisation
    for group in _SHAPE_GROUPS:
        for f in fields(getattr(r, group)):
            shapes = replace(getattr(r, group), **{f.name: _changed(getattr(getattr(r, group), f.name))})
            changed = replace(cfg, randomisation=replace(r, **{group: shapes}))
            written = dataset_meta(changed, 1, None, None)
            assert set(written["config"]["randomisation"]) > RANDOMISATION_KEYS_BEFORE_SHAPE_GROUPS | {group}
            hashes.add(meta_hash(written))
            back = GeneratorConfig.from_dict(json.loads(json.dumps(written["config"])))
            assert back.randomisation == changed.randomisation  # nested tuples read back as tuples
    assert len(hashes) == 1 + sum(len(fields(kind)) for kind in _SHAPE_GROUPS.values())
    lighter = replace(r, lighting=replace(r.lighting, elevation=(30.0, 90.0)))
    assert meta_hash(dataset_meta(replace(cfg, randomisation=lighter), 1, None, None)) != meta_hash(meta)


def test_generator_version_enters_meta_hash(monkeypatch):
    """GENERATOR_VERSION (a change of how the same config draws) enters meta.json and its hash."""
    import robloc.dataset.generate as generate_module
    from robloc.dataset.format import meta_hash

    cfg = preset_config("tiny", frames=2, size=(64, 53))
    before = generate_module.dataset_meta(cfg, 1, None, None)
    monkeypatch.setattr(generate_module, "GENERATOR_VERSION", generate_module.GENERATOR_VERSION + 1)
    after = generate_module.dataset_meta(cfg, 1, None, None)
    assert after["generator"] == before["generator"] + 1 and meta_hash(after) != meta_hash(before)
    assert meta_hash(after, leave_out=("generator",)) == meta_hash(before, leave_out=("generator",))
