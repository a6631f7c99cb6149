"""Speed (the `robloc bench` command): latency per image at batch 1 and the network's throughput."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from robloc.errors import RenderBackendError
from robloc.infer.api import Localiser
from robloc.system import cpu_name


def exported(loc: Localiser, folder: str | Path) -> Localiser:
    """``loc`` as onnxruntime runs it: its networks exported into ``folder`` (``robloc.infer.onnx``), its
    settings and presets the same: what ``bench --backend onnx`` times without a model's own model.onnx."""
    from robloc.infer.onnx import export_graphs, export_onnx

    path = export_onnx(loc.model, Path(folder) / "model.onnx")
    close = export_graphs(loc.close, Path(folder) / "close.onnx")[0] if loc.two_stage else None
    return Localiser(loc.model, backend="onnx", onnx_path=path, close=loc.close, close_onnx_path=close,
                     settings=loc.settings, presets=loc.presets)  # fmt: skip


def _bench_image(loc: Localiser, size: tuple[int, int]) -> tuple[np.ndarray, str]:
    """A render of one of the model's robots in a working pose (what the fit sees in use: noise would make it
    work hardest on garbage), or noise where no OpenGL back end is at hand."""
    from robloc.render.sample import render_view
    from robloc.robots import load_robot

    name = loc.config.robots[len(loc.config.robots) // 2]  # the middle type (the UR5 of the three URs)
    try:
        frame, _ = render_view(load_robot(name), intrinsics=loc.canonical.scaled(*size))
    except RenderBackendError:
        return np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8), "noise"
    return frame.rgb, f"a {name.upper()} render"


def _timed(call, repeats: int) -> tuple[float, float]:
    """(median, 95th percentile) milliseconds of ``call()`` after a warm-up."""
    for _ in range(5):
        call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append((time.perf_counter() - t0) * 1000)
    return float(np.median(times)), float(np.percentile(times, 95))


def benchmark(loc: Localiser, size: tuple[int, int] | None = None, repeats: int = 100, batch: int = 16) -> dict:
    """Latency per image at batch 1 (median, 95th percentile; reading an array, warping, the networks, mapping
    back, with and without the kinematic fit), each stage's network alone, and the throughput of the (first)
    network at ``batch``. ``size``: the image, by default the finder's own for one network and twice that for
    two stages (the close look needs pixels to look at: a Kinect V2's native 512x424)."""
    scale = 2 if loc.two_stage else 1
    size = size or (loc.canonical.width * scale, loc.canonical.height * scale)
    image, content = _bench_image(loc, size)
    intrinsics = loc.canonical.scaled(*size)
    latency = {fit: _timed(lambda fit=fit: loc.predict(image, intrinsics, fit=fit), repeats) for fit in (False, True)}
    x = loc.preprocess(image, intrinsics)[0][None]
    stages = {"finder_ms": _timed(lambda: loc.forward(x), repeats)[0]}
    if loc.two_stage:
        s = loc.close.config.input_size
        crop = np.random.default_rng(0).random((1, 3, s[1], s[0]), dtype=np.float32)
        camera = np.array([[4.0 * s[0], 4.0 * s[0], s[0] / 2, s[1] / 2]], np.float32)
        stages["close_look_ms"] = _timed(lambda: loc.forward_close(crop, camera), repeats)[0]
        settings = loc.settings
        stages["close_passes"] = settings.close_passes
        # more looks at the last box, in one batch: other crop sizes, and shifted (four per shift); none where the
        # model has one robot type (nothing to vote on)
        views = len(settings.close_view_scales) + 4 * len(settings.close_view_shifts)
        stages["close_views"] = views if loc.votes_on_type else 0
        # ... only where the last pass is unsure of the type (``type_vote_below``): does this image's?
        stages["votes"] = loc.read(image, intrinsics).type_views > 0
        stages["wrist_pass"] = bool(loc.distal)  # ... with the look at the wrist in that batch
        first = loc.first_look(image, intrinsics)  # does this image's first look search inside the finder's box?
        stages["searches"] = first is not None and float(first[1].confidence.mean()) < settings.search_below
        loc.configure(search_below=2.0)  # every first look searches (confidences are below 1)
        try:
            stages["searching_fit_median_ms"] = _timed(lambda: loc.predict(image, intrinsics), repeats)[0]
        finally:
            loc.settings = settings
        reading = loc.read(image, intrinsics)
        stages["fit_ms"] = (
            _timed(lambda: loc.answer(reading), repeats)[0] - _timed(lambda: loc.answer(reading, fit=False), repeats)[0]
        )
    xb = np.repeat(x, batch, axis=0)
    loc.forward(xb)
    t0 = time.perf_counter()
    rounds = max(2, repeats // batch)
    for _ in range(rounds):
        loc.forward(xb)
    throughput = batch * rounds / (time.perf_counter() - t0)
    return {
        "backend": loc.backend,
        "arch": loc.config.arch + (f" + {loc.close.config.arch}" if loc.two_stage else ""),
        "image": f"{size[0]}x{size[1]}",
        "content": content,
        "median_ms": latency[False][0],
        "p95_ms": latency[False][1],
        "fit_median_ms": latency[True][0],
        "fit_p95_ms": latency[True][1],
        **stages,
        "throughput_per_s": throughput,
        "batch": batch,
        "cpu": cpu_name(),
        "threads": torch.get_num_threads(),
        "cores": os.cpu_count(),
    }
