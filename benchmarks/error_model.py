"""Fit a model's error model (``robloc.infer.quality``) on validation renders, and measure it on other sets.

    .venv/bin/python benchmarks/error_model.py --model default --fit out/r39/val-freecam out/r39/val-lab \
        --check out/r39/test out/r39/realdev [--write src/robloc/weights/default]

Every frame with a robot is answered as ``robloc predict`` answers it (the model's default settings, or
``--preset``'s; onnxruntime where the model has its graphs); each fitted answer's features (``answer_features``)
and its fitted joints' mean error against the truth are collected. The error model is fitted on the ``--fit`` sets
together; it is scored on each set (the ``--fit`` ones each by a model fitted on the others alone, so no set scores
a model it chose) by the rank correlation of the expected error with the true one (Spearman; 1: the same order),
the median of true over expected, and the share of answers within a factor of two; so is the model's own saved
error model, where it has one. ``--write`` saves the model fitted on every ``--fit`` set into that model folder's
model.json, in every preset (``with_settings``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.fileio import write_json
from robloc.infer.api import Localiser
from robloc.infer.quality import answer_features, fit_error_model
from robloc.infer.settings import with_settings
from robloc.metrics import joint_errors, rank_correlation


def collect(loc: Localiser, root: str) -> tuple[np.ndarray, np.ndarray]:
    """(features (N, F), fitted joints' mean error (N,) in metres, the base left out as evaluate leaves it out of
    the joints) of every fitted answer of a data set."""
    data = Dataset(root)
    rows, errors = [], []
    for f in tqdm([f for f in data.frames if f.robot_visible], desc=Path(root).name, unit="frame"):
        r = loc.read(data.rgb(f), data.frame_intrinsics(f))
        if not r.robot_found:
            continue
        p = loc.answer(r)
        if p.T_cam_base is None:
            continue
        size = (p.intrinsics.width, p.intrinsics.height)
        rows.append(answer_features(p.fit_residual_px, p.box, size, p.keypoint_confidence,
                                    max(p.type_probs.values()), p.T_cam_base))  # fmt: skip
        errors.append(float(joint_errors(p.keypoints_cam[1:], f.keypoints_cam[1:]).mean()))  # as evaluate scores
    return np.array(rows), np.array(errors)


def scores(model, X: np.ndarray, e: np.ndarray) -> dict[str, float]:
    expected = np.array([model.expected_error_m(x) for x in X])
    ratio = e / expected
    return {
        "answers": len(e),
        "rank_correlation": round(rank_correlation(-expected, e), 3),  # high where the error is high
        "true_over_expected_median": round(float(np.median(ratio)), 3),
        "within_2x": round(float(np.mean((ratio > 0.5) & (ratio < 2))), 3),
        "error_cm_median": round(float(np.median(e) * 100), 2),
        "error_cm_range": [round(float(e.min() * 100), 2), round(float(e.max() * 100), 2)],
        "error_cm_mean": round(float(e.mean() * 100), 2),
        # what dropping the answers it is least sure of leaves: the mean error of the surest quarter and half
        "surest_quarter_cm_mean": round(float(e[expected <= np.percentile(expected, 25)].mean() * 100), 2),
        "surest_half_cm_mean": round(float(e[expected <= np.percentile(expected, 50)].mean() * 100), 2),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="default")
    ap.add_argument("--backend", default="onnx")
    ap.add_argument(
        "--preset",
        choices=["default", "fast", "refined"],
        default="default",
        help="answer with this preset of the model's settings (the model is fitted for each alike)",
    )
    ap.add_argument("--fit", nargs="+", required=True, help="validation sets the model is fitted on")
    ap.add_argument("--check", nargs="*", default=[], help="sets it is only measured on")
    ap.add_argument("--ridge", type=float, default=1.0)
    ap.add_argument("--write", help="a model folder whose model.json gets the fitted error model")
    ap.add_argument("--out", help="write the figures as JSON here")
    args = ap.parse_args(argv)
    loc = Localiser.load(args.model, backend=args.backend, fast=args.preset == "fast",
                         refine=args.preset == "refined")  # fmt: skip
    data = {root: collect(loc, root) for root in [*args.fit, *args.check]}
    model = fit_error_model(np.concatenate([data[r][0] for r in args.fit]),
                            np.concatenate([data[r][1] for r in args.fit]), args.ridge)  # fmt: skip
    report = {"model": dict(model.__dict__), "sets": {}}
    for root in args.fit:
        others = [o for o in args.fit if o != root] or [root]
        held = fit_error_model(np.concatenate([data[o][0] for o in others]),
                               np.concatenate([data[o][1] for o in others]), args.ridge)  # fmt: skip
        report["sets"][root] = {"scored_by": "a model fitted on " + ", ".join(others), **scores(held, *data[root])}
    for root in args.check:
        report["sets"][root] = {"scored_by": "the model fitted on every --fit set", **scores(model, *data[root])}
    saved = loc.settings.error_model
    if saved is not None:  # what the model's own error model makes of every set
        report["saved_model"] = {root: scores(saved, *data[root]) for root in data}
    print(json.dumps(report, indent=1, default=list))
    if args.out:
        write_json(args.out, json.loads(json.dumps(report, default=list)))
    if args.write:
        path = Path(args.write) / "model.json"
        saved = with_settings(json.loads(path.read_text()), error_model=model)
        if "card" in saved:  # the card's settings are the default preset's (what its figures were measured with)
            saved["card"]["inference"] = saved["inference"]["default"]
        write_json(path, saved)
        print(f"wrote the error model into {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
