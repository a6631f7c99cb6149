"""The ``robloc`` command: parses arguments and calls the library; nothing else lives here."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from robloc.errors import InputError, RoblocError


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
    intrinsics = Intrinsics.from_yaml(args.intrinsics) if args.intrinsics else Intrinsics.kinect_v2()
    if args.size:
        intrinsics = intrinsics.scaled(*_size(args.size))
    camera = _floats(args.camera, 3, "--camera (azimuth,elevation,distance)") if args.camera else None
    eye = _floats(args.eye, 3, "--eye") if args.eye else None
    target = _floats(args.target, 3, "--target") if args.target else None
    labels = render_sample(robot, Path(args.out), q=q, intrinsics=intrinsics, camera=camera, eye=eye, target=target)
    seen, total = int(labels.in_image.sum()), len(labels.in_image)
    print(
        f"{robot.name}: wrote {args.out}/rgb.png, mask.png, labels.json, overlay.png "
        f"(robot covers {100 * labels.mask_fraction:.1f} % of the image, {seen}/{total} keypoints in view)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="robloc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("render", help="render one robot pose and write rgb.png, mask.png, labels.json, overlay.png")
    p.add_argument("--robot", required=True, help="ur3, ur5 or ur10")
    p.add_argument("--q", help="6 joint angles in radians, comma-separated (default: a typical working pose)")
    p.add_argument("--camera", help="azimuth,elevation,distance in degrees and metres around the target")
    p.add_argument("--eye", help="camera position x,y,z in the robot base frame (metres); overrides --camera")
    p.add_argument("--target", help="point the camera looks at, x,y,z in the base frame (default: mid-workspace)")
    p.add_argument("--intrinsics", help="camera_info YAML (default: Kinect V2 at 512x424)")
    p.add_argument("--size", help="image size WxH; scales the intrinsics (e.g. 256x212)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=cmd_render)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except RoblocError as e:
        print(f"robloc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("robloc: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
