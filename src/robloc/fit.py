"""The kinematic fit: the joint angles and camera-to-base pose that best explain a network's keypoints.

A network's keypoints are 8 independent guesses; a robot is one rigid chain. Fitting the robot's own forward
kinematics to them (2D reprojection in the user's pixels, plus depth, weighted by confidence, with a robust
loss) gives answers that are consistent by construction: joint angles, the base's full pose in the camera frame
and keypoints the robot can actually reach, plus a reprojection residual that says how much to trust them.

What keypoints can and cannot tell: every UR keypoint from the base to the shoulder lies on the base's vertical
axis or turns with the shoulder pan, and the flange lies on the last joint's axis. So from keypoints alone the
base's yaw and the shoulder pan angle q1 are one number (only their sum shows), and q6 does not show at all.
Without given joint angles the fit fixes that gauge: q1 = q6 = 0, the pan is in ``T_cam_base``'s yaw. With
the joint angles read from the controller (``q=``), every angle is known and ``T_cam_base`` is complete: that is
marker-free hand-eye calibration from one image, and ``fit_camera`` combines several images of a fixed camera.

The solver is Levenberg-Marquardt with iteratively re-weighted residuals (Cauchy), run on several starts at once
(elbow up/down, wrist flips) with finite-difference Jacobians from one batched forward-kinematics call per step:
a few milliseconds per image on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.robots import Robot

GAUGE_JOINTS = (0, 5)  # q1 and q6: not observable from the keypoints (see the module's docstring)
PRUNE_AFTER, KEEP_STARTS = 4, 3  # LM iterations on every start, then only on the best few
# Stop once the best cost improves by less than this share for STALL_STEPS iterations running: sub-pixel steps
# by then, far below the keypoints' own error.
STALL_TOLERANCE, STALL_STEPS = 1e-4, 2


@dataclass
class FitResult:
    """The fitted robot: angles (radians), base pose in the camera frame, its keypoints, and how well it fits."""

    q: np.ndarray  # (6,)
    T_cam_base: np.ndarray  # (4, 4)
    keypoints_cam: np.ndarray  # (K, 3)
    keypoints_px: np.ndarray  # (K, 2)
    residual_px: float  # confidence-weighted RMS reprojection error of the keypoints, in the user's pixels
    q_given: bool  # the joint angles were given (all of T_cam_base is then observable)
    iterations: int


# A depth error counts this much against a sideways error of the same size (both in pixels): the pixels carry the
# pose, the depths mostly say which way each link points. Chosen on validation sets with the shipped close look
# (300 frames each of freecam seed 13 and lab seed 11 at 512x424; fitted joints mean / median, type given):
# 0.05 gave 32.7 / 22.3 and 37.3 / 24.6 cm against 0.5's 34.5 / 24.3 and 39.7 / 27.8, and the camera with the
# angles given 26.1 / 10.2 and 32.4 / 14.8 against 30.4 / 17.5 and 35.6 / 19.6; 0.02 was worse. docs/geometry.md.
DEPTH_WEIGHT = 0.05
# ... after the first PRUNE_AFTER iterations: until then, while the starts compete, the depths weigh at least this
# much, for the start the fit follows is the one whose links point the right way in depth (with the final weight
# from the first step, exact keypoints could end in a mirrored arm)
BASIN_DEPTH_WEIGHT = 0.5
NETWORK_CONFIDENCE_FLOOR = 0.2  # the least weight the fit gives a keypoint a network placed (from_network)


class TooFewKeypoints(InputError):
    """The network put fewer than 3 keypoints where a fit can use them (in front of the camera, some confidence)."""


@dataclass
class Observation:
    """What a network says about one image: pixels (K, 2), depths (K,) in metres, confidences (K,) in [0, 1]."""

    keypoints_px: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray

    @classmethod
    def from_points(cls, keypoints_cam: np.ndarray, intrinsics: Intrinsics, confidence: np.ndarray | None = None):
        """From 3D keypoints in the camera frame (a network that regresses them, such as ``mocnn``)."""
        kp = np.asarray(keypoints_cam, dtype=np.float64)
        c = np.ones(len(kp)) if confidence is None else np.asarray(confidence, dtype=np.float64)
        return cls(intrinsics.project(kp), kp[:, 2].copy(), c)

    @classmethod
    def from_network(cls, keypoints_cam: np.ndarray, intrinsics: Intrinsics, confidence: np.ndarray) -> Observation:
        """From a network's 3D keypoints and its keypoint confidences, floored at ``NETWORK_CONFIDENCE_FLOOR``.

        kpnet's confidence is its heatmap's sharpness, and training asks only for the heatmap's centre to be
        right, not for it to be sharp: its base and shoulder heatmaps come out broad (confidence ~0) while their
        centres are its most accurate keypoints. Taken as weights as they are, the fit ignored exactly those
        (paper random split: fitted base 28 cm against 2.8 cm raw; floored: 4.2 cm)."""
        c = np.maximum(np.asarray(confidence, dtype=np.float64), NETWORK_CONFIDENCE_FLOOR)
        return cls.from_points(keypoints_cam, intrinsics, c)

    def check(self, n_keypoints: int) -> None:
        px, z, c = np.asarray(self.keypoints_px), np.asarray(self.depth), np.asarray(self.confidence)
        if px.shape != (n_keypoints, 2) or z.shape != (n_keypoints,) or c.shape != (n_keypoints,):
            raise InputError(
                f"an observation needs ({n_keypoints}, 2) pixels and ({n_keypoints},) depths and confidences, "
                f"got {px.shape}, {z.shape}, {c.shape}"
            )


# -- the public calls ------------------------------------------------------------------------------------------
def fit_robot(
    robot: Robot,
    obs: Observation,
    intrinsics: Intrinsics,
    q: np.ndarray | None = None,
    depth_weight: float = DEPTH_WEIGHT,
    scale_px: float = 3.0,
    iterations: int = 30,
) -> FitResult:
    """Fit ``robot`` to one image's keypoints: joint angles and ``T_cam_base``, or only ``T_cam_base`` when the
    joint angles ``q`` are given. ``depth_weight`` weighs a depth error against a sideways error of the same size
    (depth from one image is less sure than position in it); ``scale_px`` is where the robust loss starts to
    discount a keypoint as an outlier."""
    obs.check(robot.n_keypoints)
    if q is not None:
        q = robot.check_q(q)
        return fit_camera(robot, [obs], intrinsics, [q], depth_weight, scale_px, iterations)
    problem = _Problem(robot, [obs], intrinsics, None, depth_weight, scale_px)
    return problem.solve(_gauge_zero(_starts(robot)), iterations)


def fit_camera(
    robot: Robot,
    observations: list[Observation],
    intrinsics: Intrinsics,
    qs: list[np.ndarray],
    depth_weight: float = DEPTH_WEIGHT,
    scale_px: float = 3.0,
    iterations: int = 30,
) -> FitResult:
    """One ``T_cam_base`` for a fixed camera from several images with known joint angles (marker-free hand-eye
    calibration); the result's keypoints and residual are those of the first image."""
    if not observations or len(observations) != len(qs):
        raise InputError(f"fit_camera needs one joint-angle vector per image: {len(observations)} images, {len(qs)}")
    for o in observations:
        o.check(robot.n_keypoints)
    q_all = np.stack([robot.check_q(q) for q in qs])
    problem = _Problem(robot, observations, intrinsics, q_all, depth_weight, scale_px)
    return problem.solve(q_all[:1], iterations)


def gauge_fixed(robot: Robot, q: np.ndarray, T_cam_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same robot in the fit's gauge (q1 = q6 = 0, the pan in the base's yaw), for comparing a fit without
    given joint angles against ground truth."""
    q = np.array(q, dtype=np.float64)
    T = np.array(T_cam_base, dtype=np.float64)
    turn = np.eye(4)  # the URs' pan axis is the base frame's z axis
    turn[:3, :3] = Rotation.from_rotvec([0.0, 0.0, q[0]]).as_matrix()
    q[list(GAUGE_JOINTS)] = 0.0
    return q, T @ turn


# -- the solver ------------------------------------------------------------------------------------------------
def _starts(robot: Robot) -> np.ndarray:
    """Joint-angle starts covering the arm's discrete ambiguities: elbow up or down, wrist 2 flipped, and the
    shoulder lifting forwards or backwards, wrist 1 turned either way."""
    starts = []
    for q2 in (-np.pi / 2 + 0.6, -np.pi / 2 - 0.6):
        for q3 in (1.2, -1.2):
            for q4 in (-np.pi / 2, np.pi / 2):
                for q5 in (np.pi / 2, -np.pi / 2):
                    starts.append([0.0, q2, q3, q4, q5, 0.0])
    return np.array(starts)


def _gauge_zero(q: np.ndarray) -> np.ndarray:
    q = q.copy()
    q[:, list(GAUGE_JOINTS)] = 0.0
    return q


class _Problem:
    def __init__(self, robot, observations, intrinsics, q_given, depth_weight, scale_px):
        self.robot = robot
        self.K = intrinsics
        self.q_given = q_given  # (N, 6) or None
        self.px = np.stack([np.asarray(o.keypoints_px, dtype=np.float64) for o in observations])  # (N, K, 2)
        self.z = np.stack([np.asarray(o.depth, dtype=np.float64) for o in observations])  # (N, K)
        c = np.stack([np.clip(np.asarray(o.confidence, dtype=np.float64), 0.0, 1.0) for o in observations])
        ok = np.isfinite(self.px).all(-1) & np.isfinite(self.z) & (self.z > 0)
        self.c = np.where(ok, c, 0.0)
        if (self.c > 0).sum() < 3:
            raise TooFewKeypoints("the fit needs at least 3 keypoints with a position, a depth and some confidence")
        self.px = np.where(ok[..., None], self.px, 0.0)
        self.z = np.where(ok, self.z, 1.0)
        self.final_depth_weight = depth_weight
        self.depth_weight = max(depth_weight, BASIN_DEPTH_WEIGHT)  # until PRUNE_AFTER (see BASIN_DEPTH_WEIGHT)
        self.scale = scale_px
        self.free = [] if q_given is not None else [j for j in range(6) if j not in GAUGE_JOINTS]
        self._given_poses = None

    def poses(self, q):
        """Frame poses of each candidate, (S|1, N|1, F, 3, 3) and (S|1, N|1, F, 3): computed once when the joint
        angles are given, once per candidate otherwise (the one forward-kinematics call of an iteration)."""
        if self.q_given is not None:
            if self._given_poses is None:
                Rf, pf = self.robot.frame_poses(self.q_given)
                self._given_poses = Rf[None], pf[None]
            return self._given_poses
        return self.robot.frame_poses(q[:, None])

    # residuals of many candidate solutions at once: R (S, 3, 3), t (S, 3), frame positions -> (S, N*K*3)
    def residuals(self, R, t, pf):
        kp = pf[..., self.robot.keypoint_frames, :]  # (S|1, N|1, K, 3)
        cam = np.einsum("sij,snkj->snki", R, kp) + t[:, None, None, :]
        z = np.maximum(cam[..., 2], 1e-3)
        u = self.K.fx * cam[..., 0] / z + self.K.cx
        v = self.K.fy * cam[..., 1] / z + self.K.cy
        w = np.sqrt(self.c)[None]
        ru = (u - self.px[..., 0]) * w
        rv = (v - self.px[..., 1]) * w
        rz = (z - self.z) * (self.K.fx / self.z) * self.depth_weight * w  # a depth error, in sideways pixels
        return np.stack([ru, rv, rz], -1).reshape(len(R), -1)

    def initial_pose(self, q_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rigid fits (Kabsch, confidence-weighted) of each start's keypoints (S, 6) to the first image's lifted
        observations: (S, 3, 3), (S, 3)."""
        lifted = self.K.unproject(self.px[0], self.z[0])
        model = self.robot.keypoints(q_start)  # (S, K, 3)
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
        kp = pf[..., self.robot.keypoint_frames, :]  # (S|1, N|1, K, 3)
        rp = np.einsum("sij,snkj->snki", R, kp)
        cam = rp + t[:, None, None, :]
        x, y = cam[..., 0], cam[..., 1]
        z = np.maximum(cam[..., 2], 1e-3)
        w = np.sqrt(self.c)[None]
        zeros = np.zeros_like(z)
        du = np.stack([self.K.fx / z, zeros, -self.K.fx * x / z**2], -1) * w[..., None]  # d r_u / d cam
        dv = np.stack([zeros, self.K.fy / z, -self.K.fy * y / z**2], -1) * w[..., None]
        dz = np.stack([zeros, zeros, np.broadcast_to(self.K.fx / self.z * self.depth_weight, z.shape)], -1)
        dz = dz * w[..., None]
        D = np.stack([du, dv, dz], -2)  # (S, N, K, 3 residuals, 3 coordinates)
        # d cam / d (rotation increment) = -[R p]x ; d cam / d t = I
        skew = np.zeros((*rp.shape, 3))
        skew[..., 0, 1], skew[..., 0, 2] = rp[..., 2], -rp[..., 1]
        skew[..., 1, 0], skew[..., 1, 2] = -rp[..., 2], rp[..., 0]
        skew[..., 2, 0], skew[..., 2, 1] = rp[..., 1], -rp[..., 0]
        blocks = [D @ skew, np.broadcast_to(D, D.shape)]
        if self.free:  # d p_k / d q_j = a_j x (p_k - o_j) below joint j, turned into the camera frame
            frames = [self.robot.joint_frames[j] for j in self.free]
            axes = np.stack([self.robot.chain.frames[f].axis for f in frames])  # (J, 3) in each joint's frame
            a = np.einsum("snjab,jb->snja", Rf[..., frames, :, :], axes)[..., None, :]  # (S, N, J, 1, 3)
            d = kp[..., None, :, :] - pf[..., frames, None, :]  # (S, N, J, K, 3)
            dp = np.stack([a[..., 1] * d[..., 2] - a[..., 2] * d[..., 1], a[..., 2] * d[..., 0] - a[..., 0] * d[..., 2],
                           a[..., 0] * d[..., 1] - a[..., 1] * d[..., 0]], -1)  # fmt: skip
            dp = dp * self.robot.moved_by_joint[self.free][..., None]
            dcam = np.einsum("sab,snjkb->snkja", R, dp)  # (S, N, K, J, 3)
            blocks.append(np.einsum("snkrc,snkjc->snkrj", D, dcam))
        J = np.concatenate(blocks, -1)  # (S, N, K, 3, n)
        return J.reshape(len(R), -1, J.shape[-1])

    def solve(self, q_starts, iterations) -> FitResult:
        """Levenberg-Marquardt from each start (its pose first fitted rigidly to its own arm shape)."""
        q = q_starts.astype(np.float64).copy()
        R, t = self.initial_pose(q)
        n = 6 + len(self.free)
        lam = np.full(len(q), 1e-3)
        Rf, pf = self.poses(q)
        r = self.residuals(R, t, pf)
        cost = self._robust_cost(r)
        best_cost, stalled, it = np.inf, 0, 0
        for it in range(1, iterations + 1):
            J = self.jacobian(R, t, Rf, pf)  # (S, M, n)
            w = self._irls_weights(r)  # (S, M)
            JtW = J.transpose(0, 2, 1) * w[:, None, :]
            A = JtW @ J
            g = (JtW @ r[..., None])[..., 0]
            diag = np.einsum("sii->si", A)
            A_damped = A + (lam[:, None] * np.maximum(diag, 1e-9))[..., None] * np.eye(n)[None]
            delta = -np.linalg.solve(A_damped, g[..., None])[..., 0]
            Rn, tn, qn = self._apply(R, t, q, delta)
            Rfn, pfn = self.poses(qn)
            rn = self.residuals(Rn, tn, pfn)
            cost_n = self._robust_cost(rn)
            better = cost_n < cost
            gain = np.where(better, cost - cost_n, 0.0)
            R[better], t[better], q[better], r[better], cost[better] = (
                Rn[better], tn[better], qn[better], rn[better], cost_n[better],
            )  # fmt: skip
            if self.q_given is None:
                Rf[better], pf[better] = Rfn[better], pfn[better]
            lam = np.where(better, lam * 0.3, lam * 10.0).clip(1e-9, 1e7)
            if it == PRUNE_AFTER and len(R) > KEEP_STARTS:  # follow only the most promising starts further
                keep = np.argsort(cost)[:KEEP_STARTS]
                R, t, q, r, cost, lam, gain = R[keep], t[keep], q[keep], r[keep], cost[keep], lam[keep], gain[keep]
                if self.q_given is None:
                    Rf, pf = Rf[keep], pf[keep]
            if it == PRUNE_AFTER and self.depth_weight != self.final_depth_weight:  # the basin is chosen
                self.depth_weight = self.final_depth_weight
                r = self.residuals(R, t, pf)
                cost = self._robust_cost(r)
                best_cost = np.inf
            now = float(cost.min())
            stalled = stalled + 1 if best_cost - now <= STALL_TOLERANCE * (1.0 + now) else 0
            best_cost = now
            if it > PRUNE_AFTER and stalled >= STALL_STEPS:  # the best start has stopped improving
                break
        best = int(np.argmin(cost))
        q_best = self.q_given[0] if self.q_given is not None else _wrap(q[best])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[best], t[best]
        kp_cam = self.robot.keypoints(q_best) @ R[best].T + t[best]
        px = self.K.project(kp_cam)
        res = np.linalg.norm(px - self.px[0], axis=-1)
        c = np.where(np.isfinite(res), self.c[0], 0.0)  # a fitted point behind the camera has no pixel
        rms = float(np.sqrt((c * np.nan_to_num(res) ** 2).sum() / c.sum())) if c.sum() > 0 else float("inf")
        return FitResult(q_best, T, kp_cam, px, rms, self.q_given is not None, it)

    def _irls_weights(self, r: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + (r / self.scale) ** 2)  # Cauchy

    def _robust_cost(self, r: np.ndarray) -> np.ndarray:
        return np.log1p((r / self.scale) ** 2).sum(-1)


def _wrap(q: np.ndarray) -> np.ndarray:
    return (q + np.pi) % (2 * np.pi) - np.pi
