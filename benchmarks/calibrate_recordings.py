"""`robloc calibrate` on fixed-camera recordings with known truth: each recording of a data set (the `recording`
or `paper` preset) written out as the user's CSV of image,<joint angles> with its camera_info YAML, calibrated by
the command line as a user runs it, and the camera-to-base pose it writes compared with the recording's true one.
Printed and written: per recording the rotation and translation error and the reported 1-sigma, and their medians.

    .venv/bin/python benchmarks/calibrate_recordings.py --model out/panda/panda --data out/panda/recordings \
        --robot panda --images 24 --out out/panda/calibrate.json [--calibrate-args "--outline 3"]
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from robloc.dataset.format import Dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True, help="a data set of fixed-camera recordings (recording, paper preset)")
    ap.add_argument("--robot", help="passed to robloc calibrate --robot")
    ap.add_argument("--images", type=int, default=24, help="images a recording gives (spread evenly over it)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--calibrate-args", default="", help='more flags for robloc calibrate, e.g. "--outline 3"')
    args = ap.parse_args()
    data = Dataset(args.data)
    recordings: dict[str, list] = {}
    for f in data.frames:
        if f.robot_visible:
            recordings.setdefault(f.recording, []).append(f)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        K = data.intrinsics
        camera = Path(tmp) / "camera_info.yaml"
        K.to_yaml(camera)
        for name, frames in recordings.items():
            chosen = [frames[i] for i in np.linspace(0, len(frames) - 1, min(args.images, len(frames))).astype(int)]
            table = Path(tmp) / f"{name}.csv"
            with table.open("w", newline="") as fh:
                w = csv.writer(fh)
                for f in chosen:
                    w.writerow([str((data.root / f.rgb).resolve()), *(f"{v:.9f}" for v in f.q)])
            out = Path(tmp) / f"{name}.yaml"
            robot = ["--robot", args.robot] if args.robot else []
            cmd = [sys.executable, "-m", "robloc.cli", "calibrate", str(table), "--intrinsics", str(camera),
                   "--model", args.model, "--out", str(out), *robot, *args.calibrate_args.split()]  # fmt: skip
            run = subprocess.run(cmd, capture_output=True, text=True)
            if run.returncode != 0:
                rows.append({"recording": name, "error": run.stderr.strip().splitlines()[-1]})
                print(f"{name}: {rows[-1]['error']}")
                continue
            cal = yaml.safe_load(out.read_text().split("\n", 1)[1])
            T, truth = np.array(cal["T_cam_base"]), chosen[0].T_cam_base
            rot = float(np.degrees(Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).magnitude()))
            rows.append({
                "recording": name, "images": len(chosen), "used": cal["frames_used"],
                "rotation_error_deg": rot, "translation_error_cm": 100 * float(np.linalg.norm(T[:3, 3] - truth[:3, 3])),
                "camera_distance_m": float(np.linalg.norm(truth[:3, 3])), "last_line": run.stdout.strip()[-300:],
                "silhouette_iou": (cal.get("silhouettes") or {}).get("iou_median"),
                "doubtful": bool((cal.get("silhouettes") or {}).get("doubtful")),
            })  # fmt: skip
            r = rows[-1]
            iou = "" if r["silhouette_iou"] is None else f", silhouettes' IoU {r['silhouette_iou']:.2f}"
            print(f"{name}: {r['rotation_error_deg']:.2f} deg / {r['translation_error_cm']:.1f} cm from {r['used']} of "
                  f"{r['images']} images, camera {r['camera_distance_m']:.2f} m away{iou}"
                  + (" (reported doubtful)" if r["doubtful"] else ""))  # fmt: skip
    ok = [r for r in rows if "error" not in r]
    summary = {
        "model": args.model, "data": args.data, "images_per_recording": args.images, "recordings": rows,
        "calibrate_args": args.calibrate_args,
        "median_rotation_error_deg": float(np.median([r["rotation_error_deg"] for r in ok])) if ok else None,
        "median_translation_error_cm": float(np.median([r["translation_error_cm"] for r in ok])) if ok else None,
    }  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=2))
    if ok:
        print(f"median over {len(ok)} recordings: {summary['median_rotation_error_deg']:.2f} deg / "
              f"{summary['median_translation_error_cm']:.1f} cm; wrote {args.out}")  # fmt: skip


if __name__ == "__main__":
    main()
