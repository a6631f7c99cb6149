"""The close look's mask as evidence: how fat or thin it is, model beside model, at a sweep of thresholds.

    .venv/bin/python benchmarks/mask_evidence.py --models default out/mask/two-stage-plain \
        --data out/model/val-freecam out/model/val-lab [--frames 150] [--true-box] [--out mask_evidence.json]

Per model, data set and mask logit threshold, over the first ``--frames`` frames that show the robot (a frame
where no robot was found counts as IoU 0 and every true pixel missed): the mean IoU with the true mask, the false
share (robot pixels the mask claims that are background, over the mask's pixels) and the missed share (true robot
pixels it leaves out, over the true pixels), each image's own and then the mean. A fat mask has a false share
above its missed share. ``--true-box`` reads from the true mask's box (the finder's share left out), as the
close look's own figures are measured. Thresholds are chosen on validation renders; real photos only report.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robloc.camera import points_box
from robloc.dataset.format import Dataset
from robloc.fileio import write_json
from robloc.infer import Localiser
from robloc.metrics import mask_false_missed, mask_iou

LOGITS = (-1.0, 0.0, 0.75, 1.5, 2.25, 3.0)


def measure(loc: Localiser, data: Dataset, frames: int, logits: tuple[float, ...], true_box: bool) -> dict:
    """Mean IoU, false and missed shares per threshold (keys: the threshold as text)."""
    per = {t: {"iou": [], "false": [], "missed": []} for t in logits}
    chosen = [f for f in data.frames if f.robot_visible][:frames]
    for f in tqdm(chosen, desc=data.root.name, leave=False):
        truth = data.mask(f).astype(bool)
        box = points_box(np.argwhere(truth)[:, ::-1]) if true_box else None
        r = loc.read(data.rgb(f), data.frame_intrinsics(f), box=box)
        for t in logits:
            got = r.look.mask(r.user, t) if r.look is not None else np.zeros_like(truth)
            false, missed = mask_false_missed(got[None], truth[None])
            per[t]["iou"].append(mask_iou(got[None], truth[None]))
            per[t]["false"].append(false)
            per[t]["missed"].append(missed)
    return {f"{t:g}": {k: round(float(np.mean(v)), 4) for k, v in m.items()} | {"frames": len(chosen)}
            for t, m in per.items()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", default=["default"])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--logits", type=float, nargs="+", default=list(LOGITS))
    ap.add_argument("--true-box", action="store_true", help="read from the true mask's box")
    ap.add_argument("--backend", default="onnx", choices=["torch", "onnx"])
    ap.add_argument("--out", help="also write the figures to this JSON file")
    args = ap.parse_args()
    results: dict[str, dict] = {}
    for name in args.models:
        loc = Localiser.load(name, backend=args.backend)
        own = loc.settings.mask_logit
        for d in args.data:
            rows = measure(loc, Dataset(d), args.frames, tuple(args.logits), args.true_box)
            results.setdefault(name, {})[Path(d).name] = {"own_logit": own, "by_logit": rows}
            for t, m in rows.items():
                mark = " (its own)" if float(t) == own else ""
                print(f"{name} {Path(d).name} logit {t:>5s}: IoU {m['iou']:.3f}, false {m['false']:.3f}, "
                      f"missed {m['missed']:.3f}{mark}")  # fmt: skip
    if args.out:
        write_json(args.out, results)


if __name__ == "__main__":
    main()
