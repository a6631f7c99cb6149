"""Frames per second of the whole generation pipeline (scene, render, effects, encode, write).

    .venv/bin/python benchmarks/generate_speed.py [--frames 1000] [--workers 2] [--size 512x424] [--backgrounds DIR]

Generates a freecam data set into a temporary folder and prints frames/s, with and without the start-up
(worker processes, one renderer per robot), and how long the paper's 4,350 frames would take at that rate.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from robloc.dataset.generate import generate
from robloc.dataset.presets import preset_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--size", default="512x424")
    parser.add_argument("--backgrounds", help="folder of photos (as `robloc generate --backgrounds`)")
    args = parser.parse_args()
    size = tuple(int(x) for x in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        warm = preset_config("freecam", frames=3 * args.workers, size=size)
        t0 = time.perf_counter()
        generate(warm, Path(tmp) / "warm", workers=args.workers, photos_dir=args.backgrounds, progress=False)
        startup = time.perf_counter() - t0
        cfg = preset_config("freecam", frames=args.frames, size=size)
        t0 = time.perf_counter()
        generate(cfg, Path(tmp) / "run", workers=args.workers, photos_dir=args.backgrounds, progress=False)
        total = time.perf_counter() - t0
    rate = args.frames / total
    print(
        f"generate: freecam, {args.frames} frames at {size[0]}x{size[1]}, {args.workers} workers, "
        f"{os.cpu_count()} cores, photos: {'yes' if args.backgrounds else 'no'}"
    )
    print(f"  {rate:.1f} frames/s overall ({total:.1f} s, start-up included)")
    print(f"  a run of {3 * args.workers} frames, mostly start-up: {startup:.1f} s")
    print(f"  the paper's 4,350 frames at this rate: {4350 / rate:.0f} s")


if __name__ == "__main__":
    main()
