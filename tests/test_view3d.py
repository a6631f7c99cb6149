"""The 3D view: a .rrd that Rerun's own reader opens, holding the image, mask, keypoints and the fitted robot."""

import subprocess
import sys

import pytest

rr = pytest.importorskip("rerun")

from robloc.dataset.format import Dataset  # noqa: E402
from robloc.dataset.generate import generate  # noqa: E402
from robloc.dataset.presets import preset_config  # noqa: E402
from robloc.errors import InputError  # noqa: E402
from robloc.infer.view3d import RerunView  # noqa: E402


def entities(path) -> dict[str, int]:
    """Entity path -> rows, from Rerun's own reader."""
    from rerun.chunk import RrdReader

    out: dict[str, int] = {}
    for line in RrdReader(path).store().summary().splitlines():
        entity, rows = line.split()[:2]
        out[entity] = out.get(entity, 0) + int(rows.split("=")[1])
    return out


@pytest.mark.slow
def test_predict_writes_a_3d_view_with_the_fitted_robot_in_it(tmp_path):
    root = generate(preset_config("tiny", frames=2, size=(256, 212)), tmp_path / "d", seed=3, progress=False)
    data = Dataset(root)
    images = [str(root / f.rgb) for f in data.frames]
    rrd = tmp_path / "view.rrd"
    args = ["predict", *images, "--robot", "ur5", "--out", str(tmp_path / "out"), "--rerun", str(rrd)]
    out = subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    seen = entities(rrd)
    for name in ("/world/camera", "/world/camera/image", "/world/camera/mask", "/world/camera/keypoints",
                 "/world/keypoints", "/world/ur5", "/world/ur5/wrist_3_link"):  # fmt: skip
        assert seen.get(name, 0) >= 2, (name, sorted(seen))  # one row per image
    assert any(e.startswith("/world/ur5/") and "/mesh" in e for e in seen)  # the robot's meshes, once


def test_the_view_goes_to_a_file_or_a_viewer():
    with pytest.raises(InputError, match="one of them"):
        RerunView(None, spawn=False)
