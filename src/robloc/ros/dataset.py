"""A real ROS recording as a robloc data set (``robloc dataset import --bag``): each chosen image with the joint
angles at its time (``joint_states``) and the camera pose, either one fixed calibration (``--extrinsics``, for
example what ``robloc calibrate`` wrote) or the bag's own TF between the camera's and the base's frames
(``--tf-frames``); labels and masks made from the robot model the paper's way (``robloc.dataset.importer``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from robloc.camera import Intrinsics
from robloc.dataset.importer import read_extrinsics, write_recording
from robloc.errors import InputError
from robloc.robots import load_robot
from robloc.ros.bags import Bag, message_time
from robloc.ros.predict import BagOptions, open_inputs
from robloc.ros.tf import TfGap, read_tf


def import_bag(
    path: str | Path,
    robot_name: str,
    out: str | Path,
    opts: BagOptions,
    intrinsics: Intrinsics | None = None,
    extrinsics: str | Path | None = None,
    tf_frames: tuple[str, str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Import a bag's images as a data set; images without a joint state close in time are left out (said)."""
    if (extrinsics is None) == (tf_frames is None):
        raise InputError("a bag import needs the camera pose: --extrinsics FILE or --tf-frames CAMERA BASE")
    if opts.joint_states_topic is None:
        raise InputError("a bag import needs the joint angles: give --joint-states-topic")
    path = Path(path)
    robot = load_robot(robot_name)
    with Bag(path) as bag:
        topic, K, states = open_inputs(bag, opts, intrinsics, robot.joint_names)
        fixed = read_extrinsics(extrinsics) if extrinsics is not None else None
        tree = read_tf(bag) if tf_frames is not None else None
        chosen, no_joints, no_tf = [], 0, 0  # first pass: which images, their angles and poses (no pixels kept)
        for index, t, msg, _ in bag.chosen(topic, opts.every, opts.start_s, opts.end_s):
            stamp = message_time(msg, t)
            q = states.at(stamp, opts.joint_tolerance_s)
            if q is None:
                no_joints += 1
                continue
            if fixed is not None:
                T = fixed
            else:
                try:
                    T = tree.lookup(tf_frames[0], tf_frames[1], stamp)
                except TfGap:
                    no_tf += 1
                    continue
            chosen.append((index, q, T))
        if not chosen:
            raise InputError(
                f"no image of {topic} has a joint state within {opts.joint_tolerance_s:g} s"
                + ("" if fixed is not None else " and a camera pose in the bag's TF")
            )
        for n, what in ((no_joints, "no joint state within the tolerance"), (no_tf, "no TF sample close in time")):
            if n:
                print(f"robloc: note: {n} images had {what}: left out", file=sys.stderr)
        wanted = {index: (q, T) for index, q, T in chosen}

        def frames():
            for image in bag.images(topic, opts.every, opts.start_s, opts.end_s):
                if image.index in wanted:
                    q, T = wanted[image.index]
                    yield f"{topic}:{image.index}", image.rgb, q, T

        config = {
            "source": {"bag": path.name, "image_topic": topic, "joint_states_topic": opts.joint_states_topic,
                       "camera_pose": {"extrinsics": Path(extrinsics).name} if extrinsics else {"tf": list(tf_frames)}},
            "frames": [index for index, _, _ in chosen],
        }  # fmt: skip
        return write_recording(
            robot, K, frames(), len(chosen), path.stem or path.name, config, out, overwrite, progress
        )
