"""Whether generation holds for every seed: the hard places of each preset made for many seeds.

    MUJOCO_GL=egl .venv/bin/python benchmarks/generator_seeds.py [--seeds 200] [--workers 2] [--presets ...]

A frame that no draw can make stops a whole data set, so a preset that fails for some seeds fails for some users.
Per seed this makes, without writing anything: the paper preset's first and last frame of each of its nine
recordings (a recording's tripod and lab are drawn once for all its frames: a bad draw there is the failure that
repeats; its stepped program steps over the moves a tripod cannot show), the same with the sine motion, and the first
frames of the free-camera presets. Prints, per preset, the frames made, the failures (which must be 0) and how
many frames needed a relaxation (robloc.dataset.generate.RELAXATIONS). The result is in docs/data.md.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from collections import Counter

from tqdm import tqdm

# preset name -> (preset_config arguments, how many frames of a free-camera preset per seed)
CASES = {
    "paper": ({}, 0),  # the stepped motion, its default
    "paper-sines": ({"motion": "sines"}, 0),
    "freecam": ({}, 4),
    "lab": ({}, 4),
    "workcell": ({}, 4),
    "tiny": ({}, 4),
}


CHUNK = 10  # seeds per job


def _frames(cfg, per_seed: int):
    from robloc.dataset.presets import frame_plan

    plan = frame_plan(cfg)
    if cfg.camera_mode != "per_recording":
        return plan[:per_seed]
    ends = {}
    for f in plan:  # each recording's first and last frame
        ends.setdefault(f.recording_index, []).append(f)
    return [f for frames in ends.values() for f in {frames[0].id: frames[0], frames[-1].id: frames[-1]}.values()]


def _chunk(job: tuple[str, list[int]]) -> tuple[str, int, int, list[str], Counter]:
    """One preset's frames for a run of seeds, by one FrameMaker (its renderers built once; a frame follows from
    its seed and id alone, so reusing them changes nothing)."""
    from robloc.dataset.generate import FrameMaker
    from robloc.dataset.presets import preset_config

    name, seeds = job
    kwargs, per_seed = CASES[name]
    cfg = preset_config(name.split("-")[0], **kwargs)
    maker = FrameMaker(cfg, seeds[0])
    failures, made = [], 0
    try:
        for seed in seeds:
            maker.seed = seed
            maker._recordings.clear()  # a recording's tripod and lab follow from the seed
            for f in _frames(cfg, per_seed):
                try:
                    maker.make(f)
                    made += 1
                except Exception as e:  # every failure is what this counts
                    failures.append(f"seed {seed} frame {f.id}: {type(e).__name__}: {e}")
    finally:
        maker.close()
    return name, len(seeds), made, failures, maker.relaxed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--presets", nargs="+", default=list(CASES), choices=list(CASES))
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    jobs = [(name, seeds[i : i + CHUNK]) for name in args.presets for i in range(0, len(seeds), CHUNK)]
    made, failures, relaxed = Counter(), {n: [] for n in args.presets}, {n: Counter() for n in args.presets}
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        bar = tqdm(total=len(args.presets) * len(seeds), unit="seed")
        for name, done, n, failed, r in pool.imap_unordered(_chunk, jobs):
            bar.update(done)
            made[name] += n
            failures[name] += failed
            relaxed[name] += r
    bar.close()
    print(f"seeds {args.first_seed}..{args.first_seed + args.seeds - 1}, {time.perf_counter() - t0:.0f} s")
    print("| preset | frames made | failures | relaxed (frames) |")
    print("|---|---|---|---|")
    for name in args.presets:
        r = ", ".join(f"{k}: {v}" for k, v in sorted(relaxed[name].items())) or "none"
        print(f"| {name} | {made[name]} | {len(failures[name])} | {r} |")
    for name in args.presets:
        for line in failures[name][:10]:
            print(f"  {name}: {line}")


if __name__ == "__main__":
    main()
