"""Importing a real recording: images, joint states and a calibrated camera, labelled the way the paper made
its ground truth (encoders + hand-eye calibration + robot model), into the same data set format."""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from robloc.camera import Intrinsics, check_transform
from robloc.dataset.format import DatasetWriter, make_meta
from robloc.dataset.presets import json_safe
from robloc.errors import InputError
from robloc.fileio import folder_lock, read_json
from robloc.groundtruth import frame_labels
from robloc.images import image_size, read_image
from robloc.render.renderer import Renderer
from robloc.render.scene import SceneConfig
from robloc.robots import Robot, load_robot, warn_if_degrees, warn_if_radians


def read_extrinsics(path: str | Path) -> np.ndarray:
    """``T_cam_base`` from YAML: ``T_cam_base: [[4x4]]``, ``{rows: 4, cols: 4, data: [16]}``, or
    ``translation: [x, y, z]`` with ``rotation`` as a quaternion ``[x, y, z, w]`` (the robot base in the camera)."""
    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text())
    except OSError as e:
        raise InputError(f"cannot read extrinsics file {path}: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise InputError(f"extrinsics file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if isinstance(d, dict) and "T_cam_base" in d:
        d = d["T_cam_base"]
    try:
        if isinstance(d, dict) and "data" in d:
            T = np.asarray(d["data"], dtype=np.float64).reshape(4, 4)
        elif isinstance(d, dict) and "translation" in d:
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(np.asarray(d.get("rotation", d.get("quaternion")), float)).as_matrix()
            T[:3, 3] = np.asarray(d["translation"], dtype=np.float64)
        else:
            T = np.asarray(d, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"extrinsics file {path}: cannot read a 4x4 T_cam_base ({e})") from None
    try:
        return check_transform(T, "T_cam_base")
    except InputError as e:
        raise InputError(f"extrinsics file {path}: {e}") from None


# what a header may call the images' column
IMAGE_COLUMNS = ("image", "images", "file", "filename", "file_name", "path", "image_file", "frame")


def read_joints(
    path: str | Path, joint_names: Sequence[str] | None = None, degrees: bool = False
) -> list[tuple[str, np.ndarray]]:
    """Rows of ``image,<joint angles>`` with or without a header line (a first row whose angles are not all numbers
    is one; a first row of numbers is data). The angles are radians, or degrees with ``degrees``; without a
    header the first column names the image file and the rest are the joints in the robot's order (as many as
    ``joint_names`` has; None: as many as the rows have). With a header and ``joint_names`` (the robot's), the
    columns are found by name in any order (``joint_columns``): a column named as in ``IMAGE_COLUMNS`` holds the
    images (else the first), other columns (a time stamp) are left alone; a header that names none of the joints
    is taken in the robot's order. A bad row is an error that names its line; angles that look like the other
    unit are warned about."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            rows = [(n, r) for n, r in enumerate(csv.reader(f), 1) if any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"cannot read joints file {path}: {getattr(e, 'strerror', None) or e}") from None
    n_joints = len(joint_names) if joint_names is not None else None
    header: list[str] | None = None
    columns: list[int] | None = None  # the image's column, then each joint's; None: in order (no header)
    if rows and _numbers(rows[0][1][1:]) is None:  # a header line
        header = rows.pop(0)[1]
        columns = joint_columns(header, joint_names, f"joints file {path}") if joint_names is not None else None
        if columns is None:  # the joints in the robot's order, the images' column where the header says
            if n_joints is not None and len(header) != n_joints + 1:
                raise InputError(f"joints file {path}: header has {len(header)} columns, need image + {n_joints} "
                                 "joints (or the joints' names in the header)")  # fmt: skip
            image = _image_column(header)
            columns = [image] + [i for i in range(len(header)) if i != image]
        n_joints = len(columns) - 1
    if not rows:
        raise InputError(f"joints file {path} has no rows of image,<joint angles>")
    if n_joints is None:
        n_joints = len(rows[0][1]) - 1
    if n_joints < 1:
        raise InputError(f"joints file {path} line {rows[0][0]}: need an image name and its joint angles")
    width = len(header) if header is not None else n_joints + 1
    columns = columns or list(range(width))
    out = []
    for n, row in rows:
        if len(row) != width:
            how = ", as the header" if width != n_joints + 1 else (f": {', '.join(joint_names)}" if joint_names else "")
            raise InputError(f"joints file {path} line {n}: {len(row)} columns, need {width} (image + {n_joints} "
                             f"joint angles{how})")  # fmt: skip
        cells = [row[c] for c in columns[1:]]
        q = _numbers(cells)
        if q is None:
            raise InputError(f"joints file {path} line {n}: joint angles must be numbers, got {cells}")
        if not np.all(np.isfinite(q)):
            raise InputError(f"joints file {path} line {n}: joint angles must be finite")
        name = row[columns[0]].strip()
        if not name:
            raise InputError(f"joints file {path} line {n}: the image column must name the image")
        out.append((name, q))
    table = np.stack([q for _, q in out])
    if degrees:
        warn_if_radians(table, f"joints file {path} (--degrees)")
        return [(name, np.radians(q)) for name, q in out]
    warn_if_degrees(table, f"joints file {path}")
    return out


def joint_columns(header: Sequence[str], joint_names: Sequence[str], what: str) -> list[int] | None:
    """Where a header's image and each joint's column are (image first, then ``joint_names``'s order), or None
    where the header names none of the joints (the columns are then taken in order). A joint's column is the one
    whose name is the joint's, or ends with it after a prefix (``ur10_shoulder_pan_joint``), with or without a
    ``_joint`` at the end; a joint with no column or several is refused, naming what the header has."""
    cells = [_joint_key(c) for c in header]
    found: list[int | None] = []
    for name in joint_names:
        key = _joint_key(name)
        hits = [i for i, c in enumerate(cells) if c == key or c.endswith(("_" + key, "/" + key))]
        if len(hits) > 1:
            exact = [i for i in hits if cells[i] == key]
            hits = exact if len(exact) == 1 else hits
        if len(hits) > 1:
            raise InputError(f"{what}: the header has several columns for joint {name} "
                             f"({', '.join(header[i] for i in hits)})")  # fmt: skip
        found.append(hits[0] if hits else None)
    if all(i is None for i in found):
        return None
    missing = [n for n, i in zip(joint_names, found, strict=True) if i is None]
    if missing:
        raise InputError(f"{what}: the header names no column for {', '.join(missing)} (it has "
                         f"{', '.join(header)}; the robot's joints: {', '.join(joint_names)})")  # fmt: skip
    taken = set(found)
    image = _image_column([c if i not in taken else "" for i, c in enumerate(header)])
    if image in taken:
        raise InputError(f"{what}: the header's first column is a joint ({header[image]}): name the images' "
                         f"column one of {', '.join(IMAGE_COLUMNS)}")  # fmt: skip
    return [image] + [i for i in found if i is not None]


def _image_column(header: Sequence[str]) -> int:
    """The first column a header calls the images' (``IMAGE_COLUMNS``), else the first."""
    named = [i for i, c in enumerate(header) if c.strip().lower() in IMAGE_COLUMNS]
    return named[0] if named else 0


def _joint_key(name: str) -> str:
    key = name.strip().lower()
    return key[: -len("_joint")] if key.endswith("_joint") else key


def _numbers(cells: list[str]) -> np.ndarray | None:
    try:
        return np.array([float(c) for c in cells], dtype=np.float64) if cells else None
    except ValueError:
        return None


def read_labels(path: str | Path) -> tuple[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """A labels JSON, ``{"frames": [{"image", "robot_type", "q", "T_cam_base"}, ...]}`` (joint angles in radians,
    the base in the camera frame per frame): (robot, rows of (image, q, T_cam_base)). Other fields are ignored:
    keypoints and masks are made again from q and T_cam_base, by the same code as for renders."""
    path = Path(path)
    d = read_json(path, f"labels file {path} does not exist")
    frames = d.get("frames") if isinstance(d, dict) else None
    if not isinstance(frames, list) or not frames:
        raise InputError(f"labels file {path} needs a non-empty list 'frames'")
    robots = {str(f.get("robot_type", "")).lower() for f in frames if isinstance(f, dict)}
    if len(robots) != 1 or "" in robots:
        raise InputError(f"labels file {path}: every frame needs the same robot_type, got {sorted(robots)}")
    rows = []
    for n, f in enumerate(frames):
        try:
            q = np.asarray(f["q"], dtype=np.float64)
            T = check_transform(np.asarray(f["T_cam_base"], dtype=np.float64), "T_cam_base")
            rows.append((str(f["image"]), q, T))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"labels file {path} frame {n}: needs image, q and a 4x4 T_cam_base ({e})") from None
        except InputError as e:
            raise InputError(f"labels file {path} frame {n}: {e}") from None
    for _, q, _ in rows:
        if warn_if_degrees(q, f"labels file {path}"):
            break
    return robots.pop(), rows


def import_recording(
    robot_name: str | None,
    images: str | Path,
    joints: str | Path | None,
    extrinsics: str | Path | None,
    intrinsics: str | Path,
    out: str | Path,
    overwrite: bool = False,
    progress: bool = True,
    labels: str | Path | None = None,
    degrees: bool = False,
) -> Path:
    """Build a data set from a real recording: each frame's labels and robot-model mask from its joint angles and
    the camera pose, given as a joints CSV with one extrinsics file (a fixed camera; ``read_joints``, its angles
    degrees with ``degrees``), or as a labels JSON with both per frame (``read_labels``)."""
    images = Path(images)
    if not images.is_dir():
        raise InputError(f"--images {images} is not a folder")
    K = Intrinsics.from_yaml(intrinsics)
    if labels is not None:
        if joints is not None or extrinsics is not None:
            raise InputError("give either --labels, or --joints with --extrinsics, not both")
        labelled, rows = read_labels(labels)
        if robot_name is not None and robot_name.lower() != labelled:
            raise InputError(f"--robot {robot_name} but the labels say {labelled}")
        robot = load_robot(labelled)
        source: dict[str, Any] = {"images": str(images), "labels": str(labels)}
    else:
        if robot_name is None or joints is None or extrinsics is None:
            raise InputError("an import needs --labels, or --robot with --joints and --extrinsics")
        robot = load_robot(robot_name)
        T = read_extrinsics(extrinsics)
        rows = [(name, q, T) for name, q in read_joints(joints, joint_names=robot.joint_names, degrees=degrees)]
        source = {"images": str(images), "joints": str(joints), "extrinsics": str(extrinsics)}
    for name, q, _ in rows:  # all of it checked before anything is written
        robot.check_q(q)
        if not (images / name).is_file():
            raise InputError(f"the recording names {name!r}, which is not in {images}")
        size = image_size(images / name)
        if size != K.size:
            raise InputError(f"{images / name} is {size[0]}x{size[1]}, the intrinsics say {K.width}x{K.height}")

    def frames():
        for name, q, T in rows:
            yield name, read_image(images / name), q, T  # refused as predict refuses it: one line

    config = {"source": source, "T_cam_base": json_safe([T.tolist() for _, _, T in rows])}
    return write_recording(robot, K, frames(), len(rows), images.name, config, out, overwrite, progress)


def write_recording(
    robot: Robot, K: Intrinsics, frames: Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray]], total: int,
    name: str, config: dict[str, Any], out: str | Path, overwrite: bool = False, progress: bool = True,
) -> Path:  # fmt: skip
    """A data set of a real recording's ``total`` frames (source name, rgb, q, T_cam_base), each labelled and
    masked from the robot model by the same code as renders; a random 80/20 split and an ``all`` split.
    ``config`` (where the recording came from) goes into meta.json."""
    meta = make_meta(
        preset="import", seed=None, robots=[robot.name], keypoint_names=robot.keypoint_names, intrinsics=K,
        frames=total, recordings=[{"name": name, "robot": robot.name, "frames": total}], config=config,
    )  # fmt: skip
    with folder_lock(out, "dataset import"):
        return _write_recording(robot, K, frames, total, name, meta, Path(out), overwrite, progress)


def _write_recording(
    robot: Robot, K: Intrinsics, frames: Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray]], total: int,
    name: str, meta: dict[str, Any], out: Path, overwrite: bool, progress: bool,
) -> Path:  # fmt: skip
    count = 0
    writer = DatasetWriter(out, meta, overwrite=overwrite)
    with Renderer(robot, K, SceneConfig(floor=False)) as renderer:
        for fid, (image, rgb, q, T) in enumerate(tqdm(frames, total=total, desc="importing", unit="frame",
                                                       disable=not progress)):  # fmt: skip
            robot.check_q(q)
            if writer.is_done(fid):  # an import stopped before: its whole frames are kept
                count += 1
                continue
            if (rgb.shape[1], rgb.shape[0]) != K.size:
                raise InputError(f"{image} is {rgb.shape[1]}x{rgb.shape[0]}, the intrinsics say {K.width}x{K.height}")
            frame = renderer.render(q, T)
            labels = frame_labels(robot, q, T, K, frame)
            record = labels.to_json()
            del record["keypoint_names"]
            writer.write_frame(fid, rgb, frame.mask, {"recording": name, "source_image": image, **record})
            count += 1
    if count != total:
        raise InputError(f"{name}: {count} frames were read, {total} were expected")
    rng = np.random.default_rng(0)
    order = rng.permutation(total)
    n_train = round(0.8 * total)
    splits = {
        "random": {"train": sorted(order[:n_train].tolist()), "test": sorted(order[n_train:].tolist())},
        "all": {"test": list(range(total))},
    }
    writer.finalize(list(range(total)), splits)
    return writer.root
