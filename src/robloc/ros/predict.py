"""`robloc predict recording.bag`: every chosen image of a bag through the localiser, with the camera's intrinsics
from its ``camera_info`` and, given a ``joint_states`` topic, the joint angles at each image's time (every frame
then a hand-eye calibration). Out: a JSON line per frame and an answers bag (``robloc.ros.answers``).

A bad frame in the middle (an encoding robloc cannot take, joint states too far in time, a bag that breaks off)
stops the run with one line; the frames before it are written, nothing is lost.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.infer.api import Localiser
from robloc.infer.files import overlay_prediction, summary_line
from robloc.infer.track import Tracker, TrackSettings
from robloc.robots import load_robot
from robloc.ros import JOINT_TOLERANCE_S
from robloc.ros.answers import AnswerBag, default_answer_path
from robloc.ros.bags import CAMERA_INFO, COMPRESSED, IMAGE, JOINT_STATE, Bag, JointStates


@dataclass
class BagOptions:
    """How to read a bag and where its answers go (the ``robloc predict`` / ``calibrate`` options)."""

    image_topic: str | None = None
    camera_info_topic: str | None = None
    joint_states_topic: str | None = None
    joint_prefix: str | None = None
    joint_tolerance_s: float = JOINT_TOLERANCE_S
    every: int = 1
    start_s: float | None = None
    end_s: float | None = None
    bag_out: str | Path | None = None
    base_frame: str = "robloc_base"
    camera_frame: str | None = None

    def __post_init__(self) -> None:
        if self.every < 1:
            raise InputError(f"--every must be at least 1, got {self.every}")
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise InputError(f"--end ({self.end_s:g} s) must come after --start ({self.start_s:g} s)")
        if self.joint_tolerance_s <= 0:
            raise InputError(f"--joint-tolerance must be positive, got {self.joint_tolerance_s:g}")


def open_inputs(
    bag: Bag, opts: BagOptions, intrinsics: Intrinsics | None, joint_names: list[str] | None
) -> tuple[str, Intrinsics, JointStates | None]:
    """The image topic, the camera (``intrinsics`` if given, else the bag's camera_info) and the joint states."""
    image_topic = bag.topic("image", (IMAGE, COMPRESSED), opts.image_topic, "--image-topic")
    if image_topic is None:
        raise InputError(f"{bag.path} has no image topic; its topics: {', '.join(sorted(bag.topics)) or 'none'}")
    if intrinsics is None:
        info = opts.camera_info_topic
        if info is None:  # the camera_info beside the image topic, as camera drivers publish it
            beside = image_topic.rsplit("/", 1)[0] + "/camera_info"
            info = beside if bag.topics.get(beside) == CAMERA_INFO else None
        info = bag.topic("camera_info", (CAMERA_INFO,), info, "--camera-info-topic")
        if info is None:
            raise InputError(f"{bag.path} has no camera_info topic: give the camera's intrinsics with --intrinsics")
        intrinsics, distorted = bag.intrinsics(info, rectified="rect" in image_topic.rsplit("/", 1)[-1])
        if distorted:
            print(
                f"robloc: note: {info} has lens distortion; robloc takes images as a pinhole camera's, so a "
                "rectified image topic (image_rect_color) is the better input",
                file=sys.stderr,
            )
    states = None
    if opts.joint_states_topic is not None:
        bag.topic("joint_states", (JOINT_STATE,), opts.joint_states_topic, "--joint-states-topic")
        if joint_names is None:
            raise InputError("joint states need the robot's joint names: say which robot it is with --robot")
        states = bag.joint_states(opts.joint_states_topic, joint_names, opts.joint_prefix)
    return image_topic, intrinsics, states


def robot_joint_names(loc: Localiser, robot: str | None) -> list[str] | None:
    """The joint names to find in joint_states: the named robot's, or those all the model's robots share."""
    names = {tuple(load_robot(r).joint_names) for r in ([robot] if robot else loc.robots)}
    return list(names.pop()) if len(names) == 1 else None


def predict_bag(
    loc: Localiser,
    path: str | Path,
    out: str | Path,
    opts: BagOptions,
    intrinsics: Intrinsics | None = None,
    fit: bool = True,
    robot: str | None = None,
    view: Any = None,
    track: TrackSettings | None = None,
) -> tuple[Path, Path]:
    """Run on a bag; returns (the JSON-lines file, the answers bag). ``view`` (a ``RerunView``): in 3D too.
    ``track``: the images followed from one to the next (``robloc.infer.track``) instead of each read anew."""
    tracker = Tracker(loc, track, robot) if track is not None else None
    path, out = Path(path), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines_path = out / f"{path.stem if path.is_file() else path.name}.jsonl"
    answers_path = Path(opts.bag_out) if opts.bag_out else default_answer_path(path, out)
    with Bag(path) as bag:
        joint_names = robot_joint_names(loc, robot)
        topic, K, states = open_inputs(bag, opts, intrinsics, joint_names)
        total = (bag.count(topic) + opts.every - 1) // opts.every
        done, failure = 0, None
        tmp_lines = lines_path.with_name(f".{lines_path.name}.partial")
        with AnswerBag(answers_path, opts.base_frame, opts.camera_frame) as answers, tmp_lines.open("w") as lines:
            bar = tqdm(total=total, unit="frame", desc=path.name)
            try:
                for image in bag.images(topic, opts.every, opts.start_s, opts.end_s):
                    q = None
                    if states is not None:
                        q = states.at(image.stamp_ns, opts.joint_tolerance_s)
                        if q is None:
                            raise InputError(
                                f"image {image.index} of {topic} (t = {image.stamp_ns / 1e9:.3f} s) has no joint "
                                f"state within {opts.joint_tolerance_s:g} s: raise --joint-tolerance"
                            )
                    if tracker is not None:
                        p = tracker(image.rgb, K, joint_angles=q)
                    else:
                        p = loc.predict(image.rgb, K, joint_angles=q, fit=fit, robot=robot)
                    p.source = f"{path.name}:{topic}:{image.index}"
                    record = {"frame": image.index, "stamp_ns": image.stamp_ns, **p.to_json()}
                    lines.write(json.dumps(record) + "\n")
                    answers.write(image, p, overlay_prediction(image.rgb, p), states.names if states else joint_names)
                    if view is not None:
                        view.log(view.next_step(), image.rgb, p, time_ns=image.stamp_ns)
                    done += 1
                    bar.update()
                    bar.set_postfix_str(summary_line(str(image.index), p)[:60])
            except InputError as e:
                failure = e
            finally:
                bar.close()
        tmp_lines.replace(lines_path)
    if failure is not None:
        raise InputError(f"{failure} ({done} frames before it are in {lines_path} and {answers_path})")
    if done == 0:
        raise InputError(f"{path}: no image of {topic} between --start and --end")
    print(f"{path.name}: {done} frames; wrote {lines_path} and {answers_path}")
    return lines_path, answers_path
