"""What folding the batch norms into the convolutions buys at inference (``robloc.model.fold``), timed fairly on a
machine whose speed drifts: the shipped model with its folded networks and with the networks as trained, run in
turns on the same image in one process, so both see the same machine state.

    .venv/bin/python benchmarks/batch_norm_fold.py --model default --rounds 40
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from robloc.infer import Localiser
from robloc.infer.bench import _bench_image
from robloc.model import load_model
from robloc.system import cpu_name
from robloc.weights import model_folder, stage_folders


def run(model: str, rounds: int) -> dict:
    folded = Localiser.load(model)
    plain = Localiser.load(model)
    stages = stage_folders(model_folder(model))
    if stages is None:
        plain.model = load_model(model_folder(model)).eval()
    else:
        plain.model, plain.close = (load_model(f).eval() for f in stages)
    scale = 2 if folded.two_stage else 1
    size = (folded.canonical.width * scale, folded.canonical.height * scale)
    image, content = _bench_image(folded, size)
    K = folded.canonical.scaled(*size)
    a, b = folded.read(image, K), plain.read(image, K)
    times: dict[str, list[float]] = {"folded": [], "as trained": []}
    for _ in range(3):  # warm-up
        folded.read(image, K), plain.read(image, K)
    for _ in range(rounds):
        for name, loc in (("folded", folded), ("as trained", plain)):
            t0 = time.perf_counter()
            loc.read(image, K)
            times[name].append((time.perf_counter() - t0) * 1000)
    return {
        "model": str(model), "image": f"{size[0]}x{size[1]}", "content": content, "rounds": rounds,
        "read_median_ms": {k: round(float(np.median(v)), 2) for k, v in times.items()},
        "keypoints_px_max_difference": float(np.abs(a.keypoints_px - b.keypoints_px).max()) if a.robot_found else None,
        "cpu": cpu_name(), "threads": torch.get_num_threads(),
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="default")
    p.add_argument("--rounds", type=int, default=40)
    args = p.parse_args()
    print(json.dumps(run(args.model, args.rounds), indent=2))


if __name__ == "__main__":
    main()
