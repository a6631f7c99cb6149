"""Crops for the close look: the crop camera's exact geometry (a point projects through it as through the camera
then the crop), the boxes cut and along the keypoint skeleton, and close-look data rendered with the crop camera."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from robloc.camera import Intrinsics, points_box, square_box, transform_points
from robloc.dataset.format import Dataset
from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config
from robloc.errors import InputError
from robloc.robots import load_robot
from robloc.warp import canonical_warp, map_pixels, warp_image

CAMERAS = [
    Intrinsics.kinect_v2(),
    Intrinsics.kinect_v2().scaled(256, 212),
    Intrinsics(fx=922.0, fy=918.0, cx=641.3, cy=358.9, width=1280, height=720),
    Intrinsics(fx=300.0, fy=300.0, cx=100.0, cy=90.0, width=200, height=180),
]


# -- geometry ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("K", CAMERAS)
@pytest.mark.parametrize("size", [64, 160, (96, 80)])
def test_a_point_projects_through_the_crop_camera_as_through_the_camera_then_the_crop(K, size, rng):
    p = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0.5, 5, 50)])
    u0, v0 = rng.uniform(-20, K.width / 2), rng.uniform(-20, K.height / 2)
    box = (u0, v0, u0 + rng.uniform(10, K.width / 2), v0 + rng.uniform(10, K.height / 2))
    crop = K.crop(box, size)
    w, h = (size, size) if isinstance(size, int) else size
    # the crop transform: the box's edges are the crop image's edges (pixel centres at -0.5 + 0.5 / scale)
    px = K.project(p)
    expected = np.column_stack([(px[:, 0] - box[0]) * w / (box[2] - box[0]) - 0.5,
                                (px[:, 1] - box[1]) * h / (box[3] - box[1]) - 0.5])  # fmt: skip
    np.testing.assert_allclose(crop.project(p), expected, atol=1e-9)
    # and back: crop pixels -> the camera's pixels by the one affine map, exactly the camera's projection
    np.testing.assert_allclose(map_pixels(crop.project(p), canonical_warp(K, crop)), px, atol=1e-9)


def test_the_pasted_mask_edge_falls_where_the_crops_logits_cross_the_threshold():
    """A crop 4x coarser than the image: a logit field falling along x crosses 1.5 between two crop pixels; the
    bilinear paste puts the edge there to a user pixel, the thresholded crop warped by nearest on a crop block."""
    from robloc.warp import unwarp_logits, unwarp_mask

    user = Intrinsics(fx=500.0, fy=500.0, cx=80.0, cy=60.0, width=160, height=120)
    crop = user.crop((40.0, 20.0, 120.0, 100.0), 20)  # 80 user pixels onto 20: 4 per crop pixel
    logits = np.tile(10.0 - np.arange(20.0), (20, 1))  # 1.5 between crop columns 8 and 9: at 8.5
    pasted = unwarp_logits(logits, user, crop, above=1.5)
    blocky = unwarp_mask((logits > 1.5).astype(np.uint8), user, crop)
    # crop x 8.5 is user x 40 + (8.5 + 0.5) * 4 = 76: pixels left of it are in, right of it out
    row = pasted[60]
    assert row[40:76].all() and not row[77:].any() and not row[:39].any()
    assert not pasted[:19].any() and not pasted[101:].any()  # nothing outside the crop
    assert np.argmin(blocky[60, 40:]) + 40 in (76, 77)  # the last in-block ends at crop column 8's right edge
    assert abs(int(pasted.sum()) - int(blocky.sum())) <= 2 * 80  # the same mask, up to its edge pixels


@pytest.mark.parametrize("K", CAMERAS)
def test_box_to_crop_to_original_round_trip(K, rng):
    box = square_box(np.array([K.width * 0.3, K.height * 0.2, K.width * 0.6, K.height * 0.7]), 1.3)
    crop = K.crop(box, 160)
    px = rng.uniform(-0.5, 159.5, (40, 2))
    A = canonical_warp(K, crop)  # crop -> original
    back = map_pixels(px, A)
    A_inv = canonical_warp(crop, K)  # original -> crop
    np.testing.assert_allclose(map_pixels(back, A_inv), px, atol=1e-9)
    # the crop's corners are the box's corners
    np.testing.assert_allclose(map_pixels(np.array([[-0.5, -0.5], [159.5, 159.5]]), A), box.reshape(2, 2), atol=1e-9)
    # the whole image as the box is the camera itself
    assert K.crop((-0.5, -0.5, K.width - 0.5, K.height - 0.5), K.size) == K


def test_a_crop_at_scale_one_cuts_the_pixels_out_exactly():
    K = Intrinsics.kinect_v2()
    image = np.random.default_rng(0).integers(0, 255, (K.height, K.width, 3), dtype=np.uint8)
    crop = K.crop((40 - 0.5, 30 - 0.5, 40 + 64 - 0.5, 30 + 64 - 0.5), 64)
    np.testing.assert_array_equal(warp_image(image, K, crop), image[30:94, 40:104])


def test_boxes_and_bad_crops():
    assert points_box(np.full((3, 2), np.nan)) is None
    np.testing.assert_allclose(points_box(np.array([[10.0, 20.0], [30.0, 25.0]])), [9.5, 19.5, 30.5, 25.5])
    np.testing.assert_allclose(square_box(np.array([0.0, 0.0, 10.0, 4.0]), 2.0), [-5.0, -8.0, 15.0, 12.0])
    with pytest.raises(InputError, match="u1 > u0"):
        Intrinsics.kinect_v2().crop((10, 10, 5, 20), 64)


def test_the_next_box_keeps_the_mask_parts_along_the_keypoint_skeleton_and_drops_a_far_speck():
    from robloc.infer.stages import CloseLook, along_skeleton, box_of

    user = Intrinsics.kinect_v2()
    box = np.array([100.0, 100.0, 164.0, 164.0])  # a 64-px crop at scale one: crop pixel k is user pixel k + 100.5
    crop = user.crop(box, 64)
    mask = np.zeros((64, 64), bool)
    mask[10:50, 20:26] = True  # the arm, up the crop
    mask[48:54, 20:40] = True  # ... and a link out to the right
    mask[55:58, 55:58] = True  # a speck at the crop's far corner, off the skeleton
    mask[28:31, 27:29] = True  # a part beside the arm, on its band (a wrist the mask cut off)
    kp = np.array([[23.0, 10.0], [23.0, 30.0], [23.0, 50.0], [38.0, 51.0]]) + 100.0
    look = CloseLook(crop, box, kp, np.zeros((4, 3)), np.ones(4), np.zeros(3), mask)
    bones = [(0, 1), (1, 2), (2, 3)]
    kept = along_skeleton(look, user, bones, band=0.2)
    assert not kept[55:58, 55:58].any() and kept[28:31, 27:29].all()
    _, parts = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    for part in range(1, parts.max() + 1):  # a part goes whole or stays whole
        assert kept[parts == part].all() or not kept[parts == part].any()
    assert kept.sum() == mask.sum() - 9
    assert along_skeleton(look, user, bones, band=0.0) is mask  # off: the whole mask
    np.testing.assert_allclose(box_of(look, user, bones, 0.2), [120.0, 109.5, 140.0, 154.0])
    np.testing.assert_allclose(box_of(look, user, None, 0.2), [120.0, 109.5, 158.0, 158.0])  # no bones: to the speck
    far = replace(look, keypoints_px=np.full((4, 2), 1e12))  # keypoints nowhere near any part: the whole mask
    np.testing.assert_array_equal(along_skeleton(far, user, bones, band=0.2), mask)
    lost = look.keypoints_px.copy()
    lost[3] = np.nan  # a keypoint not known: its bone is not drawn, the others are
    np.testing.assert_array_equal(along_skeleton(replace(look, keypoints_px=lost), user, bones, band=0.2), kept)


def test_the_skeleton_a_model_draws_is_its_robots_bones_by_keypoint_name():
    from robloc.infer.api import _bones

    names = load_robot("ur5").keypoint_names
    assert _bones(["ur3", "ur5", "ur10"], names) == load_robot("ur5").bones
    # a model whose keypoints are fewer or in another order gets the bones between its own keypoints
    assert _bones(["ur5"], ["flange", "wrist_3", "base"]) == [(0, 1)]


def test_close_look_data_are_rendered_with_the_crop_camera(crops):
    from robloc.dataset.check import check_dataset

    data = Dataset(crops)
    assert data.is_crops and data.meta["image_size"] == [64, 64]
    assert check_dataset(crops, progress=False).problems == []  # labels are the crop camera's projections
    source = data.intrinsics
    for f in data.frames[:6]:
        K = data.frame_intrinsics(f)
        assert K.size == (64, 64) and K.fx > source.fx * 0.5
        # the robot's box, mapped into the crop, lies inside it (the crop was drawn around it)
        corners = map_pixels(f.box.reshape(2, 2), canonical_warp(K, source))
        assert (corners[0] > -0.5 - 0.3 * 64).all() and (corners[1] < 63.5 + 0.3 * 64).all()
        # and the same robot, projected through the frame's camera, gives the labels
        kp = transform_points(f.T_cam_base, load_robot(f.robot).keypoints(f.q))
        np.testing.assert_allclose(K.project(kp), f.keypoints_px, atol=2e-3)


def test_crops_beyond_the_image_are_grey_as_inference_sees_them(tmp_path):
    from dataclasses import replace

    cfg = preset_config("tiny", frames=12, size=(128, 106), crop=48)
    cfg = replace(cfg, crop=replace(cfg.crop, pad_outside=True, scale=(2.5, 3.0)))  # crops reach beyond the frame
    assert cfg.to_dict()["crop"]["pad_outside"] is True
    generate(cfg, tmp_path / "d", seed=3, progress=False)
    data = Dataset(tmp_path / "d")
    grey = 0
    u, v = np.meshgrid(np.arange(48.0), np.arange(48.0))
    for f in data.frames:
        K = data.frame_intrinsics(f)
        inside = data.intrinsics.in_image(map_pixels(np.stack([u, v], -1), canonical_warp(data.intrinsics, K)))
        assert not data.mask(f)[~inside].any()  # nothing is seen beyond the frame's image
        far = cv2.erode((~inside).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0  # JPEG rings near the edge
        if far.sum() >= 20:
            assert np.abs(data.rgb(f)[far].astype(int) - 128).mean() <= 6
            grey += 1
    assert grey > 0


def test_whole_frame_presets_keep_their_meta():
    assert "crop" not in preset_config("freecam").to_dict()  # data sets made before crops keep their bytes
    assert "pad_outside" not in preset_config("lab", crop=160).to_dict()["crop"]  # and crops made before the knob


def test_looks_at_tiles_give_one_mask_their_mean_logits_weighted_away_from_their_sides():
    """Two crops 60 px a side overlapping in x 60-80: one says 2 everywhere, the other -1. Each look weighs by its
    distance from its own crop's sides, so across the overlap the first's weight falls as the second's rises and the
    weighted mean crosses 0 at x = 72.8 (2 (79.5 - x) = x - 59.5; a plain mean would be 0.5 all across); what only
    one crop sees is its own; nothing outside both."""
    from robloc.infer.stages import CloseLook, tiled_mask
    from robloc.warp import unwarp_logit_map

    user = Intrinsics(fx=500.0, fy=500.0, cx=80.0, cy=60.0, width=160, height=120)

    def look(box: tuple[float, ...], value: float) -> CloseLook:
        crop = user.crop(box, 20)
        n = np.zeros(1)
        return CloseLook(crop, np.array(box), n, n, n, n, np.ones((20, 20), bool), crop_logits=np.full((20, 20), value))

    a, b = look((19.5, 19.5, 79.5, 79.5), 2.0), look((59.5, 19.5, 119.5, 79.5), -1.0)
    seen = unwarp_logit_map(a.crop_logits, user, a.crop)
    assert np.isfinite(seen[20:80, 20:80]).all() and np.isnan(seen[:20]).all() and np.isnan(seen[:, 80:]).all()
    mask = tiled_mask([a, b], user, 0.0)
    row = mask[50]
    assert row[20:72].all() and not row[74:].any() and not row[:20].any()
    assert not mask[:20].any() and not mask[80:].any()
    assert tiled_mask([a], user, 1.9)[20:80, 20:80].all()  # one look alone: its own logits wherever it sees
