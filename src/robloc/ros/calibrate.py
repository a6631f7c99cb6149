"""`robloc calibrate` over a ROS bag: the images of one topic, each with the joint state nearest in time, read and
fitted together into one camera pose (``robloc.infer.calibrate``), the robot drawn at it over the images."""

from __future__ import annotations

import sys
from pathlib import Path

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.infer.api import Localiser
from robloc.infer.calibrate import CalibrationRun, calibrate_images, write_contact_sheet
from robloc.ros.bags import Bag, message_time
from robloc.ros.predict import BagOptions, open_inputs, robot_joint_names


def calibrate_bag(
    loc: Localiser, path: str | Path, opts: BagOptions, sheet: str | Path, intrinsics: Intrinsics | None = None,
    robot: str | None = None, silhouettes: bool = True, video: str | Path | None = None,
) -> CalibrationRun:  # fmt: skip
    """Calibrate from the bag at ``path``: its images (``opts``' topic, every, start and end) that have a joint
    state within ``opts.joint_tolerance_s`` (the others left out, said so); the camera ``intrinsics`` or the bag's
    camera_info; the camera's frame its images' header names. The bag is read twice (once to calibrate, once to
    draw ``sheet`` and the ``video``), keeping no image beyond the one at hand."""
    if opts.joint_states_topic is None:
        raise InputError("calibrating from a bag needs its joint angles: give --joint-states-topic")
    with Bag(path) as bag:
        topic, K, states = open_inputs(bag, opts, intrinsics, robot_joint_names(loc, robot))
        timed, seen = [], 0  # one pass, keeping no pixels: which images have a joint state close in time
        for i, t, msg, _ in bag.chosen(topic, opts.every, opts.start_s, opts.end_s):
            seen += 1
            if states.at(message_time(msg, t), opts.joint_tolerance_s) is not None:
                timed.append((i, str(msg.header.frame_id)))
        if not timed:
            raise InputError(f"no image of {topic} has a joint state within {opts.joint_tolerance_s:g} s")
        if seen > len(timed):
            print(f"robloc: note: {seen - len(timed)} images had no joint state within "
                  f"{opts.joint_tolerance_s:g} s: left out", file=sys.stderr)  # fmt: skip
        keep = {i for i, _ in timed}

        def images():
            return (
                (im.rgb, states.at(im.stamp_ns, opts.joint_tolerance_s), f"{topic}:{im.index}")
                for im in bag.images(topic, opts.every, opts.start_s, opts.end_s)
                if im.index in keep
            )

        cal = calibrate_images(loc, images(), K, robot, total=len(timed), silhouettes=silhouettes)
        drawn = write_contact_sheet(cal, images(), K, sheet, video=video)
    return CalibrationRun(cal, K, timed[0][1] or None, drawn)
