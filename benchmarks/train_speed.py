"""Training images/s of `mocnn` at 256x212 (forward, the four losses, backward, Adam step), fp32 and bf16.

    .venv/bin/python benchmarks/train_speed.py [--batch 64] [--steps 12] [--model mocnn]

bf16 uses torch.autocast on the CPU; where the CPU has no native bf16 (AVX512-BF16 or AMX) it is emulated,
and `robloc train` picks fp32 there on its own (precision = "auto").
"""

from __future__ import annotations

import argparse
import os
import time
from contextlib import nullcontext

import torch

from robloc.model import create_model
from robloc.system import cpu_name
from robloc.train.loop import native_bf16_cpu
from robloc.train.losses import total_loss


def images_per_second(model_name: str, batch: int, steps: int, precision: str, channels_last: bool) -> float:
    torch.manual_seed(0)
    model = create_model(model_name)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = model.to(memory_format=fmt)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.rand(batch, 3, 212, 256).contiguous(memory_format=fmt)
    targets = {
        "mask": (torch.rand(batch, 212, 256) > 0.9).float(),
        "keypoints_cam": torch.randn(batch, 8, 3),
        "base_cam": torch.randn(batch, 3),
        "robot_type": torch.randint(0, 3, (batch,)),
    }
    cast = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else nullcontext()

    def step() -> None:
        with cast:
            out = model(x)
        loss = total_loss(out, targets)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(2):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return batch * steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--model", default="mocnn")
    args = parser.parse_args()
    cpu = cpu_name()
    print(
        f"train benchmark: {args.model}, 256x212, batch {args.batch}; {cpu}, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} torch threads, native bf16: {'yes' if native_bf16_cpu() else 'no (emulated)'}"
    )
    for precision in ("fp32", "bf16"):
        for channels_last in (True, False):
            rate = images_per_second(args.model, args.batch, args.steps, precision, channels_last)
            layout = "channels-last" if channels_last else "contiguous"
            hours = 8000 * 64 / rate / 3600
            print(
                f"  {precision:5s} {layout:14s} {rate:6.1f} images/s  (the paper's 8000 x 64 schedule: {hours:.1f} h)"
            )


if __name__ == "__main__":
    main()
