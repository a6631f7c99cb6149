"""Speed (the `robloc bench` command): latency per image at batch 1 and the network's throughput."""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from robloc.errors import RenderBackendError
from robloc.infer.api import Localiser
from robloc.system import cpu_name


def _bench_image(loc: Localiser, size: tuple[int, int]) -> tuple[np.ndarray, str]:
    """A render of one of the model's robots in a working pose (what the fit sees in use: noise would make it
    work hardest on garbage), or noise where no OpenGL back end is at hand."""
    from robloc.render.sample import render_view
    from robloc.robots import load_robot

    name = "ur5" if "ur5" in loc.config.robots else loc.config.robots[0]
    try:
        frame, _ = render_view(load_robot(name), intrinsics=loc.canonical.scaled(*size))
    except RenderBackendError:
        return np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8), "noise"
    return frame.rgb, f"a {name.upper()} render"


def benchmark(loc: Localiser, size: tuple[int, int] = (256, 212), repeats: int = 100, batch: int = 16) -> dict:
    """Latency per image at batch 1 (median, 95th percentile; reading an array, warping, the network, mapping
    back, with and without the kinematic fit) and throughput of the network at ``batch``."""
    image, content = _bench_image(loc, size)
    intrinsics = loc.canonical.scaled(*size)
    latency = {}
    for fit in (False, True):
        for _ in range(5):
            loc.predict(image, intrinsics, fit=fit)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            loc.predict(image, intrinsics, fit=fit)
            times.append((time.perf_counter() - t0) * 1000)
        latency[fit] = (float(np.median(times)), float(np.percentile(times, 95)))
    x = np.stack([loc.preprocess(image, intrinsics)[0]] * batch)
    loc.forward(x)
    t0 = time.perf_counter()
    rounds = max(2, repeats // batch)
    for _ in range(rounds):
        loc.forward(x)
    throughput = batch * rounds / (time.perf_counter() - t0)
    return {
        "backend": loc.backend,
        "arch": loc.config.arch,
        "image": f"{size[0]}x{size[1]}",
        "content": content,
        "median_ms": latency[False][0],
        "p95_ms": latency[False][1],
        "fit_median_ms": latency[True][0],
        "fit_p95_ms": latency[True][1],
        "throughput_per_s": throughput,
        "batch": batch,
        "cpu": cpu_name(),
        "threads": torch.get_num_threads(),
        "cores": os.cpu_count(),
    }
