"""The kinematic fit: the joint angles and camera-to-base pose that best explain a network's keypoints.

A network's keypoints are 8 independent guesses; a robot is one rigid chain. Fitting the robot's own forward
kinematics to them (2D reprojection in the user's pixels, plus depth, weighted by confidence, with a robust
loss) gives answers that are consistent by construction: joint angles, the base's full pose in the camera frame
and keypoints the robot can actually reach, plus a reprojection residual that says how much to trust them.

What keypoints can and cannot tell: some joints do not show in them, the robot's gauge joints
(``Robot.gauge_joints``, from its description). On a UR every keypoint from the base to the shoulder lies on the
base's vertical axis or turns with the shoulder pan, and the flange lies on the last joint's axis. So from
keypoints alone the base's yaw and the pan angle q1 are one number (only their sum shows), and q6 does not show
at all. Without given joint angles the fit fixes that gauge: the gauge joints are 0, and the base gauge joint's
turn (``Robot.base_gauge_joint``, the UR's pan) is in ``T_cam_base``. With the joint angles read from the
controller (``q=``), every angle is known and ``T_cam_base`` is complete: that is marker-free hand-eye
calibration from one image, and ``fit_camera`` combines several images of a fixed camera.

The solver is Levenberg-Marquardt with iteratively re-weighted residuals (Cauchy), run on the robot's starts at
once (``Robot.fit_starts``; a UR's 16: shoulder forwards/backwards, elbow up/down, wrist flips), then on the best
few. Its Jacobians are analytic: the
projection's derivative times each keypoint's motion under a rotation increment, a translation and each free
joint (the joint's axis crossed with the keypoint's offset from it), all from one batched forward-kinematics
call per step: a few milliseconds per image on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.robots import Robot, load_robot
from robloc.robots.meshes import surface_points

PRUNE_AFTER, KEEP_STARTS = 4, 3  # LM iterations on every start, then only on the best few
FIT_ITERATIONS = 30  # LM iterations at most, where a caller does not say
# Stop once the best cost improves by less than this share for STALL_STEPS iterations running: sub-pixel steps
# by then, far below the keypoints' own error.
STALL_TOLERANCE, STALL_STEPS = 1e-4, 2


@dataclass
class FitResult:
    """The fitted robot: angles (radians), base pose in the camera frame, its keypoints, and how well it fits."""

    q: np.ndarray  # (n_joints,)
    T_cam_base: np.ndarray  # (4, 4)
    keypoints_cam: np.ndarray  # (K, 3)
    keypoints_px: np.ndarray  # (K, 2)
    residual_px: float  # confidence-weighted RMS reprojection error of the keypoints, in the user's pixels
    q_given: bool  # the joint angles were given (all of T_cam_base is then observable)
    iterations: int
    # ``fit_camera`` (the angles given): the pose's covariance (6, 6), rotation vector (radians, a left
    # perturbation in the camera frame: R = exp([w]) R_fit) then translation (metres): ``_Problem.covariance``
    covariance: np.ndarray | None = None


# A depth error counts this much against a sideways error of the same size (both in pixels): the pixels carry the
# pose, the depths mostly say which way each link points. Chosen on validation sets with the shipped close look
# (300 frames each of freecam seed 13 and lab seed 11 at 512x424; fitted joints mean / median, type given):
# 0.05 gave 32.7 / 22.3 and 37.3 / 24.6 cm against 0.5's 34.5 / 24.3 and 39.7 / 27.8, and the camera with the
# angles given 26.1 / 10.2 and 32.4 / 14.8 against 30.4 / 17.5 and 35.6 / 19.6; 0.02 was worse. docs/geometry.md.
DEPTH_WEIGHT = 0.05
# The depth weight of a calibration from many images (``robloc.infer.calibrate``; ``DEPTH_WEIGHT`` for one image):
# with the joint angles known, the keypoints are known points of the robot, so their pixels over many images pin
# the camera's distance, and the close look's depths only pull it by their bias (the distance it reads, off by some
# per cent, is the same in every image of one camera). Chosen on rendered recordings (the recording preset, seed
# 43, nine of 30 images at 1280x720): 0.05 gave a median of 1.74 deg / 8.8 cm (worst 9.5 deg / 50.5 cm), 0.02
# 1.28 / 2.9, 0.01 1.12 / 2.2, 0 1.08 deg / 2.8 cm (worst 2.0 deg / 3.5 cm): docs/ros.md
CALIBRATION_DEPTH_WEIGHT = 0.0
# The pose covariance's images-as-draws estimate is shrunk toward the independent-residuals one as if by this many
# images of it (``_Problem.covariance``): 6, the pose's dimensions, so that a few images still give a full rank
COVARIANCE_PRIOR_IMAGES = 6
# ... after the first PRUNE_AFTER iterations: until then, while the starts compete, the depths weigh at least this
# much, for the start the fit follows is the one whose links point the right way in depth (with the final weight
# from the first step, exact keypoints could end in a mirrored arm)
BASIN_DEPTH_WEIGHT = 0.5
NETWORK_CONFIDENCE_FLOOR = 0.2  # the least weight the fit gives a keypoint a network placed (from_network)
# The robot's outline: where an observation carries the robot's mask, the fitted robot's surface points should
# project onto it and the mask's outline should lie on them. The whole term weighs ``outline_weight`` times the
# keypoints together; its residuals are discounted as outliers from the keypoints' scale (a mask that spilled onto a
# window, a link it missed). It joins once the starts are pruned (PRUNE_AFTER): the keypoints choose the basin,
# the outline sharpens the pose in it. Off by default (0: keypoints alone): with the shipped close look's masks
# it sharpens the camera pose from given joint angles on renders (freecam seed 13, median 10.7 -> 7.7 deg at
# weight 3) but blurs it on real photos, whose masks are worse (real-dev 6.0 -> 11.3 deg; with the true masks
# there 2.6 deg): docs/geometry.md, "The robot's outline in the fit".
OUTLINE_WEIGHT = 0.0
OUTLINE_SURFACE_POINTS = 100  # per link: about 600 points on a UR
OUTLINE_PIXELS = 200  # points taken along the mask's outline


def free_joints(robot: Robot) -> list[int]:
    """The joints a fit without given angles solves for: all but the robot's gauge joints."""
    return [j for j in range(robot.n_joints) if j not in robot.gauge_joints]


class TooFewKeypoints(InputError):
    """The network put fewer than 3 keypoints where a fit can use them (in front of the camera, some confidence)."""


@dataclass
class Observation:
    """What a network says about one image: pixels (K, 2), depths (K,) in metres, confidences (K,) in [0, 1]."""

    keypoints_px: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray
    mask: np.ndarray | None = None  # (H, W) bool in the user's image: the robot's pixels (None: not known)
    # where the robust loss starts to discount this image's keypoints, in its pixels (None: the fit's
    # ``scale_px``): a network's pixel error grows with the size it saw the robot at, not with the image's
    scale_px: float | None = None

    @classmethod
    def from_points(
        cls,
        keypoints_cam: np.ndarray,
        intrinsics: Intrinsics,
        confidence: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        scale_px: float | None = None,
    ) -> Observation:
        """From 3D keypoints in the camera frame (a network that regresses them, such as ``mocnn``)."""
        kp = np.asarray(keypoints_cam, dtype=np.float64)
        c = np.ones(len(kp)) if confidence is None else np.asarray(confidence, dtype=np.float64)
        return cls(intrinsics.project(kp), kp[:, 2].copy(), c, mask, scale_px)

    @classmethod
    def from_network(
        cls,
        keypoints_cam: np.ndarray,
        intrinsics: Intrinsics,
        confidence: np.ndarray,
        mask: np.ndarray | None = None,
        scale_px: float | None = None,
    ) -> Observation:
        """From a network's 3D keypoints and its keypoint confidences, floored at ``NETWORK_CONFIDENCE_FLOOR``.

        kpnet's confidence is its heatmap's sharpness, and training asks only for the heatmap's centre to be
        right, not for it to be sharp: its base and shoulder heatmaps come out broad (confidence ~0) while their
        centres are its most accurate keypoints. Taken as weights as they are, the fit ignored exactly those
        (paper random split: fitted base 28 cm against 2.8 cm raw; floored: 4.2 cm)."""
        c = np.maximum(np.asarray(confidence, dtype=np.float64), NETWORK_CONFIDENCE_FLOOR)
        return cls.from_points(keypoints_cam, intrinsics, c, mask, scale_px)

    def check(self, n_keypoints: int, intrinsics: Intrinsics | None = None) -> None:
        px, z, c = np.asarray(self.keypoints_px), np.asarray(self.depth), np.asarray(self.confidence)
        if px.shape != (n_keypoints, 2) or z.shape != (n_keypoints,) or c.shape != (n_keypoints,):
            raise InputError(
                f"an observation needs ({n_keypoints}, 2) pixels and ({n_keypoints},) depths and confidences, "
                f"got {px.shape}, {z.shape}, {c.shape}"
            )
        if self.scale_px is not None and not (np.isfinite(self.scale_px) and self.scale_px > 0):
            raise InputError(f"an observation's scale_px must be a positive number of pixels, got {self.scale_px}")
        if (
            self.mask is not None
            and intrinsics is not None
            and np.shape(self.mask) != (intrinsics.height, intrinsics.width)
        ):
            raise InputError(
                f"an observation's mask must be the image's size ({intrinsics.height}, {intrinsics.width}), "
                f"got {np.shape(self.mask)}"
            )


# -- the public calls ------------------------------------------------------------------------------------------
def fit_robot(
    robot: Robot,
    obs: Observation,
    intrinsics: Intrinsics,
    q: np.ndarray | None = None,
    depth_weight: float = DEPTH_WEIGHT,
    scale_px: float = 3.0,
    iterations: int = FIT_ITERATIONS,
    outline_weight: float = OUTLINE_WEIGHT,
) -> FitResult:
    """Fit ``robot`` to one image's keypoints: joint angles and ``T_cam_base``, or only ``T_cam_base`` when the
    joint angles ``q`` are given. ``depth_weight`` weighs a depth error against a sideways error of the same size
    (depth from one image is less sure than position in it); ``scale_px`` is where the robust loss starts to
    discount a keypoint as an outlier, in pixels, for an observation without its own (``Observation.scale_px``);
    ``outline_weight`` weighs the robot's outline against the observation's
    mask, where it has one (``OUTLINE_WEIGHT``), against the keypoints."""
    return fit_candidates(robot, obs, intrinsics, q, depth_weight, scale_px, iterations, outline_weight)[0]


def fit_candidates(
    robot: Robot,
    obs: Observation,
    intrinsics: Intrinsics,
    q: np.ndarray | None = None,
    depth_weight: float = DEPTH_WEIGHT,
    scale_px: float = 3.0,
    iterations: int = FIT_ITERATIONS,
    outline_weight: float = OUTLINE_WEIGHT,
    start: FitResult | None = None,
    keep: int = KEEP_STARTS,
) -> list[FitResult]:
    """``fit_robot``'s answers from the ``keep`` starts it follows to the end (the arm's discrete ambiguities:
    elbow, wrist), best first: the hypotheses render-and-compare weighs (``robloc.refine``). With ``start`` (a
    fit's answer), one solution, from that answer's angles and pose."""
    obs.check(robot.n_keypoints, intrinsics)
    q_given = None if q is None else robot.check_q(q)[None]
    problem = _Problem(robot, [obs], intrinsics, q_given, depth_weight, scale_px, outline_weight)
    if start is not None:
        q0 = q_given if q_given is not None else np.asarray(start.q, dtype=np.float64)[None]
        pose = (start.T_cam_base[None, :3, :3], start.T_cam_base[None, :3, 3])
        return problem.solve_all(q0, iterations, pose)
    starts = q_given if q_given is not None else _gauge_zero(robot, robot.fit_starts)
    return problem.solve_all(starts, iterations, keep=keep)


def fit_camera(
    robot: Robot,
    observations: list[Observation],
    intrinsics: Intrinsics,
    qs: list[np.ndarray],
    depth_weight: float = DEPTH_WEIGHT,
    scale_px: float = 3.0,
    iterations: int = FIT_ITERATIONS,
    outline_weight: float = OUTLINE_WEIGHT,
    with_covariance: bool = False,
    starts: list[np.ndarray] | None = None,
) -> FitResult:
    """One ``T_cam_base`` for a fixed camera from several images with known joint angles (marker-free hand-eye
    calibration); the result's keypoints and residual are those of the first image, and ``with_covariance`` its
    pose's covariance (``FitResult.covariance``). The fit starts from the first image's keypoints fitted rigidly,
    or from each of ``starts`` (4x4 poses: the images' own, say), keeping the one that explains every image best."""
    if not observations or len(observations) != len(qs):
        raise InputError(f"fit_camera needs one joint-angle vector per image: {len(observations)} images, {len(qs)}")
    for o in observations:
        o.check(robot.n_keypoints, intrinsics)
    q_all = np.stack([robot.check_q(q) for q in qs])
    problem = _Problem(robot, observations, intrinsics, q_all, depth_weight, scale_px, outline_weight)
    if starts:
        T = np.stack([np.asarray(s, dtype=np.float64) for s in starts])
        result = problem.solve(np.repeat(q_all[:1], len(T), axis=0), iterations, (T[:, :3, :3], T[:, :3, 3]))
    else:
        result = problem.solve(q_all[:1], iterations)
    if with_covariance:
        result.covariance = problem.covariance(result.T_cam_base[:3, :3], result.T_cam_base[:3, 3])
    return result


def pose_information(
    robot: Robot, qs: np.ndarray, T_cam_base: np.ndarray, intrinsics: Intrinsics, depth_weight: float = DEPTH_WEIGHT
) -> np.ndarray:
    """What each image of a fixed camera at ``T_cam_base`` would tell ``fit_camera`` about its pose, for joint
    angles ``qs`` (N, n_joints) not yet recorded: (N, 6, 6), J^T J of that image's keypoint residuals (confidence
    one, read where they project) with respect to the pose (rotation increment, then translation), the fit's own
    residuals and Jacobian. Summed over images and inverted, times the residuals' variance, it is the pose's
    covariance; how much an image adds to the sum is how much recording it would pin the pose down."""
    qs = np.atleast_2d(np.asarray(qs, dtype=np.float64))
    kp = robot.keypoints(qs) @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]  # (N, K, 3)
    px = intrinsics.project(kp)  # a keypoint behind the camera tells nothing (NaN: left out)
    observations = [Observation(px[i], kp[i, :, 2], np.ones(robot.n_keypoints)) for i in range(len(qs))]
    problem = _Problem(robot, observations, intrinsics, qs, depth_weight, 3.0)
    problem.depth_weight = problem.final_depth_weight
    Rf, pf = problem.poses(None)
    J = problem.jacobian(T_cam_base[None, :3, :3], T_cam_base[None, :3, 3], Rf, pf)[0][:, :6]
    J = J.reshape(len(qs), -1, 6)
    return np.einsum("nmi,nmj->nij", J, J)


def gauge_fixed(robot: Robot, q: np.ndarray, T_cam_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same robot in the fit's gauge (its gauge joints at 0, the base gauge joint's turn in the base's: a
    UR's q1 = q6 = 0, the pan in the base's yaw), for comparing a fit without given joint angles against ground
    truth."""
    q = np.array(q, dtype=np.float64)
    T = np.array(T_cam_base, dtype=np.float64)
    b = robot.base_gauge_joint
    if b is not None:  # turn the base about that joint's axis (a UR's pan: the base frame's z axis)
        axis, point = robot.joint_axis(b)
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec(axis * q[b]).as_matrix()
        if np.any(np.cross(axis, point)):  # an axis off the base's origin: the turn moves the origin too
            turn[:3, 3] = point - turn[:3, :3] @ point
        T = T @ turn
    q[list(robot.gauge_joints)] = 0.0
    return q, T


# -- the solver ------------------------------------------------------------------------------------------------
def _gauge_zero(robot: Robot, q: np.ndarray) -> np.ndarray:
    q = q.copy()
    q[:, list(robot.gauge_joints)] = 0.0
    return q


class _Outline:
    """One image's robot mask as the fit reads it: how far each pixel lies outside the mask (0 on it) with the
    distance's gradient, and up to ``n_pixels`` pixels along the mask's outline (not the image's border, where a
    robot is cut, not outlined)."""

    def __init__(self, mask: np.ndarray, n_pixels: int):
        m = np.ascontiguousarray(mask, dtype=np.uint8)
        self.distance = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
        self.grad_v, self.grad_u = np.gradient(self.distance)
        inner = cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        v, u = np.nonzero((m > 0) & (inner == 0))
        pick = np.unique(np.linspace(0, len(u) - 1, min(n_pixels, len(u))).astype(int)) if len(u) else []
        self.pixels = np.stack([u[pick], v[pick]], -1).astype(np.float64)  # (B, 2)

    def sample(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The distance and its gradient (d/du, d/dv) at pixels (u, v), bilinear, clamped to the image."""
        h, w = self.distance.shape
        u = np.clip(np.nan_to_num(u, nan=0.0), 0.0, w - 1.0)
        v = np.clip(np.nan_to_num(v, nan=0.0), 0.0, h - 1.0)
        u0, v0 = np.minimum(u.astype(int), w - 2), np.minimum(v.astype(int), h - 2)
        fu, fv = u - u0, v - v0
        out = []
        for a in (self.distance, self.grad_u, self.grad_v):
            top = a[v0, u0] * (1 - fu) + a[v0, u0 + 1] * fu
            bottom = a[v0 + 1, u0] * (1 - fu) + a[v0 + 1, u0 + 1] * fu
            out.append(top * (1 - fv) + bottom * fv)
        return out[0], out[1], out[2]


class _Problem:
    def __init__(self, robot, observations, intrinsics, q_given, depth_weight, scale_px, outline_weight=0.0):
        self.robot = robot
        self.K = intrinsics
        self.q_given = q_given  # (N, n_joints) or None
        self.px = np.stack([np.asarray(o.keypoints_px, dtype=np.float64) for o in observations])  # (N, K, 2)
        self.z = np.stack([np.asarray(o.depth, dtype=np.float64) for o in observations])  # (N, K)
        c = np.stack([np.clip(np.asarray(o.confidence, dtype=np.float64), 0.0, 1.0) for o in observations])
        ok = np.isfinite(self.px).all(-1) & np.isfinite(self.z) & (self.z > 0)
        self.c = np.where(ok, c, 0.0)
        self._sqrt_c = np.sqrt(self.c)[None]  # each keypoint residual's weight, (1, N, K)
        if (self.c > 0).sum() < 3:
            raise TooFewKeypoints("the fit needs at least 3 keypoints with a position, a depth and some confidence")
        self.px = np.where(ok[..., None], self.px, 0.0)
        self.z = np.where(ok, self.z, 1.0)
        self.final_depth_weight = depth_weight
        self.depth_weight = max(depth_weight, BASIN_DEPTH_WEIGHT)  # until PRUNE_AFTER (see BASIN_DEPTH_WEIGHT)
        self.scale = scale_px  # the cost's unit
        # each image's own robust scale (Observation.scale_px), one per keypoint residual: (N * K * 3,)
        self.obs_scale = np.array([scale_px if o.scale_px is None else float(o.scale_px) for o in observations])
        self.kp_scales = np.repeat(self.obs_scale, robot.n_keypoints * 3)
        self.free = [] if q_given is not None else free_joints(robot)
        self._free_frames = [robot.joint_frames[j] for j in self.free]
        self._free_axes = np.array([robot.chain.frames[f].axis for f in self._free_frames]).reshape(-1, 3)
        self._free_moved = robot.moved_by_joint[self.free][..., None].astype(np.float64)  # (J, K, 1)
        self._given_poses = None
        # the outline term (OUTLINE_WEIGHT): every image needs a mask with an outline, else keypoints alone
        masks = [o.mask for o in observations]
        self.outlines = None
        self.outline_on = False  # joins after PRUNE_AFTER
        if outline_weight > 0 and all(m is not None and np.any(m) for m in masks):
            outlines = [_Outline(m, OUTLINE_PIXELS) for m in masks]
            if all(len(o.pixels) >= 3 for o in outlines):
                self.outlines = outlines
                self.surface_frames, self.surface_local, self.surface_moved = _surface(robot)
                self._surface_free_moved = self.surface_moved[self.free][..., None].astype(np.float64)  # (J, P, 1)
                n_kp = robot.n_keypoints * 3  # the keypoints' residuals per image
                p, b = len(self.surface_local), [len(o.pixels) for o in outlines]
                # weights: the surface points' and the outline's residuals each half the keypoints' share
                self.w_surface = np.sqrt(0.5 * outline_weight * n_kp / p)
                self.w_outline = [np.sqrt(0.5 * outline_weight * n_kp / (2 * n)) for n in b]

    def poses(self, q):
        """Frame poses of each candidate, (S|1, N|1, F, 3, 3) and (S|1, N|1, F, 3): computed once when the joint
        angles are given, once per candidate otherwise (the one forward-kinematics call of an iteration)."""
        if self.q_given is not None:
            if self._given_poses is None:
                Rf, pf = self.robot.frame_poses(self.q_given)
                self._given_poses = Rf[None], pf[None]
            return self._given_poses
        return self.robot.frame_poses(q[:, None])

    # residuals of many candidate solutions at once: R (S, 3, 3), t (S, 3), frame poses -> (S, M): the
    # keypoints' (N*K*3), then, with the outline on, per image its surface points' and its outline's
    def residuals(self, R, t, Rf, pf):
        kp = pf[..., self.robot.keypoint_frames, :]  # (S|1, N|1, K, 3)
        cam = kp @ R.transpose(0, 2, 1)[:, None] + t[:, None, None, :]  # R p + t (matmul: fewer, faster calls)
        z = np.maximum(cam[..., 2], 1e-3)
        u = self.K.fx * cam[..., 0] / z + self.K.cx
        v = self.K.fy * cam[..., 1] / z + self.K.cy
        w = self._sqrt_c
        ru = (u - self.px[..., 0]) * w
        rv = (v - self.px[..., 1]) * w
        rz = (z - self.z) * (self.K.fx / self.z) * self.depth_weight * w  # a depth error, in sideways pixels
        r = np.stack([ru, rv, rz], -1).reshape(len(R), -1)
        if not self.outline_on:
            return r
        return np.concatenate([r, *(part for part, _ in self._outline_terms(R, t, Rf, pf, jacobian=False))], -1)

    def _surface(self, R, t, Rf, pf):
        """The surface points in the base frame (S|1, N|1, P, 3), turned by R (S, N|1, P, 3) and in the camera."""
        base = np.einsum("snpij,pj->snpi", Rf[..., self.surface_frames, :, :], self.surface_local)
        base = base + pf[..., self.surface_frames, :]
        rp = base @ R.transpose(0, 2, 1)[:, None]
        return base, rp, rp + t[:, None, None, :]

    def _outline_terms(self, R, t, Rf, pf, jacobian: bool):
        """Per image, the outline's residuals (S, P + 2B) and, with ``jacobian``, their Jacobian (S, P + 2B, n):
        each surface point's distance outside the mask, then each outline pixel's offset from the nearest
        projected surface point (its correspondence found anew at every pose, as in ICP)."""
        base, rp, cam = self._surface(R, t, Rf, pf)
        Jp_all = None
        if jacobian:  # d (u, v) / d unknowns of every surface point in every image: (S, N, P, 2, n)
            P_all = _projection_jacobian(self.K, cam, np.maximum(cam[..., 2], 1e-3))
            Jp_all = self._rows_jacobian(P_all, R, rp, base, Rf, pf, self._surface_free_moved)
        out = []
        for n, outline in enumerate(self.outlines):
            c = cam[:, min(n, cam.shape[1] - 1)]  # (S, P, 3)
            z = np.maximum(c[..., 2], 1e-3)
            u = self.K.fx * c[..., 0] / z + self.K.cx
            v = self.K.fy * c[..., 1] / z + self.K.cy
            d, du, dv = outline.sample(u, v)
            nearest = np.stack([cKDTree(np.stack([u[i], v[i]], -1)).query(outline.pixels)[1] for i in range(len(u))])
            take = np.arange(len(u))[:, None]
            ou = (u[take, nearest] - outline.pixels[:, 0]) * self.w_outline[n]
            ov = (v[take, nearest] - outline.pixels[:, 1]) * self.w_outline[n]
            r = np.concatenate([d * self.w_surface, np.stack([ou, ov], -1).reshape(len(u), -1)], -1)
            J = None
            if jacobian:
                Jp = Jp_all[:, min(n, Jp_all.shape[1] - 1)]  # (S, P, 2, n)
                J_in = (du[..., None] * Jp[:, :, 0] + dv[..., None] * Jp[:, :, 1]) * self.w_surface
                J_out = Jp[take, nearest] * self.w_outline[n]  # (S, B, 2, n)
                J = np.concatenate([J_in, J_out.reshape(len(u), -1, J_out.shape[-1])], 1)
            out.append((r, J))
        return out

    def initial_pose(self, q_start: np.ndarray, model: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rigid fits (Kabsch, confidence-weighted) of each start's keypoints (S, n_joints) to the first image's lifted
        observations: (S, 3, 3), (S, 3). ``model``: the starts' keypoints (S, K, 3) in the base frame, where known."""
        lifted = self.K.unproject(self.px[0], self.z[0])
        model = self.robot.keypoints(q_start) if model is None else model  # (S, K, 3)
        w = self.c[0] / self.c[0].sum()
        mu_a, mu_b = np.einsum("k,skc->sc", w, model), w @ lifted
        H = np.einsum("skc,k,kd->scd", model - mu_a[:, None], w, lifted - mu_b)
        U, _, Vt = np.linalg.svd(H)
        V, Ut = Vt.transpose(0, 2, 1), U.transpose(0, 2, 1)
        fix = np.tile(np.eye(3), (len(q_start), 1, 1))
        fix[:, 2, 2] = np.sign(np.linalg.det(V @ Ut))
        R = V @ fix @ Ut
        return R, mu_b - np.einsum("sij,sj->si", R, mu_a)

    def _apply(self, R, t, q, delta):
        """The candidates moved by ``delta`` (S, 6 + free): a rotation increment, a translation, free angles."""
        dR = Rotation.from_rotvec(delta[:, :3]).as_matrix()
        q = q.copy()
        if self.free:
            q[:, self.free] += delta[:, 6:]
        return dR @ R, t + delta[:, 3:6], q

    def jacobian(self, R, t, Rf, pf):
        """Analytic Jacobian (S, M, 6 + free) of ``residuals``: rotation increment, translation, free angles."""
        J = self._keypoint_jacobian(R, t, Rf, pf)
        if not self.outline_on:
            return J
        return np.concatenate([J, *(part for _, part in self._outline_terms(R, t, Rf, pf, jacobian=True))], 1)

    def _keypoint_jacobian(self, R, t, Rf, pf):
        """The keypoints' rows of ``jacobian`` (S, N*K*3, n): each residual's (u, v, depth) derivative with respect
        to its camera point, weighted, through ``_rows_jacobian``."""
        kp = pf[..., self.robot.keypoint_frames, :]  # (S|1, N|1, K, 3)
        rp = kp @ R.transpose(0, 2, 1)[:, None]
        cam = rp + t[:, None, None, :]
        z = np.maximum(cam[..., 2], 1e-3)
        w = self._sqrt_c  # (1, N, K)
        S, N, K = len(R), max(cam.shape[1], self.c.shape[0]), self.robot.n_keypoints
        D = np.zeros((S, N, K, 3, 3))  # d residual (u, v, depth) / d camera point, weighted
        fz, gz = self.K.fx / z * w, self.K.fy / z * w
        D[..., 0, 0] = fz
        D[..., 0, 2] = -fz * cam[..., 0] / z
        D[..., 1, 1] = gz
        D[..., 1, 2] = -gz * cam[..., 1] / z
        D[..., 2, 2] = self.K.fx / self.z * self.depth_weight * w
        return self._rows_jacobian(D, R, rp, kp, Rf, pf, self._free_moved).reshape(S, -1, 6 + len(self.free))

    def _rows_jacobian(self, D, R, rp, points, Rf, pf, free_moved):
        """Residual rows' derivatives (S, N, P, r, 6 + free) with respect to the rotation increment, the translation
        and the free angles, from their derivatives D (S, N, P, r, 3) with respect to camera points at ``points``
        (S|1, N|1, P, 3) in the base frame (``rp``: turned by R), each moved by free joint j where ``free_moved[j]``
        (J, P, 1) is 1: D times each camera point's own derivatives (3, 6 + free), which are omega x R p =
        -[R p]x omega for the rotation increment, the identity for the translation and R (a_j x (p - o_j)) for
        joint j (its axis a_j through its origin o_j)."""
        S, N, P = D.shape[:3]
        G = np.zeros((S, N, P, 3, 6 + len(self.free)))
        x, y, z = rp[..., 0], rp[..., 1], rp[..., 2]
        G[..., 0, 1], G[..., 0, 2], G[..., 1, 0] = z, -y, -z
        G[..., 1, 2], G[..., 2, 0], G[..., 2, 1] = x, y, -x
        G[..., 0, 3] = G[..., 1, 4] = G[..., 2, 5] = 1.0
        if self.free:
            frames = self._free_frames
            a = (Rf[..., frames, :, :] @ self._free_axes[..., None])[..., 0]  # (S|1, N|1, J, 3)
            d = points[..., None, :, :] - pf[..., frames, None, :]  # (S|1, N|1, J, P, 3)
            v = _cross(a[..., None, :], d) * free_moved  # (S|1, N|1, J, P, 3), 0 where j does not move the point
            G[..., 6:] = R[:, None, None] @ np.moveaxis(v, -3, -1)  # (S, N, P, 3, J)
        return D @ G

    def solve(self, q_starts, iterations, pose=None) -> FitResult:
        """Levenberg-Marquardt from each start (its pose first fitted rigidly to its own arm shape, or ``pose``:
        (R (S, 3, 3), t (S, 3)) given); the best solution."""
        return self.solve_all(q_starts, iterations, pose)[0]

    def solve_all(self, q_starts, iterations, pose=None, keep=KEEP_STARTS) -> list[FitResult]:
        """``solve``'s solutions from every start still followed at the end (``keep`` of them), best first."""
        q = q_starts.astype(np.float64).copy()
        Rf, pf = self.poses(q)
        if pose is None:  # each start's pose fitted rigidly to its own arm shape (its keypoints: the poses' own)
            R, t = self.initial_pose(q, pf[:, 0, self.robot.keypoint_frames] if self.q_given is None else None)
        else:
            R, t = np.array(pose[0], float), np.array(pose[1], float)
            # a start from an answer is in its basin already: the final weights from the first step
            self.depth_weight = self.final_depth_weight
            self.outline_on = self.outlines is not None
        n = 6 + len(self.free)
        eye = np.eye(n)[None]
        lam = np.full(len(q), 1e-3)
        r = self.residuals(R, t, Rf, pf)
        cost = self._robust_cost(r)
        best_cost, stalled, it = np.inf, 0, 0
        for it in range(1, iterations + 1):
            J = self.jacobian(R, t, Rf, pf)  # (S, M, n)
            w = self._irls_weights(r)  # (S, M)
            JtW = J.transpose(0, 2, 1) * w[:, None, :]
            A = JtW @ J
            g = (JtW @ r[..., None])[..., 0]
            diag = np.einsum("sii->si", A)
            A_damped = A + (lam[:, None] * np.maximum(diag, 1e-9))[..., None] * eye
            delta = -np.linalg.solve(A_damped, g[..., None])[..., 0]
            Rn, tn, qn = self._apply(R, t, q, delta)
            Rfn, pfn = self.poses(qn)
            rn = self.residuals(Rn, tn, Rfn, pfn)
            cost_n = self._robust_cost(rn)
            better = cost_n < cost
            if better.all():  # the usual step: every candidate moves (no copies)
                R, t, q, r, cost = Rn, tn, qn, rn, cost_n
                if self.q_given is None:
                    Rf, pf = Rfn, pfn
            elif better.any():
                R[better], t[better], q[better], r[better], cost[better] = (
                    Rn[better], tn[better], qn[better], rn[better], cost_n[better],
                )  # fmt: skip
                if self.q_given is None:
                    Rf[better], pf[better] = Rfn[better], pfn[better]
            lam = np.where(better, lam * 0.3, lam * 10.0).clip(1e-9, 1e7)
            if it == PRUNE_AFTER and len(R) > keep:  # follow only the most promising starts further
                kept = np.argsort(cost)[:keep]
                R, t, q, r, cost, lam = R[kept], t[kept], q[kept], r[kept], cost[kept], lam[kept]
                if self.q_given is None:
                    Rf, pf = Rf[kept], pf[kept]
            if it == PRUNE_AFTER and (self.depth_weight != self.final_depth_weight or self.outlines):
                # the basin is chosen: the final depth weight, and the outline joins
                self.depth_weight = self.final_depth_weight
                self.outline_on = self.outlines is not None
                r = self.residuals(R, t, Rf, pf)
                cost = self._robust_cost(r)
                best_cost = np.inf
            now = float(cost.min())
            stalled = stalled + 1 if best_cost - now <= STALL_TOLERANCE * (1.0 + now) else 0
            best_cost = now
            if it > PRUNE_AFTER and stalled >= STALL_STEPS:  # the best start has stopped improving
                break
        order = np.argsort(cost)
        return self._results(q[order], R[order], t[order], it)

    def covariance(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The covariance (6, 6) of the pose (R, t) the angles-given problem settled on: the robust Gauss-Newton
        sandwich A^-1 B A^-1, A = J^T W J over every residual, B the sum over images of each image's score outer
        product (its keypoints' J_i^T W_i r_i): an image's keypoints err together (one close look read them), so
        images, not keypoints, are the independent draws."""
        Rf, pf = self.poses(None)
        R, t = R[None], t[None]
        r = self.residuals(R, t, Rf, pf)[0]
        J = self.jacobian(R, t, Rf, pf)[0][:, :6]
        w = self._irls_weights(r[None])[0]
        A = (J * w[:, None]).T @ J
        n_kp = self.robot.n_keypoints * 3
        scores = [(J[i * n_kp : (i + 1) * n_kp] * (w * r)[i * n_kp : (i + 1) * n_kp, None]).sum(0)
                  for i in range(len(self.px))]  # fmt: skip
        n = len(scores)
        B = sum(np.outer(g, g) for g in scores) * n / max(1, n - 1)
        # B's rank is at most the number of images: from fewer than six it says nothing of some directions (a
        # singular covariance, sure of them). Shrunk toward what independent residuals would give (their
        # variance times A), the more the fewer the images.
        sigma2 = float((w * r**2).sum() / max(1, len(r) - 6))
        share = n / (n + COVARIANCE_PRIOR_IMAGES)
        B = share * B + (1 - share) * sigma2 * A
        A_inv = np.linalg.pinv(A)
        return A_inv @ B @ A_inv

    def _results(self, q, R, t, iterations) -> list[FitResult]:
        """The ``FitResult`` of each candidate (S, ...), in the order given (one forward-kinematics call for all)."""
        if self.q_given is not None:
            q_best = np.repeat(self.q_given[:1], len(R), 0)
        else:
            q_best = _wrap(q, self.robot.joint_limits)
        kp_cam = self.robot.keypoints(q_best) @ R.transpose(0, 2, 1) + t[:, None, :]
        px = self.K.project(kp_cam)
        res = np.linalg.norm(px - self.px[0], axis=-1)  # (S, K)
        known = np.isfinite(res)
        c = np.where(known, self.c[0], 0.0)  # a fitted point behind the camera has no pixel
        total = c.sum(-1)
        square = (c * np.where(known, res, 0.0) ** 2).sum(-1)
        rms = np.where(total > 0, np.sqrt(square / np.where(total > 0, total, 1.0)), np.inf)
        T = np.tile(np.eye(4), (len(R), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = R, t
        given = self.q_given is not None
        return [FitResult(q_best[i], T[i], kp_cam[i], px[i], float(rms[i]), given, iterations) for i in range(len(R))]

    def _scales(self) -> np.ndarray | float:
        """Where the robust loss starts to discount each residual: each image's scale (``Observation.scale_px``,
        else ``scale_px``) for its keypoints', and with the outline on, the same scale (times each residual's
        weight) for its outline's."""
        if not self.outline_on:
            return self.kp_scales
        scales = [self.kp_scales]
        for n, outline in enumerate(self.outlines):
            scales.append(np.full(len(self.surface_local), self.obs_scale[n] * self.w_surface))
            scales.append(np.full(2 * len(outline.pixels), self.obs_scale[n] * self.w_outline[n]))
        return np.concatenate(scales)

    def _irls_weights(self, r: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + (r / self._scales()) ** 2)  # Cauchy

    def _robust_cost(self, r: np.ndarray) -> np.ndarray:
        # Cauchy, each residual's counted at its own scale: s^2 log(1 + r^2 / s^2) ~ r^2 near 0 (keypoints alone:
        # in units of scale_px^2, as before)
        s = self._scales()
        return ((s / self.scale) ** 2 * np.log1p((r / s) ** 2)).sum(-1)


@cache
def _surface_of(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    robot = load_robot(name)
    points = surface_points(robot, OUTLINE_SURFACE_POINTS)
    frames = np.concatenate([np.full(len(v), f) for f, v in points.items()])
    moved = np.array([np.isin(frames, sorted(robot.frames_moved_by(j))) for j in range(robot.n_joints)])
    return frames, np.concatenate(list(points.values())), moved


def _surface(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the robot's surface for the outline: their chain frames (P,), coordinates in those frames (P, 3),
    and which joints move them (joints, P); read once per robot."""
    return _surface_of(robot.name)


def _projection_jacobian(K: Intrinsics, cam: np.ndarray, z: np.ndarray) -> np.ndarray:
    """d (u, v) / d camera point (..., 2, 3) at camera points ``cam`` (..., 3) with depths ``z`` (clamped)."""
    x, y, zeros = cam[..., 0], cam[..., 1], np.zeros_like(z)
    du = np.stack([K.fx / z, zeros, -K.fx * x / z**2], -1)
    dv = np.stack([zeros, K.fy / z, -K.fy * y / z**2], -1)
    return np.stack([du, dv], -2)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis, broadcast (numpy's cross, with fewer calls: the fit runs it every step)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _wrap(q: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """Angles ``(..., n_joints)`` into [-pi, pi), then turned once more where that alone brings one inside its
    joint's limits ``(n_joints, 2)`` (a Panda's joint 6 turns from 0 to 3.75: 3.3, not -3.0)."""
    q = (q + np.pi) % (2 * np.pi) - np.pi
    low, high = limits.T
    q = np.where((q < low) & (q + 2 * np.pi <= high), q + 2 * np.pi, q)
    return np.where((q > high) & (q - 2 * np.pi >= low), q - 2 * np.pi, q)
