"""Render and compare: the CPU silhouette, the comparison with the image's evidence, and the refinement."""

import cv2
import numpy as np
import pytest
from conftest import random_q

from robloc.camera import Intrinsics, look_at, transform_points
from robloc.errors import InputError
from robloc.fit import Observation, fit_robot
from robloc.refine import Evidence, RefineSettings, compare, refine
from robloc.render.silhouette import SilhouetteRenderer, _clustered, _front_faces_cover, silhouette_renderer
from robloc.robots import load_robot

K = Intrinsics.kinect_v2()


def _scene(robot, rng):
    q = random_q(robot, rng)
    q[1] = rng.uniform(-np.pi + 0.3, -0.3)
    eye = rng.normal(size=3)
    eye = eye / np.linalg.norm(eye) * rng.uniform(2.0, 2.6) * robot.reach
    eye[2] = abs(eye[2]) + 0.5
    return q, look_at(eye, [0.0, 0.0, 0.3 * robot.reach])


def _crop_camera(robot, q, T, size=160):
    px = K.project(transform_points(T, robot.keypoints(q)))
    lo, hi = px.min(0), px.max(0)
    c, side = (lo + hi) / 2, 1.4 * (hi - lo).max()
    return K.crop(np.array([c[0] - side / 2, c[1] - side / 2, c[0] + side / 2, c[1] + side / 2]), size)


def test_clustering_merges_a_cells_vertices_and_drops_the_triangles_that_collapse():
    v = np.array([[0.0, 0, 0], [0.001, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = np.array([[0, 1, 2], [1, 2, 3], [0, 2, 3], [0, 2, 3]])
    mv, mf = _clustered(v, f, 0.01)
    assert len(mv) == 3 and len(mf) == 1  # (0, 1) merged: one triangle collapses, the repeat goes
    np.testing.assert_allclose(sorted(mv[:, 0]), [0.0, 0.0005, 1.0])


def test_the_silhouette_is_where_the_robot_is_and_follows_the_pose(rng):
    robot = load_robot("ur5")
    r = silhouette_renderer("ur5")
    q, T = _scene(robot, rng)
    sil = r.render(q, T, K)
    assert sil.shape == (K.height, K.width) and 0.005 < sil.mean() < 0.5
    # every keypoint in the image projects onto (or within a pixel or two of) the silhouette
    px = K.project(transform_points(T, robot.keypoints(q)))
    dist = cv2.distanceTransform((~sil).astype(np.uint8), cv2.DIST_L2, 3)
    inside = K.in_image(px)
    assert (dist[np.round(px[inside, 1]).astype(int), np.round(px[inside, 0]).astype(int)] < 3).all()
    # moved sideways by 5 cm, the silhouette moves by fx * 5 cm / depth pixels
    T2 = T.copy()
    T2[0, 3] += 0.05
    moved = r.render(q, T2, K)
    shift = np.nonzero(moved)[1].mean() - np.nonzero(sil)[1].mean()
    depth = transform_points(T, robot.keypoints(q))[:, 2].mean()
    assert shift == pytest.approx(K.fx * 0.05 / depth, rel=0.25)
    # behind the camera: nothing
    T3 = T.copy()
    T3[2, 3] = -5.0
    assert not r.render(q, T3, K).any()


def test_back_faces_are_left_out_only_of_closed_links_and_the_silhouette_stays_the_same(rng):
    import trimesh

    box = trimesh.creation.box((0.2, 0.1, 0.05))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    assert _front_faces_cover(v, f) and _front_faces_cover(v, f[:, ::-1])  # closed, either winding
    assert not _front_faces_cover(v, f[:6])  # three sides of it: open, its back faces show
    for name in ("ur5", "panda"):
        r = SilhouetteRenderer(load_robot(name))
        assert 0.5 < r.cullable.mean() <= 1  # most links closed
        robot, cullable = r.robot, r.cullable.copy()
        for _ in range(3):
            q, T = _scene(robot, rng)
            cam = _crop_camera(robot, q, T)
            v = r.vertices_cam(q, T)
            culled = r.coverage(v, cam) >= 0.5
            r.cullable = np.zeros_like(cullable)
            every = r.coverage(v, cam) >= 0.5
            r.cullable = cullable
            assert (culled & every).sum() >= 0.995 * (culled | every).sum()


def test_the_silhouettes_coverage_is_the_finer_fill_averaged_and_undoes_its_fat_edges(rng):
    robot = load_robot("ur3")
    r = SilhouetteRenderer(robot)
    q, T = _scene(robot, rng)
    v = r.vertices_cam(q, T)
    cover = r.coverage(v, K, supersample=2)
    assert cover.dtype == np.float32 and cover.min() >= 0 and cover.max() <= 1
    assert set(np.unique(cover * 4).astype(int)) <= {0, 1, 2, 3, 4}
    coarse = r.draw(v, K).astype(bool)  # every pixel a triangle touches: (all but rounding) a superset
    assert ((cover > 0) & ~coarse).sum() <= 0.01 * (cover > 0).sum() and (cover >= 0.5).sum() < coarse.sum()
    # the same area as a fill eight times finer, to a few per cent
    fine = r.coverage(v, K, supersample=8)
    assert cover.sum() == pytest.approx(fine.sum(), rel=0.05)


def _evidence_of(robot, q, T, camera, size=160):
    """Evidence as a perfect close look would give it: its mask the robot's true silhouette."""
    sil = silhouette_renderer(robot.name).render(q, T, camera)
    logits = np.where(sil, 6.0, -6.0).astype(np.float32)
    rgb = np.zeros((K.height, K.width, 3), np.uint8)
    full = silhouette_renderer(robot.name).render(q, T, K)
    rgb[full] = 200  # a bright robot on black: its edges are the outline
    return Evidence.from_crop(camera, logits, rgb, K, RefineSettings(evidence_size=size))


def test_the_true_pose_compares_best(rng):
    robot = load_robot("ur5")
    q, T = _scene(robot, rng)
    camera = _crop_camera(robot, q, T)
    ev = _evidence_of(robot, q, T, camera)
    kp = transform_points(T, robot.keypoints(q))
    obs = Observation.from_points(kp, K)
    true = fit_robot(robot, obs, K, q=q)
    settings = RefineSettings(edge_weight=0.5)
    best = compare(robot, true, ev, obs, 3.0, settings)
    assert best.soft_iou > 0.85 and best.keypoint_cost < 1e-3 and best.edge_px < 1.5
    for dq, dt in (([0, 0, 0.15, 0, 0, 0], 0.0), ([0] * 6, 0.05)):  # the elbow bent, the robot moved
        wrong = fit_robot(robot, obs, K, q=q)
        wrong.q = q + np.array(dq)
        wrong.T_cam_base = T.copy()
        wrong.T_cam_base[1, 3] += dt
        assert compare(robot, wrong, ev, obs, 3.0, settings).cost > best.cost + 0.05


def test_the_contour_step_on_a_true_mask_sharpens_the_camera_from_given_angles(rng):
    robot = load_robot("ur5")
    noise = np.random.default_rng(3)
    errors = {"fit": [], "refined": []}
    # the contour step alone on a perfect mask: the edge term and the snap to the image's edges (which put the
    # target up to a pixel outside a perfect outline) left out
    settings = RefineSettings(local_step="contour", keypoint_weight=0.05, evidence_size=160, edge_weight=0.0,
                              snap_px=0.0)  # fmt: skip
    for _ in range(8):
        q, T = _scene(robot, rng)
        kp = transform_points(T, robot.keypoints(q))
        px = K.project(kp) + noise.normal(0, 4.0, (len(kp), 2))
        ev = _evidence_of(robot, q, T, _crop_camera(robot, q, T))
        obs = Observation(px, kp[:, 2] * noise.uniform(0.9, 1.1, len(kp)), np.ones(len(kp)))
        fit = fit_robot(robot, obs, K, q=q)
        out = refine(robot, obs, K, ev, q=q, settings=settings)
        for name, r in (("fit", fit), ("refined", out.fit)):
            errors[name].append([np.linalg.norm(r.T_cam_base[:3, 3] - T[:3, 3]), _angle_deg(r.T_cam_base, T)])
        assert 0 < out.quality <= 1 and out.trusted.shape == (8,) and out.hypotheses == 1
        assert out.comparison.soft_iou >= compare(robot, fit, ev, obs, 3.0, settings).soft_iou
    fit, refined = np.median(errors["fit"], 0), np.median(errors["refined"], 0)
    assert refined[0] < 0.75 * fit[0] and refined[1] < 0.5 * fit[1], (fit, refined)  # measured: 0.56, 0.25


def _angle_deg(Ta, Tb):
    return np.degrees(np.arccos(np.clip((np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1) / 2, -1, 1)))


def test_a_keypoint_the_answer_does_not_explain_is_untrusted_and_the_quality_falls_with_the_evidence(rng):
    robot = load_robot("ur5")
    q, T = _scene(robot, rng)
    kp = transform_points(T, robot.keypoints(q))
    px = K.project(kp)
    px[5] += 80.0  # a wrist keypoint on a rack behind the arm
    camera = _crop_camera(robot, q, T)
    ev = _evidence_of(robot, q, T, camera)
    mask = silhouette_renderer("ur5").render(q, T, K)
    obs = Observation(px, kp[:, 2], np.ones(len(kp)), mask=mask, scale_px=3.0)
    out = refine(robot, obs, K, ev, settings=RefineSettings(depth_scales=(1.0,)))
    assert not out.trusted[5] and out.trusted.sum() >= 6
    # the same answer against a mask of nothing at all compares worse
    empty = Evidence(ev.camera, np.zeros_like(ev.probability), np.zeros_like(ev.edges))
    worse = refine(robot, obs, K, empty, settings=RefineSettings(depth_scales=(1.0,)))
    assert worse.quality < out.quality


def test_the_contour_target_snaps_to_the_images_edges_near_the_masks_outline():
    from robloc.refine import _target

    cam = Intrinsics(64, 64, 32.0, 32.0, 64, 64)
    mask = np.zeros((64, 64), bool)
    mask[18:46, 18:46] = True  # a mask two pixels fat all round the robot's true square, 20:44
    edges = np.zeros((64, 64), bool)
    # the square's edges but its bottom side (there the mask's own outline is kept), and one far from the mask
    edges[20, 20:44] = edges[20:44, 20] = edges[20:44, 43] = True
    edges[5, 5:60] = True
    snapped, distance = _target(mask, cam, edges, snap_px=3.0)
    taken = {(int(u), int(v)) for u, v in snapped}
    assert not any(v == 5 for _, v in taken)  # the far edge
    assert (30, 20) in taken and (30, 18) not in taken  # the top side on the image's edge
    assert (30, 45) in taken and (30, 43) not in taken  # the bottom side on the mask's outline (no edge there)
    plain, _ = _target(mask, cam)
    assert (30, 18) in {(int(u), int(v)) for u, v in plain}
    assert distance[20, 30] == 0 and distance[18, 30] == 2


def test_refine_settings_refuse_what_cannot_be_weighed():
    for bad in ({"depth_scales": ()}, {"depth_scales": (0.0,)}, {"mask_weight": -1.0}, {"evidence_size": 2},
                {"keypoint_weight": float("nan")}, {"snap_px": -1.0}):  # fmt: skip
        with pytest.raises(InputError):
            RefineSettings(**bad)


def test_calibrate_refines_each_images_pose_and_averages_them(rng):
    from robloc.infer.calibrate import calibrate

    robot = load_robot("ur5")
    noise = np.random.default_rng(5)
    _, T = _scene(robot, rng)  # one fixed camera, four arm poses
    observations, evidences, qs = [], [], []
    for _ in range(4):
        q = random_q(robot, rng)
        q[1] = rng.uniform(-np.pi + 0.3, -0.3)
        kp = transform_points(T, robot.keypoints(q))
        px = K.project(kp) + noise.normal(0, 3.0, (len(kp), 2))
        mask = silhouette_renderer("ur5").render(q, T, K)
        observations.append(Observation(px, kp[:, 2], np.ones(len(kp)), mask=mask, scale_px=3.0))
        evidences.append(_evidence_of(robot, q, T, _crop_camera(robot, q, T), size=80))
        qs.append(q)
    sources = [f"image{i}" for i in range(4)]
    cal = calibrate(robot, observations, qs, K, sources, evidences=evidences, settings=RefineSettings())
    assert cal.used == 4 and np.linalg.norm(cal.T_cam_base[:3, 3] - T[:3, 3]) < 0.05
    R = cal.T_cam_base[:3, :3]
    assert _angle_deg(cal.T_cam_base, T) < 5.0 and np.allclose(R @ R.T, np.eye(3))


@pytest.mark.parametrize("angles_free", [False, True])
def test_the_contour_steps_jacobian_is_its_residuals_derivative(rng, angles_free):
    from robloc.refine import _ContourStep

    robot = load_robot("ur5")
    q, T = _scene(robot, rng)
    cam = _crop_camera(robot, q, T, 80)
    r = silhouette_renderer("ur5")
    pick = np.linspace(0, len(r.frames) - 1, 50).astype(int)
    distance = cv2.GaussianBlur(rng.uniform(0, 20, (80, 80)), (9, 9), 3)  # smooth: the bilinear patch is its slope
    free = [1, 2, 3, 4] if angles_free else []
    kp = K.project(transform_points(T, robot.keypoints(q))) + rng.normal(0, 3, (8, 2))
    step = _ContourStep(robot, cam, K, T[:3, :3], T[:3, 3], q, free, r.frames[pick], r.local[pick], distance,
                        rng.integers(0, 50, 30), rng.uniform(0, 80, (30, 2)), kp, np.full(8, 0.1))  # fmt: skip
    J = step.jacobian()
    n = 6 + len(free)
    numeric = np.stack([(step.residuals(e) - step.residuals(-e)) / 2e-6 for e in np.eye(n) * 1e-6], -1)
    # the distance's bilinear patches have kinks at pixel edges: compare where a step stays in one patch
    np.testing.assert_allclose(J, numeric, rtol=1e-3, atol=1e-3 * np.abs(numeric).max())


def _perturbed(T, rng, degrees, metres):
    from scipy.spatial.transform import Rotation

    out = T.copy()
    axis = rng.normal(size=3)
    out[:3, :3] = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).as_matrix() @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + rng.normal(size=3) / np.sqrt(3) * metres
    return out


def test_one_camera_pose_is_refined_against_every_images_silhouette_at_once(rng):
    from robloc.refine import CameraRefineSettings, refine_camera, working_camera, working_mask

    robot = load_robot("ur5")
    _, T = _scene(robot, rng)
    qs = []
    for _ in range(5):
        q = random_q(robot, rng)
        q[1] = rng.uniform(-np.pi + 0.3, -0.3)
        qs.append(q)
    masks = [silhouette_renderer("ur5").render(q, T, K) > 0.5 for q in qs]
    start = _perturbed(T, rng, 2.0, 0.04)
    settings = CameraRefineSettings(width=512, iterations=15)
    out = refine_camera(robot, start, qs, masks, K, settings)
    assert out is not None and out.images == 5 and out.steps >= 1
    # from 2 deg / 4 cm off to within a degree and a centimetre of the camera the masks were drawn from
    assert _angle_deg(out.T_cam_base, T) < 1.0 and np.linalg.norm(out.T_cam_base[:3, 3] - T[:3, 3]) < 0.01
    assert out.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(out.covariance) > -1e-12)
    # each image's agreement at the answer: the silhouette drawn there covers its mask
    assert out.ious.shape == (5,) and out.ious.min() > 0.9
    # images without a mask take no part; fewer than three with one: nothing to refine
    assert refine_camera(robot, start, qs, [masks[0], None, masks[2], None, None], K, settings) is None
    with pytest.raises(InputError):
        CameraRefineSettings(width=4)
    # masks held drawn down (``working_mask``, as calibrate holds a long recording's) give the same answer
    small = CameraRefineSettings(width=K.width // 2, iterations=3)
    drawn = [working_mask(m, K, small) for m in masks]
    assert drawn[0].shape == (working_camera(K, small).height, K.width // 2)
    np.testing.assert_array_equal(refine_camera(robot, start, qs, drawn, K, small).T_cam_base,
                                  refine_camera(robot, start, qs, masks, K, small).T_cam_base)  # fmt: skip


def test_calibrate_refines_the_keypoints_pose_against_the_silhouettes(rng):
    from robloc.infer.calibrate import calibrate
    from robloc.refine import CameraRefineSettings

    robot = load_robot("ur5")
    _, T = _scene(robot, rng)
    observations, masks, qs = [], [], []
    for _ in range(6):
        q = random_q(robot, rng)
        q[1] = rng.uniform(-np.pi + 0.3, -0.3)
        kp = transform_points(T, robot.keypoints(q))
        px = K.project(kp) + 6.0  # every keypoint read 6 px right and down: a bias that every image shares
        observations.append(Observation(px, kp[:, 2], np.ones(len(kp)), scale_px=3.0))
        masks.append(silhouette_renderer("ur5").render(q, T, K) > 0.5)
        qs.append(q)
    sources = [f"image{i}" for i in range(6)]
    keypoints = calibrate(robot, observations, qs, K, sources)
    both = calibrate(robot, observations, qs, K, sources, masks=masks, silhouettes=CameraRefineSettings(width=512))
    assert keypoints.silhouette_images == 0 and both.silhouette_images == 6
    off = [np.linalg.norm(c.T_cam_base[:3, 3] - T[:3, 3]) for c in (keypoints, both)]
    assert off[1] < 0.5 * off[0] and _angle_deg(both.T_cam_base, T) < _angle_deg(keypoints.T_cam_base, T)
    written = both.to_yaml_dict("camera", "base")["silhouettes"]
    assert written["images"] == 6 and written["iou_median"] > 0.9 and not written["doubtful"]
    # masks that are not this robot where the keypoints put it (a disc in a corner of every image): the robot
    # drawn at the answer covers them poorly, and the calibration says it is doubtful
    v, u = np.mgrid[: K.height, : K.width]
    discs = [(u - 0.15 * K.width) ** 2 + (v - 0.2 * K.height) ** 2 < (0.1 * K.height) ** 2] * 6
    wrong = calibrate(robot, observations, qs, K, sources, masks=discs, silhouettes=CameraRefineSettings(width=512))
    assert wrong.silhouette_iou is not None and wrong.silhouette_iou < 0.3 and wrong.doubtful
    assert wrong.to_yaml_dict("camera", "base")["silhouettes"]["doubtful"] and not keypoints.doubtful
    # the residual is the keypoints' at the pose written: near the truth they are the bias off, 6 px each way
    assert keypoints.residual_px < both.residual_px and abs(both.residual_px - 6.0 * np.sqrt(2)) < 1.5


def test_the_evidence_takes_the_mask_as_its_settings_say():
    crop = Intrinsics(fx=100.0, fy=100.0, cx=39.5, cy=39.5, width=80, height=80)
    logits = np.tile(np.linspace(-4, 4, 80, dtype=np.float32), (80, 1))  # rising left to right
    rgb = np.zeros((K.height, K.width, 3), np.uint8)
    sharp = Evidence.from_crop(crop, logits, rgb, K, RefineSettings(evidence_size=80, evidence_logit=1.5))
    assert set(np.unique(sharp.probability)) == {0.0, 1.0}
    on = sharp.probability
    assert on[:, logits[0] > 1.6].min() == 1 and on[:, logits[0] < 1.4].max() == 0
    soft = Evidence.from_crop(crop, logits, rgb, K, RefineSettings(evidence_size=40, evidence_logit=None))
    p = soft.probability
    assert p.shape == (40, 40) and 0 < p.min() < 0.05 and 0.95 < p.max() < 1
