"""Bad input, everywhere at once: every command refuses what it cannot use with one line that says what is wrong
(exit status 2) and writes nothing of it, or, within a batch, skips it with one line and goes on; never a
traceback. A table: each case names the command line (paths in braces are the fixtures' files) and the words its
error must hold."""

from __future__ import annotations

import json
import os
import re
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from robloc.camera import Intrinsics
from robloc.errors import RoblocWarning
from robloc.model import create_model, save_model

Q = "0.1,-1.2,1.0,-1.4,-1.6,0.2"  # a UR's six joint angles, radians


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300,
        env={**os.environ, "MUJOCO_GL": "egl", **(env or {})},
    )  # fmt: skip


def _png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG whose header claims ``width`` x ``height`` with almost no pixels behind it (a decompression bomb's
    shape, without the memory)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 16))
                     + chunk(b"IEND", b""))  # fmt: skip


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    """Every bad file of the table, made once; keys are what the table's braces name."""
    d = tmp_path_factory.mktemp("bad")
    rng = np.random.default_rng(0)
    colour = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    Image.fromarray(colour).save(d / "good.png")
    (d / "notes.jpg").write_text("hello")
    (d / "empty.png").write_bytes(b"")
    Image.fromarray(colour).save(d / "full.jpg")
    (d / "truncated.jpg").write_bytes((d / "full.jpg").read_bytes()[:300])
    (d / "truncated.png").write_bytes((d / "good.png").read_bytes()[:2000])
    Image.fromarray(np.zeros((1, 1, 3), np.uint8)).save(d / "tiny.png")
    Image.fromarray(colour[..., 0]).save(d / "grey.png")
    Image.fromarray(np.dstack([colour, colour[..., :1]])).save(d / "rgba.png")
    Image.fromarray(colour[..., 0].astype(np.uint16) * 200).save(d / "deep.png")
    Image.fromarray(colour[..., 0] > 128).save(d / "bw.png")
    Image.fromarray(colour[..., 0].astype(np.float32)).save(d / "float.tif")
    palette = Image.fromarray(colour).convert("P")
    palette.info["transparency"] = 0
    palette.save(d / "ptrans.png", transparency=0)
    _png_header_only(d / "bomb.png", 16_000, 12_000)  # 192 M pixels
    (d / "adir").mkdir()
    (d / "junk.mp4").write_text("not a video")
    (d / "empty.mp4").write_bytes(b"")
    (d / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    good_k = Intrinsics(fx=150.0, fy=150.0, cx=79.5, cy=59.5, width=160, height=120)
    good_k.to_yaml(d / "camera.yaml")
    Intrinsics(fx=100, fy=100, cx=50, cy=40, width=100, height=80).to_yaml(d / "other_size.yaml")
    matrix = "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{fx}, 0, 80, 0, {fy}, 60, 0, 0, 1]\n"
    for name, fx, fy in (("nan", ".nan", 150), ("zero", 0, 150), ("negative", 150, -150)):
        (d / f"{name}.yaml").write_text("image_width: 160\nimage_height: 120\n" + matrix.format(fx=fx, fy=fy))
    (d / "no_size.yaml").write_text(matrix.format(fx=150, fy=150))
    (d / "not_yaml.yaml").write_text("image_width: [\n")
    # joint-angle tables for calibrate, beside their images
    for i in range(3):
        shutil.copy(d / "good.png", d / f"shot{i}.png")
    rows = [f"shot{i}.png,{Q}" for i in range(3)]
    (d / "columns.csv").write_text("image,q1,q2,q3,q4,q5,q6\n" + rows[0] + "\nshot1.png,0.1,0.2\n")
    (d / "words.csv").write_text("image,q1,q2,q3,q4,q5,q6\n" + rows[0] + "\nshot1.png,a,b,c,d,e,f\n")
    (d / "nan.csv").write_text(rows[0] + "\nshot1.png,nan,0,0,0,0,0\n")
    (d / "empty.csv").write_text("image,q1,q2,q3,q4,q5,q6\n")
    (d / "unnamed.csv").write_text(",0.1,0.2,0.3,0.4,0.5,0.6\n")
    (d / "missing_images.csv").write_text("gone0.png," + Q + "\ngone1.png," + Q + "\n")
    (d / "five.csv").write_text("\n".join(f"shot{i}.png,0.1,0.2,0.3,0.4,0.5" for i in range(3)) + "\n")
    (d / "short_first.csv").write_text("shot0.png,0.1,0.2,0.3\n" + rows[1] + "\n")  # the first row is the bad one
    (d / "header_gap.csv").write_text("image,shoulder_pan_joint,shoulder_lift_joint,elbow_joint,wrist_1_joint,"
                                      "wrist_2_joint,time\n" + rows[0] + "\n")  # fmt: skip
    # model folders, each wrong in one way
    model = d / "model"
    save_model(create_model("mocnn_tiny"), model)
    (d / "no_model").mkdir()
    (d / "no_weights").mkdir()
    shutil.copy(model / "model.json", d / "no_weights" / "model.json")
    shutil.copytree(model, d / "damaged")
    weights = bytearray((model / "model.safetensors").read_bytes())
    weights[-1] ^= 0xFF  # one bit of one weight: still a readable file
    (d / "damaged" / "model.safetensors").write_bytes(bytes(weights))
    shutil.copytree(model, d / "newer")
    meta = json.loads((model / "model.json").read_text())
    (d / "newer" / "model.json").write_text(json.dumps({**meta, "version": 99}))
    shutil.copytree(model, d / "not_json")
    (d / "not_json" / "model.json").write_text("{")
    # a recording to import: labels that cannot be read, and an image robloc does not take
    (d / "corrupt.json").write_text("{frames: ")
    (d / "no_frames.json").write_text('{"frames": []}')
    T = np.eye(4)
    T[2, 3] = 2.0
    frame = {"image": "deep.png", "robot_type": "ur5", "q": [0.1, -1.2, 1.0, -1.4, -1.6, 0.2], "T_cam_base": T.tolist()}
    (d / "deep_labels.json").write_text(json.dumps({"frames": [frame]}))
    (d / "five_labels.json").write_text(json.dumps({"frames": [{**frame, "image": "good.png", "q": [0.1] * 5}]}))
    (d / "bad_extrinsics.yaml").write_text("T_cam_base: [[1, 0], [0, 1]]\n")
    (d / "config.toml").write_text("steps = -3\n")
    return {p.stem if p.is_dir() else p.name: str(p) for p in d.iterdir()} | {"dir": str(d)}


# (case, command line, what its error says)
CASES = [
    # predict, images: each refused before the model is loaded
    ("text as jpg", "predict {notes.jpg}", "notes.jpg is not a readable image"),
    ("empty file", "predict {empty.png}", "empty.png is not a readable image"),
    ("truncated jpeg", "predict {truncated.jpg}", "truncated.jpg is not a readable image"),
    ("truncated png", "predict {truncated.png}", "truncated.png is not a readable image"),
    ("1x1 image", "predict {tiny.png}", "too small"),
    ("grey", "predict {grey.png}", "grayscale image"),
    ("rgba", "predict {rgba.png}", "alpha channel"),
    ("16-bit", "predict {deep.png}", "16-bit image"),
    ("1-bit", "predict {bw.png}", "black-and-white"),
    ("float", "predict {float.tif}", "floating-point"),
    ("palette with transparency", "predict {ptrans.png}", "transparency"),
    ("decompression bomb", "predict {bomb.png}", "larger than 150000000 pixels"),
    ("missing image", "predict {dir}/nowhere.png", "nowhere.png does not exist"),
    ("folder as image", "predict {adir}", "is a folder, not an image"),
    ("junk video", "predict {junk.mp4}", "junk.mp4 is not a readable video"),
    ("empty video", "predict {empty.mp4}", "empty.mp4 is not a readable video"),
    ("missing bag", "predict {dir}/nowhere.bag", "nowhere.bag does not exist"),
    ("junk bag", "predict {junk.bag}", "junk.bag is not a readable ROS bag"),
    # predict, intrinsics
    ("intrinsics nan", "predict {good.png} --intrinsics {nan.yaml}", "fx=nan must be a positive number"),
    ("intrinsics zero", "predict {good.png} --intrinsics {zero.yaml}", "fx=0.0 must be a positive number"),
    ("intrinsics negative", "predict {good.png} --intrinsics {negative.yaml}", "fy=-150.0 must be a positive"),
    ("intrinsics no size", "predict {good.png} --intrinsics {no_size.yaml}", "no image size"),
    ("intrinsics not yaml", "predict {good.png} --intrinsics {not_yaml.yaml}", "not valid YAML"),
    ("intrinsics missing", "predict {good.png} --intrinsics {dir}/gone.yaml", "gone.yaml"),
    (
        "intrinsics of another size",
        "predict {good.png} --intrinsics {other_size.yaml}",
        "is 160x120 but the intrinsics are for 100x80",
    ),
    # predict, joint angles
    ("angles not numbers", "predict {good.png} --joint-angles a,b,c", "must be numbers"),
    ("angles nan", "predict {good.png} --joint-angles nan,0,0,0,0,0", "must be finite"),
    (
        "five angles",
        "predict {good.png} --model {model} --joint-angles 0.1,0.2,0.3,0.4,0.5",
        "5 joint angles given, the robot has 6",
    ),
    ("robot unknown", "predict {good.png} --model {model} --robot ur7", "--robot 'ur7' is not one this model knows"),
    # model folders
    ("no model.json", "predict {good.png} --model {no_model}", "holds no model.json"),
    ("no weights", "predict {good.png} --model {no_weights}", "no model.safetensors"),
    ("damaged weights", "predict {good.png} --model {damaged}", "is damaged: its sha256"),
    ("newer model", "predict {good.png} --model {newer}", "written by a newer robloc"),
    ("model.json not json", "predict {good.png} --model {not_json}", "is corrupt"),
    ("export without a model", "export --model {no_model}", "holds no model.json"),
    ("evaluate on no data", "evaluate --model {model} --data {dir}/gone", "is not a folder"),
    # calibrate
    ("calibrate without intrinsics", "calibrate {columns.csv}", "needs the camera's --intrinsics"),
    ("csv short row", "calibrate {columns.csv} --intrinsics {camera.yaml}", "line 3: 3 columns, need 7"),
    ("csv words", "calibrate {words.csv} --intrinsics {camera.yaml}", "line 3: joint angles must be numbers"),
    ("csv nan", "calibrate {nan.csv} --intrinsics {camera.yaml}", "line 2: joint angles must be finite"),
    (
        "csv short first row, robot known",
        "calibrate {short_first.csv} --intrinsics {camera.yaml} --robot ur10",
        "line 1: 4 columns, need 7 (image + 6 joint angles: shoulder_pan_joint",
    ),
    (
        "csv header lacks a joint",
        "calibrate {header_gap.csv} --intrinsics {camera.yaml} --robot ur10",
        "the header names no column for wrist_3_joint",
    ),
    ("calibrate bag in degrees", "calibrate {dir}/nowhere.bag --joint-states-topic /j --degrees", "a bag's joint"),
    ("csv empty", "calibrate {empty.csv} --intrinsics {camera.yaml}", "has no rows"),
    ("csv unnamed image", "calibrate {unnamed.csv} --intrinsics {camera.yaml}", "must name the image"),
    ("csv images missing", "calibrate {missing_images.csv} --intrinsics {camera.yaml}", "none of the 2 images"),
    (
        "csv five joints",
        "calibrate {five.csv} --intrinsics {camera.yaml} --model {model}",
        "line 1: 6 columns, need 7 (image + 6 joint angles: shoulder_pan_joint, shoulder_lift_joint,",
    ),
    ("calibrate video not mp4", "calibrate {five.csv} --intrinsics {camera.yaml} --video {dir}/v.avi", "is an MP4"),
    ("calibrate suggest none", "calibrate {five.csv} --intrinsics {camera.yaml} --suggest 0", "at least 1, got 0"),
    ("track without fit", "predict {good.png} --track --no-fit", "leave out --no-fit"),
    ("still camera without track", "predict {good.png} --still-camera", "give --track too"),
    ("calibrate missing bag", "calibrate {dir}/nowhere.bag --joint-states-topic /j", "does not exist"),
    # dataset import / check / show
    (
        "import images not a folder",
        "dataset import --images {good.png} --labels {corrupt.json} --intrinsics {camera.yaml}",
        "is not a folder",
    ),
    (
        "import labels corrupt",
        "dataset import --images {dir} --labels {corrupt.json} --intrinsics {camera.yaml}",
        "is corrupt",
    ),
    (
        "import labels empty",
        "dataset import --images {dir} --labels {no_frames.json} --intrinsics {camera.yaml}",
        "needs a non-empty list 'frames'",
    ),
    (
        "import 16-bit image",
        "dataset import --images {dir} --labels {deep_labels.json} --intrinsics {camera.yaml}",
        "16-bit image",
    ),
    (
        "import five angles",
        "dataset import --images {dir} --labels {five_labels.json} --intrinsics {camera.yaml}",
        "ur5 has 6 joints",
    ),
    (
        "import bad extrinsics",
        "dataset import --robot ur5 --images {dir} --joints {nan.csv} --extrinsics "
        "{bad_extrinsics.yaml} --intrinsics {camera.yaml}",
        "extrinsics",
    ),
    ("check not a data set", "dataset check {adir}", "not a robloc data set"),
    ("show missing", "dataset show {dir}/gone", "does not exist"),
    # render, generate, train
    ("render robot unknown", "render --robot ur7", "unknown robot 'ur7'"),
    ("render five angles", "render --robot ur5 --q 0.1,0.2,0.3,0.4,0.5", "ur5 has 6 joints"),
    ("render size", "render --robot ur5 --size big", "--size must look like 512x424"),
    ("generate zero frames", "generate --preset tiny --frames 0", "--frames must be at least 1"),
    ("train no data", "train --data {dir}/gone", "is not a folder"),
    ("train bad config", "train --data {adir} --config {config.toml}", "steps"),
]


@pytest.mark.parametrize(("line", "words"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_in_one_line_and_nothing_is_written(files, tmp_path, line, words):
    out = tmp_path / "out"
    args = re.sub(r"\{([^}]+)\}", lambda m: files[m.group(1)], line).split()
    if args[0] in ("predict", "render", "generate", "train", "evaluate", "calibrate") or args[:2] == [
        "dataset",
        "import",
    ]:
        args += ["--out", str(out / "answer.yaml" if args[0] == "calibrate" else out)]  # fmt: skip
    r = run_cli(*args)
    errors = [line for line in r.stderr.splitlines() if line.startswith("robloc: error: ")]
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(errors) == 1 and words in errors[0], r.stderr
    written = [p for p in out.rglob("*") if p.is_file() and p.name != ".robloc.lock"] if out.exists() else []
    assert written == [], written  # nothing of it, whole or half


def test_there_are_forty_cases_and_more():
    assert len(CASES) >= 40


def test_a_batch_goes_on_past_its_bad_files_and_degrees_are_questioned(files, tmp_path):
    """One call, good and bad images mixed: the good ones answered, each bad one a line, exit 2; angles that look
    like degrees are warned about, not refused."""
    out = tmp_path / "out"
    bad = ["notes.jpg", "rgba.png", "bomb.png"]
    r = run_cli("predict", files["good.png"], *(files[b] for b in bad), files["shot1.png"], "--model",
                files["model"], "--out", str(out), "--joint-angles", "10,-70,60,-80,-90,12")  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[0].startswith("robloc: warning: --joint-angles: joint angles beyond 2 pi (90)")
    assert [b in line for b, line in zip(bad, lines[1:], strict=True)] == [True] * 3
    assert sorted(p.name for p in out.iterdir()) == ["good.json", "good.overlay.png", "shot1.json",
                                                     "shot1.overlay.png"]  # fmt: skip


def test_a_bad_file_is_refused_before_the_heavy_imports(files, tmp_path):
    """The input is read before torch, MuJoCo and the model are: refusing it costs a fraction of loading them."""
    code = (
        "import sys, time; t = time.perf_counter(); from robloc.cli import main; "
        f"s = main(['predict', {files['notes.jpg']!r}, '--out', {str(tmp_path)!r}]); "
        "print(s, 'torch' in sys.modules, 'mujoco' in sys.modules, time.perf_counter() - t)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    status, torch_loaded, mujoco_loaded, _ = r.stdout.split()
    assert (status, torch_loaded, mujoco_loaded) == ("2", "False", "False"), r.stdout + r.stderr
    code = "import sys; from robloc.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "False", r.stderr  # --help: the parser alone


def test_a_header_less_joints_csv_keeps_its_first_row(files):
    from robloc.dataset.importer import read_joints

    d = Path(files["dir"])
    (d / "headerless.csv").write_text(f"shot0.png,{Q}\nshot1.png,{Q}\n")
    (d / "headed.csv").write_text(f"image,a,b,c,d,e,f\nshot0.png,{Q}\nshot1.png,{Q}\n")
    for name in ("headerless.csv", "headed.csv"):
        rows = read_joints(d / name)
        assert [r[0] for r in rows] == ["shot0.png", "shot1.png"], name
        np.testing.assert_allclose(rows[0][1], [float(x) for x in Q.split(",")])


def test_a_joints_csv_header_names_its_columns_in_any_order(tmp_path):
    from robloc.dataset.importer import read_joints
    from robloc.robots import load_robot

    names = load_robot("ur10").joint_names
    q = np.array([0.1, -1.2, 1.0, -1.4, -1.6, 0.2])
    order = [4, 0, 5, 2, 1, 3]
    # a time stamp first, the images' column in the middle, the joints shuffled and prefixed as a tf_prefix does
    header = ["stamp"] + [f"ur10_{names[i]}" for i in order[:3]] + ["image"] + [f"ur10_{names[i]}" for i in order[3:]]
    row = ["12.5"] + [str(q[i]) for i in order[:3]] + ["shot0.png"] + [str(q[i]) for i in order[3:]]
    path = tmp_path / "named.csv"
    path.write_text(",".join(header) + "\n" + ",".join(row) + "\n")
    ((image, angles),) = read_joints(path, joint_names=names)
    assert image == "shot0.png"
    np.testing.assert_allclose(angles, q)
    # the same angles in degrees, with --degrees, read as the same radians
    degrees = tmp_path / "degrees.csv"
    degrees.write_text("image," + ",".join(names) + "\nshot0.png," + ",".join(map(str, np.degrees(q).tolist())) + "\n")
    np.testing.assert_allclose(read_joints(degrees, joint_names=names, degrees=True)[0][1], q)
    with pytest.warns(RoblocWarning, match="look like degrees|robloc takes radians"):
        read_joints(degrees, joint_names=names)  # degrees read as radians: questioned
    radians = tmp_path / "radians.csv"
    radians.write_text("shot0.png," + ",".join(map(str, q.tolist())) + "\n")
    with pytest.warns(RoblocWarning, match="look like radians"):
        read_joints(radians, joint_names=names, degrees=True)
    # a header of other names (q1..q6) is the joints in the robot's order
    plain = tmp_path / "plain.csv"
    plain.write_text("image,q1,q2,q3,q4,q5,q6\nshot0.png," + ",".join(map(str, q.tolist())) + "\n")
    np.testing.assert_allclose(read_joints(plain, joint_names=names)[0][1], q)
