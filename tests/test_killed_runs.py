"""Runs that survive being killed, a disk that fills, and one writer at a time: ``kill -9`` at random points of
generate, train, predict into an answers bag, calibrate and dataset import leaves no file half-written (every file
there reads whole; only atomic writes' hidden temporaries may stay, and the rerun removes them), and the rerun
resumes or redoes to what an uninterrupted run makes."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from safetensors import safe_open

from robloc.dataset.format import Dataset
from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.errors import InputError
from robloc.fileio import LOCK_FILE, folder_lock

CLI = [sys.executable, "-m", "robloc.cli"]
ENV = {**os.environ, "MUJOCO_GL": "egl"}
KILLS = 2  # random points per command


def run(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=600, env=ENV, **kwargs)


def kill_part_way(args: list[str], started, rng: np.random.Generator, longest_s: float) -> bool:
    """Start ``robloc args``, wait until ``started()`` says it is writing, then a random part of ``longest_s``
    more, and kill it (SIGKILL: no handler, no cleanup); whether it was still running then."""
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not started():
        time.sleep(0.01)
    time.sleep(rng.uniform(0.0, longest_s))
    running = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return running


def kill_and_rerun(args: list[str], out: Path, started, rng: np.random.Generator, longest_s: float,
                   rerun: tuple[str, ...] = ()) -> bool:  # fmt: skip
    """``kill_part_way`` into ``out``, every file left there whole, then the same command (with ``rerun``) to
    its end; whether the kill came while it ran."""
    killed = kill_part_way([*args, "--out", str(out)], started, rng, longest_s)
    assert_all_whole(out)
    r = run(*args, "--out", str(out), *rerun)
    assert r.returncode == 0, r.stderr
    return killed


def temporary(p: Path) -> bool:
    """An atomic write's hidden temporary (``robloc.fileio.atomic_path``) or an answers bag's partial folder."""
    return any(part.startswith(".") and (".tmp" in part or part.endswith(".partial")) for part in p.parts)


def assert_all_whole(folder: Path) -> None:
    """Every file under ``folder`` (temporaries aside) reads whole as what its name says it is."""
    for p in folder.rglob("*"):
        if not p.is_file() or temporary(p.relative_to(folder)) or p.name == LOCK_FILE:
            continue
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".jsonl":
            [json.loads(line) for line in p.read_text().splitlines()]
        elif p.suffix in (".png", ".jpg"):
            with Image.open(p) as im:
                im.load()
        elif p.suffix == ".yaml":
            yaml.safe_load(p.read_text())
        elif p.suffix == ".safetensors":
            with safe_open(str(p), framework="pt") as f:
                [f.get_tensor(k) for k in f.keys()]  # noqa: SIM118


def no_temporaries(folder: Path) -> bool:
    return not any(temporary(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    """Renders of one robot, seen by one camera, as a recording: images, a joints CSV, labels, intrinsics."""
    root = tmp_path_factory.mktemp("shots")
    data = root / "data"
    generate(preset_config("tiny", frames=36, size=(256, 212)), data, seed=5, progress=False)
    ds = Dataset(data)
    frames = [f for f in ds.frames if f.robot == "ur10"]
    images = root / "images"
    images.mkdir()
    labels, rows = [], []
    for f in frames:
        name = f"{f.id:03d}.png"
        Image.fromarray(ds.rgb(f)).save(images / name)
        labels.append({"image": name, "robot_type": "ur10", "q": f.q.tolist(), "T_cam_base": f.T_cam_base.tolist()})
        rows.append(",".join([name, *(f"{v:.6f}" for v in f.q)]))
    (images / "labels.json").write_text(json.dumps({"frames": labels}))
    (images / "joints.csv").write_text("\n".join(rows) + "\n")  # no header line
    ds.intrinsics.to_yaml(root / "camera.yaml")
    return root


@pytest.mark.slow
def test_generate_killed_anywhere_resumes_to_the_same_data_set(tmp_path):
    args = ["generate", "--preset", "tiny", "--frames", "40", "--size", "128x106", "--seed", "4", "--workers", "1"]
    clean = tmp_path / "clean"
    assert run(*args, "--out", str(clean)).returncode == 0
    rng = np.random.default_rng(0)
    killed = []
    for k in range(KILLS):
        out = tmp_path / f"killed{k}"
        killed.append(kill_and_rerun(args, out, lambda out=out: (out / "rgb").is_dir(), rng, 1.5))
        assert (out / "labels.jsonl").read_text() == (clean / "labels.jsonl").read_text()
        assert no_temporaries(out) and not (out / LOCK_FILE).exists()
        assert run("dataset", "check", str(out)).returncode == 0
    assert any(killed)


@pytest.mark.slow
def test_train_killed_anywhere_resumes(tmp_path, shots):
    config = tmp_path / "train.toml"
    config.write_text("checkpoint_every = 5\nval_every = 20\n")
    args = ["train", "--data", str(shots / "data"), "--model", "mocnn_tiny", "--steps", "40", "--batch-size", "4",
            "--config", str(config)]  # fmt: skip
    rng = np.random.default_rng(1)
    killed = []
    for k in range(KILLS):
        out = tmp_path / f"run{k}"
        killed.append(kill_and_rerun(args, out, lambda out=out: (out / "config.json").exists(), rng, 2.0,
                                     ("--resume",)))  # fmt: skip
        assert (out / "model" / "model.json").is_file() and no_temporaries(out)
        assert run("predict", str(shots / "images" / f"{_first(shots)}.png"), "--model", str(out),
                   "--out", str(tmp_path / "p")).returncode == 0  # fmt: skip
    assert any(killed)


def _first(shots: Path) -> str:
    return sorted(p.stem for p in (shots / "images").glob("*.png"))[0]


@pytest.mark.slow
def test_predict_into_an_answers_bag_killed_anywhere_is_redone(tmp_path, shots):
    pytest.importorskip("rosbags")
    from test_ros import read_topic, write_bag

    bag = tmp_path / "shots.bag"
    ds = Dataset(shots / "data")
    frames = [f for f in ds.frames if f.robot == "ur10"]
    write_bag(bag, (ds.intrinsics, [(ds.rgb(f), f.q) for f in frames]), ros1=True)
    out = tmp_path / "answers"
    answers = out / "shots.robloc.bag"
    rng = np.random.default_rng(2)
    killed = []
    for _ in range(KILLS):
        killed.append(kill_part_way(["predict", str(bag), "--out", str(out)],
                                    lambda: (out / ".shots.robloc.bag.partial").exists(), rng, 1.0))  # fmt: skip
        assert not answers.exists() or len(read_topic(answers, "/robloc/mask")) == len(frames)
        assert_all_whole(out)
        r = run("predict", str(bag), "--out", str(out))
        assert r.returncode == 0, r.stderr
        assert len(read_topic(answers, "/robloc/mask")) == len(frames)
        assert len((out / "shots.jsonl").read_text().splitlines()) == len(frames)
        assert no_temporaries(out)
    assert any(killed)


@pytest.mark.slow
def test_calibrate_killed_anywhere_leaves_no_half_calibration(tmp_path, shots):
    args = ["calibrate", str(shots / "images" / "joints.csv"), "--intrinsics", str(shots / "camera.yaml"), "--robot",
            "ur10"]  # fmt: skip
    clean = run(*args, "--out", str(tmp_path / "clean.yaml"))
    assert clean.returncode in (0, 2) and "Traceback" not in clean.stderr, clean.stderr
    rng = np.random.default_rng(3)
    killed = []
    for k in range(KILLS):
        out = tmp_path / f"cal{k}.yaml"
        killed.append(kill_part_way([*args, "--out", str(out)], lambda: True, rng, 4.0))
        assert not out.exists() or yaml.safe_load(out.read_text())["T_cam_base"]
        assert no_temporaries(tmp_path)
        r = run(*args, "--out", str(out))
        assert r.returncode == clean.returncode, r.stderr
        if clean.returncode == 0:
            assert out.read_text() == (tmp_path / "clean.yaml").read_text()
    assert any(killed)


@pytest.mark.slow
def test_dataset_import_killed_anywhere_resumes_to_the_same_data_set(tmp_path, shots):
    args = ["dataset", "import", "--images", str(shots / "images"), "--labels", str(shots / "images" / "labels.json"),
            "--intrinsics", str(shots / "camera.yaml")]  # fmt: skip
    clean = tmp_path / "clean"
    assert run(*args, "--out", str(clean)).returncode == 0
    rng = np.random.default_rng(4)
    killed = []
    for k in range(KILLS):
        out = tmp_path / f"imported{k}"
        killed.append(kill_and_rerun(args, out, lambda out=out: (out / "meta.json").exists(), rng, 1.0))
        assert (out / "labels.jsonl").read_text() == (clean / "labels.jsonl").read_text()
        assert no_temporaries(out) and run("dataset", "check", str(out)).returncode == 0
    assert any(killed)


def _file_size_limit(limit: int):
    def set_limit() -> None:  # in the child: writes past ``limit`` bytes fail (EFBIG), as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return set_limit


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_keeps_what_was_written(tmp_path, shots):
    image = shots / "images" / f"{_first(shots)}.png"
    out = tmp_path / "out"
    assert run("predict", str(image), "--out", str(out)).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    r = run("predict", str(image), "--out", str(out), preexec_fn=_file_size_limit(2000))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("robloc: error: File too large"), r.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the earlier answer, whole; no temporaries
    data = tmp_path / "data"
    args = ["generate", "--preset", "tiny", "--frames", "12", "--size", "128x106", "--seed", "2", "--workers", "1"]
    r = run(*args, "--out", str(data), preexec_fn=_file_size_limit(6000))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "File too large" in r.stderr, r.stderr
    assert_all_whole(data)
    assert run(*args, "--out", str(data)).returncode == 0  # room again: it goes on


def test_one_writer_at_a_time_and_a_stale_lock_is_taken_over(tmp_path):
    folder = tmp_path / "d"
    with folder_lock(folder, "generate"):
        owner = json.loads((folder / LOCK_FILE).read_text())
        assert owner["pid"] == os.getpid()
        held = rf"being written by another robloc generate \(pid {os.getpid()}"
        with pytest.raises(InputError, match=held), folder_lock(folder, "generate"):
            pass
        r = run("generate", "--preset", "tiny", "--frames", "2", "--out", str(folder))
        assert r.returncode == 2 and "being written by another robloc generate" in r.stderr
    assert not (folder / LOCK_FILE).exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = {"pid": int(dead.stdout), "host": owner["host"], "command": "train"}
    (folder / LOCK_FILE).write_text(json.dumps(stale))  # its writer killed: the process is gone
    (folder / ".labels.jsonl.abc.tmp.jsonl").write_text("half")  # and what it left half-written
    with folder_lock(folder, "train"):
        assert json.loads((folder / LOCK_FILE).read_text())["pid"] == os.getpid()
        assert not (folder / ".labels.jsonl.abc.tmp.jsonl").exists()
