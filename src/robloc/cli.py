"""The ``robloc`` command: parses arguments and calls the library; nothing else lives here."""

from __future__ import annotations

import argparse
import functools
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robloc.errors import InputError, RoblocError, RoblocWarning


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit status 2
        self.exit(2, f"robloc: error: {message} (see: {self.prog} --help)\n")


def _floats(text: str, n: int | None, what: str) -> np.ndarray:
    try:
        values = np.array([float(x) for x in text.replace(",", " ").split()])
    except ValueError:
        raise InputError(f"{what} must be numbers separated by commas, got {text!r}") from None
    if n is not None and len(values) != n:
        raise InputError(f"{what} needs {n} numbers, got {len(values)} ({text!r})")
    return values


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must look like 512x424, got {text!r}") from None
    return w, h


def cmd_render(args: argparse.Namespace) -> None:
    from robloc.camera import Intrinsics
    from robloc.render.sample import render_sample
    from robloc.robots import load_robot

    robot = load_robot(args.robot)
    q = robot.check_q(_floats(args.q, None, "--q")) if args.q else None
    if q is not None:
        from robloc.robots import warn_if_degrees

        warn_if_degrees(q, "--q")
    intrinsics = Intrinsics.from_yaml(args.intrinsics) if args.intrinsics else Intrinsics.kinect_v2()
    if args.size:
        intrinsics = intrinsics.scaled(*_size(args.size))
    camera = _floats(args.camera, 3, "--camera (azimuth,elevation,distance)") if args.camera else None
    eye = _floats(args.eye, 3, "--eye") if args.eye else None
    target = _floats(args.target, 3, "--target") if args.target else None
    labels = render_sample(robot, Path(args.out), q=q, intrinsics=intrinsics, camera=camera, eye=eye, target=target)
    seen, total = int(labels.in_image.sum()), len(labels.in_image)
    print(
        f"{robot.name}: wrote {args.out}/rgb.png, mask.png, labels.json, overlay.png, camera.yaml "
        f"(robot covers {100 * labels.mask_fraction:.1f} % of the image, {seen}/{total} keypoints in view)"
    )


def cmd_generate(args: argparse.Namespace) -> None:
    from robloc.dataset.families import Families, parse_axes, parse_held_out
    from robloc.dataset.generate import generate, parse_shard
    from robloc.dataset.presets import preset_config

    if args.held_out is not None and args.families is None:
        raise InputError("--held-out says which families --families in or held-out divides: give --families too")
    if args.held_out_axes is not None and args.families is None:
        raise InputError("--held-out-axes chooses what the held-out side holds out: give --families held-out")
    families = None
    if args.families:
        families = Families(args.families, parse_held_out(args.held_out), parse_axes(args.held_out_axes))
    camera = {name: tuple(_floats(text, 2, f"--{name} (LOW,HIGH)"))
              for name, text in (("elevation", args.elevation), ("roll", args.roll)) if text}  # fmt: skip
    cfg = preset_config(args.preset, frames=args.frames, size=_size(args.size) if args.size else None, crop=args.crop,
                        motion=args.motion, no_robot=args.no_robot, focus=args.crop_focus,
                        looks=args.looks, robots=tuple(args.robot or ()), families=families,
                        recordings=args.recordings, camera=camera)  # fmt: skip
    shard = parse_shard(args.shard)
    root = generate(
        cfg,
        args.out,
        seed=args.seed,
        workers=args.workers,
        photos_dir=args.backgrounds,
        shard=shard,
        overwrite=args.overwrite,
    )
    part = f" (shard {shard[0]}/{shard[1]})" if shard else ""
    print(f"{cfg.preset}: {root} holds {cfg.frames} frames{part}, complete")


def cmd_dataset_check(args: argparse.Namespace) -> int:
    from robloc.dataset.check import check_dataset

    report = check_dataset(args.dir)
    print("\n".join(report.summary))
    if report.ok:
        print("check: OK")
        return 0
    shown = report.problems[:50]
    print(f"check: {len(report.problems)} problem(s)", *shown, sep="\n  ")
    if len(report.problems) > len(shown):
        print(f"  ... and {len(report.problems) - len(shown)} more")
    return 1


def cmd_dataset_show(args: argparse.Namespace) -> None:
    from robloc.dataset.show import contact_sheet

    out = contact_sheet(args.dir, args.out or Path(args.dir) / "contact_sheet.png", n=args.n, seed=args.seed)
    print(f"wrote {out}")


def cmd_dataset_import(args: argparse.Namespace) -> None:
    from robloc.dataset.importer import import_recording

    if args.bag is not None:
        from robloc.camera import Intrinsics
        from robloc.ros.dataset import import_bag

        if args.images or args.joints or args.labels or args.degrees:
            raise InputError("--bag takes its images and joint angles (radians) from the bag: no --images, --joints, "
                             "--labels, --degrees")  # fmt: skip
        if args.robot is None:
            from robloc.robots import ROBOT_NAMES

            raise InputError(f"a bag import needs --robot ({', '.join(ROBOT_NAMES)}, or a description file's path)")
        intrinsics = Intrinsics.from_yaml(args.intrinsics) if args.intrinsics else None
        root = import_bag(
            args.bag, args.robot, args.out, _bag_options(args), intrinsics, args.extrinsics,
            tuple(args.tf_frames) if args.tf_frames else None, overwrite=args.overwrite,
        )  # fmt: skip
        print(f"imported {args.bag} into {root}")
        return
    if args.images is None or args.intrinsics is None:
        raise InputError("an import needs --images and --intrinsics (or --bag)")
    root = import_recording(
        args.robot, args.images, args.joints, args.extrinsics, args.intrinsics, args.out,
        overwrite=args.overwrite, labels=args.labels, degrees=args.degrees,
    )  # fmt: skip
    print(f"imported {args.images} into {root}")


def cmd_dataset_negatives(args: argparse.Namespace) -> None:
    from robloc.dataset.format import Dataset
    from robloc.pipeline.negatives import finder_negatives

    out = finder_negatives(args.model, args.data, args.out, overwrite=args.overwrite)
    print(f"wrote {len(Dataset(out))} hard negatives to {out}")


def cmd_dataset_merge(args: argparse.Namespace) -> None:
    from robloc.dataset.generate import merge_shards

    root = merge_shards(args.shards, args.out, overwrite=args.overwrite)
    print(f"merged {len(args.shards)} shards into {root}")


def cmd_train(args: argparse.Namespace) -> None:
    for d in args.data:  # before the heavy imports
        if not Path(d).is_dir():
            raise InputError(f"--data {d} is not a folder")
    from dataclasses import replace

    from robloc.train.config import TrainConfig
    from robloc.train.loop import train

    overrides = {
        k: v
        for k, v in {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "model": args.model,
            "seed": args.seed,
            "split": args.split,
            "style_photos": args.style_photos,
        }.items()
        if v is not None
    }
    cfg = TrainConfig.from_file(args.config, overrides) if args.config else TrainConfig.from_dict(overrides)
    if args.input_size is not None:  # merged into the config's other model overrides
        raw = args.input_size.lower()
        try:
            w, h = (int(x) for x in (raw if "x" in raw else f"{raw}x{raw}").split("x"))
        except ValueError:
            raise InputError(f"--input-size must look like 224 (a crop's side) or 256x212, got {raw!r}") from None
        if min(w, h) < 32 or w % 16 or h % 16:
            raise InputError(f"--input-size {args.input_size}: each side at least 32 px and a multiple of 16")
        cfg = replace(cfg, model_overrides={**cfg.model_overrides, "input_size": [w, h]})
    run = train(cfg, args.data[0] if len(args.data) == 1 else args.data, args.out, resume=args.resume, init=args.init)
    print(f"trained {cfg.model} for {cfg.steps} steps: {run}/model (best on validation: {run}/best)")


def cmd_evaluate(args: argparse.Namespace) -> None:
    if not Path(args.data).is_dir():
        raise InputError(f"--data {args.data} is not a folder")
    _check_model(args.model)
    from robloc.evaluate import evaluate

    m = evaluate(args.model, args.data, args.out, part=args.part, protocol=args.split, fit=not args.no_fit,
                 true_boxes=args.true_boxes, outline_weight=_outline(args), fast=args.fast,
                 refine=args.refine)  # fmt: skip
    fitted = ""
    if "fitted" in m:
        f = m["fitted"]
        t = f["given_robot_type"]
        fitted = (
            f"; fitted: joints {f['joint_error_cm']:.2f} cm, base {f['base_error_cm']:.2f} cm (true type: "
            f"{t['joint_error_cm']:.2f}, {t['base_error_cm']:.2f}), base rotation "
            f"{f['base_rotation_error_deg']['median']:.1f} deg median"
        )
    c, found = m["keypoint_error_px_canonical"], m["robot_found"]
    fitted += (
        f"; 2D {c['mean']:.2f} / {c['median']:.2f} px mean / median at {c['camera']}, robot found in "
        f"{found['found']}/{found['frames']}"
    )
    print(
        f"{m['frames']} frames: mask {100 * m['mask_accuracy']:.1f} %, type {100 * m['type_accuracy']:.1f} %, "
        f"joints {m['joint_error_cm']:.2f} cm, base {m['base_error_cm']:.2f} cm, ADD AUC {m['add_auc']:.3f}, "
        f"PCK AUC {m['pck_auc']:.3f}{fitted}; report in {args.out}/report.md"
    )


def cmd_compare(args: argparse.Namespace) -> None:
    from robloc.evaluate.report import compare_reports

    table = compare_reports(args.reports)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")


def _outline(args: argparse.Namespace) -> float:
    if not np.isfinite(args.outline) or args.outline < 0:
        raise InputError(f"--outline must be a weight of 0 or more, got {args.outline}")
    return float(args.outline)


def _check_model(model: str | None) -> None:
    """That ``model`` names a model folder (its model.json read), before torch is imported to load it."""
    from robloc.weights import model_folder, read_model_json

    read_model_json(model_folder(model or "default"))


def _localiser(model: str | None, backend: str, outline: float = 0.0, fast: bool = False, refine: bool = False):
    _check_model(model)
    from robloc.infer import Localiser

    loc = Localiser.load(model or "default", backend=backend, fast=fast, refine=refine)
    return loc.configure(outline_weight=outline)


JOINTS_CSV_HELP = ("a CSV of image,<joint angles>, a row per image, radians (or --degrees); a header line is optional "
                   "(a first row of numbers is data) and, where it names the joints, its columns may come in any "
                   "order, an 'image' column among them")  # fmt: skip
DEGREES_HELP = "the joints CSV's angles are degrees (robloc takes radians otherwise)"
REFINE_HELP = ("render and compare after the fit: hypotheses scored against the close look's mask, the best refined "
               "on the robot's silhouette; adds a quality score, the trusted keypoints and the rendered silhouette "
               "(about 0.14 s more an image on two cores; docs/geometry.md)")  # fmt: skip
FAST_HELP = ("the speed setting: the close look's passes alone (no search inside the finder's box, no type vote), "
             "the type and the 3D a little worse (docs/inference.md)")  # fmt: skip


def cmd_predict(args: argparse.Namespace) -> int:
    from robloc.camera import Intrinsics
    from robloc.infer.files import predict_files
    from robloc.ros import is_bag

    intrinsics = Intrinsics.from_yaml(args.intrinsics) if args.intrinsics else None
    q = _floats(args.joint_angles, None, "--joint-angles") if args.joint_angles else None
    if q is not None:
        from robloc.robots import warn_if_degrees

        if not np.all(np.isfinite(q)):
            raise InputError(f"--joint-angles must be finite numbers, got {args.joint_angles!r}")
        warn_if_degrees(q, "--joint-angles")
    bags = [i for i in args.inputs if is_bag(i)]
    files = [i for i in args.inputs if not is_bag(i)]
    if bags and q is not None:
        raise InputError("--joint-angles are for images and videos; a bag's come from --joint-states-topic")
    if args.track and args.no_fit:
        raise InputError("--track follows the fitted answer from frame to frame: leave out --no-fit")
    if args.still_camera and not args.track:
        raise InputError("--still-camera says how to track: give --track too")

    @functools.cache
    def model():  # loaded once the first input has been read: a bad file is refused without waiting for it
        loc = _localiser(args.model, args.backend, _outline(args), args.fast, args.refine)
        if args.robot is not None and args.robot not in loc.robots:
            raise InputError(f"--robot {args.robot!r} is not one this model knows ({', '.join(loc.robots)})")
        if q is not None:
            from robloc.robots import check_joint_angles

            check_joint_angles(q, [args.robot] if args.robot else loc.robots, "--joint-angles")
        return loc

    fit = not args.no_fit
    view = None
    if args.rerun or args.rerun_spawn:
        from robloc.infer.view3d import RerunView

        view = RerunView(args.rerun, spawn=args.rerun_spawn)
    try:
        errors = []
        track = None
        if args.track:
            from robloc.infer.track import TrackSettings

            track = TrackSettings(still_camera=args.still_camera)
        if files:
            errors = predict_files(model, files, args.out, intrinsics, joint_angles=q, fit=fit, robot=args.robot,
                                   view=view, track=track)  # fmt: skip
        for bag in bags:
            from robloc.ros.predict import predict_bag

            try:
                if not Path(bag).exists():
                    raise InputError(f"{bag} does not exist")
                predict_bag(model(), bag, args.out, _bag_options(args), intrinsics, fit=fit, robot=args.robot,
                            view=view, track=track)  # fmt: skip
            except InputError as e:
                errors.append(str(e))
                print(f"robloc: error: {e}", file=sys.stderr)
    finally:
        if view is not None:
            view.close()
            if args.rerun:
                print(f"wrote the 3D view {args.rerun} (open it with `rerun {args.rerun}`)")
    return 2 if errors else 0


def cmd_calibrate(args: argparse.Namespace) -> None:
    from robloc.camera import Intrinsics
    from robloc.ros import is_bag

    if args.suggest is not None and args.suggest < 1:
        raise InputError(f"--suggest takes how many configurations to suggest: at least 1, got {args.suggest}")
    if args.video is not None and Path(args.video).suffix.lower() != ".mp4":
        raise InputError(f"--video {args.video}: the overlay video is an MP4 (name it .mp4)")
    intrinsics = Intrinsics.from_yaml(args.intrinsics) if args.intrinsics else None
    bag = is_bag(args.input)
    if bag and args.degrees:
        raise InputError("--degrees is for a joints CSV: a bag's joint states are radians")
    if not bag:  # the CSV and its images are checked before the model is loaded
        from robloc.infer.calibrate import joints_table

        if intrinsics is None:
            raise InputError("calibrating from image files needs the camera's --intrinsics")
        joints_table(args.input, [args.robot] if args.robot else (), args.degrees)
    from robloc.infer.calibrate import calibrate_files, write_calibration
    from robloc.robots import load_robot

    loc = _localiser(args.model, args.backend, _outline(args), refine=args.refine)
    if args.robot is not None and args.robot not in loc.robots:
        raise InputError(f"--robot {args.robot!r} is not one this model knows ({', '.join(loc.robots)})")
    sheet = Path(args.sheet) if args.sheet else Path(args.out).with_suffix(".png")
    how = dict(robot=args.robot, silhouettes=not args.keypoints_only, video=args.video)
    if bag:
        from robloc.ros.calibrate import calibrate_bag

        run = calibrate_bag(loc, args.input, _bag_options(args), sheet, intrinsics, **how)
    else:
        run = calibrate_files(loc, args.input, intrinsics, sheet, degrees=args.degrees, **how)
    cal, camera, sheet = run.calibration, run.intrinsics, run.sheet
    camera_frame = args.camera_frame or run.camera_frame or "camera"
    base_frame = args.base_frame or load_robot(cal.robot).description.base_frame  # the robot's own base
    out = write_calibration(cal, args.out, camera_frame, base_frame)
    if args.suggest is not None:
        _suggest_next(cal, camera, args.suggest, Path(args.out))
    t = cal.T_cam_base[:3, 3]
    s_iou = cal.silhouette_iou
    covers = "" if s_iou is None else f"; drawn there the robot covers the masks at IoU {s_iou:.2f}"
    print(
        f"{cal.robot}: base at ({t[0]:+.3f}, {t[1]:+.3f}, {t[2]:.3f}) m from {cal.used} of {len(cal.frames)} images, "
        f"1-sigma {100 * cal.translation_sigma_m:.1f} cm / {cal.rotation_sigma_deg:.1f} deg (single images spread "
        f"{100 * cal.translation_spread_m:.1f} cm / {cal.rotation_spread_deg:.1f} deg{covers}); wrote {out}, the robot "
        f"drawn at it over the images in {sheet}" + (f" and {args.video}" if args.video else "")
    )
    if cal.doubtful:
        print(f"robloc: warning: the robot drawn at this pose covers its masks poorly (median IoU "
              f"{cal.silhouette_iou:.2f}): the answer is likely wrong; look at {sheet} (something in front of the "
              "robot, or another robot type?)", file=sys.stderr)  # fmt: skip


def _suggest_next(cal, intrinsics, n: int, out: Path) -> None:
    """``calibrate --suggest N``: the next N joint configurations to record, written beside the calibration."""
    from robloc.infer.suggest import write_suggestions
    from robloc.robots import load_robot

    recorded = np.stack([f.q for f in cal.frames if f.used])
    files = write_suggestions(load_robot(cal.robot), cal.T_cam_base, cal.covariance, recorded, intrinsics, n,
                              out.with_name(out.stem + "-next.yaml"))  # fmt: skip
    s = files.suggestion
    (r0, t0), (r1, t1) = s.sigmas(s.covariance_now), s.sigmas(s.covariance_after)
    also = f" (and as {files.program_kind} in {files.program})" if files.program else ""
    print(f"{len(s.q)} configurations to record next in {files.yaml}{also}: 1-sigma {100 * t0:.1f} cm / "
          f"{r0:.2f} deg now, about {100 * t1:.1f} cm / {r1:.2f} deg predicted with them")  # fmt: skip


def _bag_options(args: argparse.Namespace):
    from robloc.ros.predict import BagOptions

    return BagOptions(
        image_topic=args.image_topic, camera_info_topic=args.camera_info_topic,
        joint_states_topic=args.joint_states_topic, joint_prefix=args.joint_prefix,
        joint_tolerance_s=args.joint_tolerance, every=args.every, start_s=args.start, end_s=args.end,
        bag_out=getattr(args, "bag_out", None), base_frame=args.base_frame or "robloc_base",
        camera_frame=args.camera_frame,
    )  # fmt: skip


def _add_bag_arguments(p: argparse.ArgumentParser) -> None:
    from robloc.ros import JOINT_TOLERANCE_S

    g = p.add_argument_group("ROS bags (ROS 1 .bag, ROS 2 folder or .mcap; pip install 'robloc[ros]')")
    g.add_argument("--image-topic", help="the colour image topic (default: the bag's only Image/CompressedImage)")
    g.add_argument("--camera-info-topic", help="default: the camera_info beside the image topic (or --intrinsics)")
    g.add_argument("--joint-states-topic", help="sensor_msgs/JointState: the joint angles at each image's time")
    g.add_argument("--joint-prefix", help="the robot's joint-name prefix where joint_states hold several robots")
    g.add_argument(
        "--joint-tolerance", type=float, default=JOINT_TOLERANCE_S,
        help=f"seconds (default {JOINT_TOLERANCE_S:g}) a joint state may be from an image's time",
    )  # fmt: skip
    g.add_argument("--every", type=int, default=1, help="take every N-th image")
    g.add_argument("--start", type=float, help="seconds after the bag's start")
    g.add_argument("--end", type=float, help="seconds after the bag's start")
    g.add_argument("--base-frame", help="TF name of the robot's base (predict: robloc_base; calibrate: the robot "
                   "description's base frame, base for the URs)")  # fmt: skip
    g.add_argument("--camera-frame", help="TF name of the camera (default: the images' frame_id)")


def cmd_export(args: argparse.Namespace) -> None:
    loc = _localiser(args.model, "torch")  # checks the folder before torch loads
    from robloc.infer import export_graphs, export_onnx
    from robloc.weights import model_folder, stage_folders

    if not loc.two_stage:
        if not args.onnx:
            raise InputError("--onnx FILE is needed: where to write the network")
        path = export_onnx(loc.model, args.onnx)
        print(f"wrote {path}")
        return
    finder, close = stage_folders(model_folder(args.model))  # a graph per stage, beside each stage's weights
    for net, folder in ((loc.model, finder), (loc.close, close)):
        for path in export_graphs(net, folder / "model.onnx"):  # and a close look's parts (robloc.infer.onnx)
            print(f"wrote {path}")


def cmd_settings(args: argparse.Namespace) -> None:
    """A model's inference settings shown, or changed (``--set``, ``--copy-from``) in its model.json or in a copy
    of its folder (``--out``): what a user retunes for a camera or a lab without editing JSON by hand."""
    from robloc.infer.settings import (
        PRESETS,
        changed_settings,
        copied_settings,
        settings_table,
        with_settings,
        write_settings,
    )
    from robloc.weights import SHIPPED_MODELS, model_folder, read_model_json

    folder = model_folder(args.model)
    top = read_model_json(folder)
    if args.fields and not args.copy_from:
        raise InputError("--fields names what --copy-from MODEL copies")
    if args.copy_from and not args.fields:
        raise InputError("--copy-from MODEL needs --fields NAME ... (the settings to copy)")
    changes = dict(_setting_pair(text) for text in args.set or [])
    presets = args.preset or list(PRESETS)
    if not changes and not args.copy_from:
        if args.out or args.preset:
            raise InputError("nothing to change: give --set NAME=VALUE or --copy-from MODEL --fields NAME ...")
        print(f"{folder}:")
        print(settings_table(top))
        return
    new = changed_settings(top, changes, presets) if changes else top
    if args.copy_from:
        new = copied_settings(new, read_model_json(model_folder(args.copy_from)), args.fields, presets)
    if args.out is None and str(args.model) in SHIPPED_MODELS and not Path(args.model).exists():
        raise InputError(f"{args.model!r} is a model shipped inside the package: give --out DIR for a copy of it "
                         "with these settings")  # fmt: skip
    target = write_settings(folder, new, args.out)
    before, after = with_settings(top)["inference"], new["inference"]
    for name in after["default"]:
        where = [p for p in PRESETS if before[p][name] != after[p][name]]
        if where:
            print(f"{name}: {_setting_text(before[where[0]][name])} -> {_setting_text(after[where[0]][name])} "
                  f"({', '.join(where)})")  # fmt: skip
    print(f"wrote {target / 'model.json'}")
    if (target / "MODEL_CARD.md").is_file():
        _note(
            "its MODEL_CARD.md was measured with the settings before: measure it again (robloc evaluate, then "
            "robloc model-card --remeasure)"
        )


def _setting_pair(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` of ``--set``: the value as JSON (numbers, true/false, null, lists, objects), else text."""
    import json

    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise InputError(f"--set takes NAME=VALUE, got {text!r}")
    try:
        return name.strip(), json.loads(value)
    except json.JSONDecodeError:
        return name.strip(), value


def _setting_text(value: Any) -> str:
    import json

    text = json.dumps(value, separators=(",", ":"))
    return text if len(text) <= 60 else text[:57] + "..."


def cmd_model_card(args: argparse.Namespace) -> None:
    from robloc.pipeline.card import write_model_card

    if args.remeasure:
        from robloc.pipeline.card import remeasure_two_stage_card

        if args.run or args.close_run or args.out or args.command or args.chain:
            raise InputError("--remeasure takes only --report and --real-report: the card keeps how it was made")
        out = remeasure_two_stage_card(args.remeasure, args.report, args.real_report)
        print(f"wrote {out}/model.json and MODEL_CARD.md with the new evaluation")
        return
    if not (args.run and args.out and args.command):
        raise InputError("robloc model-card needs --run, --out and --command (or --remeasure MODEL)")
    if args.close_run:
        from robloc.pipeline.card import write_two_stage_card

        out = write_two_stage_card(
            args.run, args.close_run, args.report, args.out, args.command, args.real_report, chain=args.chain
        )
        print(f"wrote {out}/finder, {out}/close, model.json and MODEL_CARD.md")
        return
    out = write_model_card(args.run, args.report, args.out, args.command, args.real_report, chain=args.chain)
    print(f"wrote {out}/model.safetensors, model.json and MODEL_CARD.md")


def cmd_stack(args: argparse.Namespace) -> None:
    from robloc.model import save_two_stage

    for d in args.gate_data or ():
        if not Path(d).is_dir():
            raise InputError(f"--gate-data {d} is not a folder")
    if args.model is not None:
        if args.finder or args.close or args.out or args.distal or not args.gate_data:
            raise InputError("--model chooses a two-stage folder's settings again: give it --gate-data, not "
                             "--finder, --close, --out or --distal")  # fmt: skip
        _choose_settings(Path(args.model), args.gate_data)
        print(f"chose the settings of {args.model} again: measure it anew (robloc evaluate), then robloc model-card "
              f"--remeasure {args.model} --report REPORT")  # fmt: skip
        return
    if not (args.finder and args.close and args.out):
        raise InputError("stack needs --finder, --close and --out (or --model and --gate-data)")
    from robloc.infer.settings import InferenceSettings, saved_presets

    inference = saved_presets(InferenceSettings(distal_pass=args.distal))  # today's defaults, the wrist pass as said
    out = save_two_stage(args.finder, args.close, args.out, {"inference": inference})
    if args.gate_data:
        _choose_settings(out, args.gate_data)
    print(f"wrote the two-stage model {out} (finder {args.finder}, close look {args.close})")


def _choose_settings(folder: Path, gate_data: list[str]) -> None:
    """``robloc.pipeline.gate.choose_settings``, said in two lines."""
    from robloc.pipeline.gate import choose_settings

    gate, mask = choose_settings(folder, gate_data)
    said = (f"; 'no robot' on {gate['said_no_robot']} of the {gate['frames_without_robot']} frames without one"
            if gate.get("frames_without_robot") else "")  # fmt: skip
    print(f"'no robot' gate ({', '.join(gate['features'])}) keeps {gate['confirmed']} of the "
          f"{gate['found_by_finder']} robots the finder found{said}")  # fmt: skip
    iou = mask["mean_iou"][format(mask["logit"], "g")]
    print(f"mask threshold: logit {mask['logit']:g} (mean IoU {iou} on the {mask['robot_frames']} robot frames; "
          f"logit 0: {mask['mean_iou'].get('0')})")  # fmt: skip


def cmd_bench(args: argparse.Namespace) -> None:
    import tempfile

    loc = _localiser(args.model, "torch", fast=args.fast)  # checks the folder before torch loads
    from robloc.infer import benchmark
    from robloc.infer.bench import exported

    backends = ["torch", "onnx"] if args.backend == "both" else [args.backend]
    with tempfile.TemporaryDirectory() as tmp:
        for backend in backends:
            runner = exported(loc, tmp) if backend == "onnx" else loc
            if args.refine:  # "with the kinematic fit" is then with render and compare too
                runner.make_refined()
            r = benchmark(runner, repeats=args.repeats)
            print(
                f"{r['arch']} {backend:5s} {r['image']} ({r['content']}): {r['median_ms']:.2f} ms median, "
                f"{r['p95_ms']:.2f} ms p95 "
                f"per image (batch 1, preprocessing included); with the kinematic fit {r['fit_median_ms']:.2f} ms "
                f"median, {r['fit_p95_ms']:.2f} ms p95; {r['throughput_per_s']:.0f} images/s at batch {r['batch']} "
                f"(network only); {r['cpu']}, {r['cores']} cores, {r['threads']} torch threads"
            )
            if "close_look_ms" in r:
                print(
                    f"  stages, median: finder {r['finder_ms']:.2f} ms, close look {r['close_look_ms']:.2f} ms per "
                    f"pass ({r['close_passes']} passes per image, then {r['close_views']} more of the last box for the "
                    f"type{' and one of the wrist' if r.get('wrist_pass') else ''}, in one batch, where the type is "
                    f"in doubt: this image's {'is' if r['votes'] else 'is not'}), fit "
                    f"{r['fit_ms']:.2f} ms; a first look that searches inside the finder's box (this "
                    f"image's {'does' if r['searches'] else 'does not'}): {r['searching_fit_median_ms']:.2f} ms "
                    f"with the fit"
                )


MODEL_HELP = "a training run or model folder, or a shipped model's name (default: the shipped model 'default')"


USAGE = """Find a robot arm in colour images: which robot it is, where its base and joints are in 3D relative to the
camera, its joint angles, the camera-to-base pose and its pixels. Start with `robloc predict photo.jpg --intrinsics
camera_info.yaml --out answers/` (the shipped model); `robloc COMMAND --help` says more of each command."""


OUTLINE_HELP = (
    "weigh the robot's outline against the model's mask in the kinematic fit, WEIGHT times the keypoints (e.g. 3; "
    "default 0: keypoints alone): sharper where the masks are good (docs/geometry.md)"
)
# --part and --split mean one thing each: a data set's split is how its frames are divided into parts (frame,
# random, recording; `train --split`, `evaluate --split`), a part is one of them (train, val, test, or all frames;
# `evaluate --part`). Spellings from before are still read, with a note.
PARTS = ("train", "val", "test", "all")


def _note(text: str) -> None:
    print(f"robloc: note: {text}", file=sys.stderr)


class _SplitOrOldPart(argparse.Action):
    """``evaluate --split``: a split's name; a part's name there is the spelling from before ``--part``."""

    def __call__(self, parser, namespace, value, option_string=None) -> None:
        if value in PARTS:
            _note(f"evaluate --split {value} is now --part {value} (--split names a split: random, recording, frame)")
            namespace.part = value
        else:
            namespace.split = value


class _OldProtocol(argparse.Action):
    """``evaluate --protocol``: the spelling from before of ``--split``."""

    def __call__(self, parser, namespace, value, option_string=None) -> None:
        _note(f"evaluate --protocol {value} is now --split {value}")
        namespace.split = value


ROBOT_HELP = "a robot name (ur3, ur5, ur10, panda) or the path of a robot description file (name.yaml)"


def _render_parser(sub) -> None:
    p = sub.add_parser("render", help="render one robot pose and write rgb.png, mask.png, labels.json, overlay.png")
    p.add_argument("--robot", required=True, help=ROBOT_HELP)
    p.add_argument(
        "--q", help="the robot's joint angles in radians, comma-separated (default: its description's view pose)"
    )
    p.add_argument("--camera", help="azimuth,elevation,distance in degrees and metres around the target")
    p.add_argument("--eye", help="camera position x,y,z in the robot base frame (metres); overrides --camera")
    p.add_argument("--target", help="point the camera looks at, x,y,z in the base frame (default: mid-workspace)")
    p.add_argument("--intrinsics", help="camera_info YAML (default: Kinect V2 at 512x424)")
    p.add_argument("--size", help="image size WxH; scales the intrinsics (e.g. 256x212)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_render)


def _generate_parser(sub) -> None:
    p = sub.add_parser(
        "generate", help="generate a synthetic data set (presets: paper, recording, freecam, lab, workcell, tiny)"
    )
    p.add_argument(
        "--preset",
        required=True,
        help="paper (the nine recordings of Table I), recording (fixed-camera recordings of any robot, three a "
        "robot), freecam (a free camera), lab (freecam in a lab by day), workcell (lab with tools on the flange and "
        "other arms in the room), tiny",
    )
    p.add_argument("--out", required=True, help="data set folder (an unfinished one is continued)")
    p.add_argument(
        "--robot", action="append", metavar="ROBOT",
        help="the robot to show (a name, or the path of a description file: docs/robots.md); again for several "
        "(default: the preset's, ur3, ur5 and ur10)",
    )  # fmt: skip
    p.add_argument(
        "--motion", choices=["sines", "stepped"],
        help="paper, recording: how each recording's joints move (stepped, the default: nested sweeps in steps, a "
        "frame after each move, as the paper describes its recordings; or sines)",
    )  # fmt: skip
    p.add_argument(
        "--looks", choices=["per_frame", "per_recording"],
        help="paper, recording: whether surfaces, lights and camera effects change with every frame (per_frame) or "
        "stay for a whole recording as in a real lab (per_recording, the default)",
    )  # fmt: skip
    p.add_argument(
        "--recordings", type=int,
        help="recording: how many recordings, the robots taking turns (default: 3 of each robot)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    p.add_argument(
        "--frames",
        type=int,
        help="number of frames (paper: scales the nine recordings alike; recording: shared out over its recordings)",
    )
    p.add_argument("--size", help="image size WxH (default 512x424, the Kinect V2's)")
    p.add_argument(
        "--crop", type=int, metavar="SIDE",
        help="close-look data: SIDE x SIDE crops around the robot, rendered with the crop camera of a --size frame",
    )  # fmt: skip
    p.add_argument(
        "--crop-focus", choices=("robot", "distal"),
        help="what --crop's crops are around: the whole robot (default) or its distal keypoints (the wrist, "
        "for the close look's wrist pass)",
    )  # fmt: skip
    p.add_argument(
        "--no-robot", type=float, metavar="SHARE",
        help="this share of the frames drawn without the robot (same scenes and cameras; an empty mask): what "
        "a network learns to answer 'no robot' from",
    )  # fmt: skip
    p.add_argument(
        "--families", choices=("in", "held-out"),
        help="draw scenes from one side of the held-out scene families (docs/datasets.md): 'in', never a held-out "
        "family (what a validation model trains on), or 'held-out', only held-out ones (what stands for an unseen lab)",
    )  # fmt: skip
    p.add_argument(
        "--held-out", metavar="FAMILIES",
        help="with --families: the held-out families, axis:value comma-separated (default: photos:5, support:cart, "
        "tool:screwdriver, tool:column, lighting:windows, clutter:racks, camera:high)",
    )  # fmt: skip
    p.add_argument(
        "--held-out-axes", metavar="AXES",
        help="with --families held-out: only these axes (comma-separated: photos, support, tool, lighting, clutter, "
        "camera) draw their held-out families, the rest the in side's: what one kind of unseen content costs",
    )  # fmt: skip
    p.add_argument(
        "--elevation", metavar="LOW,HIGH",
        help="a free camera's elevation above the look-at point, degrees (presets: 0,70), for views a preset does "
        "not draw: 70,88 looks down from overhead, --elevation=-20,0 (a negative LOW after '=') up from below",
    )  # fmt: skip
    p.add_argument("--roll", metavar="LOW,HIGH",
                   help="a free camera's roll about its axis, degrees (presets: -10,10; --roll=-60,60)")  # fmt: skip
    p.add_argument("--backgrounds", help="folder of photos for backdrops and surface textures")
    p.add_argument("--shard", help="K/N: make only shard K of N (join them with `robloc dataset merge`)")
    p.add_argument("--overwrite", action="store_true", help="replace a data set made with another config")
    p.set_defaults(func=cmd_generate)


def _train_parser(sub) -> None:
    p = sub.add_parser("train", help="train a model (the paper's schedule by default)")
    p.add_argument(
        "--data", required=True, nargs="+",
        help="data set folder, or several trained on as one (the first one's validation part is the run's)",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--config", help="TOML, YAML or JSON file of training options (robloc.train.config.TrainConfig)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--init", help="start from a trained model's weights (a model folder or a run folder)")
    p.add_argument(
        "--model",
        help="named model config (robloc.model.MODELS: mocnn, kpnet, cropnet, cropnet_efflite0, cropnet_efflite1 "
        "and the _tiny ones); overrides the config file",
    )
    p.add_argument("--steps", type=int, help="overrides the config file")
    p.add_argument(
        "--input-size", metavar="N|WxH",
        help="the network's input in pixels (a close look's crop side, e.g. 224; the shipped close look's is 160): "
        "joins the config file's model_overrides; with --init, the init model's weights at this size",
    )  # fmt: skip
    p.add_argument("--batch-size", type=int, help="overrides the config file")
    p.add_argument("--seed", type=int, help="overrides the config file")
    p.add_argument(
        "--style-photos", metavar="DIR", help="the photos fourier_style mixes toward; overrides the config file"
    )
    p.add_argument(
        "--split", help="how the data set's frames are divided into parts (frame; paper data: random or recording); "
        "training uses its train part",
    )  # fmt: skip
    p.set_defaults(func=cmd_train)


def _evaluate_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="evaluate a model on a data set: metrics.json, report.md, figures")
    p.add_argument("--model", required=True, help="a training run or model folder, or a shipped model (default)")
    p.add_argument("--data", required=True, help="data set folder")
    p.add_argument("--part", default="test", help="which part of the split to evaluate on: train, "
                   "val, test (the default) or all frames")  # fmt: skip
    p.add_argument("--split", action=_SplitOrOldPart, help="how the data set's frames are divided into parts (paper "
                   "data: random or recording; default: the data set's first)")  # fmt: skip
    p.add_argument("--protocol", action=_OldProtocol, help=argparse.SUPPRESS)  # the spelling from before of --split
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--no-fit", action="store_true", help="score the raw network output only (faster)")
    p.add_argument("--true-boxes", action="store_true", help="two stages: start the close look from the true robot box")
    p.add_argument("--outline", type=float, default=0.0, metavar="WEIGHT", help=OUTLINE_HELP)
    p.add_argument("--fast", action="store_true", help=FAST_HELP)
    p.add_argument("--refine", action="store_true", help=REFINE_HELP)
    p.set_defaults(func=cmd_evaluate)


def _compare_parser(sub) -> None:
    p = sub.add_parser("compare", help="put several evaluation reports side by side")
    p.add_argument("reports", nargs="+", help="report folders (or their metrics.json)")
    p.add_argument("--out", help="also write the table to this markdown file")
    p.set_defaults(func=cmd_compare)


def _predict_parser(sub) -> None:
    p = sub.add_parser("predict", help="find the robot in images or videos: an overlay and JSON per image")
    p.add_argument("inputs", nargs="+", help="image files, videos or ROS bags")
    p.add_argument("--out", required=True)
    p.add_argument("--intrinsics", help="camera_info YAML of the camera (default: assume the canonical view)")
    p.add_argument("--model", help=MODEL_HELP)
    p.add_argument("--backend", choices=["torch", "onnx"], default="torch")
    p.add_argument(
        "--joint-angles",
        help="the robot's joint angles in radians (as many as it has joints), comma-separated, from its "
        "controller: the fit then solves only for the camera-to-base pose (every image of this call is taken to "
        "show these angles)",
    )
    p.add_argument(
        "--robot",
        help="which robot it is (one of the model's types), if you know: the fit uses its kinematics whatever "
        "the network guesses, which fixes the scale and so the distance",
    )
    p.add_argument("--no-fit", action="store_true", help="report the network's raw output, without the kinematic fit")
    p.add_argument("--outline", type=float, default=0.0, metavar="WEIGHT", help=OUTLINE_HELP)
    p.add_argument("--fast", action="store_true", help=FAST_HELP)
    p.add_argument("--refine", action="store_true", help=REFINE_HELP)
    p.add_argument(
        "--track", action="store_true",
        help="videos and bags: follow the robot from frame to frame (the previous answer's box, one close-look "
        "pass, the type held, joint angles smoothed) instead of reading every frame anew; the finder looks again "
        "every 30 frames and when the track is lost",
    )  # fmt: skip
    p.add_argument("--still-camera", action="store_true", help="with --track: the camera does not move (the base's "
                   "position averaged over the last 30 frames)")  # fmt: skip
    _add_bag_arguments(p)
    p.add_argument("--bag-out", help="the answers bag (default: OUT/NAME.robloc.bag, or a ROS 2 folder for ROS 2)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="a 3D view of every answer, for the Rerun viewer "
                   "(pip install 'robloc[view]')")  # fmt: skip
    p.add_argument("--rerun-spawn", action="store_true", help="the 3D view live in a Rerun viewer it starts")
    p.set_defaults(func=cmd_predict)


def _calibrate_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="a fixed camera's pose relative to the robot base from many images with known joint angles (YAML)",
    )
    p.add_argument(
        "input", help=f"a ROS bag (with --joint-states-topic), or {JOINTS_CSV_HELP[0].lower()}{JOINTS_CSV_HELP[1:]}"
    )
    p.add_argument("--out", required=True, help="the calibration YAML to write")
    p.add_argument("--intrinsics", help="camera_info YAML (needed for image files; a bag's camera_info otherwise)")
    p.add_argument("--model", help=MODEL_HELP)
    p.add_argument("--backend", choices=["torch", "onnx"], default="torch")
    p.add_argument("--robot", help="which robot it is (one of the model's types), if you know")
    p.add_argument("--degrees", action="store_true", help=DEGREES_HELP)
    p.add_argument("--outline", type=float, default=0.0, metavar="WEIGHT", help=OUTLINE_HELP)
    p.add_argument("--refine", action="store_true", help=REFINE_HELP)
    p.add_argument(
        "--keypoints-only", action="store_true",
        help="the pose from the keypoints alone, without refining it against every image's silhouette at once "
        "(faster, less accurate: docs/ros.md)",
    )  # fmt: skip
    p.add_argument(
        "--sheet", metavar="PNG",
        help="the contact sheet: the robot drawn at the calibrated pose over each image (default: --out as .png)",
    )  # fmt: skip
    p.add_argument("--video", metavar="MP4", help="also every image so drawn, as a video (a bag's overlay video)")
    p.add_argument(
        "--suggest", type=int, metavar="N",
        help="also suggest the next N joint configurations to record (in view, clear of the robot itself and its "
        "mounting plane) that shrink the pose's uncertainty most: written as --out's name with -next.yaml",
    )  # fmt: skip
    _add_bag_arguments(p)
    p.set_defaults(func=cmd_calibrate)


def _export_parser(sub) -> None:
    p = sub.add_parser("export", help="write a model as ONNX")
    p.add_argument("--model", help=MODEL_HELP)
    p.add_argument("--onnx", help="output file (a two-stage model: a model.onnx beside each stage's weights)")
    p.set_defaults(func=cmd_export)


def _model_card_parser(sub) -> None:
    p = sub.add_parser("model-card", help="a model folder with its model card, from a training run and its report")
    p.add_argument("--run", help="the training run folder")
    p.add_argument("--report", required=True, help="a `robloc evaluate` report on a test set the run never saw")
    p.add_argument("--out", help="the model folder to write")
    p.add_argument("--command", help="the command that makes it all, for the card (e.g. make default-chain)")
    p.add_argument(
        "--chain", nargs="+", metavar="CMD",
        help="the commands --command runs, in order, inits included (the card lists them; the Makefile's recipes "
        "pass their own)",
    )  # fmt: skip
    p.add_argument("--real-report", help="a `robloc evaluate` report on labelled real photographs (optional)")
    p.add_argument(
        "--close-run", help="a close look's training run: --run is then the finder (a run or a model folder)"
    )
    p.add_argument(
        "--remeasure",
        metavar="MODEL",
        help="a two-stage model folder whose card takes --report (and --real-report) as its evaluation, its record "
        "of how it was made kept (the runs that made it may be gone); the reports must score this folder",
    )
    p.set_defaults(func=cmd_model_card)


def _stack_parser(sub) -> None:
    p = sub.add_parser("stack", help="a two-stage model folder from a finder and a close look")
    p.add_argument("--finder", help="the whole-frame model (run or model folder, or `default`)")
    p.add_argument("--close", help="the close-look model (a cropnet run or model folder)")
    p.add_argument("--out", help="the two-stage model folder to write")
    p.add_argument(
        "--gate-data",
        nargs="+",
        metavar="DATA",
        help="labelled validation data sets (never the test set) to choose the 'no robot' gate on (a score of "
        "the finder and the close look that keeps 99 %% of the robots the finder finds there, weighed against "
        "their frames drawn without the robot) and the mask's threshold (the logit with the best mean mask IoU "
        "there); without: the built-in ones",
    )
    p.add_argument(
        "--distal", action="store_true",
        help="the close look was trained on crops around the robot's distal keypoints too (robloc generate "
        "--crop-focus distal): it looks once more at the wrist, whose keypoints it then takes where surer",
    )  # fmt: skip
    p.add_argument(
        "--model", help="instead of --finder/--close/--out: a two-stage model folder whose gate and mask "
        "threshold are chosen again on --gate-data, in place (its card then wants model-card --remeasure)",
    )  # fmt: skip
    p.set_defaults(func=cmd_stack)


def _settings_parser(sub) -> None:
    p = sub.add_parser(
        "settings", help="show a model's inference settings, or change them in its model.json (or a copy of it)"
    )
    p.add_argument("model", help=MODEL_HELP)
    p.add_argument(
        "--set", action="append", metavar="NAME=VALUE",
        help="change one setting (JSON values: 1.5, true, null, [[0.6, 2]]; refine.NAME inside render and "
        "compare's); again for more",
    )  # fmt: skip
    p.add_argument("--preset", action="append", help="change only this preset (default, fast, refined); again for "
                   "more (default: every preset)")  # fmt: skip
    p.add_argument("--copy-from", metavar="MODEL", help="take --fields from this model's same presets")
    p.add_argument("--fields", nargs="+", metavar="NAME", help="with --copy-from: the settings to take")
    p.add_argument("--out", help="write a copy of the model's folder with the changed settings, the model kept")
    p.set_defaults(func=cmd_settings)


def _bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="latency and throughput of a model, both back ends")
    p.add_argument("--model", help=MODEL_HELP)
    p.add_argument("--backend", choices=["torch", "onnx", "both"], default="both")
    p.add_argument("--repeats", type=int, default=100)
    p.add_argument("--fast", action="store_true", help=FAST_HELP)
    p.add_argument("--refine", action="store_true", help="time the fit with render and compare (--refine) after it")
    p.set_defaults(func=cmd_bench)


def _dataset_parsers(sub) -> None:
    ds = sub.add_parser("dataset", help="check, show, import or merge data sets").add_subparsers(
        dest="dataset_command", required=True, parser_class=_Parser
    )
    p = ds.add_parser("check", help="validate a data set and print its summary (exit status 1 on problems)")
    p.add_argument("dir")
    p.set_defaults(func=cmd_dataset_check)
    p = ds.add_parser("show", help="write a contact sheet of frames with their overlays")
    p.add_argument("dir")
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="which frames are picked")
    p.add_argument("--out", help="PNG file (default: DIR/contact_sheet.png)")
    p.set_defaults(func=cmd_dataset_show)
    _dataset_import_parser(ds)
    p = ds.add_parser("merge", help="join the shards of one data set")
    p.add_argument("shards", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_dataset_merge)
    p = ds.add_parser("negatives", help="hard negatives for a close look: crops of what a two-stage model's finder "
                      "boxes in frames drawn without the robot")  # fmt: skip
    p.add_argument("--model", required=True, help="a two-stage model folder or a shipped model's name")
    p.add_argument("--data", nargs="+", required=True, help="data sets made with --no-robot 1 (whole frames)")
    p.add_argument("--out", required=True)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_dataset_negatives)


def _dataset_import_parser(ds) -> None:
    p = ds.add_parser("import", help="make a data set from a real recording (images + joint states + calibration)")
    p.add_argument("--robot", help=f"{ROBOT_HELP} (a labels file says it itself)")
    p.add_argument("--images", help="folder of the recording's images")
    p.add_argument("--joints", help=JOINTS_CSV_HELP)
    p.add_argument("--degrees", action="store_true", help=DEGREES_HELP)
    p.add_argument("--extrinsics", help="YAML with T_cam_base (the robot base in the camera frame), fixed camera")
    p.add_argument(
        "--labels", help="instead of --joints/--extrinsics: JSON with image, robot_type, q, T_cam_base per frame"
    )
    p.add_argument("--intrinsics", help="camera_info YAML (a bag's camera_info topic otherwise)")
    p.add_argument("--out", required=True)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--bag", help="a ROS bag instead of --images: its images, joint_states and camera_info")
    p.add_argument(
        "--tf-frames", nargs=2, metavar=("CAMERA", "BASE"),
        help="with --bag: the camera pose from the bag's TF between these frames (or --extrinsics)",
    )  # fmt: skip
    _add_bag_arguments(p)
    p.set_defaults(func=cmd_dataset_import)


# one function per command, in the order `robloc --help` lists them
COMMAND_PARSERS = (_render_parser, _generate_parser, _train_parser, _evaluate_parser, _compare_parser,
                   _predict_parser, _calibrate_parser, _export_parser, _model_card_parser, _stack_parser,
                   _bench_parser, _settings_parser, _dataset_parsers)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="robloc", description=USAGE)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in COMMAND_PARSERS:
        add(sub)
    return parser


_SHOW_WARNING = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, RoblocWarning):  # robloc's own: one line, no source line under it
        print(f"robloc: warning: {message}", file=sys.stderr)
    else:
        _SHOW_WARNING(message, category, filename, lineno, file, line)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.showwarning = _show_warning
    try:
        status = args.func(args)
    except RoblocError as e:
        print(f"robloc: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the system's refusal (a full disk, a folder not writable): what it said, and where
        where = f": {e.filename}" if e.filename else ""
        print(f"robloc: error: {e.strerror or e}{where} (what was written before is kept)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("robloc: interrupted", file=sys.stderr)
        return 130
    return status or 0


if __name__ == "__main__":
    sys.exit(main())
