"""Held-out scene families (robloc.dataset.families): the two sides draw disjoint content, a preset's unvaried axes
stay as they are, older data sets keep their meta.json, and a held-out set is made from the command line. And the
Fourier-style augmentation that moves renders toward photos' statistics (robloc.train.data.fourier_style)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from robloc.dataset.families import AXES, DEFAULT_HELD_OUT, HIGH_CAMERA, Families, parse_axes, parse_held_out
from robloc.dataset.presets import PRESETS, GeneratorConfig, preset_config
from robloc.errors import InputError
from robloc.render.randomise import TOOLS
from robloc.render.textures import PhotoLibrary
from robloc.train.config import TrainConfig
from robloc.train.data import fourier_style


def test_the_two_sides_of_a_workcell_draw_disjoint_supports_tools_lights_clutter_and_cameras():
    inside = preset_config("workcell", families=Families("in"))
    held = preset_config("workcell", families=Families("held-out"))
    r_in, r_held = inside.randomisation, held.randomisation
    kinds = r_in.support_kinds
    assert r_in.support_weights[kinds.index("cart")] == 0 and min(r_in.support_weights[:3]) > 0
    assert [w > 0 for w in r_held.support_weights] == [k == "cart" for k in kinds]
    assert set(r_in.tool_kinds) == {"gripper", "vacuum", "camera"}
    assert set(r_held.tool_kinds) == {"screwdriver", "column"}
    assert r_in.window_probability == 0 and r_held.window_probability == 1
    assert r_in.racks == (0, 0) and r_held.racks[0] >= 1
    assert inside.camera.elevation == (0.0, HIGH_CAMERA) and held.camera.elevation == (HIGH_CAMERA, 70.0)
    # the config carries its side, and meta.json says it whole
    back = GeneratorConfig.from_dict(json.loads(json.dumps(held.to_dict())))
    assert back.families == held.families and back.randomisation.tool_kinds == r_held.tool_kinds
    assert back.to_dict() == held.to_dict()


@pytest.mark.parametrize("axis", ["camera", "clutter", "photos"])
def test_a_held_out_set_of_one_axis_draws_the_in_side_on_every_other(axis):
    inside = preset_config("workcell", families=Families("in"))
    held = preset_config("workcell", families=Families("held-out"))
    one = preset_config("workcell", families=Families("held-out", axes=(axis,)))

    def drawn(cfg):
        r = cfg.randomisation
        return {"camera": cfg.camera.elevation, "clutter": r.racks, "photos": cfg.families.values("photos"),
                "support": r.support_weights, "tool": r.tool_kinds, "lighting": r.window_probability}  # fmt: skip

    a, b, c = drawn(inside), drawn(held), drawn(one)
    for key in a:
        assert c[key] == (b[key] if key == axis else a[key]), key
    assert a[axis] != b[axis]
    back = GeneratorConfig.from_dict(json.loads(json.dumps(one.to_dict())))
    assert back.families == one.families and back.to_dict()["families"]["axes"] == [axis]


def test_families_never_add_what_a_preset_does_not_draw():
    inside, held = (preset_config("freecam", families=Families(side)) for side in ("in", "held-out"))
    for cfg in (inside, held):  # freecam has no windows, racks or tools: neither side gets them
        assert cfg.randomisation.window_probability == 0 and cfg.randomisation.racks == (0, 0)
        assert cfg.randomisation.tool_probability == 0


def test_data_sets_without_families_keep_their_meta_json():
    for name in PRESETS:
        d = preset_config(name).to_dict()
        assert "families" not in d and "tool_kinds" not in d["randomisation"]
    assert preset_config("workcell").randomisation.tool_kinds == TOOLS


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda: Families("outside"), "must be one of in, held-out"),
        (lambda: Families("in", ("support:boat",)), "unknown family 'support:boat'"),
        (lambda: Families("in", ("camera:level", "camera:high")), "every camera family"),
        (lambda: preset_config("paper", families=Families("in")), "recordings are fixed"),
        (lambda: parse_held_out(" , "), "names no family"),
        (lambda: Families("held-out", axes=("weather",)), "unknown axis 'weather'"),
        (lambda: Families("held-out", ("support:cart",), axes=("camera",)), "camera axis holds no family out"),
        (lambda: Families("in", axes=("camera",)), "give --families held-out"),
        (lambda: parse_axes(","), "names no axis"),
    ],
)
def test_bad_families_are_refused_in_one_line(make, words):
    with pytest.raises(InputError, match=words):
        make()


def test_the_photo_folder_splits_into_disjoint_parts(tmp_path):
    from PIL import Image

    for i in range(11):
        Image.fromarray(np.full((8, 8, 3), i * 20, np.uint8)).save(tmp_path / f"{i:02d}.png")
    library = PhotoLibrary(tmp_path)
    inside, held = Families("in").photos(library), Families("held-out").photos(library)
    names_in, names_held = {p.name for p in inside.files}, {p.name for p in held.files}
    assert not names_in & names_held and names_in | names_held == {p.name for p in library.files}
    assert names_held == {"09.png", "10.png"}  # the last fifth, in file order
    assert int(held.image(0)[0, 0, 0]) == 9 * 20  # the subset reads its own photos
    assert len(AXES["photos"]) == 5 and "photos:5" in DEFAULT_HELD_OUT


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robloc.cli", *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MUJOCO_GL": "egl"})  # fmt: skip


def test_generate_draws_a_held_out_set_and_refuses_held_out_without_a_side(tmp_path):
    r = _cli("generate", "--preset", "tiny", "--frames", "3", "--held-out", "support:cart", "--out",
             str(tmp_path / "x"))  # fmt: skip
    assert r.returncode == 2 and "give --families too" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    r = _cli("generate", "--preset", "tiny", "--frames", "3", "--held-out-axes", "camera", "--out",
             str(tmp_path / "x"))  # fmt: skip
    assert r.returncode == 2 and "give --families held-out" in r.stderr and "Traceback" not in r.stderr
    r = _cli("generate", "--preset", "tiny", "--frames", "3", "--families", "held-out", "--held-out",
             "support:floor,camera:level", "--out", str(tmp_path / "held"), "--workers", "1")  # fmt: skip
    if r.returncode != 0 and "OpenGL" in r.stderr:
        pytest.skip(r.stderr.strip())
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "held" / "meta.json").read_text())
    assert meta["config"]["families"] == {"side": "held-out", "held_out": ["support:floor", "camera:level"]}
    assert meta["config"]["camera"]["elevation"] == [0.0, HIGH_CAMERA]
    rows = [json.loads(line) for line in (tmp_path / "held" / "labels.jsonl").read_text().splitlines()]
    assert len(rows) == 3


def test_fourier_style_moves_an_images_colour_toward_a_photos_and_keeps_its_edges():
    g = torch.Generator().manual_seed(0)
    images = 0.3 + 0.05 * torch.rand(6, 3, 64, 64, generator=g)
    images[:, :, 20:44, 30:34] = 0.6  # an edge the style must keep
    photo = torch.full((1, 3, 64, 64), 0.5)
    photo[:, 0] = 0.7  # a reddish photo
    spectra = torch.fft.fft2(photo).abs()
    out = fourier_style(images, spectra, torch.Generator().manual_seed(1), 1.0)
    before, after = images.mean((2, 3)), out.mean((2, 3))
    target = photo.mean((2, 3))
    # each channel's mean moved 30-100 % of the way to the photo's (the zero frequency is in every window)
    moved = (after - before) / (target - before)
    assert bool(((moved > 0.29) & (moved < 1.01)).all()), moved
    edge = lambda x: x[..., 32] - x[..., 28]  # noqa: E731 - across the bar's left edge
    assert torch.allclose(edge(out), edge(images), atol=0.08)
    assert torch.equal(fourier_style(images, spectra, torch.Generator().manual_seed(1), 0.0), images)
    with pytest.raises(InputError, match="give style_photos"):
        TrainConfig(fourier_style=0.5).validate()


def test_the_gap_table_gives_a_row_per_held_out_set_and_the_gap_each_way():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benchmarks" / "families_gap.py"
    spec = importlib.util.spec_from_file_location("families_gap", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    row = {"in": {"px": 10.0, "iou": 0.8, "joints": 50.0}, "all": {"px": 20.0, "iou": 0.6, "joints": 60.0},
           "camera": {"px": 11.0, "iou": 0.8, "joints": 40.0}}  # fmt: skip
    lines = bench.gap_table({"m": row}, ["all", "camera"]).splitlines()
    assert len(lines) == 4 and "held-out set" in lines[0]
    assert lines[2] == "| m | all | 10 / 20 / +100 % | 0.8 / 0.6 / +25 % | 50 / 60 / +20 % |"
    assert lines[3] == "| m | camera | 10 / 11 / +10 % | 0.8 / 0.8 / +0 % | 50 / 40 / -20 % |"
    one = bench.gap_table({"m": row}, ["all"]).splitlines()  # one set: no set column
    assert "held-out set" not in one[0] and one[2].startswith("| m | 10 / 20 /")
