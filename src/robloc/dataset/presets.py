"""Generation presets: the paper's nine recordings, a free-moving camera, the free camera in a cluttered lab by
day (what real photographs of robot cells show), and a tiny set for tests.

A preset is a ``GeneratorConfig``; the frame plan (which frame shows which robot in which recording) and the
splits follow from the config and the seed alone, before anything is rendered.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from robloc.camera import Intrinsics
from robloc.dataset.families import Families
from robloc.errors import InputError
from robloc.render.randomise import RandomisationConfig
from robloc.robots import ROBOT_NAMES, load_robot

# Table I of the paper: (recording, robot, frames).
PAPER_RECORDINGS = (
    ("rec1", "ur3", 211),
    ("rec2", "ur3", 252),
    ("rec3", "ur3", 463),
    ("rec4", "ur5", 252),
    ("rec5", "ur5", 756),
    ("rec6", "ur5", 1512),
    ("rec7", "ur10", 112),
    ("rec8", "ur10", 278),
    ("rec9", "ur10", 514),
)
PRESETS = ("paper", "recording", "freecam", "lab", "workcell", "tiny")
FIXED_CAMERA_PRESETS = ("paper", "recording")  # a tripod per recording: --motion and --looks apply
RECORDINGS_PER_ROBOT = 3  # the recording preset's (one of each robot held out by its "recording" split)
RECORDING_FRAMES = 400  # frames a recording, where --frames does not say
# the recording preset's changes while a camera records: its lights swing by up to 30 %, a person walks through
# about 15 % of its frames (``RandomisationConfig.light_drift``, ``people_passing``)
RECORDING_LIGHT_DRIFT = 0.3
RECORDING_PEOPLE = 0.15


@dataclass
class CameraRanges:
    """Where a free camera may be: around a look-at point near the robot (degrees, metres)."""

    azimuth: tuple[float, float] = (0.0, 360.0)
    elevation: tuple[float, float] = (0.0, 70.0)
    distance: tuple[float, float] = (1.0, 4.0)
    roll: tuple[float, float] = (-10.0, 10.0)
    target_jitter: float = 0.3  # look-at point: up to this far from the middle of the robot's workspace
    min_height: float = 0.3  # above the floor


# What a close look's crop can be around (``CropConfig.focus``); a distal crop's side is DISTAL_SCALE times the
# longer side of its focus box (``robloc.camera.focus_box``, at least FOCUS_MIN_SHARE of the keypoints' extent).
FOCI = ("robot", "distal")
DISTAL_SCALE = (1.3, 2.2)


@dataclass
class CropConfig:
    """The close look's training views: each frame is the robot's box in the preset's camera, squared and
    jittered the way a finder's boxes are wrong, rendered directly at ``size`` with the crop camera
    (``Intrinsics.crop``) instead of cropped from a big frame."""

    size: int = 160
    scale: tuple[float, float] = (1.05, 1.6)  # the crop's side / the robot box's longer side
    shift: float = 0.15  # the crop's centre moves up to this share of its side, each axis
    # A crop that zooms in cannot show more detail than the camera it is cut from: render it, take it down to the
    # source camera's pixel density and back up (bilinear), as inference's warp does.
    native_resolution: bool = True
    # Where the crop reaches beyond the frame's image, inference's warp shows PAD_GREY (nothing was seen there):
    # paint it so and take it out of the mask. Off by default, so data sets made before it keep their meta.json.
    pad_outside: bool = False
    # What the crop is around: "robot", the robot's box (what a finder sees); "distal", the box around the robot's
    # distal keypoints (``Robot.distal_keypoints``, grown to FOCUS_MIN_SHARE of the keypoints' extent:
    # ``robloc.camera.focus_box``), a closer look at the wrist where the keypoints lie close together. Data sets
    # made before this knob keep their meta.json.
    focus: str = "robot"


@dataclass
class Recording:
    name: str
    robot: str
    frames: int


@dataclass
class GeneratorConfig:
    """Everything that decides a data set's content, but the seed. Stored whole in meta.json."""

    preset: str
    robots: tuple[str, ...] = ROBOT_NAMES  # names, or description files' paths (``load_robot``)
    frames: int = 0
    image_size: tuple[int, int] = (512, 424)
    camera_mode: str = "per_frame"  # or "per_recording" (a fixed tripod per recording, as in the paper)
    recordings: list[Recording] = field(default_factory=list)
    camera: CameraRanges = field(default_factory=CameraRanges)
    # Tripod distance to the robot per robot type (fixed cameras), metres. None: each robot's description's for
    # this preset (``Robot.tripod_distance``; the URs' 1-3.5 m depending on their size), filled in on creation.
    tripod_distance: dict[str, tuple[float, float]] | None = None
    tripod_elevation: tuple[float, float] = (10.0, 40.0)
    # Joint angles drawn within these (radians). None: the robots' descriptions' sampling limits
    # (``Robot.sampling_limits``; a UR's shoulder lift kept above the base), filled in on creation where every robot
    # of the config has the same; robots with limits of their own keep None and are drawn within theirs.
    q_low: tuple[float, ...] | None = None
    q_high: tuple[float, ...] | None = None
    min_in_view: float = 0.7  # share of the robot's surface that must project into the image
    min_mask_fraction: float = 0.002  # and of the image the visible robot must cover
    split: str = "frame"  # "paper": random 80/20 + held-out recordings; "frame": train/val/test by frame
    split_fractions: tuple[float, ...] = (0.8, 0.1, 0.1)
    randomisation: RandomisationConfig = field(default_factory=RandomisationConfig)
    backgrounds_sha256: str | None = None  # which photos, if any (their folder may differ between machines)
    crop: CropConfig | None = None  # close-look views of the robot instead of whole frames (stage 2's data)
    # How a recording's joints move (per_recording cameras): "sines", every joint along an incommensurate sine;
    # or "stepped", the paper's words (Section II): a robot program steps the joints through their ranges in
    # nested loops, a frame saved after each move (``stepped_counts``, ``stepped_pose``).
    motion: str = "sines"
    # What a stepped recording does where the program's next pose collides or leaves the view: "redraw", the
    # joints after the shoulder drawn at random instead (such frames have no neighbour a step away); or "skip",
    # the program goes on to its next move: the recording is the reachable poses of a grid grown until it has
    # enough, a frame after each move (``FrameMaker._stepped_program``). Data sets made before this knob keep
    # their meta.json.
    blocked_moves: str = "redraw"
    # Share of frames drawn like the others but rendered without the robot (its tool and any other arm): an
    # empty mask, the label ``robot_visible`` false. What a network learns to answer "no robot" from
    # (robloc.train.losses).
    no_robot: float = 0.0
    # How a recording's looks change (per_recording cameras): "per_frame", surfaces, lights, the robot's colours
    # and the camera's effects drawn anew for every frame (the surroundings' layout stays); or "per_recording",
    # drawn once per recording (the camera's settings and noise too), as a real lab's stay while the robot moves.
    # Data sets made before this knob keep their meta.json.
    looks: str = "per_frame"
    # Which side of the held-out scene families the frames are drawn from (robloc.dataset.families): None, every
    # family. Its restrictions are written into the knobs above; data sets made before it keep their meta.json.
    families: Families | None = None

    def __post_init__(self) -> None:
        if self.blocked_moves not in BLOCKED_MOVES:
            raise InputError(f"blocked_moves must be one of {', '.join(BLOCKED_MOVES)}, got {self.blocked_moves!r}")
        # what the robots' descriptions say, written into the config (and so into meta.json) where it is one
        # thing for all of them: a data set records the ranges it was drawn from
        robots = [load_robot(r) for r in dict.fromkeys([*self.robots, *(r.robot for r in self.recordings)])]
        if self.tripod_distance is None:
            self.tripod_distance = {r.name: r.tripod_distance(self.preset) for r in robots}
        if self.q_low is None and self.q_high is None:
            limits = {r.sampling_limits.tobytes(): r.sampling_limits for r in robots}
            if len(limits) == 1:
                low, high = next(iter(limits.values())).T
                self.q_low, self.q_high = tuple(low.tolist()), tuple(high.tolist())

    def joint_range(self, robot) -> tuple[np.ndarray, np.ndarray]:
        """The range ``robot``'s joint angles are drawn from: the config's, else its description's (both
        ``(n_joints,)``)."""
        if self.q_low is not None and len(self.q_low) == robot.n_joints:
            return np.asarray(self.q_low), np.asarray(self.q_high)
        if self.q_low is not None:
            raise InputError(f"the config's joint ranges have {len(self.q_low)} values; {robot.name} has "
                             f"{robot.n_joints} joints ({', '.join(robot.joint_names)})")  # fmt: skip
        low, high = robot.sampling_limits.T
        return low, high

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.kinect_v2().scaled(*self.image_size)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["randomisation"] = self.randomisation.to_dict()  # knobs newer than a data set are left out while off
        if d["crop"] is None:  # data sets made before crops existed keep their meta.json
            del d["crop"]
        else:
            if not d["crop"]["pad_outside"]:  # and those made before this knob
                del d["crop"]["pad_outside"]
            if d["crop"]["focus"] == "robot":  # ... and this one
                del d["crop"]["focus"]
        if d["motion"] == "sines":  # and those made before stepped recordings
            del d["motion"]
        if d["blocked_moves"] == "redraw":  # and those made before blocked moves could be skipped
            del d["blocked_moves"]
        if d["no_robot"] == 0.0:  # and those made before frames without the robot
            del d["no_robot"]
        if d["looks"] == "per_frame":  # and those made before a recording's looks could stay
            del d["looks"]
        if self.families is None:  # and those made before scene families
            del d["families"]
        else:
            d["families"] = self.families.to_dict()
        d["intrinsics"] = self.intrinsics.to_dict()
        return json_safe(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GeneratorConfig:
        d = dict(d)
        d.pop("intrinsics", None)
        d["robots"] = tuple(d["robots"])
        d["image_size"] = tuple(d["image_size"])
        d["recordings"] = [Recording(**r) for r in d["recordings"]]
        d["camera"] = CameraRanges(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["camera"].items()})
        d["tripod_distance"] = {k: tuple(v) for k, v in d["tripod_distance"].items()}
        for k in ("tripod_elevation", "q_low", "q_high", "split_fractions"):
            d[k] = None if d.get(k) is None else tuple(d[k])
        d["randomisation"] = RandomisationConfig.from_dict(d["randomisation"])
        if d.get("families") is not None:
            d["families"] = Families.from_dict(d["families"])
        if d.get("crop") is not None:
            d["crop"] = CropConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["crop"].items()})
        return cls(**d)


def json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return round(float(obj), 12)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


MOTIONS = ("sines", "stepped")
BLOCKED_MOVES = ("redraw", "skip")
LOOKS = ("per_frame", "per_recording")


def stepped_counts(frames: int, n_joints: int) -> tuple[int, ...]:
    """Steps per joint of a nested sweep with at least ``frames`` poses, as even as can be (the inner joints
    take the fewer steps, every joint at least two): the program's first ``frames`` poses are the recording."""
    k = [max(2, math.ceil(frames ** (1.0 / n_joints) - 1e-9))] * n_joints
    for j in reversed(range(n_joints)):  # drop steps from the inner joints while enough poses remain
        while k[j] > 2 and math.prod(k) // k[j] * (k[j] - 1) >= frames:  # every joint moves: 2 steps at least
            k[j] -= 1
    return tuple(k)


def stepped_pose(
    index: int, counts: tuple[int, ...], offsets: np.ndarray, low: np.ndarray, high: np.ndarray
) -> np.ndarray:
    """Pose ``index`` of a nested sweep (the first joint the outer loop): grid step per joint in reflected
    order, so that each move turns one joint by one step, as a program that sweeps back and forth does;
    step i of a joint of k steps is at ``low + (high - low) * (i + offset) / k``."""
    steps, inner = [], math.prod(counts)
    for k in counts:
        inner //= k
        digit = (index // inner) % k
        if (index // (inner * k)) % 2:  # the loop outside this one is on an odd pass: this one runs back
            digit = k - 1 - digit
        steps.append(digit)
    t = (np.asarray(steps, dtype=np.float64) + offsets) / np.asarray(counts, dtype=np.float64)
    return low + (high - low) * t


def preset_config(
    name: str,
    frames: int | None = None,
    size: tuple[int, int] | None = None,
    crop: int | None = None,
    motion: str | None = None,
    no_robot: float | None = None,
    focus: str | None = None,
    looks: str | None = None,
    robots: tuple[str, ...] | None = None,
    families: Families | None = None,
    recordings: int | None = None,
    camera: dict[str, tuple[float, float]] | None = None,
) -> GeneratorConfig:
    """The named preset, with ``frames`` and ``size`` overriding its defaults; ``crop`` (a side in pixels) makes
    it the close look's data: robot-centred crops of the preset's frames at their camera's ``size`` (``focus``
    "distal": crops around the robot's distal keypoints instead, ``CropConfig.focus``); ``looks`` (paper) whether a
    recording's looks change with every frame (``GeneratorConfig.looks``); ``robots`` (names or description
    files, ``load_robot``) instead of the preset's UR3, UR5 and UR10, each robot's ranges from its description;
    ``families`` one side of the held-out scene families (``Families.apply``); ``recordings`` (recording) how many
    recordings, the robots taking turns; ``camera`` a free camera's ranges (``CameraRanges`` fields: elevation,
    roll, azimuth, distance, each (low, high)) instead of the preset's, for views it does not draw."""
    _check_options(name, frames, crop, motion, focus)
    if recordings is not None and (name != "recording" or recordings < 1):
        raise InputError("--recordings is the recording preset's number of recordings: at least 1"
                         if name == "recording" else "--recordings is for the recording preset")  # fmt: skip
    cfg = _recording(frames, robots, recordings) if name == "recording" else _PRESET_MAKERS[name](frames)
    if robots:
        if name == "paper":
            raise InputError("--robot: the paper preset is its own recordings' robots; choose recording, freecam, "
                             "lab, workcell or tiny for another robot")  # fmt: skip
        keypoints = {tuple(load_robot(r).keypoint_names) for r in robots}
        if len(keypoints) > 1:
            raise InputError(
                f"--robot: the robots of one data set share one keypoint list, these have {len(keypoints)}"
            )
        # the ranges come from the new robots' descriptions (None: filled in anew)
        cfg = replace(cfg, robots=tuple(robots), q_low=None, q_high=None, tripod_distance=None)
    if size is not None:
        cfg = replace(cfg, image_size=size)
    if motion is not None:  # blocked moves are a stepped program's: a sine recording has none
        cfg = replace(cfg, motion=motion, blocked_moves=cfg.blocked_moves if motion == "stepped" else "redraw")
    if looks is not None:
        cfg = _with_looks(cfg, looks)
    if crop is not None:
        distal = focus == "distal"
        cfg = replace(
            cfg, crop=CropConfig(size=crop, scale=DISTAL_SCALE, focus="distal") if distal else CropConfig(size=crop)
        )
    if no_robot is not None:
        if not 0.0 <= no_robot <= 1.0:
            raise InputError(f"--no-robot is a share of frames: between 0 and 1, got {no_robot}")
        cfg = replace(cfg, no_robot=float(no_robot))
    if camera:
        cfg = replace(cfg, camera=_camera_ranges(cfg, camera))
    if families is not None:
        cfg = families.apply(cfg)
    return cfg


CAMERA_LIMITS = {"elevation": (-90.0, 90.0), "roll": (-180.0, 180.0), "azimuth": (-360.0, 720.0),
                 "distance": (0.2, 20.0)}  # fmt: skip


def _camera_ranges(cfg: GeneratorConfig, ranges: dict[str, tuple[float, float]]) -> CameraRanges:
    """The preset's free-camera ranges with ``ranges`` instead (each checked against ``CAMERA_LIMITS``)."""
    if cfg.camera_mode != "per_frame":
        raise InputError(f"--elevation / --roll: the {cfg.preset} preset's cameras stand on tripods; choose "
                         "freecam, lab, workcell or tiny")  # fmt: skip
    for name, (lo, hi) in ranges.items():
        if name not in CAMERA_LIMITS:
            raise InputError(f"no camera range {name!r} (known: {', '.join(CAMERA_LIMITS)})")
        a, b = CAMERA_LIMITS[name]
        if not (a <= lo <= hi <= b):
            raise InputError(f"--{name} must be LOW,HIGH with {a:g} <= LOW <= HIGH <= {b:g}, got {lo:g},{hi:g}")
    return replace(cfg.camera, **{k: (float(lo), float(hi)) for k, (lo, hi) in ranges.items()})


def _check_options(name: str, frames: int | None, crop: int | None, motion: str | None, focus: str | None) -> None:
    """Refuse the options ``preset_config`` cannot make a preset with, before anything is made."""
    if focus is not None and focus not in FOCI:
        raise InputError(f"--crop-focus must be one of {', '.join(FOCI)}, got {focus!r}")
    if focus is not None and crop is None:
        raise InputError("--crop-focus is for close-look data: give --crop too")
    if crop is not None and crop < 16:
        raise InputError(f"--crop must be at least 16 pixels, got {crop}")
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}: choose one of {', '.join(PRESETS)}")
    if motion is not None and motion not in MOTIONS:
        raise InputError(f"--motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
    if motion is not None and name not in FIXED_CAMERA_PRESETS:
        raise InputError("--motion is for recordings with a fixed camera: the paper and recording presets")
    if frames is not None and frames < 1:
        raise InputError(f"--frames must be at least 1, got {frames}")


def _with_looks(cfg: GeneratorConfig, looks: str) -> GeneratorConfig:
    if looks not in LOOKS:
        raise InputError(f"--looks must be one of {', '.join(LOOKS)}, got {looks!r}")
    if cfg.camera_mode != "per_recording":
        raise InputError("--looks is for recordings with a fixed camera: the paper and recording presets")
    return replace(cfg, looks=looks)


# -- the presets, each from its frames (None: its own number) -------------------------------------------------
def _paper(frames: int | None) -> GeneratorConfig:
    """Table I's nine recordings, each from a tripod of its own; ``frames`` scales them alike."""
    recordings = [Recording(n, r, f) for n, r, f in PAPER_RECORDINGS]
    if frames is not None:  # keep the nine recordings and their proportions
        total = sum(r.frames for r in recordings)
        recordings = [replace(r, frames=max(1, round(r.frames * frames / total))) for r in recordings]
    # the tripods: each robot's description's distances for "paper", near enough that the robot covers about the
    # seed's "6-17 % of the whole image" (Section III-B): 9 % mean, where the descriptions' default 1-3.5 m gave
    # 2 % (docs/paper-reproduction.md, "Is it the image scale?")
    return _tripods("paper", recordings, RandomisationConfig(occluder_probability=0.15))


def _recording(
    frames: int | None, robots: tuple[str, ...] | None = None, recordings: int | None = None
) -> GeneratorConfig:
    """Fixed cameras for any robot (``robots``, else the URs): the paper's kind of recording (a tripod per
    recording, a robot program stepping the joints, the looks kept while the robot moves) in the `lab` preset's
    rooms, its light drifting and people walking through, three recordings per robot (or ``recordings``, the
    robots taking turns), each robot's tripod distances its description's."""
    robots = tuple(robots or ROBOT_NAMES)
    lab = _lab_by_day(occluder_probability=0.15, light_drift=RECORDING_LIGHT_DRIFT, people_passing=RECORDING_PEOPLE)
    return _tripods("recording", _recordings_of(robots, frames, recordings), lab, robots)


def _tripods(
    preset: str, recordings: list[Recording], randomisation: RandomisationConfig, robots: tuple[str, ...] = ROBOT_NAMES
) -> GeneratorConfig:
    """Recordings from a tripod each, as the paper's: split its way (the random 80/20 and a recording per robot
    held out), most of the robot in view."""
    return GeneratorConfig(
        preset=preset,
        robots=robots,
        camera_mode="per_recording",
        recordings=recordings,
        frames=sum(r.frames for r in recordings),
        split="paper",
        min_in_view=0.85,
        randomisation=randomisation,
        # the joints as Section II moves them (measured against the sines: docs/paper-reproduction.md)
        motion="stepped",
        # a robot program steps over the moves it cannot make: every frame one of the program's poses
        blocked_moves="skip",
        # a real lab's looks stay while its robot moves (measured against per-frame looks: "Is it the looks?")
        looks="per_recording",
    )


def _recordings_of(
    robots: tuple[str, ...] | list[str], frames: int | None, recordings: int | None = None
) -> list[Recording]:
    """``RECORDINGS_PER_ROBOT`` recordings of each robot (names or description files) in the robots' order, or
    ``recordings`` of them with the robots taking turns; ``frames`` (default ``RECORDING_FRAMES`` a recording)
    shared out as evenly as they go."""
    if recordings is None:
        robots_of = [r for r in robots for _ in range(RECORDINGS_PER_ROBOT)]
    else:
        robots_of = sorted((robots[i % len(robots)] for i in range(recordings)), key=list(robots).index)
    n = len(robots_of)
    total = frames if frames is not None else RECORDING_FRAMES * n
    if total < n:
        raise InputError(f"--frames: the recording preset makes {n} recordings; give at least {n} frames")
    counts = [total // n + (i < total % n) for i in range(n)]
    names = [load_robot(r).name for r in robots_of]
    return [Recording(f"{name}-{names[:i].count(name) + 1}", r, counts[i])
            for i, (r, name) in enumerate(zip(robots_of, names, strict=True))]  # fmt: skip


def _freecam(frames: int | None) -> GeneratorConfig:
    return GeneratorConfig(preset="freecam", frames=frames or 20_000)


def _lab_by_day(**more: Any) -> RandomisationConfig:
    """The free camera's randomisation in a cluttered lab by day: open racks, bright windows, mobile bases."""
    return RandomisationConfig(
        racks=(0, 2),
        window_probability=0.4,
        support_weights=(0.15, 0.2, 0.25, 0.4),  # floor, pedestal, table, cart: mobile bases are common
        max_props=40,
        **more,
    )


def _lab(frames: int | None) -> GeneratorConfig:
    return GeneratorConfig(preset="lab", frames=frames or 20_000, randomisation=_lab_by_day())


def _workcell(frames: int | None) -> GeneratorConfig:
    """The lab, and what real robots carry and stand among: a tool on the flange, another arm in the room."""
    cell = _lab_by_day(tool_probability=0.6, twin_probability=0.35)
    return GeneratorConfig(preset="workcell", frames=frames or 20_000, randomisation=cell)


def _tiny(frames: int | None) -> GeneratorConfig:
    return GeneratorConfig(preset="tiny", frames=frames or 24, image_size=(128, 106), min_mask_fraction=0.001)


# each preset from its frames; `recording` (``_recording``) takes its robots too, for they are its recordings
_PRESET_MAKERS = {
    "paper": _paper,
    "freecam": _freecam,
    "lab": _lab,
    "workcell": _workcell,
    "tiny": _tiny,
}


@dataclass(frozen=True)
class PlannedFrame:
    id: int
    robot: str
    recording: str
    recording_index: int  # which recording (-1 for per-frame cameras)
    index: int  # frame number within its recording


def frame_plan(cfg: GeneratorConfig) -> list[PlannedFrame]:
    """Which robot and recording each frame id belongs to."""
    if cfg.camera_mode == "per_recording":
        plan, fid = [], 0
        for r_index, rec in enumerate(cfg.recordings):
            for k in range(rec.frames):
                plan.append(PlannedFrame(fid, rec.robot, rec.name, r_index, k))
                fid += 1
        return plan
    n = len(cfg.robots)
    # types balanced: frame i shows robot i mod n
    return [PlannedFrame(i, cfg.robots[i % n], cfg.preset, -1, i) for i in range(cfg.frames)]


def recordings_summary(cfg: GeneratorConfig) -> list[dict[str, Any]]:
    if cfg.camera_mode == "per_recording":
        return [{"name": r.name, "robot": load_robot(r.robot).name, "frames": r.frames} for r in cfg.recordings]
    counts = {load_robot(robot).name: 0 for robot in cfg.robots}  # by name, where a robot was given by path
    for f in frame_plan(cfg):
        counts[load_robot(f.robot).name] += 1
    return [{"name": cfg.preset, "robot": robot, "frames": c} for robot, c in counts.items()]


def make_splits(cfg: GeneratorConfig, seed: int) -> dict[str, dict[str, list[int]]]:
    """The data set's splits: for the paper, its random 80/20 over all frames and a split holding out one whole
    recording per robot; otherwise train/val/test by frame."""
    plan = frame_plan(cfg)
    ids = np.array([f.id for f in plan])
    rng = np.random.default_rng([seed, 7_000_001])
    order = rng.permutation(ids)
    if cfg.split == "paper":
        n_train = round(0.8 * len(ids))
        random = {"train": sorted(order[:n_train].tolist()), "test": sorted(order[n_train:].tolist())}
        held_out = []
        for robot in dict.fromkeys(r.robot for r in cfg.recordings):
            names = [r.name for r in cfg.recordings if r.robot == robot]
            held_out.append(names[int(rng.integers(len(names)))])
        recording = {
            "train": [f.id for f in plan if f.recording not in held_out],
            "test": [f.id for f in plan if f.recording in held_out],
        }
        return {"random": random, "recording": recording}
    fractions = np.asarray(cfg.split_fractions, dtype=np.float64)
    bounds = np.round(np.cumsum(fractions / fractions.sum()) * len(ids)).astype(int)
    parts = np.split(order, bounds[:-1])
    return {"frame": {name: sorted(p.tolist()) for name, p in zip(("train", "val", "test"), parts, strict=False)}}
