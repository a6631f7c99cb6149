"""The command line: what it writes, and one clear line with exit status 2 for bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from robloc.cli import main


def run_cli(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "robloc.cli", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=120,
    )


def test_render_writes_pictures_and_labels(tmp_path, capsys):
    out = tmp_path / "sample"
    assert (
        main(["render", "--robot", "ur10", "--q", "0.2,-1.3,1.4,-1.2,-1.57,0", "--size", "256x212", "--out", str(out)])
        == 0
    )
    assert "ur10" in capsys.readouterr().out
    for name in ("rgb.png", "mask.png", "overlay.png", "labels.json"):
        assert (out / name).is_file()
    rgb = np.asarray(Image.open(out / "rgb.png"))
    mask = np.asarray(Image.open(out / "mask.png"))
    assert rgb.shape == (212, 256, 3) and mask.shape == (212, 256)
    labels = json.loads((out / "labels.json").read_text())
    assert labels["robot"] == "ur10"
    assert len(labels["keypoints_cam"]) == 8 and len(labels["keypoints_px"]) == 8
    assert labels["intrinsics"]["width"] == 256
    assert labels["mask_fraction"] == pytest.approx((mask > 0).mean(), abs=1e-6)
    np.testing.assert_allclose(labels["base_cam"], np.array(labels["T_cam_base"])[:3, 3], atol=1e-6)
    assert not list(out.glob(".*.tmp*"))  # atomic writes leave no temporary files


@pytest.mark.parametrize(
    ("args", "env", "message"),
    [
        (["--robot", "ur7"], {}, "unknown robot 'ur7'"),
        (["--robot", "ur5", "--q", "1,2"], {}, "6 joints"),
        (["--robot", "ur5", "--q", "1,2,3,4,5,nan"], {}, "finite"),
        (["--robot", "ur5", "--q", "a,b"], {}, "numbers"),
        (["--robot", "ur5", "--eye", "0,0,0.05"], {}, "inside the robot"),
        (["--robot", "ur5", "--intrinsics", "MISSING.yaml"], {}, "cannot read intrinsics"),
        (["--robot", "ur5", "--size", "0x10"], {}, "positive"),
        (["--robot", "ur5"], {"MUJOCO_GL": "bogus"}, "MUJOCO_GL"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path, args, env, message):
    result = run_cli("render", *args, "--out", str(tmp_path / "o"), env=env)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert message in lines[0]


def test_negative_focal_length_in_yaml(tmp_path):
    cam = tmp_path / "cam.yaml"
    cam.write_text("image_width: 64\nimage_height: 48\ncamera_matrix: {data: [-50, 0, 32, 0, 50, 24, 0, 0, 1]}\n")
    result = run_cli("render", "--robot", "ur3", "--intrinsics", str(cam), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "positive" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_missing_gl_library_is_reported(tmp_path):
    import ctypes.util

    if ctypes.util.find_library("OSMesa"):
        pytest.skip("OSMesa is installed here, so it cannot be missing")
    result = run_cli("render", "--robot", "ur5", "--out", str(tmp_path / "o"), env={"MUJOCO_GL": "osmesa"})
    assert result.returncode == 2
    assert "libosmesa6" in result.stderr and len(result.stderr.strip().splitlines()) == 1
