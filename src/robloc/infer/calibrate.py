"""`robloc calibrate`: a fixed camera's pose relative to the robot's base from many images with known joint angles
(a recording with ``joint_states``, or image files with a CSV of angles): marker-free hand-eye calibration.

Each image is read by the localiser and fitted alone with its joint angles (``robloc.fit.fit_camera``); images
where no robot was found, the fit failed, or whose single-image pose is far from the others' (a robust cut around
their median) are left out; the rest are fitted together into one ``T_cam_base``, from kept images' own poses
(``JOINT_STARTS`` of them; the one that explains every image best: not the first image's alone). That pose is
then refined against every kept image's silhouette at once (``robloc.refine.refine_camera``: the robot drawn at
the pose with each image's joint angles, its outline pulled onto the close look's mask's): a keypoint's bias is
shared by every image of one camera and does not average out, a silhouette's outline has none of its own. The
spread of the single-image poses around it says how far to trust it, the covariance how far to trust the joint
pose. Written as YAML with the 4x4 matrix, the translation and
quaternion ``static_transform_publisher`` and tf2 take, and the command line that publishes it.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from robloc.camera import Intrinsics
from robloc.errors import InputError, RoblocError
from robloc.fileio import atomic_path
from robloc.fit import CALIBRATION_DEPTH_WEIGHT, OUTLINE_WEIGHT, Observation, TooFewKeypoints, fit_camera
from robloc.infer.api import Localiser, softmax
from robloc.infer.settings import InferenceSettings
from robloc.refine import CameraRefineSettings, Evidence, RefineSettings, refine, refine_camera, working_mask
from robloc.robots import Robot, check_joint_angles, common_joint_names, load_robot

MIN_FRAMES = 3  # fewer usable images than this: no calibration
OUTLIER_MADS = 4.0  # single-image poses this many (scaled) median deviations from the median are left out
OUTLIER_FLOOR_M = 0.02  # ... but never closer than this: a tight cluster keeps its members
# the stacked fit starts from at most this many of the kept images' own poses, spread evenly over the recording
# (each start is the whole problem again for the first steps: a bag of hundreds of images would multiply it)
JOINT_STARTS = 8


@dataclass
class CalibrationFrame:
    source: str
    used: bool
    reason: str  # why it was left out ("" when used)
    T_cam_base: np.ndarray | None = None  # the single-image fit
    residual_px: float | None = None
    q: np.ndarray | None = None  # the image's joint angles


@dataclass
class Calibration:
    robot: str
    T_cam_base: np.ndarray  # (4, 4): base -> camera, from every used image together
    residual_px: float  # the used images' keypoints' RMS pixel distance from their robot at the calibrated pose
    translation_spread_m: float  # RMS distance of the single-image translations from the joint one
    rotation_spread_deg: float  # RMS angle between the single-image rotations and the joint one
    frames: list[CalibrationFrame] = field(default_factory=list)
    # (6, 6): the joint pose's covariance, rotation vector (radians) then translation (metres), both in the camera
    # frame (the rotation a left perturbation: R = exp([w]) R_joint): the stacked fit's (``robloc.fit``, images as
    # the independent draws), or with render and compare the refined poses' scatter over their count; each times
    # the settings' calibration_sigma_scale squared (``robloc.infer.settings``)
    covariance: np.ndarray | None = None
    # how many images' silhouettes refined the pose after the keypoints (``robloc.refine.refine_camera``; 0: the
    # keypoints' pose), and their contour residual's RMS there (pixels of the silhouettes' working camera)
    silhouette_images: int = 0
    silhouette_residual_px: float | None = None
    # ... and how well the robot drawn at the answer covers those images' masks: their IoU's median (None without
    # silhouettes); under the settings' ``calibration_min_iou`` the answer is doubtful: a pose that explains the
    # keypoints but not the pixels, as where something stands in front of the robot in every image
    silhouette_iou: float | None = None
    doubtful: bool = False

    @property
    def rotation_sigma_deg(self) -> float | None:
        """The rotation's 1-sigma: the RMS length of its error vector (sqrt of the rotation block's trace)."""
        return None if self.covariance is None else float(np.degrees(np.sqrt(np.trace(self.covariance[:3, :3]))))

    @property
    def translation_sigma_m(self) -> float | None:
        """The translation's 1-sigma: the RMS length of its error vector (sqrt of its block's trace)."""
        return None if self.covariance is None else float(np.sqrt(np.trace(self.covariance[3:, 3:])))

    @property
    def used(self) -> int:
        return sum(f.used for f in self.frames)

    def to_yaml_dict(self, camera_frame: str, base_frame: str) -> dict[str, Any]:
        T = self.T_cam_base
        t = [round(float(v), 6) for v in T[:3, 3]]
        qx, qy, qz, qw = (round(float(v), 6) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
        n = self.used
        return {
            "parent_frame": camera_frame,
            "child_frame": base_frame,
            "robot": self.robot,
            "T_cam_base": [[round(float(v), 6) for v in row] for row in T],
            "translation": t,
            "quaternion_xyzw": [qx, qy, qz, qw],
            "frames_used": n,
            "frames_seen": len(self.frames),
            "fit_residual_px": round(float(self.residual_px), 3),
            "silhouettes": {
                "images": self.silhouette_images,
                "contour_residual_px": round(float(self.silhouette_residual_px), 3),
                "iou_median": None if self.silhouette_iou is None else round(float(self.silhouette_iou), 3),
                "doubtful": self.doubtful,
            }
            if self.silhouette_images
            else None,
            "spread": {
                "translation_rms_m": round(float(self.translation_spread_m), 5),
                "rotation_rms_deg": round(float(self.rotation_spread_deg), 4),
                "translation_standard_error_m": round(float(self.translation_spread_m / np.sqrt(max(1, n))), 5),
            },
            # the same transform the other way (the camera in the base frame), for a tree where the camera's frame
            # already has a parent (its driver's camera_link) and the base is the one to hang it from
            "T_base_cam": [[round(float(v), 6) for v in row] for row in np.linalg.inv(T)],
            "static_transform_publisher": {
                "ros2": f"ros2 run tf2_ros static_transform_publisher --x {t[0]} --y {t[1]} --z {t[2]} "
                f"--qx {qx} --qy {qy} --qz {qz} --qw {qw} --frame-id {camera_frame} --child-frame-id {base_frame}",
                "ros1": f"rosrun tf2_ros static_transform_publisher {t[0]} {t[1]} {t[2]} {qx} {qy} {qz} {qw} "
                f"{camera_frame} {base_frame}",
            },
            "uncertainty": None
            if self.covariance is None
            else {
                "rotation_1sigma_deg": round(self.rotation_sigma_deg, 4),
                "translation_1sigma_m": round(self.translation_sigma_m, 5),
                "covariance": [[float(f"{v:.6g}") for v in row] for row in self.covariance],
                "covariance_is": "rotation vector (rad) then translation (m), camera frame; 1-sigma = sqrt(trace) "
                "of each block, the RMS length of the error vector",
            },
            "left_out": [{"source": f.source, "why": f.reason} for f in self.frames if not f.used],
        }


def calibrate(
    robot: Robot, observations: list[Observation | None], qs: list[np.ndarray], intrinsics: Intrinsics,
    sources: list[str], reasons: list[str] | None = None, outline_weight: float = OUTLINE_WEIGHT,
    evidences: list[Evidence | None] | None = None, settings: RefineSettings | None = None,
    depth_weight: float = CALIBRATION_DEPTH_WEIGHT, from_each_image: bool = True,
    masks: list[np.ndarray | None] | None = None, silhouettes: CameraRefineSettings | None = None,
    sure: InferenceSettings | None = None,
) -> Calibration:  # fmt: skip
    """One ``T_cam_base`` from per-image observations (None: nothing seen, with ``reasons``) and joint angles
    (``outline_weight``: the fit's, ``robloc.fit.fit_camera``). With each image's ``evidences`` (render and
    compare, ``robloc.refine``, with ``settings``), each image's pose is refined against its image, and the joint
    pose is the mean of the refined poses kept (their rotations' chordal mean, their translations' mean). With
    each image's robot ``masks`` (user pixels), that pose is then refined against every kept image's silhouette
    at once (``robloc.refine.refine_camera``, with ``silhouettes``), and its covariance is that problem's. How sure
    it says it is and when it is doubtful: the ``sure`` settings' ``calibration_*`` (the model's; default
    ``InferenceSettings()``)."""
    sure = sure or InferenceSettings()
    reasons = reasons or [""] * len(observations)
    evidences = evidences or [None] * len(observations)
    frames = []
    for obs, q, source, why, ev in zip(observations, qs, sources, reasons, evidences, strict=True):
        if obs is None:
            frames.append(CalibrationFrame(source, False, why or "no robot found", q=q))
            continue
        try:
            if ev is not None:
                r = refine(robot, obs, intrinsics, ev, q=q, settings=settings).fit
            else:
                r = fit_camera(robot, [obs], intrinsics, [q], outline_weight=outline_weight, depth_weight=depth_weight)
        except TooFewKeypoints:
            frames.append(CalibrationFrame(source, False, "too few keypoints to fit", q=q))
            continue
        frames.append(CalibrationFrame(source, True, "", r.T_cam_base, r.residual_px, q))
    good = [f for f in frames if f.used]
    if len(good) >= MIN_FRAMES:  # single-image poses far from the rest are wrong readings: leave them out
        t = np.stack([f.T_cam_base[:3, 3] for f in good])
        d = np.linalg.norm(t - np.median(t, axis=0), axis=1)
        cut = max(OUTLIER_MADS * 1.4826 * np.median(np.abs(d - np.median(d))) + np.median(d), OUTLIER_FLOOR_M)
        for f, dist in zip(good, d, strict=True):
            if dist > cut:
                f.used, f.reason = False, f"its pose is {float(dist):.2f} m from the others' median"
    used = [i for i, f in enumerate(frames) if f.used]
    if len(used) < MIN_FRAMES:
        raise InputError(
            f"only {len(used)} of {len(frames)} images could be used (at least {MIN_FRAMES} are needed): "
            "more images where the robot is seen, in several poses"
        )
    if all(evidences[i] is not None for i in used):  # refined poses: their mean, as uncertain as their scatter says
        T = np.eye(4)
        T[:3, :3] = Rotation.from_matrix(np.stack([frames[i].T_cam_base[:3, :3] for i in used])).mean().as_matrix()
        T[:3, 3] = np.mean([frames[i].T_cam_base[:3, 3] for i in used], axis=0)
        covariance = sure.calibration_sigma_scale**2 * pose_covariance([frames[i].T_cam_base for i in used], T)
    else:  # one pose for every image's keypoints, as uncertain as the stacked problem says
        spread = np.unique(np.linspace(0, len(used) - 1, min(JOINT_STARTS, len(used))).round().astype(int))
        starts = [frames[used[k]].T_cam_base for k in spread] if from_each_image else None
        joint = fit_camera(robot, [observations[i] for i in used], intrinsics, [qs[i] for i in used],
                           outline_weight=outline_weight, with_covariance=True, depth_weight=depth_weight,
                           starts=starts)  # fmt: skip
        T = joint.T_cam_base
        covariance = sure.calibration_sigma_scale**2 * joint.covariance
    outlined = None
    if masks is not None:  # every kept image's silhouette against its mask, one pose for all
        outlined = refine_camera(robot, T, [qs[i] for i in used], [masks[i] for i in used], intrinsics, silhouettes)
        if outlined is not None:
            T = outlined.T_cam_base
            covariance = sure.calibration_silhouette_sigma_scale**2 * outlined.covariance + silhouette_depth_covariance(
                T, sure.calibration_silhouette_depth_sigma
            )
    iou = None if outlined is None or not len(outlined.ious) else float(np.median(outlined.ious))
    residual = keypoint_residual(robot, T, [observations[i] for i in used], [qs[i] for i in used], intrinsics)
    t_err = [np.linalg.norm(frames[i].T_cam_base[:3, 3] - T[:3, 3]) for i in used]
    r_err = [np.degrees(Rotation.from_matrix(frames[i].T_cam_base[:3, :3] @ T[:3, :3].T).magnitude()) for i in used]
    return Calibration(
        robot=robot.name, T_cam_base=T, residual_px=float(residual),
        translation_spread_m=float(np.sqrt(np.mean(np.square(t_err)))),
        rotation_spread_deg=float(np.sqrt(np.mean(np.square(r_err)))), frames=frames,
        covariance=covariance, silhouette_images=0 if outlined is None else outlined.images,
        silhouette_residual_px=None if outlined is None else outlined.residual_px,
        silhouette_iou=iou, doubtful=iou is not None and iou < sure.calibration_min_iou,
    )  # fmt: skip


def keypoint_residual(
    robot: Robot, T: np.ndarray, observations: list[Observation], qs: list[np.ndarray], intrinsics: Intrinsics
) -> float:
    """The images' keypoints' RMS pixel distance (confidence-weighted) from the robot's own keypoints projected
    at pose ``T`` with each image's joint angles: how well one pose explains every image's keypoints."""
    num = den = 0.0
    for obs, q in zip(observations, qs, strict=True):
        px = intrinsics.project(robot.keypoints(np.asarray(q, dtype=np.float64)) @ T[:3, :3].T + T[:3, 3])
        d2 = np.sum((px - np.asarray(obs.keypoints_px, dtype=np.float64)) ** 2, axis=-1)
        c = np.where(np.isfinite(d2), np.asarray(obs.confidence, dtype=np.float64), 0.0)
        num, den = num + float((c * np.nan_to_num(d2)).sum()), den + float(c.sum())
    return float(np.sqrt(num / den)) if den > 0 else float("inf")


def silhouette_depth_covariance(T: np.ndarray, share: float) -> np.ndarray:
    """The part (6, 6) of a silhouette-refined pose's covariance that the masks' shared thickness gives: along the
    camera's ray through the base, ``share`` of its distance as its 1-sigma (translation only)."""
    t = np.asarray(T, dtype=np.float64)[:3, 3]
    ray = t / max(float(np.linalg.norm(t)), 1e-9)
    out = np.zeros((6, 6))
    out[3:, 3:] = (share * float(np.linalg.norm(t))) ** 2 * np.outer(ray, ray)
    return out


def pose_covariance(poses: list[np.ndarray], T: np.ndarray) -> np.ndarray:
    """The covariance (6, 6) of the joint pose ``T`` from single-image ``poses`` (4, 4) of it: their deviations
    from it (rotation vectors of R_i R^T, translation differences, camera frame) have this scatter, and the joint
    pose, as their mean, that over their count."""
    x = np.stack([np.concatenate([Rotation.from_matrix(P[:3, :3] @ T[:3, :3].T).as_rotvec(), P[:3, 3] - T[:3, 3]])
                  for P in poses])  # fmt: skip
    n = len(x)
    return (x.T @ x) / (n * max(1, n - 1))


def calibrate_images(
    loc: Localiser, images: Iterable[tuple[np.ndarray, np.ndarray, str]], intrinsics: Intrinsics,
    robot: str | None = None, total: int | None = None, silhouettes: bool = True,
) -> Calibration:  # fmt: skip
    """Read each (rgb, joint angles, source) with the localiser, then ``calibrate``: with ``silhouettes``, the
    pose refined against every image's silhouette at once (the masks of ``Localiser.fine_mask``, held drawn
    down by ``working_mask``). The robot type: ``robot``, or the one the images' type probabilities favour
    together. An image given as the ``RoblocError`` that
    reading it raised is left out with that reason, said on one line."""
    readings, qs, sources, reasons, masks = [], [], [], [], []
    for rgb, q, source in tqdm(images, total=total, unit="image", desc="reading"):
        if isinstance(rgb, RoblocError):
            print(f"robloc: note: {source} left out: {rgb}", file=sys.stderr)
            readings.append(None)
            masks.append(None)
            reasons.append(str(rgb))
        else:
            readings.append(loc.read(rgb, intrinsics))
            mask = loc.fine_mask(rgb, readings[-1]) if silhouettes else None
            masks.append(None if mask is None else working_mask(mask, intrinsics))  # held drawn down: a long bag
            reasons.append("")
        qs.append(np.asarray(q, np.float64))
        sources.append(source)
    if not readings:
        raise InputError("no images to calibrate from")
    found = [r if r is not None and r.robot_found else None for r in readings]
    if robot is None:
        votes = np.zeros(len(loc.robots))
        for r in found:
            if r is not None:
                votes += softmax(r.type_logits)
        robot = loc.robots[int(votes.argmax())]
    kind = loc.robots.index(robot)  # the depths in that robot's metres
    refined = loc.settings.refine is not None
    observations = [None if r is None else loc.observation(r, kind, with_mask=refined) for r in found]
    evidences = [None if r is None else r.evidence for r in found] if refined else None
    return calibrate(load_robot(robot), observations, qs, intrinsics, sources, reasons,
                     outline_weight=loc.settings.outline_weight, evidences=evidences,
                     settings=loc.settings.refine, masks=masks if silhouettes else None,
                     sure=loc.settings)  # fmt: skip


@dataclass
class CalibrationRun:
    """A calibration as ``robloc calibrate`` makes it from a recording or image files: the answer, the camera
    its images came from, the camera's frame where the recording names one, and the contact sheet drawn."""

    calibration: Calibration
    intrinsics: Intrinsics
    camera_frame: str | None
    sheet: Path


def joints_table(
    path: str | Path, robots: Sequence[str] = (), degrees: bool = False
) -> tuple[Path, list[tuple[str, np.ndarray]]]:
    """The rows (image name, joint angles in radians) of a joints CSV and the folder its names are relative to:
    refused (before any model is loaded, where ``robots`` are named) where it is malformed or none of the images
    it names is there. A header's columns are found by the joints' names where ``robots`` share one list of them
    (``robloc.dataset.importer.read_joints``); ``degrees``: the file's angles are degrees."""
    from robloc.dataset.importer import read_joints

    rows = read_joints(path, joint_names=common_joint_names(robots), degrees=degrees)  # images relative to the CSV
    base = Path(path).parent
    if not any((base / name).is_file() for name, _ in rows):
        raise InputError(f"none of the {len(rows)} images {path} names is there (looked in {base}/)")
    return base, rows


def calibrate_files(
    loc: Localiser, joints_csv: str | Path, intrinsics: Intrinsics, sheet: str | Path, robot: str | None = None,
    silhouettes: bool = True, video: str | Path | None = None, degrees: bool = False,
) -> CalibrationRun:  # fmt: skip
    """``calibrate_images`` on the image files a joints CSV names (``joints_table``), each with its row's angles; a
    file that cannot be read is left out, said so, and the rest go on. Draws the contact sheet (``sheet``, a PNG)
    and, with ``video``, the overlay video (an MP4). ``degrees``: the CSV's angles are degrees."""
    from robloc.images import read_image

    robots = [robot] if robot else loc.robots
    base, rows = joints_table(joints_csv, robots, degrees)
    check_joint_angles(np.stack([q for _, q in rows]), robots, f"joints file {joints_csv}")

    def images():  # one at a time, twice (read, then drawn): a bag-sized folder is never held whole
        for name, q in rows:
            try:
                yield read_image(base / name), q, name
            except InputError as e:
                yield e, q, name

    cal = calibrate_images(loc, images(), intrinsics, robot, total=len(rows), silhouettes=silhouettes)
    drawn = write_contact_sheet(cal, images(), intrinsics, sheet, video=video)
    return CalibrationRun(cal, intrinsics, None, drawn)


def write_calibration(cal: Calibration, out: str | Path, camera_frame: str, base_frame: str) -> Path:
    out = Path(out)
    text = "# robloc calibrate: the camera's pose relative to the robot's base (parent: camera, child: base)\n"
    text += yaml.safe_dump(cal.to_yaml_dict(camera_frame, base_frame), sort_keys=False, width=200)
    with atomic_path(out) as tmp:
        tmp.write_text(text)
    return out


SHEET_FRAMES = 48  # a contact sheet shows at most this many images (spread evenly over a longer recording)
SHEET_WIDTH = 320  # each image's width there


def draw_calibration(
    rgb: np.ndarray, q: np.ndarray, cal: Calibration, frame: CalibrationFrame, intrinsics: Intrinsics, width: int
) -> np.ndarray:
    """One image (RGB, ``width`` wide) with the robot's outline drawn at the calibrated pose and its joint angles:
    green where the image was used, orange where it was left out (its reason written on it), and the image's own
    single-image pose's outline thin and white where it differs."""
    import cv2

    from robloc.render.silhouette import silhouette_renderer

    h, w = rgb.shape[:2]
    height = max(1, round(h * width / w))
    camera = intrinsics.scaled(w, h).scaled(width, height)
    view = np.ascontiguousarray(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA))
    renderer = silhouette_renderer(cal.robot)

    def outline(T: np.ndarray, colour: tuple[int, int, int], thickness: int) -> None:
        mask = renderer.render(q, T, camera).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(view, contours, -1, colour, thickness, cv2.LINE_AA)

    if frame.T_cam_base is not None:
        outline(frame.T_cam_base, (255, 255, 255), 1)
    outline(cal.T_cam_base, (60, 220, 60) if frame.used else (255, 150, 30), 2)
    lines = [Path(frame.source).name] + ([] if frame.used else [f"left out: {frame.reason}"])
    cv2.rectangle(view, (0, 0), (width - 1, 13 * len(lines) + 1), (0, 0, 0), -1)
    for k, line in enumerate(lines):
        cv2.putText(view, line[: width // 6], (3, 10 + 13 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1,
                    cv2.LINE_AA)  # fmt: skip
    return view


def write_contact_sheet(
    cal: Calibration, images: Iterable[tuple[np.ndarray, np.ndarray, str]], intrinsics: Intrinsics, out: str | Path,
    video: str | Path | None = None, fps: float = 10.0,
) -> Path:  # fmt: skip
    """The check a person looks at: every image (at most ``SHEET_FRAMES``, spread evenly) with the robot drawn at
    the calibrated pose (``draw_calibration``), in one PNG; ``images`` are the ones calibrated, in their order.
    With ``video``, every image so drawn at its own size, as an MP4 (a bag's overlay video)."""
    import cv2

    from robloc.fileio import write_image

    n = len(cal.frames)
    shown = set(np.linspace(0, n - 1, min(n, SHEET_FRAMES)).round().astype(int).tolist()) if n else set()
    tiles = []
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(atomic_path(video)) if video is not None else None
        writer = None
        try:
            for i, ((rgb, q, source), frame) in enumerate(zip(images, cal.frames, strict=False)):
                if isinstance(rgb, RoblocError) or source != frame.source:
                    continue
                q = np.asarray(q, np.float64)
                if i in shown:
                    tiles.append(draw_calibration(rgb, q, cal, frame, intrinsics, SHEET_WIDTH))
                if tmp is not None:
                    full = draw_calibration(rgb, q, cal, frame, intrinsics, rgb.shape[1])
                    if writer is None:
                        writer = _video_writer(tmp, video, full.shape[1], full.shape[0], fps)
                    writer.write(cv2.cvtColor(full, cv2.COLOR_RGB2BGR))
        finally:
            if writer is not None:
                writer.release()
    if not tiles:
        raise InputError("no image to draw the calibration on")
    cols = min(4, len(tiles))
    th = max(t.shape[0] for t in tiles)
    sheet = np.zeros((th * ((len(tiles) + cols - 1) // cols), cols * SHEET_WIDTH, 3), np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * th : r * th + tile.shape[0], c * SHEET_WIDTH : (c + 1) * SHEET_WIDTH] = tile
    out = Path(out)
    write_image(out, sheet)
    return out


def _video_writer(tmp: Path, path: str | Path, width: int, height: int, fps: float):
    import cv2

    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise InputError(f"--video {path}: OpenCV cannot write an MP4 video there")
    return writer
