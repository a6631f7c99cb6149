"""Render and compare: the fitted robot checked against the image, and the answer the image explains best.

The kinematic fit (``robloc.fit``) follows its keypoints wherever they land: on a rack behind the arm, on a
gripper, inside a crop that cut the arm. Nothing there asks whether the robot it answers with looks like the
picture. This module does: a hypothesis (joint angles, ``T_cam_base``, a robot type) is drawn as a silhouette
(``robloc.render.silhouette``) in the close look's crop camera and compared with what the image shows there,

- the close look's mask probabilities: one minus their soft IoU with the silhouette's pixel coverage;
- the image's own edges, both ways: the silhouette's outline to the nearest image edge, and the image edges on
  the close look's robot to the nearest point of the outline (each distance capped at ``edge_cap_px``), in units
  of that cap;
- the keypoints: their confidence-weighted Cauchy cost at the fit's robust scale (as ``robloc.fit`` counts it),

weighed into one cost (``RefineSettings``). Global, then local: the hypotheses are the fit's solutions from
every start it follows to the end (elbow and wrist flips), at each of ``depth_scales`` (the whole robot read
nearer or farther), each scored; the best (after an optional coordinate sweep of the joints and the distance) is
then refined, by the fit's own Levenberg-Marquardt with the robot's outline against the mask (analytic Jacobians
through the kinematics: ``robloc.fit``, ``outline_weight``), then by a contour step on the silhouette's own
outline (analytic derivatives too; the better one with a true mask), each kept
only where the image says it is better. Settings chosen on validation renders: docs/geometry.md, "Render and
compare". Keypoints the answer does not explain (farther from its keypoint than ``trust_scales`` robust
scales) are reported untrusted, and the answer's cost becomes one quality score in (0, 1].

For a fixed camera seen in many images with known joint angles (``robloc calibrate``), ``refine_camera`` solves
one pose against every image's silhouette at once with the same contour step.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.fit import FitResult, Observation, TooFewKeypoints, fit_candidates, free_joints
from robloc.metrics import mask_iou
from robloc.render.silhouette import silhouette_renderer
from robloc.robots import Robot
from robloc.warp import warp_image


@dataclass(frozen=True)
class RefineSettings:
    """What render-and-compare weighs and how far it searches (chosen on validation renders: docs/geometry.md,
    "Render and compare")."""

    depth_scales: tuple[float, ...] = (1.0,)  # hypotheses: the close look's depths times each
    hypotheses: int = 6  # the fit's solutions kept per depth scale (its starts followed to the end)
    mask_weight: float = 1.0  # the cost of (1 - soft IoU) with the close look's mask (``evidence_logit``)
    edge_weight: float = 1.0  # the cost of the two-way edge distance, in units of edge_cap_px
    keypoint_weight: float = 0.2  # the cost of the keypoints' mean robust cost
    # then the best hypothesis's free joints, one at a time, turned by each of these steps either way (radians,
    # coarse to fine), and its distance by each of depth_steps (shares), a turn kept where it compares better: the
    # arm's other configurations near the keypoints' (a link the keypoints put on the wrong side)
    sweep_steps: tuple[float, ...] = ()
    depth_steps: tuple[float, ...] = ()
    # ... and the whole robot turned about each of the camera's axes through its keypoints' centre by each of
    # these steps (radians) either way: the pose's own ambiguities (with the angles given, the only ones)
    turn_steps: tuple[float, ...] = ()
    # the local step from the best hypothesis: "contour" (the silhouette's outline against the mask's, ``_local``),
    # "outline" (the fit's own outline term against the mask: ``robloc.fit``, ``outline_weight``), "both" (the
    # outline step, then the contour step from where it ends) or "none"
    local_step: str = "both"
    local_iterations: int = 8  # the contour step's Levenberg-Marquardt iterations
    outline_weight: float = 6.0  # the outline step's weight
    outline_scale: float = 1.0  # ... and its robust scale, times the keypoints' (a wider basin above 1)
    local_starts: int = 1  # the local step runs from this many of the best hypotheses
    contour_scale_px: float = 2.0  # where its robust loss starts to discount a contour residual (evidence pixels)
    evidence_size: int = 160  # the comparison's pixels a side (the crop drawn down to it)
    # the close look's mask as the comparison takes it: its probabilities (None), or its pixels above this logit
    evidence_logit: float | None = 1.5
    edge_cap_px: float = 4.0  # at evidence_size
    # the contour step's target: the mask's outline, or (> 0) the image's edges within this many evidence pixels
    # of it in its place (``_target``)
    snap_px: float = 3.0
    trust_scales: float = 3.0  # a keypoint farther than this many robust scales from the answer's is untrusted

    def __post_init__(self) -> None:
        if not self.depth_scales or any(not (np.isfinite(s) and s > 0) for s in self.depth_scales):
            raise InputError(f"depth_scales must be positive numbers, got {self.depth_scales}")
        for name in ("mask_weight", "edge_weight", "keypoint_weight", "contour_scale_px", "outline_scale", "snap_px"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InputError(f"{name} must be a number >= 0, got {getattr(self, name)}")
        if self.evidence_size < 8 or self.edge_cap_px <= 0 or self.trust_scales <= 0 or self.contour_scale_px <= 0:
            raise InputError("evidence_size must be >= 8; edge_cap_px, trust_scales and contour_scale_px > 0")
        if self.local_step not in ("contour", "outline", "both", "none"):
            raise InputError(f"local_step must be contour, outline, both or none, got {self.local_step!r}")
        if self.local_iterations < 0 or self.hypotheses < 1 or self.local_starts < 1:
            raise InputError("local_iterations must be >= 0, hypotheses and local_starts >= 1")


@dataclass
class Evidence:
    """What an image shows of its robot, in one camera (a close look's crop, drawn down to the comparison's
    size): the close look's mask probabilities and the image's edges there."""

    camera: Intrinsics
    probability: np.ndarray  # (S, S) float32 in [0, 1]
    edges: np.ndarray  # (S, S) bool: the image's edges (Canny)
    edge_distance: np.ndarray = field(init=False)  # (S, S) float32: pixels to the nearest edge

    def __post_init__(self) -> None:
        e = np.ascontiguousarray(~self.edges, dtype=np.uint8)
        self.edge_distance = cv2.distanceTransform(e, cv2.DIST_L2, 3).astype(np.float32)

    @classmethod
    def from_crop(
        cls, crop: Intrinsics, logits: np.ndarray, rgb: np.ndarray, user: Intrinsics, settings: RefineSettings
    ) -> Evidence:
        """From a close look's crop camera ``crop``, its mask logits (S, S) and the user's image ``rgb``, as
        ``settings`` take them (``evidence_size`` a side; the mask's probabilities, or 1 above ``evidence_logit``
        and 0 below): one construction for ``predict`` and every measurement of it."""
        size, logit = settings.evidence_size, settings.evidence_logit
        camera = crop.scaled(size, size)
        logits = np.asarray(logits, dtype=np.float32)
        p = (logits > logit).astype(np.float32) if logit is not None else 1.0 / (1.0 + np.exp(-logits))
        p = cv2.resize(p, (size, size), interpolation=cv2.INTER_AREA)
        grey = cv2.cvtColor(warp_image(rgb, user, camera), cv2.COLOR_RGB2GRAY)
        # thresholds from the crop's own gradients (a dim photo and a bright render get the same share of edges)
        v = float(np.median(grey))
        edges = cv2.Canny(cv2.GaussianBlur(grey, (3, 3), 0), int(max(0, 0.66 * v)), int(min(255, 1.33 * v) + 1))
        return cls(camera, p, edges > 0)


@dataclass
class Comparison:
    """How one hypothesis compares with the image's evidence; ``cost`` weighs the parts (``RefineSettings``)."""

    soft_iou: float  # the silhouette's coverage against the close look's mask probabilities
    edge_px: float  # the two-way edge distance, mean of both ways, at the evidence's size (capped)
    keypoint_cost: float  # the keypoints' mean robust cost
    cost: float
    coverage: np.ndarray | None = field(default=None, repr=False)  # (S, S) the silhouette it was scored on


@dataclass
class Refined:
    """The refinement's answer: the fit's form, how it compares with the image, and what it trusted."""

    fit: FitResult
    comparison: Comparison
    trusted: np.ndarray  # (K,) bool: keypoints the answer explains
    quality: float  # in (0, 1]: exp(-cost); larger is better
    hypotheses: int  # how many were scored
    refined: bool  # the local step was kept


def compare(
    robot: Robot,
    fit: FitResult,
    evidence: Evidence,
    obs: Observation,
    scale_px: float,
    settings: RefineSettings,
) -> Comparison:
    """Score one hypothesis (``fit``'s angles and pose for ``robot``) against the image's ``evidence`` and the
    keypoints ``obs`` (robust scale ``scale_px`` in the user's pixels)."""
    renderer = silhouette_renderer(robot.name)
    cover = renderer.coverage(renderer.vertices_cam(fit.q, fit.T_cam_base), evidence.camera)
    p = evidence.probability
    inter = float((cover * p).sum())
    union = float((cover + p - cover * p).sum())
    soft_iou = inter / union if union > 0 else 0.0
    edge = _edge_distance(cover >= 0.5, p >= 0.5, evidence, settings.edge_cap_px) if settings.edge_weight else 0.0
    d = np.linalg.norm(fit.keypoints_px - np.asarray(obs.keypoints_px), axis=-1)
    c = np.where(np.isfinite(d), np.asarray(obs.confidence, dtype=np.float64), 0.0)
    kp = float((c * np.log1p((np.nan_to_num(d, nan=0.0) / scale_px) ** 2)).sum() / max(c.sum(), 1e-9))
    cost = settings.mask_weight * (1 - soft_iou) + settings.edge_weight * edge / settings.edge_cap_px
    return Comparison(soft_iou, edge, kp, cost + settings.keypoint_weight * kp, cover)


def _edge_distance(silhouette: np.ndarray, robot: np.ndarray, evidence: Evidence, cap: float) -> float:
    """Both ways: the silhouette's outline pixels to the image's nearest edge, and the image's edges on (or a cap
    from) the close look's robot to the silhouette's nearest outline pixel; each capped at ``cap``."""
    outline = _outline_mask(silhouette)
    if not outline.any():
        return cap
    to_image = float(np.minimum(evidence.edge_distance[outline], cap).mean())
    near = cv2.dilate(robot.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=max(1, round(cap))) > 0
    edges = evidence.edges & near
    if not edges.any():
        return to_image
    to_outline = cv2.distanceTransform(np.ascontiguousarray(~outline, dtype=np.uint8), cv2.DIST_L2, 3)
    return 0.5 * (to_image + float(np.minimum(to_outline[edges], cap).mean()))


def refine(
    robot: Robot,
    obs: Observation,
    user: Intrinsics,
    evidence: Evidence,
    q: np.ndarray | None = None,
    settings: RefineSettings | None = None,
    scale_px: float = 3.0,
) -> Refined:
    """The answer for ``robot`` that the image explains best: the fit's hypotheses at each depth scale, scored
    against ``evidence``, the best refined locally with the outline against ``obs.mask`` (where it has one). With
    joint angles ``q``, only ``T_cam_base`` is solved for. Raises ``TooFewKeypoints`` as the fit does."""
    settings = settings or RefineSettings()
    scale = float(obs.scale_px) if obs.scale_px is not None else scale_px
    keypoints_only = replace(obs, mask=None)
    scored: list[tuple[Comparison, FitResult, Observation]] = []
    for s in settings.depth_scales:
        scaled = replace(keypoints_only, depth=np.asarray(obs.depth, dtype=np.float64) * s)
        for fit in fit_candidates(robot, scaled, user, q=q, scale_px=scale_px, keep=settings.hypotheses):
            scored.append((compare(robot, fit, evidence, keypoints_only, scale, settings), fit, scaled))
    if not scored:
        raise TooFewKeypoints("no hypothesis could be fitted")
    best_cmp, best, best_obs = min(scored, key=lambda x: x[0].cost)
    hypotheses = len(scored)
    if settings.sweep_steps or settings.depth_steps or settings.turn_steps:
        best, best_cmp, n = _sweep(robot, best, best_cmp, evidence, keypoints_only, user, q is None, settings, scale)
        hypotheses += n
    refined = False
    # the local step from the best few hypotheses (the sweep's best in the first place), the best kept
    starts = [(best, best_cmp, best_obs)]
    starts += [(f, c, o) for c, f, o in sorted(scored, key=lambda x: x[0].cost)[1 : settings.local_starts]]
    for start, start_cmp, start_obs in starts:
        local, local_cmp = start, start_cmp
        if settings.local_step in ("outline", "both") and obs.mask is not None and np.any(obs.mask):
            try:
                wide = replace(start_obs, mask=obs.mask, scale_px=scale * settings.outline_scale)
                moved = fit_candidates(robot, wide, user, q=q, scale_px=scale_px,
                                       outline_weight=settings.outline_weight, start=start)[0]  # fmt: skip
                moved_cmp = compare(robot, moved, evidence, keypoints_only, scale, settings)
                if moved_cmp.cost < local_cmp.cost:
                    local, local_cmp = moved, moved_cmp
            except TooFewKeypoints:
                pass
        if settings.local_step in ("contour", "both") and settings.local_iterations > 0:
            local, local_cmp = _local(robot, local, local_cmp, keypoints_only, user, evidence, q is None, settings,
                                      scale)  # fmt: skip
        if local_cmp.cost < best_cmp.cost:
            best_cmp, best, refined = local_cmp, local, True
    d = np.linalg.norm(best.keypoints_px - np.asarray(obs.keypoints_px), axis=-1)
    c = np.where(np.isfinite(d), np.asarray(obs.confidence, dtype=np.float64), 0.0)
    rms = float(np.sqrt((c * np.nan_to_num(d) ** 2).sum() / c.sum())) if c.sum() > 0 else float("inf")
    best = replace(best, residual_px=rms)
    trusted = np.isfinite(d) & (np.nan_to_num(d, nan=np.inf) <= settings.trust_scales * scale)
    return Refined(best, best_cmp, trusted, float(np.exp(-best_cmp.cost)), hypotheses, refined)


def _sweep(
    robot: Robot,
    start: FitResult,
    start_cmp: Comparison,
    evidence: Evidence,
    obs: Observation,
    user: Intrinsics,
    angles_free: bool,
    settings: RefineSettings,
    scale: float,
) -> tuple[FitResult, Comparison, int]:
    """Coarse-to-fine coordinate search from ``start``: each free joint turned by each of ``sweep_steps`` either
    way, then the robot moved along its viewing ray by each of ``depth_steps`` and turned about each camera axis by
    each of ``turn_steps``, each change kept where it compares
    better (``compare``); the best, its comparison and how many hypotheses were scored."""
    free = free_joints(robot) if angles_free else []
    best, best_cmp, n = start, start_cmp, 0
    moves = [("q", j, d) for d in settings.sweep_steps for j in free] + [("z", 0, d) for d in settings.depth_steps]
    moves += [("r", axis, d) for d in settings.turn_steps for axis in range(3)]
    for kind, j, d in moves:
        for sign in (1.0, -1.0):
            if kind == "q":
                q = np.asarray(best.q, dtype=np.float64).copy()
                q[j] += sign * d
                T = best.T_cam_base
            elif kind == "r":  # turned about camera axis j through the keypoints' centre
                q, T = best.q, best.T_cam_base.copy()
                turn = Rotation.from_rotvec(sign * d * np.eye(3)[j]).as_matrix()
                centre = best.keypoints_cam.mean(0)
                T[:3, :3] = turn @ T[:3, :3]
                T[:3, 3] = turn @ (T[:3, 3] - centre) + centre
            else:
                q, T = best.q, best.T_cam_base.copy()
                T[:3, 3] *= 1.0 + sign * d  # along the ray through the base: nearer or farther
            kp = robot.keypoints(q) @ T[:3, :3].T + T[:3, 3]
            candidate = replace(best, q=q, T_cam_base=T, keypoints_cam=kp, keypoints_px=user.project(kp))
            cmp = compare(robot, candidate, evidence, obs, scale, settings)
            n += 1
            if cmp.cost < best_cmp.cost:
                best, best_cmp = candidate, cmp
                break
    return best, best_cmp, n


def _outline_mask(mask: np.ndarray) -> np.ndarray:
    """``mask``'s outline (H, W) bool: its pixels with a neighbour outside it."""
    m = mask.astype(np.uint8)
    return (m > 0) & (cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE) == 0)


def _contour(mask: np.ndarray) -> np.ndarray:
    """The pixels (N, 2) (u, v) of ``mask``'s outline inside the image (``_outline_mask``), the image's own border
    left out (where a crop cut the robot it has no outline)."""
    edge = _outline_mask(mask)
    edge[[0, -1], :] = False
    edge[:, [0, -1]] = False
    v, u = np.nonzero(edge)
    return np.stack([u, v], -1).astype(np.float64)


def _local(
    robot: Robot,
    start: FitResult,
    start_cmp: Comparison,
    obs: Observation,
    user: Intrinsics,
    evidence: Evidence,
    angles_free: bool,
    settings: RefineSettings,
    scale: float,
) -> tuple[FitResult, Comparison]:
    """The local step: Levenberg-Marquardt on the silhouette's contour against the close look's mask and the
    keypoints, from ``start``. Each iteration draws the silhouette, takes the mesh vertices on its outline, and
    asks (both ways, robust) that they lie on the mask's outline and that each outline pixel of the mask has one
    of them beside it (its nearest, found anew each time as in ICP), with the keypoints at ``keypoint_weight``.
    Analytic derivatives through the kinematics (``_ContourStep.jacobian``); a step is kept only where the
    comparison (``compare``) says the image explains it better."""
    cam = evidence.camera
    target = _target(evidence.probability >= 0.5, cam, evidence.edges, settings.snap_px)
    if target is None:
        return start, start_cmp
    free = free_joints(robot) if angles_free else []
    px_obs = np.nan_to_num(np.asarray(obs.keypoints_px, dtype=np.float64))
    conf = np.where(np.isfinite(obs.keypoints_px).all(1), np.asarray(obs.confidence, dtype=np.float64), 0.0)
    w_kp = np.sqrt(conf * settings.keypoint_weight / max(conf.sum(), 1e-9)) * cam.fx / user.fx  # evidence px
    current, current_cmp, lam, refused = start, start_cmp, 1e-2, 0
    for _ in range(settings.local_iterations):
        if refused >= 2:  # two steps in a row the image did not take: the damping says it has converged
            break
        step_problem = _contour_problem(robot, cam, user, current.q, current.T_cam_base, free, target,
                                        px_obs, w_kp, current_cmp.coverage)  # fmt: skip
        if step_problem is None:
            break
        r, J = step_problem.residuals(np.zeros(6 + len(free))), step_problem.jacobian()
        w = 1.0 / (1.0 + (r / settings.contour_scale_px) ** 2)  # Cauchy
        A = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        step = -np.linalg.solve(A + lam * np.diag(np.maximum(np.diag(A), 1e-9)), g)
        candidate = _moved(robot, current, step, free, user)
        cmp = compare(robot, candidate, evidence, obs, scale, settings)
        if cmp.cost < current_cmp.cost:
            current, current_cmp, lam, refused = candidate, cmp, max(lam * 0.3, 1e-6), 0
        else:
            lam, refused = lam * 10.0, refused + 1
    return current, current_cmp


def _target(
    mask: np.ndarray, cam: Intrinsics, edges: np.ndarray | None = None, snap_px: float = 0.0
) -> tuple[np.ndarray, np.ndarray] | None:
    """A mask's outline pixels (B, 2) in ``cam`` (its size) and each pixel's distance to that outline, or None
    where it has fewer than 8 outline pixels: what a contour step pulls a silhouette's outline toward. With the
    image's ``edges`` (S, S) bool and ``snap_px`` > 0, the outline is snapped to the image: the edges within
    ``snap_px`` of the mask's outline take its place, and its pixels with no edge that near are kept (a mask's
    outline is a few pixels off where an edge in the image is not)."""
    target = _contour(mask)
    if len(target) < 8:
        return None
    if edges is not None and snap_px > 0:
        outline = _mask_of(target, cam)
        to_outline = cv2.distanceTransform(np.ascontiguousarray(1 - outline), cv2.DIST_L2, 3)
        near = np.ascontiguousarray(edges) & (to_outline <= snap_px)
        to_edge = cv2.distanceTransform(np.ascontiguousarray(~near, dtype=np.uint8), cv2.DIST_L2, 3)
        lone = (outline > 0) & (to_edge > snap_px)
        v, u = np.nonzero(near | lone)
        if len(u) >= 8:
            target = np.stack([u, v], -1).astype(np.float64)
    to_target = cv2.distanceTransform(
        np.ascontiguousarray(1 - _mask_of(target, cam), dtype=np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE
    ).astype(np.float64)
    return target, to_target


def _contour_problem(
    robot: Robot, cam: Intrinsics, user: Intrinsics, q: np.ndarray, T: np.ndarray, free: list[int],
    target: tuple[np.ndarray, np.ndarray], px_obs: np.ndarray, w_kp: np.ndarray, cover: np.ndarray | None = None,
) -> _ContourStep | None:  # fmt: skip
    """One contour step's problem at (q, T) in camera ``cam``: the robot's silhouette drawn there (or ``cover``,
    the coverage already drawn for it), the mesh vertices on its outline (within a pixel of it, at most 400),
    paired with ``target`` (``_target``) both ways, and the keypoints ``px_obs`` (user pixels) at weights ``w_kp``;
    None where the silhouette shows too little outline."""
    renderer = silhouette_renderer(robot.name)
    verts = renderer.vertices_cam(q, T)
    cover = cover if cover is not None else renderer.coverage(verts, cam)
    outline = _contour(cover >= 0.5)
    if len(outline) < 8:
        return None
    near_outline = cv2.distanceTransform(np.ascontiguousarray(1 - _mask_of(outline, cam), dtype=np.uint8),
                                         cv2.DIST_L2, 3)  # fmt: skip
    uv = cam.project(verts)
    on = np.flatnonzero(cam.in_image(uv) & (verts[:, 2] > 0))
    on = on[near_outline[np.round(uv[on, 1]).astype(int), np.round(uv[on, 0]).astype(int)] <= 1.0]
    if len(on) < 8:
        return None
    on = on[np.linspace(0, len(on) - 1, min(400, len(on))).astype(int)]
    pixels, distance = target
    return _ContourStep(robot, cam, user, T[:3, :3], T[:3, 3], np.asarray(q, dtype=np.float64), free,
                        renderer.frames[on], renderer.local[on], distance, _nearest(uv[on], pixels), pixels, px_obs,
                        w_kp)  # fmt: skip


DAMPING_TRIES = 6  # a camera step's damping is raised tenfold at most this many times before it has converged


@dataclass(frozen=True)
class CameraRefineSettings:
    """The stacked silhouette fit of one camera's pose over many images (``refine_camera``; chosen on rendered
    fixed-camera recordings: docs/ros.md, "Calibrating a camera")."""

    width: int = 640  # the working camera: the user's drawn down to at most this many pixels wide
    scale_px: float = 1.0  # where the robust loss starts to discount a contour residual (working pixels)
    iterations: int = 15  # Levenberg-Marquardt iterations, each drawing every image's silhouette anew
    max_images: int = 60  # at most this many images (spread evenly over the recording) take part

    def __post_init__(self) -> None:
        if self.width < 16 or self.iterations < 1 or self.max_images < 1:
            raise InputError("width must be >= 16, iterations and max_images >= 1")
        if not (np.isfinite(self.scale_px) and self.scale_px > 0):
            raise InputError(f"scale_px must be a number > 0, got {self.scale_px}")


@dataclass
class CameraRefined:
    """``refine_camera``'s answer."""

    T_cam_base: np.ndarray  # (4, 4)
    covariance: np.ndarray  # (6, 6): rotation vector (left, camera frame) then translation; images as the draws
    images: int  # the images whose silhouettes took part
    residual_px: float  # the contour residuals' RMS at the answer (working pixels)
    steps: int  # the steps kept
    # each image's agreement at the answer: the IoU of the robot's silhouette drawn there with the image's mask
    # (working pixels), in the order of the images that took part
    ious: np.ndarray = field(default_factory=lambda: np.zeros(0))


def working_camera(intrinsics: Intrinsics, settings: CameraRefineSettings | None = None) -> Intrinsics:
    """The camera ``refine_camera`` works in: the user's drawn down to at most ``settings.width`` pixels wide."""
    s = settings or CameraRefineSettings()
    share = min(1.0, s.width / intrinsics.width)
    return intrinsics.scaled(max(8, round(intrinsics.width * share)), max(8, round(intrinsics.height * share)))


def working_mask(mask: np.ndarray, intrinsics: Intrinsics, settings: CameraRefineSettings | None = None) -> np.ndarray:
    """A mask of the user's image (or one already drawn down) in ``working_camera``'s pixels, bool: its pixels'
    share (area-averaged) at least a half. What ``refine_camera`` keeps of each image's mask; given it, it keeps it
    as it is, so a caller holding many images' masks can hold them drawn down."""
    cam = working_camera(intrinsics, settings)
    small = cv2.resize(np.asarray(mask, dtype=np.float32), (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return small >= 0.5


def refine_camera(
    robot: Robot, T_cam_base: np.ndarray, qs: list[np.ndarray], masks: list[np.ndarray | None],
    intrinsics: Intrinsics, settings: CameraRefineSettings | None = None, min_images: int = 3,
) -> CameraRefined | None:  # fmt: skip
    """One camera's pose ``T_cam_base`` refined against many images at once: in every image (joint angles ``qs``,
    the robot's mask ``masks`` in the user's pixels or drawn down by ``working_mask``, None where there is none)
    the robot's silhouette at that pose is drawn, and one Levenberg-Marquardt step moves the pose so that every
    silhouette's outline lies on its mask's outline (both ways, Cauchy at ``scale_px``: ``_ContourStep``, the
    contour step of a single image with the joint angles given), stacked over the images; each step kept where the
    stacked cost is lower. The pose's covariance is the robust sandwich over images (each image's score as one
    draw), unscaled. None where fewer than ``min_images`` images show an outline."""
    s = settings or CameraRefineSettings()
    chosen = [i for i, m in enumerate(masks) if m is not None and np.any(m)]
    chosen = [chosen[k] for k in np.unique(np.linspace(0, len(chosen) - 1, min(s.max_images, len(chosen))).round()
                                           .astype(int))] if chosen else []  # fmt: skip
    cam = working_camera(intrinsics, s)
    targets, kept_masks = [], []
    for i in chosen:
        mask = working_mask(masks[i], intrinsics, s)
        target = _target(mask, cam)
        if target is not None:
            targets.append((np.asarray(qs[i], dtype=np.float64), target))
            kept_masks.append(mask)
    if len(targets) < min_images:
        return None

    no_kp = np.zeros((robot.n_keypoints, 2)), np.zeros(robot.n_keypoints)

    renderer = silhouette_renderer(robot.name)
    covers: list[np.ndarray] = []  # each image's silhouette at the pose problems() last drew

    def problems(T: np.ndarray) -> list[_ContourStep]:
        covers[:] = [renderer.coverage(renderer.vertices_cam(q, T), cam) for q, _ in targets]
        built = (_contour_problem(robot, cam, cam, q, T, [], target, *no_kp, cover)
                 for (q, target), cover in zip(targets, covers, strict=True))  # fmt: skip
        return [p for p in built if p is not None]

    def cost(probs: list[_ContourStep], x: np.ndarray) -> float:
        return sum(float((s.scale_px**2 * np.log1p((p.residuals(x) / s.scale_px) ** 2)).sum()) for p in probs)

    def normal(probs: list[_ContourStep]) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        A, scores, residuals = np.zeros((6, 6)), [], []
        for p in probs:
            r, J = p.residuals(np.zeros(6)), p.jacobian()
            w = 1.0 / (1.0 + (r / s.scale_px) ** 2)  # Cauchy
            A += (J * w[:, None]).T @ J
            scores.append((J * w[:, None]).T @ r)
            residuals.append(r)
        return A, scores, residuals

    T, lam, steps, probs = np.array(T_cam_base, dtype=np.float64), 1e-2, 0, None
    for _ in range(s.iterations):
        probs = problems(T)
        if len(probs) < min_images:
            return None
        A, scores, _ = normal(probs)
        g, before = np.sum(scores, axis=0), cost(probs, np.zeros(6))
        for _ in range(DAMPING_TRIES):  # the damping raised until the step lowers the stacked cost
            x = -np.linalg.solve(A + lam * np.diag(np.maximum(np.diag(A), 1e-9)), g)
            if cost(probs, x) < before:
                lam = max(lam * 0.3, 1e-6)
                break
            lam *= 10.0
        else:
            break  # no step lowers it: converged
        T = T.copy()
        T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ T[:3, :3]
        T[:3, 3] = T[:3, 3] + x[3:]
        steps, probs = steps + 1, None  # drawn at the pose before the step
    if probs is None:  # the answer's own silhouettes (not drawn yet where the last iteration took a step)
        probs = problems(T)
        if len(probs) < min_images:
            return None
    A, scores, residuals = normal(probs)
    n = len(scores)
    B = sum(np.outer(g, g) for g in scores) * n / max(1, n - 1)
    A_inv = np.linalg.pinv(A)
    rms = float(np.sqrt(np.mean(np.concatenate(residuals) ** 2)))
    # the answer's silhouettes, drawn for its last problems, against each image's mask
    ious = np.array([mask_iou((c >= 0.5)[None], m[None]) for c, m in zip(covers, kept_masks, strict=True)])
    return CameraRefined(T, A_inv @ B @ A_inv, n, rms, steps, ious)


@dataclass
class _ContourStep:
    """One contour iteration's residuals as a function of the step x (rotation vector, translation, free angles),
    all in evidence pixels: the outline vertices' distance to the mask's outline, each mask outline pixel's offset
    from its nearest outline vertex, and the keypoints; with their Jacobian at x = 0."""

    robot: Robot
    cam: Intrinsics
    user: Intrinsics
    R0: np.ndarray  # (3, 3) the current T_cam_base
    t0: np.ndarray  # (3,)
    q0: np.ndarray  # (n_joints,)
    free: list[int]
    frames: np.ndarray  # (P,) the outline vertices' chain frames
    local: np.ndarray  # (P, 3) ... and their coordinates there
    distance: np.ndarray  # (S, S) pixels to the mask's outline
    nearest: np.ndarray  # (B,) for each mask outline pixel, its nearest outline vertex
    target: np.ndarray  # (B, 2) the mask's outline pixels
    px_obs: np.ndarray  # (K, 2) the keypoints, user pixels
    w_kp: np.ndarray  # (K,) their weights, evidence pixels per user pixel

    def _weights(self) -> tuple[float, float, float]:
        n_a, n_b = len(self.frames), len(self.target)
        return np.sqrt(0.5 * n_b / n_a), np.sqrt(0.5), np.sqrt(n_a + n_b)

    def _points(self, x: np.ndarray):
        q = self.q0.copy()
        q[self.free] += x[6:]
        Rf, pf = self.robot.frame_poses(q)
        base = np.einsum("vij,vj->vi", Rf[self.frames], self.local) + pf[self.frames]
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ self.R0
        t = self.t0 + x[3:6]
        return Rf, pf, base, R, t

    def residuals(self, x: np.ndarray) -> np.ndarray:
        _, pf, base, R, t = self._points(np.asarray(x, dtype=np.float64))
        w_a, w_b, w_k = self._weights()
        uv = self.cam.project(base @ R.T + t)
        r_a = _bilinear(self.distance, uv)[0]
        r_b = (uv[self.nearest] - self.target).reshape(-1)
        kp = self.user.project(pf[self.robot.keypoint_frames] @ R.T + t)
        r_k = ((kp - self.px_obs) * self.w_kp[:, None]).reshape(-1)
        return np.concatenate([r_a * w_a, r_b * w_b, r_k * w_k])

    def jacobian(self) -> np.ndarray:
        """d residuals / d x at x = 0 (M, 6 + free): d cam / d rotation increment = -[R p]x, / d translation =
        I, / d q_j = R (a_j x (p - o_j)) below joint j; then through the projection and the distance's gradient."""
        Rf, pf, base, R, t = self._points(np.zeros(6 + len(self.free)))
        w_a, w_b, w_k = self._weights()

        def dcam(points: np.ndarray, frames: np.ndarray) -> np.ndarray:  # (N, 3, n)
            rp = points @ R.T
            skew = np.zeros((len(rp), 3, 3))
            skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = rp[:, 2], -rp[:, 1], rp[:, 0]
            skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = -rp[:, 2], rp[:, 1], -rp[:, 0]
            blocks = [skew, np.broadcast_to(np.eye(3), (len(rp), 3, 3))]
            for j in self.free:
                f = self.robot.joint_frames[j]
                a = Rf[f] @ self.robot.chain.frames[f].axis
                moved = np.isin(frames, sorted(self.robot.frames_moved_by(j)))
                blocks.append(((np.cross(a, points - pf[f]) * moved[:, None]) @ R.T)[..., None])
            return np.concatenate(blocks, -1)

        def project_jacobian(K: Intrinsics, c: np.ndarray) -> np.ndarray:  # (N, 2, 3)
            z = np.maximum(c[:, 2], 1e-3)
            zero = np.zeros_like(z)
            du = np.stack([K.fx / z, zero, -K.fx * c[:, 0] / z**2], -1)
            dv = np.stack([zero, K.fy / z, -K.fy * c[:, 1] / z**2], -1)
            return np.stack([du, dv], 1)

        cam_pts = base @ R.T + t
        D = np.einsum("nac,ncm->nam", project_jacobian(self.cam, cam_pts), dcam(base, self.frames))  # (P, 2, n)
        _, grad_u, grad_v = _bilinear(self.distance, self.cam.project(cam_pts), with_gradient=True)
        J_a = (grad_u[:, None] * D[:, 0] + grad_v[:, None] * D[:, 1]) * w_a
        J_b = D[self.nearest].reshape(-1, D.shape[-1]) * w_b
        kf = np.array(self.robot.keypoint_frames)
        kp = pf[kf]
        Dk = np.einsum("nac,ncm->nam", project_jacobian(self.user, kp @ R.T + t), dcam(kp, kf))
        J_k = (Dk * self.w_kp[:, None, None]).reshape(-1, Dk.shape[-1]) * w_k
        return np.concatenate([J_a, J_b, J_k])


def _bilinear(image: np.ndarray, uv: np.ndarray, with_gradient: bool = False):
    """``image`` (H, W) sampled at pixels ``uv`` (N, 2) bilinearly, clamped to it: the values (N,), and with
    ``with_gradient`` the bilinear patch's own derivatives d/du, d/dv (N,) (the derivative of the values)."""
    h, w = image.shape
    u = np.clip(np.nan_to_num(uv[:, 0]), 0, w - 1.001)
    v = np.clip(np.nan_to_num(uv[:, 1]), 0, h - 1.001)
    u0, v0 = u.astype(int), v.astype(int)
    fu, fv = u - u0, v - v0
    a, b = image[v0, u0], image[v0, u0 + 1]
    c, d = image[v0 + 1, u0], image[v0 + 1, u0 + 1]
    value = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
    if not with_gradient:
        return value, None, None
    return value, (b - a) * (1 - fv) + (d - c) * fv, (c - a) * (1 - fu) + (d - b) * fu


def _mask_of(pixels: np.ndarray, cam: Intrinsics) -> np.ndarray:
    m = np.zeros((cam.height, cam.width), np.uint8)
    m[pixels[:, 1].astype(int), pixels[:, 0].astype(int)] = 1
    return m


def _nearest(points: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """For each of ``pixels`` (B, 2), the index of the nearest of ``points`` (P, 2)."""
    from scipy.spatial import cKDTree

    return cKDTree(points).query(pixels)[1]


def _moved(robot: Robot, fit: FitResult, step: np.ndarray, free: list[int], user: Intrinsics) -> FitResult:
    """``fit`` moved by a local step (rotation vector, translation, free angles), its keypoints recomputed."""
    T = fit.T_cam_base.copy()
    T[:3, :3] = Rotation.from_rotvec(step[:3]).as_matrix() @ T[:3, :3]
    T[:3, 3] = T[:3, 3] + step[3:6]
    q = np.asarray(fit.q, dtype=np.float64).copy()
    if free:
        q[free] += step[6:]
    kp = robot.keypoints(q) @ T[:3, :3].T + T[:3, 3]
    return replace(fit, q=q, T_cam_base=T, keypoints_cam=kp, keypoints_px=user.project(kp))
