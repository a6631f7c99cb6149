"""Files in, files out (the `robloc predict` command): images and videos, an overlay and JSON for each."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from tqdm import tqdm

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.fileio import atomic_path, write_image, write_json
from robloc.images import check_intrinsics, read_image

if TYPE_CHECKING:  # the model is loaded when the first input has been read
    from robloc.infer.api import Localiser, Prediction
    from robloc.infer.track import TrackSettings

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")


def overlay_prediction(rgb: np.ndarray, p: Prediction) -> np.ndarray:
    """The image with the predicted mask tinted, joints as red circles and the base magenta."""
    from robloc.visualize import draw_overlay

    if not p.robot_found:
        return rgb.copy()
    return draw_overlay(rgb, p.mask, predicted_px=p.keypoints_px[1:], base_px=p.keypoints_px[0], tint=0.35)


def summary_line(name: str, p: Prediction) -> str:
    if not p.robot_found:
        return f"{name}: no robot found, {p.time_ms:.1f} ms"
    b = p.base_cam
    assumed = " (intrinsics assumed)" if p.intrinsics_assumed else ""
    fit = "" if p.fit_residual_px is None else f", fit residual {p.fit_residual_px:.1f} px"
    if p.quality is not None:
        trusted = f"{int(p.trusted_keypoints.sum())}/{len(p.trusted_keypoints)}"
        fit += f", quality {p.quality:.2f} ({trusted} keypoints trusted)"
    if p.expected_error_m is not None:
        fit += f", joints likely off by ~{100 * p.expected_error_m:.0f} cm"
    sure = "given" if p.robot_type_given else f"{100 * p.type_probs[p.robot_type]:.0f} %"
    return (
        f"{name}: {p.robot_type} ({sure}), base at ({b[0]:+.2f}, {b[1]:+.2f}, "
        f"{b[2]:.2f}) m, robot covers {100 * p.mask.mean():.1f} % of the image{fit}, {p.time_ms:.1f} ms{assumed}"
    )


def predict_files(
    loc: Localiser | Callable[[], Localiser],
    inputs: list[str | Path],
    out: str | Path,
    intrinsics: Intrinsics | None = None,
    joint_angles: np.ndarray | None = None,
    fit: bool = True,
    robot: str | None = None,
    view: Any = None,
    track: TrackSettings | None = None,
) -> list[str]:
    """Run on image and video files, writing an overlay and a JSON file per image (an annotated video and a
    JSON-lines file per video); returns the one-line errors of the inputs that failed (the rest are done).
    ``view`` (a ``robloc.infer.view3d.RerunView``) gets every answer in 3D as well. ``loc`` may be a function
    that loads the model: it is called once, when the first input has been read and found good (bad files are
    refused before the model's seconds of loading; an error it raises stops the call). ``track``: a video's
    frames followed from one to the next (``robloc.infer.track``) instead of each read anew."""
    out = Path(out)
    errors: list[str] = []

    def refuse(e: InputError) -> None:  # one line, and on to the next input
        errors.append(str(e))
        print(f"robloc: error: {e}", file=sys.stderr)

    model = functools.cache(loc) if callable(loc) else (lambda: loc)
    for item in inputs:
        path = Path(item)
        video = path.suffix.lower() in VIDEO_SUFFIXES
        try:
            if video:
                _open_video(path).release()  # that it opens; read as it runs
            else:
                rgb = read_image(path)
                if intrinsics is not None:  # before the model loads
                    check_intrinsics(intrinsics, rgb.shape[1], rgb.shape[0], str(path))
        except InputError as e:
            refuse(e)
            continue
        localiser = model()  # read first, then loaded (once): a model that cannot be is the whole call's error
        try:
            if video:
                _predict_video(localiser, path, out, intrinsics, joint_angles, fit, robot, view, track)
                print(f"{path.name}: wrote {out / path.stem}.annotated.mp4 and {path.stem}.jsonl")
                continue
            p = localiser.predict(rgb, intrinsics, joint_angles, fit, robot)
            p.source = str(path)
            if "reduced_to" in p.extra:
                w, h = p.extra["reduced_to"]
                print(f"robloc: note: {path.name} is {rgb.shape[1]}x{rgb.shape[0]}: looked at reduced to {w}x{h} "
                      "(the intrinsics with it); the answer is in its own pixels", file=sys.stderr)  # fmt: skip
            write_image(out / f"{path.stem}.overlay.png", overlay_prediction(rgb, p))
            if p.silhouette is not None:  # render and compare: the answer's own silhouette, a mask of its own
                write_image(out / f"{path.stem}.silhouette.png", p.silhouette)
            write_json(out / f"{path.stem}.json", p.to_json())
            if view is not None:
                view.log(view.next_step(), rgb, p)
            print(summary_line(path.name, p))
        except InputError as e:
            refuse(e)
    return errors


def _open_video(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise InputError(f"{path} does not exist" if not path.exists() else f"{path} is not a file")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise InputError(f"{path} is not a readable video")
    return capture


def _predict_video(
    loc: Localiser,
    path: Path,
    out: Path,
    intrinsics: Intrinsics | None,
    joint_angles: np.ndarray | None,
    fit: bool,
    robot: str | None,
    view: Any = None,
    track: TrackSettings | None = None,
) -> None:
    from robloc.infer.track import Tracker

    tracker = Tracker(loc, track, robot) if track is not None else None
    capture = _open_video(path)
    fps = capture.get(cv2.CAP_PROP_FPS) or 25.0
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))  # an estimate: only for the progress bar
    video_path, lines_path = out / f"{path.stem}.annotated.mp4", out / f"{path.stem}.jsonl"
    writer = None
    try:
        with atomic_path(video_path) as video_tmp, atomic_path(lines_path) as lines_tmp, lines_tmp.open("w") as lines:
            bar = tqdm(total=count if count > 0 else None, unit="frame", desc=path.name)
            index = 0
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                if tracker is not None:
                    p = tracker(rgb, intrinsics, joint_angles)
                else:
                    p = loc.predict(rgb, intrinsics, joint_angles, fit, robot)
                lines.write(json.dumps({"frame": index, **p.to_json()}) + "\n")
                if view is not None:
                    view.log(view.next_step(), rgb, p)
                if writer is None:
                    h, w = rgb.shape[:2]
                    writer = cv2.VideoWriter(str(video_tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                writer.write(cv2.cvtColor(overlay_prediction(rgb, p), cv2.COLOR_RGB2BGR))
                index += 1
                bar.update()
            bar.close()
            if index == 0:
                raise InputError(f"{path} holds no frames that could be read")
            writer.release()
            writer = None
    finally:
        if writer is not None:
            writer.release()
        capture.release()
