"""Scene content real labs have: a tool on the flange and another arm in the room are seen, never the robot; with
the knobs off, older data sets keep their bytes."""

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from robloc.camera import Intrinsics, look_at
from robloc.dataset.check import check_dataset
from robloc.dataset.format import Dataset
from robloc.dataset.generate import generate
from robloc.dataset.presets import PRESETS, preset_config
from robloc.errors import RenderBackendError
from robloc.render import Renderer
from robloc.render.randomise import SceneRandomiser, sample_room
from robloc.render.sample import orbit_eye
from robloc.robots import load_robot

SMALL = Intrinsics.kinect_v2().scaled(256, 212)
# sha256 of the poses, cameras and crop boxes of freecam, 3 frames, 128x106, crops of 48, seed 5, made before
# the tool and twin knobs existed (the whole data set's files also hashed the same by hand)
BEFORE_THE_KNOBS = "fc345222c3663c7551719548e9de77386e8d6ba3572067709cd8d0d2cfbde880"
Q = np.array([0.0, -1.2, 1.2, -1.0, -1.57, 0.0])


def scene(tool: float, twin: float):
    cfg = replace(preset_config("workcell").randomisation, tool_probability=tool, twin_probability=twin)
    try:
        r = Renderer(load_robot("ur5"), SMALL, cfg.scene_config())
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")
    return r, SceneRandomiser(r, cfg)


def hidden(r: Renderer, prefix: str):
    """Context: the geoms whose names start with ``prefix`` made invisible, then restored."""
    geoms = [g for g in range(r.model.ngeom) if r.model.geom(g).name.startswith(prefix)]
    alpha = r.model.geom_rgba[geoms, 3].copy()

    class _Hidden:
        def __enter__(self):
            r.model.geom_rgba[geoms, 3] = 0.0

        def __exit__(self, *exc):
            r.model.geom_rgba[geoms, 3] = alpha

    return _Hidden()


def test_a_tool_on_the_flange_is_seen_moves_with_it_and_is_not_the_robot():
    r, randomiser = scene(tool=1.0, twin=0.0)
    with r:
        flange = r.robot.keypoints(Q)[-1]
        seen = 0
        for seed in range(6):
            rng = np.random.default_rng(seed)
            randomiser.set_room(sample_room(rng, randomiser.cfg))
            randomiser.set_looks(rng)  # mounts a tool (tool_probability 1)
            eye = orbit_eye(flange, 60.0 * seed, 20.0, 0.6)
            T = look_at(eye, flange)
            with_tool = r.render(Q, T)
            with hidden(r, "tool_part"):
                without = r.render(Q, T)
            # the tool only hides the robot, never adds to its mask
            assert not (with_tool.mask & ~without.mask).any()
            changed = (np.abs(with_tool.rgb.astype(int) - without.rgb.astype(int)).sum(-1) > 30) & ~with_tool.mask
            seen += changed.sum() > 20
            parts = [g for g in range(r.model.ngeom) if r.model.geom(g).name.startswith("tool_part")]
            used = [g for g in parts if r.model.geom_rgba[g, 3] > 0]
            assert used and np.linalg.norm(r.data.geom_xpos[used] - flange, axis=1).max() < 0.45
        assert seen >= 4  # seen from most sides


def test_another_arm_stands_beyond_reach_off_the_line_of_sight_and_is_not_the_robot():
    r, randomiser = scene(tool=0.0, twin=1.0)
    with r:
        placed = 0
        for seed in range(8):
            rng = np.random.default_rng(seed)
            room = sample_room(rng, randomiser.cfg)
            randomiser.set_room(room)
            r.set_pose(Q)
            eye = orbit_eye(np.array([0, 0, 0.3]), 45.0 * seed, 30.0, 5.0)
            T = look_at(eye, np.array([0, 0, 0.3]))
            randomiser.place_surroundings(rng, room, T, r.robot.keypoints(Q), r.robot.reach)
            randomiser.set_looks(rng)
            root = r.data.mocap_pos[0]
            if root[2] < -10:
                continue  # no free place this time: hidden far below the floor
            placed += 1
            assert np.linalg.norm(root[:2]) > 1.2 * r.robot.reach
            frame = r.render(Q, T)
            with hidden(r, "twin/"):
                alone = r.render(Q, T)
            assert not (frame.mask & ~alone.mask).any()
            # a frame without a robot has neither arm: what it shows is the room with both hidden
            with hidden(r, "twin/"), hidden(r, "robot/"):
                room_only = r.render(Q, T)
            empty = r.render(Q, T, robot=False)
            assert not empty.mask.any()
            np.testing.assert_array_equal(empty.rgb, room_only.rgb)
            assert r.render(Q, T).mask.sum() == frame.mask.sum()  # and the next frame has them back
        assert placed >= 4


def test_knobs_off_keep_older_data_sets_and_the_workcell_preset_makes_valid_data(tmp_path):
    for name in PRESETS:  # older data sets' meta.json and scene model while the knobs are off
        if name == "workcell":
            continue
        cfg = preset_config(name)
        assert "tool_probability" not in cfg.to_dict()["randomisation"]
        scene_cfg = cfg.randomisation.scene_config()
        assert scene_cfg.tool_parts == 0 and not scene_cfg.twin
    # the draws of a crop data set made before the knobs existed (poses, cameras, crop boxes), unchanged
    try:
        out = generate(preset_config("freecam", frames=3, size=(128, 106), crop=48), tmp_path / "fc", seed=5,
                       progress=False)  # fmt: skip
    except RenderBackendError as e:
        pytest.skip(f"no OpenGL back end: {e}")
    rows = [json.loads(line) for line in (out / "labels.jsonl").read_text().splitlines()]
    key = json.dumps([[r["q"], r["T_cam_base"], r["intrinsics"], r["box"]] for r in rows])
    assert hashlib.sha256(key.encode()).hexdigest() == BEFORE_THE_KNOBS
    cell = generate(preset_config("workcell", frames=4, size=(128, 106)), tmp_path / "cell", seed=1, progress=False)
    assert Dataset(cell).meta["config"]["randomisation"]["tool_probability"] == 0.6
    assert check_dataset(cell, progress=False).ok
