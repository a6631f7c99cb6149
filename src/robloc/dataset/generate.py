"""Generating a synthetic data set: fast (worker processes), reproducible (each frame follows from the seed and
its id alone) and crash-safe (a frame counts as done only when all its files are whole; run the same command
again and it goes on where it stopped).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import shutil
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from robloc.camera import Intrinsics, focus_box, look_at, points_box, square_box, transform_points
from robloc.dataset.format import (
    META,
    PARTS,
    SPLITS,
    DatasetWriter,
    make_meta,
    read_labels,
    read_meta,
    write_frame,
    write_labels,
)
from robloc.dataset.presets import (
    GeneratorConfig,
    PlannedFrame,
    frame_plan,
    make_splits,
    recordings_summary,
    stepped_counts,
    stepped_pose,
)
from robloc.errors import InputError, RoblocError
from robloc.fileio import atomic_path, folder_lock, write_json
from robloc.groundtruth import frame_labels
from robloc.render.randomise import (
    Room,
    SceneRandomiser,
    Walk,
    bright_windows,
    camera_effects,
    composite_backdrop,
    light_drift,
    sample_room,
    sample_walks,
)
from robloc.render.renderer import Renderer
from robloc.render.sample import orbit_eye
from robloc.render.textures import PhotoLibrary
from robloc.robots import Robot, load_robot
from robloc.robots.meshes import surface_points
from robloc.warp import PAD_GREY, canonical_warp, map_pixels

MAX_ATTEMPTS = 40  # scene draws per frame at each step of RELAXATIONS (a valid frame is found within a few)
# Where MAX_ATTEMPTS draws of a frame find no valid scene (none shows any of the robot), the frame is drawn on from
# a sub-stream of its seed, never given up, each step more lenient: the recording's surroundings drawn again for
# this frame alone (a tripod's lab keeps them otherwise; a free camera's frames draw their own anyway), then no
# surroundings (the room's support and floor, the backdrop photo). Deterministic: the same bytes with any workers.
RELAXATIONS = ("as drawn", "own surroundings", "no surroundings")
# What the same config and seed render changes when this does: it enters meta.json (and so meta_hash), so a data
# set made before is not continued with frames of another look, nor read from a decode cache made of it. The ranges
# drawn from are the config's own (RandomisationConfig and its shape groups, in meta.json when changed): bump this
# for a change of how the code draws from them. 2: props and tool parts posed from their own turn
# (docs/datasets.md); data sets without it are 1. 3: a fixed camera's recording whose looks stay keeps its backdrop
# photo and its windows' daylight (and the exposure chosen for it) in every frame, as its room's other looks. 4: ...
# and its props' looks where the robot passes through one of them (hidden for that frame, it drew nothing, and
# every prop and texture after it drew another look: a room that changed while the camera recorded).
GENERATOR_VERSION = 4
PROGRAM_CHUNK = 256  # a stepped program's poses checked at once
MAX_TRIPODS = 20  # tripods drawn for a stepped recording that must reach its frames' poses
# a sine recording's joints sweep at these frequencies (incommensurate, so the joints combine), a robot with n joints
# the first n; more joints than listed is a description this generator does not know how to sweep
SWEEP_FREQUENCIES = (1.0, 1.37, 1.71, 2.23, 2.89, 3.41, 3.97, 4.53, 5.09)
_SURFACE_POINTS_PER_LINK = 60
# A stepped program that steps over blocked moves grows its grid until it has its recording's frames, up to this
# many times its first grid's poses (the near tripods' UR3 reaches one in eleven): less is a preset's error.
MAX_PROGRAM_GROWTH = 64


class GenerationError(RoblocError):
    """A frame could not be made within the preset's limits."""


@dataclass
class _RecordingSetup:
    room: Room
    T_cam_base: np.ndarray
    frequencies: np.ndarray
    phases: np.ndarray
    step: float
    points_of_interest: np.ndarray
    counts: tuple[int, ...] | None = None  # stepped motion: steps per joint
    offsets: np.ndarray | None = None  # stepped motion: where in its first step each joint's grid starts
    program: np.ndarray | None = None  # stepped motion, blocked moves skipped: the recording's poses, in order
    walks: tuple[Walk, ...] = ()  # people walking through the view (``people_passing``)
    light: np.ndarray | None = None  # each frame's light, a share of the recording's (``light_drift``)


class FrameMaker:
    """Makes the frames of one data set in one process, with one renderer per robot built on first use."""

    def __init__(self, cfg: GeneratorConfig, seed: int, photos: PhotoLibrary | None = None):
        self.cfg = cfg
        self.seed = seed
        # the held-out scene families' share of the photos (robloc.dataset.families)
        self.photos = cfg.families.photos(photos) if photos is not None and cfg.families is not None else photos
        self.intrinsics = cfg.intrinsics  # the camera of the frames (crops are cut from its view)
        c = cfg.crop
        # crops: one renderer of the crop size, its camera changed per frame
        self.render_intrinsics = self.intrinsics.crop((-0.5, -0.5, 0.5, 0.5), c.size) if c else self.intrinsics
        self._half_fov = math.atan(self.intrinsics.width / 2 / self.intrinsics.fx)  # where people walk through
        self._scenes: dict[str, tuple[Renderer, SceneRandomiser, dict[int, np.ndarray]]] = {}
        self._recordings: dict[int, _RecordingSetup] = {}
        self.relaxed: Counter[str] = Counter()  # frames (and recordings' tripods) that needed RELAXATIONS' steps

    def close(self) -> None:
        for renderer, _, _ in self._scenes.values():
            renderer.close()
        self._scenes.clear()

    def _scene(self, robot: Robot) -> tuple[Renderer, SceneRandomiser, dict[int, np.ndarray]]:
        if robot.name not in self._scenes:
            rcfg = self.cfg.randomisation
            renderer = Renderer(robot, self.render_intrinsics, rcfg.scene_config())
            points = surface_points(robot, _SURFACE_POINTS_PER_LINK, renderer.scene_config.face_budget)
            self._scenes[robot.name] = (renderer, SceneRandomiser(renderer, rcfg, self.photos), points)
        return self._scenes[robot.name]

    # -- pieces of a frame -------------------------------------------------------------------------------------
    def _surface_px(self, robot: Robot, points: dict[int, np.ndarray], q: np.ndarray, T_cam_base: np.ndarray,
                    poses: tuple[np.ndarray, np.ndarray] | None = None):  # fmt: skip
        """Pixels of the robot's sampled surface at pose q ``(n_joints,)`` or many ``(N, n_joints)`` (``poses``:
        their ``Robot.frame_poses``, where known)."""
        R, p = robot.frame_poses(q) if poses is None else poses
        world = np.concatenate(
            [p[..., i, None, :] + pts @ np.swapaxes(R[..., i, :, :], -1, -2) for i, pts in points.items()], axis=-2
        )
        return self.intrinsics.project(transform_points(T_cam_base, world))

    def view_share(self, robot: Robot, points: dict[int, np.ndarray], q: np.ndarray, T_cam_base: np.ndarray) -> float:
        """Share of the robot's surface (sampled mesh vertices) that projects into the image."""
        px = self._surface_px(robot, points, q, T_cam_base)
        return float(self.intrinsics.in_image(px).mean())

    def crop_camera(
        self, rng: np.random.Generator, robot: Robot, points, q: np.ndarray, T_cam_base: np.ndarray
    ) -> tuple[Intrinsics, np.ndarray]:
        """The close look's camera for one view, and the robot's box in the frame's camera it was made from: the
        box around the robot's surface inside the image (what a finder sees), squared, scaled and shifted."""
        c = self.cfg.crop
        if c.focus == "distal":  # around the wrist's keypoints: a closer look at the chain's far end
            kp = self.intrinsics.project(transform_points(T_cam_base, robot.keypoints(q)))
            box = focus_box(kp, robot.distal_keypoints)
        else:
            px = self._surface_px(robot, points, q, T_cam_base)
            box = points_box(px[self.intrinsics.in_image(px)])
        square = square_box(box, scale=rng.uniform(*c.scale), min_side=4.0)
        side = square[2] - square[0]
        square = square + np.tile(rng.uniform(-c.shift, c.shift, 2) * side, 2)
        return self.intrinsics.crop(square, c.size), box

    def _free_pose(self, rng: np.random.Generator, renderer: Renderer) -> np.ndarray | None:
        lo, hi = self.cfg.joint_range(renderer.robot)
        for _ in range(30):
            q = rng.uniform(lo, hi)
            renderer.set_pose(q)
            if not renderer.in_contact():
                return q
        return None

    def _free_camera(
        self, rng: np.random.Generator, robot: Robot, points, q: np.ndarray, randomiser: SceneRandomiser
    ) -> np.ndarray | None:
        c = self.cfg.camera
        for _ in range(20):
            target = np.array([0.0, 0.0, 0.3 * robot.reach]) + rng.uniform(-1, 1, 3) * c.target_jitter
            eye = orbit_eye(target, rng.uniform(*c.azimuth), rng.uniform(*c.elevation), rng.uniform(*c.distance))
            if eye[2] < randomiser.floor_z + c.min_height or randomiser.inside_prop(eye):
                continue
            T = look_at(eye, target, roll=math.radians(rng.uniform(*c.roll)))
            if self.view_share(robot, points, q, T) >= self.cfg.min_in_view:
                return T
        return None

    def _recording(self, index: int, robot: Robot) -> _RecordingSetup:
        if index not in self._recordings:
            for tripod in range(MAX_TRIPODS):
                try:
                    self._recordings[index] = self._draw_recording(index, robot, tripod)
                    break
                except GenerationError:
                    if tripod == MAX_TRIPODS - 1:
                        raise
                    self.relaxed["another tripod"] += 1
        return self._recordings[index]

    def _draw_recording(self, index: int, robot: Robot, tripod: int) -> _RecordingSetup:
        """Recording ``index``'s lab, tripod and motion; ``tripod`` > 0: drawn again from a sub-stream, where
        the first tripod's stepped program could not reach its frames' poses."""
        rng = np.random.default_rng([self.seed, 1_000_003, index, *([tripod] if tripod else [])])
        cfg = self.cfg
        room = sample_room(rng, cfg.randomisation)
        dist = rng.uniform(*cfg.tripod_distance.get(robot.name, robot.tripod_distance(cfg.preset)))
        target = np.array([0.0, 0.0, 0.3 * robot.reach]) + rng.uniform(-0.15, 0.15, 3)
        eye = orbit_eye(target, rng.uniform(0, 360), rng.uniform(*cfg.tripod_elevation), dist)
        eye[2] = max(eye[2], -room.height + 0.5)
        T = look_at(eye, target, roll=math.radians(rng.uniform(-3, 3)))
        n = robot.n_joints  # SWEEP_FREQUENCIES' first n, in a recording's own order
        if n > len(SWEEP_FREQUENCIES):
            raise GenerationError(f"{robot.name} has {n} joints; a recording's sines sweep at most "
                                  f"{len(SWEEP_FREQUENCIES)} (SWEEP_FREQUENCIES)")  # fmt: skip
        frequencies = rng.permutation(np.array(SWEEP_FREQUENCIES[:n]))
        phases = rng.uniform(0, 2 * np.pi, n)
        rec = cfg.recordings[index]
        step = rng.uniform(0.7, 1.3) / max(1, rec.frames)  # a recording-specific step along the sweep
        mid = self._sweep(robot, frequencies, phases, 0.5)
        setup = _RecordingSetup(room, T, frequencies, phases, step, robot.keypoints(mid))
        if cfg.motion == "stepped":  # drawn after the rest: sine recordings keep their draws
            setup.counts = stepped_counts(rec.frames, n)
            setup.offsets = rng.uniform(0.0, 1.0, n)
            if cfg.blocked_moves == "skip":
                setup.counts, setup.program = self._stepped_program(setup, rec.frames, robot)
        # what changes while the camera records, from a stream of its own (the draws above stay as they were)
        changes = np.random.default_rng([self.seed, 2_000_047, index])
        rcfg = cfg.randomisation
        setup.walks = tuple(sample_walks(changes, rcfg.people, rcfg.people_passing, rec.frames))
        setup.light = light_drift(changes, rcfg.light_drift, rec.frames)
        return setup

    def _reachable(self, robot: Robot, q: np.ndarray, T_cam_base: np.ndarray, camera: bool = True) -> bool:
        """Whether a recording can show pose q: no contact (itself, the floor), the camera outside the robot
        (``camera``; a redrawn pose is checked without it, as before it existed, so older data sets keep their
        draws), and enough of it in view."""
        renderer, _, points = self._scene(robot)
        renderer.set_pose(q)
        return (
            not renderer.in_contact()
            and (not camera or renderer.link_around_camera(q, T_cam_base) is None)
            and self.view_share(robot, points, q, T_cam_base) >= self.cfg.min_in_view
        )

    def _reachable_many(self, robot: Robot, qs: np.ndarray, T_cam_base: np.ndarray) -> np.ndarray:
        """``_reachable`` (with the camera) of many poses ``(N, n_joints)`` at once: the geometric checks for
        all of them together, the contacts only where those pass."""
        renderer, _, points = self._scene(robot)
        poses = robot.frame_poses(qs)
        share = self.intrinsics.in_image(self._surface_px(robot, points, qs, T_cam_base, poses)).mean(axis=-1)
        ok = (share >= self.cfg.min_in_view) & ~renderer.camera_inside_robot(poses, T_cam_base)
        for i in np.flatnonzero(ok):
            renderer.set_pose(qs[i])
            ok[i] = not renderer.in_contact()
        return ok

    def _stepped_program(self, rec: _RecordingSetup, frames: int, robot: Robot) -> tuple[tuple[int, ...], np.ndarray]:
        """A recording whose program steps over the moves it cannot make: the nested sweep's reachable poses in
        the program's order, a frame saved after each move, on the smallest grid that has ``frames`` of them
        (``stepped_counts``'s, the joint with the fewest steps given one more until it does); the program stops
        at the recording's last frame. The same in every worker: the surroundings earlier frames placed are
        taken away (only the room's own support and floor stay) while it is checked, as when a frame's pose
        is."""
        _, randomiser, _ = self._scene(robot)
        randomiser.set_room(rec.room)
        lo, hi = self.cfg.joint_range(robot)
        counts = list(stepped_counts(frames, len(lo)))
        limit = MAX_PROGRAM_GROWTH * math.prod(counts)
        while math.prod(counts) <= limit:
            program, total = [], math.prod(counts)
            for start in range(0, total, PROGRAM_CHUNK):  # the program's poses in order, checked a chunk at once
                poses = np.array([stepped_pose(i, tuple(counts), rec.offsets, lo, hi)
                                  for i in range(start, min(total, start + PROGRAM_CHUNK))])  # fmt: skip
                program.extend(poses[self._reachable_many(robot, poses, rec.T_cam_base)])
                if len(program) >= frames:
                    return tuple(counts), np.asarray(program[:frames])
            counts[int(np.argmin(counts))] += 1  # the outermost of the joints with the fewest steps
        raise GenerationError(
            f"a stepped recording of {robot.name} reaches fewer than {frames} poses from its tripod on a grid "
            f"{MAX_PROGRAM_GROWTH} times its first: loosen the preset's limits"
        )

    def _sweep(self, robot: Robot, frequencies: np.ndarray, phases: np.ndarray, t: float) -> np.ndarray:
        """Every joint through its range, in combination: incommensurate sines over the sampling range."""
        lo, hi = self.cfg.joint_range(robot)
        return lo + (hi - lo) * (0.5 + 0.5 * np.sin(2 * np.pi * frequencies * t + phases))

    def _sweep_pose(self, rec: _RecordingSetup, k: int, rng: np.random.Generator, robot: Robot) -> np.ndarray | None:
        """Frame k's pose on the recording's sweep (t = k * step). Where that pose collides or leaves the view,
        the programmed motion would have gone round: keep the sweep's joints before ``Robot.redraw_from`` (a UR's
        base and shoulder) and redraw the rest, and failing that, redraw every joint."""
        if rec.program is not None:  # reachable by construction
            return rec.program[k].copy()
        lo, hi = self.cfg.joint_range(robot)
        if rec.counts is not None:
            q_sweep = stepped_pose(k, rec.counts, rec.offsets, lo, hi)
        else:
            q_sweep = self._sweep(robot, rec.frequencies, rec.phases, k * rec.step)
        for attempt in range(60):
            q = q_sweep.copy()
            if attempt:
                first = robot.redraw_from if attempt < 30 else 0
                q[first:] = rng.uniform(lo[first:], hi[first:])
            if self._reachable(robot, q, rec.T_cam_base, camera=False):
                return q
        return None

    # -- a whole frame -------------------------------------------------------------------------------------------
    def make(self, planned: PlannedFrame) -> tuple[np.ndarray, np.ndarray, dict[str, Any], int]:
        """(rgb, mask, label record, JPEG quality) of one planned frame."""
        cfg, rcfg = self.cfg, self.cfg.randomisation
        robot = load_robot(planned.robot)
        renderer, randomiser, points = self._scene(robot)
        rng = np.random.default_rng([self.seed, planned.id])
        per_recording = cfg.camera_mode == "per_recording"
        rec = self._recording(planned.recording_index, robot) if per_recording else None
        # without the robot: a draw of its own, so that the other frames of a data set stay as they were
        hidden = cfg.no_robot > 0 and np.random.default_rng([self.seed, 3_000_017, planned.id]).uniform() < cfg.no_robot
        best = None  # (mask fraction, frame, labels): what to keep if no draw reaches min_mask_fraction
        # a recording whose looks stay: surfaces, lights and the camera's effects drawn once for all its frames
        steady = rec is not None and cfg.looks == "per_recording"
        looks_rng = np.random.default_rng([self.seed, 2_000_029, planned.recording_index]) if steady else rng
        effects_rng = np.random.default_rng([self.seed, 2_000_039, planned.recording_index]) if steady else rng
        # ... and what shows through the room (the backdrop's photo, the windows' daylight and the exposure the
        # camera chose for it): a fixed camera's background does not change while its robot moves
        backdrop_rng = np.random.default_rng([self.seed, 2_000_041, planned.recording_index]) if steady else rng
        windows_rng = np.random.default_rng([self.seed, 2_000_043, planned.recording_index]) if steady else rng
        for attempt in range(MAX_ATTEMPTS * len(RELAXATIONS)):
            relax = attempt // MAX_ATTEMPTS
            if attempt % MAX_ATTEMPTS == 0 and best is not None and best[0] > 0.0:
                break  # the draws so far show the robot: keep the best of them
            room = rec.room if rec else sample_room(rng, rcfg)
            randomiser.set_room(room)
            if rec:
                q = self._sweep_pose(rec, planned.index, rng, robot)
                if q is None:
                    continue
                T = rec.T_cam_base
                # a static lab: the same surroundings in every frame of a recording (relaxed: this frame's own)
                stream = [planned.recording_index] if relax == 0 else [4_000_037, planned.id, attempt]
                geometry_rng = np.random.default_rng([self.seed, 2_000_003, *stream])
                interest = rec.points_of_interest
            else:
                q = self._free_pose(rng, renderer)
                if q is None:
                    continue
                T = self._free_camera(rng, robot, points, q, randomiser)
                if T is None:
                    continue
                geometry_rng, interest = rng, robot.keypoints(q)
            renderer.set_pose(q)
            randomiser.place_surroundings(geometry_rng, room, T, interest, robot.reach, bare=relax >= 2)
            randomiser.set_looks(looks_rng, steady=steady)
            if rec is not None:  # a fixed camera's recording: its light drifting, people walking through
                if steady and rcfg.light_drift > 0:
                    randomiser.dim_lights(float(rec.light[planned.index]))
                for walk in rec.walks:
                    if walk.shows(planned.index):
                        randomiser.place_person(walk, planned.index, T, self._half_fov, robot.reach)
            K, box = self.crop_camera(rng, robot, points, q, T) if cfg.crop else (self.intrinsics, None)
            try:
                frame = renderer.render(q, T, K)
            except InputError:  # the camera ended up inside the robot: draw again
                continue
            labels = frame_labels(robot, q, T, K, frame)
            if best is None or labels.mask_fraction > best[0]:
                # the scene is chosen as for a frame with the robot (same cameras, same framing), then drawn
                # again without it while its looks are still set
                shown = renderer.render(q, T, K, robot=False) if hidden else frame
                best = (labels.mask_fraction, frame, labels, K, box, shown, relax)
            if labels.mask_fraction >= cfg.min_mask_fraction:
                break
        if best is None or best[0] == 0.0:  # not even the robot alone in its room: the preset cannot show it
            raise GenerationError(
                f"no draw of frame {planned.id} shows the robot, even without surroundings "
                f"({MAX_ATTEMPTS * len(RELAXATIONS)} draws): the preset's cameras cannot see it; please report it"
            )
        _, with_robot, labels, K, box, frame, relaxed = best
        if relaxed:  # the draw kept needed a step of RELAXATIONS
            self.relaxed[RELAXATIONS[relaxed]] += 1
        rgb = composite_backdrop(frame.rgb, frame.depth, backdrop_rng, self.photos)
        robot_pixels = with_robot.mask & np.isfinite(with_robot.depth)  # the windows stay behind where it would be
        far = float(with_robot.depth[robot_pixels].max()) if robot_pixels.any() else None
        rgb = bright_windows(rgb, frame.depth, frame.mask, windows_rng, rcfg, far)
        zoom = K.fx / self.intrinsics.fx
        if cfg.crop and cfg.crop.native_resolution and zoom > 1.0:
            # the sensor's own pixels: noise and blur happen there, then the crop is sampled up from them
            size = rgb.shape[1]
            small = cv2.resize(rgb, (max(4, round(size / zoom)),) * 2, interpolation=cv2.INTER_AREA)
            rgb = cv2.resize(camera_effects(small, effects_rng, rcfg), (size, size), interpolation=cv2.INTER_LINEAR)
        else:
            rgb = camera_effects(rgb, effects_rng, rcfg)
        mask = frame.mask
        if cfg.crop and cfg.crop.pad_outside:
            rgb, mask = _pad_outside(rgb, mask, K, self.intrinsics)
        quality = int(rng.integers(rcfg.jpeg_quality[0], rcfg.jpeg_quality[1] + 1))
        record = labels.to_json()
        del record["keypoint_names"]  # in meta.json, once
        if hidden:  # the labels say where the robot would be; the image and its mask have none of it
            record["robot_visible"] = False
            record["mask_fraction"] = 0.0
            record["occluded"] = [True] * len(record["occluded"])  # no keypoint is seen
        if cfg.crop:  # the crop's own camera, and the robot's box in the frame's camera it was cut from
            record["intrinsics"] = K.to_dict()
            record["box"] = np.round(box, 3).tolist()
        return rgb, mask, {"recording": planned.recording, **record}, quality


def _pad_outside(rgb: np.ndarray, mask: np.ndarray, crop: Intrinsics, source: Intrinsics):
    """The crop as a user's image would give it: PAD_GREY and no robot where it reaches beyond the source image."""
    h, w = mask.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    inside = source.in_image(map_pixels(np.stack([u, v], -1), canonical_warp(source, crop)))
    if inside.all():
        return rgb, mask
    rgb = rgb.copy()
    rgb[~inside] = PAD_GREY
    return rgb, mask & inside


# -- running it -----------------------------------------------------------------------------------------------
def parse_shard(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise InputError(f"--shard must look like K/N (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= k < n:
        raise InputError(f"--shard {text}: need 0 <= K < N")
    return k, n


def dataset_meta(
    cfg: GeneratorConfig, seed: int, photos: PhotoLibrary | None, shard: tuple[int, int] | None
) -> dict[str, Any]:
    robot0 = load_robot(cfg.robots[0])
    return make_meta(
        preset=cfg.preset,
        seed=seed,
        robots=list(dict.fromkeys(load_robot(f.robot).name for f in frame_plan(cfg))),  # names, not paths
        keypoint_names=robot0.keypoint_names,
        intrinsics=cfg.intrinsics,
        image_size=(cfg.crop.size, cfg.crop.size) if cfg.crop else None,
        frames=cfg.frames,
        recordings=recordings_summary(cfg),
        config=cfg.to_dict(),
        backgrounds=None if photos is None else {"photos": len(photos), "sha256": cfg.backgrounds_sha256},
        shard=shard,
        generator=GENERATOR_VERSION,
    )


_WORKER: dict[str, Any] = {}


def _init_worker(cfg_dict: dict, seed: int, photos_dir: str | None, root: str, threads: int) -> None:
    os.environ["LP_NUM_THREADS"] = str(threads)  # Mesa's rasteriser threads, before any GL context exists
    photos = PhotoLibrary(photos_dir) if photos_dir else None
    _WORKER["maker"] = FrameMaker(GeneratorConfig.from_dict(cfg_dict), seed, photos)
    _WORKER["root"] = Path(root)


def _work(planned: PlannedFrame) -> int:
    rgb, mask, record, quality = _WORKER["maker"].make(planned)
    write_frame(_WORKER["root"], planned.id, rgb, mask, record, quality)
    return planned.id


def generate(
    cfg: GeneratorConfig,
    out: str | Path,
    seed: int = 0,
    workers: int = 1,
    photos_dir: str | Path | None = None,
    shard: tuple[int, int] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Generate (or finish) the data set ``cfg`` with ``seed`` in ``out``; returns ``out``. One run at a time in
    ``out`` (``folder_lock``)."""
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    with folder_lock(out, "generate"):
        return _generate(cfg, Path(out), seed, workers, photos_dir, shard, overwrite, progress)


def _generate(
    cfg: GeneratorConfig, out: Path, seed: int, workers: int, photos_dir: str | Path | None,
    shard: tuple[int, int] | None, overwrite: bool, progress: bool,
) -> Path:  # fmt: skip
    photos = PhotoLibrary(photos_dir) if photos_dir else None
    if photos is not None and cfg.backgrounds_sha256 is None:
        cfg = replace(cfg, backgrounds_sha256=photos.content_hash())
    meta = dataset_meta(cfg, seed, photos, shard)
    writer = DatasetWriter(out, meta, overwrite=overwrite)
    if writer.already_complete:  # the same command again on a finished data set: nothing to do
        return writer.root
    plan = frame_plan(cfg)
    if shard is not None:
        plan = [f for f in plan if f.id % shard[1] == shard[0]]
    todo = [f for f in plan if not writer.is_done(f.id)]
    bar = tqdm(total=len(plan), initial=len(plan) - len(todo), unit="frame", desc=f"{cfg.preset}", disable=not progress)
    try:
        if workers == 1 or len(todo) <= 1:
            maker = FrameMaker(cfg, seed, photos)
            try:
                for f in todo:
                    rgb, mask, record, quality = maker.make(f)
                    write_frame(writer.root, f.id, rgb, mask, record, quality)
                    bar.update()
            finally:
                maker.close()
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            args = (cfg.to_dict(), seed, str(photos_dir) if photos_dir else None, str(writer.root), threads)
            with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=args) as pool:
                for _ in pool.imap_unordered(_work, todo, chunksize=4):
                    bar.update()
    finally:
        bar.close()
    splits = make_splits(cfg, seed) if shard is None else None
    writer.finalize([f.id for f in plan], splits)
    return writer.root


def merge_shards(shard_dirs: list[str | Path], out: str | Path, overwrite: bool = False) -> Path:
    """Join the shards of one data set (``--shard K/N`` runs) into the data set a single run would have made."""
    if not shard_dirs:
        raise InputError("give the shard folders to merge")
    metas = [read_meta(Path(d)) for d in shard_dirs]
    for d, m in zip(shard_dirs, metas, strict=True):
        if m.get("shard") is None:
            raise InputError(f"{d} is not a shard (it was not made with --shard)")
        if not m.get("complete"):
            raise InputError(f"shard {d} is not complete: run its generate command again")
    core = [{k: v for k, v in m.items() if k != "shard"} for m in metas]
    if any(c != core[0] for c in core[1:]):
        raise InputError("the shards were made with different configs or seeds; they cannot be merged")
    n = metas[0]["shard"][1]
    ks = sorted(m["shard"][0] for m in metas)
    if ks != list(range(n)):
        missing = sorted(set(range(n)) - set(ks))
        raise InputError(f"shards of {n}: have {ks}; missing {missing or 'none'}, or some given twice")
    meta = {**metas[0], "shard": None, "complete": False}  # same keys in the same order as a single run
    cfg = GeneratorConfig.from_dict(meta["config"])
    writer = DatasetWriter(out, meta, overwrite=overwrite)
    records = []
    for d in shard_dirs:
        d = Path(d)
        for r in read_labels(d):
            for key in ("rgb", "mask"):
                with atomic_path(writer.root / r[key]) as tmp:
                    shutil.copyfile(d / r[key], tmp)
            records.append(r)
    records.sort(key=lambda r: r["id"])
    if [r["id"] for r in records] != [f.id for f in frame_plan(cfg)]:
        raise InputError("the shards' frames do not add up to the whole data set")
    write_labels(writer.root, records)
    write_json(writer.root / SPLITS, make_splits(cfg, meta["seed"]))
    write_json(writer.root / META, {**meta, "complete": True})
    shutil.rmtree(writer.root / PARTS, ignore_errors=True)
    return writer.root
