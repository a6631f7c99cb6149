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
from robloc.ros.bags import Bag
from robloc.ros.messages import stamp_ns
from robloc.ros.predict import BagOptions, open_inputs
from robloc.ros.tf import read_tf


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
        chosen, skipped = [], 0  # first pass: which images, their angles and camera poses (no pixels kept)
        start, stop = bag.window(opts.start_s, opts.end_s)
        for index, (t, msg, _) in enumerate(bag.messages(topic, start, stop), bag.count_before(topic, start)):
            if index % opts.every:
                continue
            stamp = stamp_ns(msg.header) or t
            q = states.at(stamp, opts.joint_tolerance_s)
            if q is None:
                skipped += 1
                continue
            T = fixed if fixed is not None else tree.lookup(tf_frames[0], tf_frames[1], stamp)
            chosen.append((index, q, T))
        if not chosen:
            raise InputError(f"no image of {topic} has a joint state within {opts.joint_tolerance_s:g} s")
        if skipped:
            print(f"robloc: note: {skipped} images had no joint state within {opts.joint_tolerance_s:g} s: left out",
                  file=sys.stderr)  # fmt: skip
        wanted = {index: (q, T) for index, q, T in chosen}

        def frames():
            for image in bag.images(topic, opts.every, opts.start_s, opts.end_s):
                if image.index in wanted:
                    q, T = wanted[image.index]
                    yield f"{topic}:{image.index}", image.rgb, q, T

        config = {
            "source": {"bag": path.name, "image_topic": topic, "joint_states_topic": opts.joint_states_topic,
                       "camera_pose": f"extrinsics {Path(extrinsics).name}" if extrinsics else f"tf {tf_frames}"},
            "frames": [index for index, _, _ in chosen],
        }  # fmt: skip
        return write_recording(
            robot, K, frames(), len(chosen), path.stem or path.name, config, out, overwrite, progress
        )
