"""The gap between scenes a close look was trained on and scenes of families it never saw.

Each model is evaluated from the true robot boxes (the finder's share left out: ``robloc evaluate --true-boxes``)
on two validation sets drawn with ``robloc generate --families in`` and ``--families held-out`` (seeds no run
trains on), and the table gives, for each side, the 2D keypoint error (median over images of each image's median,
in the frames' own pixels), the mask IoU and the fitted joints with the robot type given, then the gap: the
held-out figure over the in-family one. `make families` runs it on the models it trains (docs/sim-to-real.md,
"Held-out scene families").

    .venv/bin/python benchmarks/families_gap.py --in out/fam/val-in --held-out out/fam/val-held \\
        --model base=out/fam/two-stage-in fourier=out/fam/two-stage-fourier --out out/fam/gap

Several held-out sets, each ``NAME=PATH`` (a bare path is ``held-out``), give a row each: `make families-axes`
scores sets that hold out one axis of content each (``robloc generate --families held-out --held-out-axes
camera``), to say which kind of unseen content the gap comes from.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from robloc.evaluate.run import evaluate

MEASURES = (  # (name, what the table calls it, lower is better)
    ("px", "2D px (image medians' median)", True),
    ("iou", "mask IoU", False),
    ("joints", "fitted joints cm (type given)", True),
)


def scores(metrics: dict) -> dict[str, float]:
    fitted = metrics.get("fitted", {}).get("given_robot_type", {})
    return {
        "px": metrics["keypoint_error_px_image_median"],
        "iou": metrics["mask_iou"],
        "joints": fitted.get("joint_error_cm", float("nan")),
    }


def gap(held: float, inside: float, lower_better: bool) -> float:
    """How much worse the held-out side reads, as a share of the in-family figure (0.15: 15 % worse)."""
    return (held / inside - 1.0) if lower_better else (1.0 - held / inside)


def gap_table(rows: dict[str, dict[str, dict[str, float]]], held: list[str]) -> str:
    """A markdown table: a row per model (and per held-out set, where there are several), each measure as in /
    held-out / gap. ``rows``: model -> set ("in" and each of ``held``) -> ``scores``."""
    header = ["model"] + (["held-out set"] if len(held) > 1 else []) + [
        f"{label}: in / held-out / gap" for _, label, _ in MEASURES]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, row in rows.items():
        for side in held:
            cells = [name] + ([side] if len(held) > 1 else [])
            for key, _, lower in MEASURES:
                a, b = row["in"][key], row[side][key]
                cells.append(f"{a:.3g} / {b:.3g} / {100 * gap(b, a, lower):+.0f} %")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--in", dest="inside", required=True, help="a data set drawn with --families in")
    ap.add_argument("--held-out", nargs="+", required=True,
                    help="data sets drawn with --families held-out, each [NAME=]PATH")  # fmt: skip
    ap.add_argument("--model", nargs="+", required=True, help="NAME=PATH, two-stage model folders")
    ap.add_argument("--out", required=True, help="folder for the reports and gap.md / gap.json")
    args = ap.parse_args()
    out = Path(args.out)
    held = dict(spec.partition("=")[::2] if "=" in spec else ("held-out", spec) for spec in args.held_out)
    if "in" in held or len(held) < len(args.held_out):
        raise SystemExit("--held-out: each set needs its own name, and not 'in'")
    rows = {}
    for spec in args.model:
        name, _, path = spec.partition("=")
        rows[name] = {
            side: scores(evaluate(path, data, out / f"{name}-{side}", part="all", true_boxes=True, progress=False))
            for side, data in (("in", args.inside), *held.items())
        }
    table = gap_table(rows, list(held))
    out.mkdir(parents=True, exist_ok=True)
    (out / "gap.md").write_text(table + "\n")
    (out / "gap.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(table)


if __name__ == "__main__":
    main()
