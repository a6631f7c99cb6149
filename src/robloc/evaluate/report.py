"""The evaluation report: the paper's Table II and Figures 6-7 for our model, beside the paper's numbers, with
the field's metrics (ADD AUC, PCK AUC), honest baselines and the speed; and a table comparing reports."""

from __future__ import annotations

import csv
import itertools
from pathlib import Path
from typing import Any

import numpy as np

from robloc.camera import Intrinsics
from robloc.dataset.format import Dataset
from robloc.errors import InputError
from robloc.evaluate.fitted import Fitted
from robloc.evaluate.predict import Evaluated
from robloc.fileio import read_json, write_json
from robloc.metrics import (
    Predictions,
    Targets,
    add_auc,
    base_errors,
    confusion_matrix,
    distribution_cm,
    joint_errors,
    line_of_sight_summary,
    mask_false_missed,
    mask_iou,
    paper_metrics,
    pck_auc,
    rank_correlation,
)
from robloc.robots import ROBOT_NAMES, Robot

PAPER = {  # Table II of the paper
    "MO-CNN (paper)": {"mask_accuracy": 0.98, "type_accuracy": 0.983, "joint_error_cm": 3.16, "base_error_cm": 2.74},
    "C-CNN (paper)": {"mask_accuracy": 0.946, "type_accuracy": None, "joint_error_cm": 3.32, "base_error_cm": 2.97},
}
DISTANCE_BINS = (0.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, np.inf)  # metres from the camera to the robot base


def _keypoints(pred: Predictions | Targets) -> np.ndarray:
    return np.concatenate([pred.base[:, None], pred.joints], axis=1)


def _subset(x: Predictions | Targets, keep: np.ndarray):
    return type(x)(x.mask[keep], x.robot_type[keep], x.base[keep], x.joints[keep])


def compute_metrics(
    ev: Evaluated, data: Dataset, robots: list[str], keypoint_names: list[str], canonical: Intrinsics
) -> dict[str, Any]:
    """Every number of the report, from one evaluated split part."""
    pred, gt = ev.pred, ev.gt
    m: dict[str, Any] = paper_metrics(pred, gt)
    pred_kp, gt_kp = _keypoints(pred), _keypoints(gt)
    m["add_auc"] = add_auc(pred_kp, gt_kp)
    robot = gt.mask.reshape(len(gt.mask), -1).any(1)
    if robot.any():  # how the mask errs, over the frames that show the robot
        m["mask_false_share"], m["mask_missed_share"] = mask_false_missed(pred.mask[robot], gt.mask[robot])
    frames = [data.frame(int(i)) for i in ev.ids]
    gt_px = np.stack([f.keypoints_px for f in frames])
    in_image = np.stack([f.in_image for f in frames])
    pred_px = np.where(np.isfinite(pred_kp[..., 2:]) & (pred_kp[..., 2:] > 0), ev.keypoints_px, np.nan)
    m["pck_auc"] = pck_auc(pred_px, gt_px, in_image)
    px_err = np.linalg.norm(pred_px - gt_px, axis=-1)[in_image]
    finite = px_err[np.isfinite(px_err)]
    m["keypoint_error_px"] = float(np.mean(finite)) if len(finite) else None
    # per image the median over its keypoints in view, then the median over images: what one photo's answer is
    # typically off by, in the data set's own pixels (robust to a few lost keypoints per image)
    per_image = np.where(in_image, np.linalg.norm(pred_px - gt_px, axis=-1), np.nan)
    seen = np.isfinite(per_image).any(axis=1)
    m["keypoint_error_px_image_median"] = (
        float(np.median(np.nanmedian(per_image[seen], axis=1))) if seen.any() else None
    )
    # the same in the finder's camera (256x212 for the shipped models), so figures compare across image sizes
    scale = np.array([canonical.fx / data.frame_intrinsics(f).fx for f in frames])[:, None]
    err_canonical = (np.linalg.norm(pred_px - gt_px, axis=-1) * scale)[in_image]
    err_canonical = err_canonical[np.isfinite(err_canonical)]
    m["keypoint_error_px_canonical"] = _stats(err_canonical) | {"camera": f"{canonical.width}x{canonical.height}"}
    m["keypoints_predicted_behind_camera"] = int((~np.isfinite(px_err)).sum())  # left out of the mean above
    m["frames"] = len(ev.ids)
    n_missed = len(ev.not_found_ids)
    m["robot_found"] = {"frames": len(ev.ids) + n_missed, "found": len(ev.ids), "not_found": n_missed,
                        "rate": len(ev.ids) / (len(ev.ids) + n_missed)}  # fmt: skip
    if ev.without_robot:
        m["no_robot"] = {"frames": ev.without_robot, "said_no_robot": ev.said_no_robot,
                         "rate": ev.said_no_robot / ev.without_robot}  # fmt: skip
    errors = joint_errors(pred_kp, gt_kp)
    m["per_keypoint_cm"] = {name: distribution_cm(errors[:, k]) for k, name in enumerate(keypoint_names)}
    m["per_robot"] = {}
    for t, robot in enumerate(robots):
        keep = gt.robot_type == t
        if keep.any():
            m["per_robot"][robot] = {"frames": int(keep.sum()), **paper_metrics(_subset(pred, keep), _subset(gt, keep))}
    m["type_confusion"] = {"robots": robots, "rows_true_columns_predicted": confusion_matrix(
        pred.robot_type, gt.robot_type, len(robots)).tolist()}  # fmt: skip
    distance = np.linalg.norm(gt.base, axis=1)
    m["by_camera_distance"] = []
    for lo, hi in itertools.pairwise(DISTANCE_BINS):
        keep = (distance >= lo) & (distance < hi)
        if keep.any():
            m["by_camera_distance"].append({
                "from_m": lo, "to_m": None if np.isinf(hi) else hi, "frames": int(keep.sum()),
                "joint_error_cm": float(joint_errors(pred.joints[keep], gt.joints[keep]).mean() * 100),
                "base_error_cm": float(base_errors(pred.base[keep], gt.base[keep]).mean() * 100),
            })  # fmt: skip
    m["ms_per_image"] = ev.ms_per_image
    return m


def joint_labels(robot: Robot) -> list[str]:
    """How reports name a robot's joints: ``q1 (shoulder pan)`` for a UR's ``shoulder_pan_joint``."""
    names = [n.removesuffix("_joint").replace("_", " ") for n in robot.joint_names]
    return [f"q{j + 1} ({name})" for j, name in enumerate(names)]


def fitted_metrics(fitted: Fitted, ev: Evaluated, keypoint_names: list[str], robot: Robot) -> dict[str, Any]:
    """The kinematic fit's numbers: the same position errors as the raw output, and what only a fit gives
    (``robot``: whose joints the angle errors are of, the model's first type)."""
    gt_kp = _keypoints(ev.gt)
    kp = fitted.keypoints
    joint_names = joint_labels(robot)
    angles = fitted.joint_angle_error_deg
    ok = np.isfinite(kp).all((1, 2))  # frames the fit could not take keep the raw output's score
    kp = np.where(ok[:, None, None], kp, _keypoints(ev.pred))
    kp_type_given = np.where(ok[:, None, None], fitted.type_given_keypoints, _keypoints(ev.pred))
    types = (
        np.where(fitted.robot_type >= 0, fitted.robot_type, ev.pred.robot_type)
        if fitted.robot_type is not None
        else ev.pred.robot_type
    )
    joint_error = joint_errors(kp[:, 1:], gt_kp[:, 1:]).mean(1)  # per frame, what the answers' own scores rank
    given_type_error = joint_errors(kp_type_given[:, 1:], gt_kp[:, 1:])  # (N, J)
    return {
        "frames_not_fitted": fitted.failed,
        "type_accuracy": float((types == ev.gt.robot_type).mean()),  # what predict returns: the fit may change it
        "joint_error_cm": float(joint_errors(kp[:, 1:], gt_kp[:, 1:]).mean() * 100),
        "base_error_cm": float(base_errors(kp[:, 0], gt_kp[:, 0]).mean() * 100),
        "add_auc": add_auc(kp, gt_kp),
        "base_rotation_error_deg": _stats(fitted.rotation_error_deg),
        "joint_angle_error_deg": {name: _stats(angles[:, j]) for j, name in enumerate(joint_names)},
        "gauge_joints": [joint_names[j] for j in robot.gauge_joints],  # not scored: the keypoints do not show them
        "fit_residual_px": _stats(fitted.residual_px),
        "given_robot_type": {
            "joint_error_cm": float(given_type_error.mean() * 100),
            # per frame, its joints' mean error: the median over frames
            "joint_error_cm_median": float(np.median(given_type_error.mean(1)) * 100),
            "line_of_sight": line_of_sight_summary(kp_type_given[:, 1:], gt_kp[:, 1:]),
            "base_error_cm": float(base_errors(kp_type_given[:, 0], gt_kp[:, 0]).mean() * 100),
            "add_auc": add_auc(kp_type_given, gt_kp),
        },
        "given_joint_angles": {
            "rotation_error_deg": _stats(fitted.calibration_rotation_error_deg),
            "translation_error_cm": _stats(fitted.calibration_translation_error_m * 100),
            **_dream_add(fitted, gt_kp),
        },
        **_refined_metrics(fitted, joint_error),
        **_expected_error_metrics(fitted, joint_error),
    }


def _dream_add(fitted: Fitted, gt_kp: np.ndarray) -> dict[str, float]:
    """DREAM's ADD AUC (0-10 cm): the keypoints of the true joint angles placed by the camera pose fitted from them
    (DREAM's PnP with the joint configuration known); a frame that could not be fitted counts as beyond 10 cm."""
    if fitted.calibration_keypoints is None:
        return {}
    kp = np.where(np.isfinite(fitted.calibration_keypoints), fitted.calibration_keypoints, np.inf)
    return {"add_auc": add_auc(kp, gt_kp)}


def _refined_metrics(fitted: Fitted, joint_error: np.ndarray) -> dict[str, Any]:
    """Render and compare's own numbers, where it ran: the quality score against the fitted joints' error (rank
    correlation: how well it orders the answers), the silhouette's and the close look's mask's IoU."""
    if fitted.quality is None or not np.isfinite(fitted.quality).any():
        return {}
    return {
        "refined": {
            "quality": _stats(fitted.quality),
            "quality_rank_correlation": rank_correlation(fitted.quality, joint_error),
            "silhouette_iou": _stats(fitted.silhouette_iou),
            "mask_iou": _stats(fitted.mask_iou),
        }
    }


def _expected_error_metrics(fitted: Fitted, joint_error: np.ndarray) -> dict[str, Any]:
    """The answers' own expected errors (the model's error model), where it has one: how well they order the
    answers by their fitted joints' error (rank correlation, 1: exactly), the median of the true error over the
    expected one, and the share of answers within a factor of two of it."""
    x = fitted.expected_error
    if x is None or not np.isfinite(x).any():
        return {}
    ok = np.isfinite(x) & np.isfinite(joint_error) & (x > 0)
    ratio = joint_error[ok] / x[ok]
    return {
        "expected_error": {
            "expected_error_cm": _stats(x * 100),
            "rank_correlation": rank_correlation(-x, joint_error),
            "true_over_expected_median": float(np.median(ratio)) if len(ratio) else None,
            "within_2x": float(np.mean((ratio > 0.5) & (ratio < 2))) if len(ratio) else None,
        }
    }


def _stats(x: np.ndarray) -> dict[str, float] | None:
    """Mean, median, 95th percentile over the finite values (None if there are none)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if not len(x):
        return None
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "p95": float(np.percentile(x, 95))}


def baselines(ev: Evaluated, train: Targets | None, n_types: int) -> dict[str, dict[str, float]]:
    """What guessing gets: an all-background mask, the training set's majority type, its mean positions."""
    gt = ev.gt
    out: dict[str, dict[str, float]] = {
        "all-background mask": {
            "mask_accuracy": float((~gt.mask).mean()),
            "mask_iou": mask_iou(np.zeros_like(gt.mask), gt.mask),
        }
    }
    if train is not None and len(train.base):
        majority = int(np.bincount(train.robot_type, minlength=n_types).argmax())
        out["majority type"] = {"type_accuracy": float((gt.robot_type == majority).mean())}
        n = len(gt.base)
        mean_base = np.broadcast_to(train.base.mean(0), (n, 3))
        mean_joints = np.broadcast_to(train.joints.mean(0), (n, *train.joints.shape[1:]))
        guess = Targets(gt.mask, gt.robot_type, mean_base, mean_joints)
        out["mean positions"] = {
            "joint_error_cm": float(joint_errors(mean_joints, gt.joints).mean() * 100),
            "base_error_cm": float(base_errors(mean_base, gt.base).mean() * 100),
            "add_auc": add_auc(_keypoints(guess), _keypoints(gt)),
        }
    return out


def _fmt(v: Any, kind: str) -> str:
    if v is None:
        return "-"
    if kind == "%":
        return f"{100 * v:.1f} %"
    if kind == "cm":
        return f"{v:.2f} cm"
    return f"{v:.3f}"


def write_report(
    out: Path,
    metrics: dict[str, Any],
    base: dict[str, dict[str, float]],
    context: dict[str, Any],
    figures: list[tuple[str, str]],
) -> None:
    """``metrics.json`` and ``report.md`` in ``out``."""
    write_json(out / "metrics.json", {**metrics, "baselines": base, "context": context})
    # the paper's Table II beside robloc's where the robots are the paper's (reports before "robots": theirs)
    beside_paper = set(context.get("robots", ROBOT_NAMES)) <= set(ROBOT_NAMES)
    rows = [
        ("mask_accuracy", "Mask accuracy", "%"),
        ("type_accuracy", "Robot type accuracy", "%"),
        ("joint_error_cm", "Joint position error (mean)", "cm"),
        ("base_error_cm", "Base position error (mean)", "cm"),
    ]
    lines = [
        f"# robloc evaluation: {context['model']}",
        "",
        f"Data: `{context['data']}` ({context['preset']} preset), protocol `{context['protocol']}`, part "
        f"`{context['part']}`, {metrics['frames']} frames."
        + (
            " The paper's numbers come from its own recordings (random 80/20 over nine fixed-camera recordings); "
            "ours from the data and split named here."
            if beside_paper
            else ""
        )
        + (
            " Run with the speed setting (`--fast`): no search inside the finder's box, no type vote."
            if metrics.get("fast")
            else ""
        ),
        "",
        "| Measure | robloc | MO-CNN (paper) | C-CNN (paper) |" if beside_paper else "| Measure | robloc |",
        "|---|---|---|---|" if beside_paper else "|---|---|",
    ]
    for key, label, kind in rows:
        paper = [_fmt(PAPER[p][key], kind) for p in PAPER]
        lines.append(f"| {label} | {_fmt(metrics[key], kind)} | {paper[0]} | {paper[1]} |" if beside_paper
                     else f"| {label} | {_fmt(metrics[key], kind)} |")  # fmt: skip
    lines += [
        "",
        "## The field's metrics",
        "",
        f"- mask IoU {metrics['mask_iou']:.3f}"
        + (
            f" (of its pixels {100 * metrics['mask_false_share']:.1f} % not robot; of the robot's "
            f"{100 * metrics['mask_missed_share']:.1f} % missed)"
            if "mask_false_share" in metrics
            else ""
        ),
        f"- ADD AUC (all {len(metrics['per_keypoint_cm'])} keypoints, base included; mean 3D distance per image, "
        f"0-10 cm): {metrics['add_auc']:.3f}",
        f"- PCK AUC (2D, keypoints inside the image, 0-20 px at {context['image_size']}): {metrics['pck_auc']:.3f}",
        f"- mean 2D keypoint error: {_fmt(metrics['keypoint_error_px'], 'f')} px at {context['image_size']}",
        f"- 2D keypoint error, median over images of each image's median: "
        f"{_fmt(metrics.get('keypoint_error_px_image_median'), 'f')} px at {context['image_size']}",
    ]
    fails = metrics.get("failures")
    if fails:
        kinds = ", ".join(f"{kind} {n}" for kind, n in fails["kinds"].items())
        lines.append(f"- failed keypoints ({fails['rule']}): {fails['failed']} of {fails['keypoints_in_view']} in "
                     f"view, in {fails['frames_with_a_failure']} frames: {kinds} (`failures.png`)")  # fmt: skip
    c = metrics.get("keypoint_error_px_canonical")
    if c:
        lines.append(f"- 2D keypoint error in the finder's camera ({c['camera']}): mean {c['mean']:.2f} px, median "
                     f"{c['median']:.2f} px, 95th percentile {c['p95']:.2f} px")  # fmt: skip
    f = metrics.get("robot_found")
    if f:
        lines.append(f"- robot found in {f['found']} of {f['frames']} frames ({100 * f['rate']:.1f} %); the numbers "
                     "above are over the frames where it was found")  # fmt: skip
    n = metrics.get("no_robot")
    if n:
        lines.append(f"- frames drawn without the robot: \"no robot\" in {n['said_no_robot']} of {n['frames']} "
                     f"({100 * n['rate']:.1f} %)")  # fmt: skip
    lines += [
        "",
        "## Baselines (what guessing gets)",
        "",
        "| baseline | " + " | ".join(sorted({k for b in base.values() for k in b})) + " |",
    ]
    keys = sorted({k for b in base.values() for k in b})
    lines.append("|---" * (len(keys) + 1) + "|")
    for name, b in base.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(b.get(k), "f") for k in keys) + " |")
    if "fitted" in metrics:
        lines += _fitted_lines(metrics)
    lines += ["", "## Per keypoint (cm)", "", "| keypoint | mean | median | 95th percentile |", "|---|---|---|---|"]
    for name, d in metrics["per_keypoint_cm"].items():
        lines.append(f"| {name} | {d['mean']:.2f} | {d['median']:.2f} | {d['p95']:.2f} |")
    lines += ["", "## Per robot", "", "| robot | frames | mask | type | joints | base |", "|---|---|---|---|---|---|"]
    for robot, r in metrics["per_robot"].items():
        lines.append(
            f"| {robot} | {r['frames']} | {_fmt(r['mask_accuracy'], '%')} | {_fmt(r['type_accuracy'], '%')} | "
            f"{_fmt(r['joint_error_cm'], 'cm')} | {_fmt(r['base_error_cm'], 'cm')} |"
        )
    conf = metrics["type_confusion"]
    lines += ["", "## Type confusion (rows: true, columns: predicted)", "",
              "| | " + " | ".join(conf["robots"]) + " |", "|---" * (len(conf["robots"]) + 1) + "|"]  # fmt: skip
    for robot, row in zip(conf["robots"], conf["rows_true_columns_predicted"], strict=True):
        lines.append(f"| {robot} | " + " | ".join(str(v) for v in row) + " |")
    lines += [
        "",
        "## Errors against camera distance",
        "",
        "| distance (m) | frames | joints | base |",
        "|---|---|---|---|",
    ]
    for b in metrics["by_camera_distance"]:
        to = "..." if b["to_m"] is None else f"{b['to_m']:.1f}"
        lines.append(
            f"| {b['from_m']:.1f}-{to} | {b['frames']} | {b['joint_error_cm']:.2f} cm | {b['base_error_cm']:.2f} cm |"
        )
    lines += [
        "",
        "## Speed",
        "",
        f"The networks with their warps (Localiser.read), batch 1, median, {context['input_size']}"
        f"{' (the speed setting, --fast: no search, no type vote)' if metrics.get('fast') else ''}: "
        f"{metrics['ms_per_image']:.1f} ms per image on "
        f"{context['hardware']} ({context['threads']} torch threads); the paper: 15 ms on a GTX 1080.",
        "",
        "## Figures",
        "",
    ]
    lines += [f"![{title}]({name})\n" for name, title in figures]
    (out / "report.md").write_text("\n".join(lines) + "\n")


def _gauge_words(f: dict[str, Any]) -> str:
    """Which joints the keypoints do not show (the fit's gauge), in words."""
    gauge = [name.split(" ")[0] for name in f.get("gauge_joints", ["q1", "q6"])]  # older reports: a UR's
    if not gauge:
        return "every joint shows in keypoints"
    return f"{' and '.join(gauge)} {'does' if len(gauge) == 1 else 'do'} not show in keypoints, see `robloc.fit`"


def _fitted_lines(metrics: dict[str, Any]) -> list[str]:
    f = metrics["fitted"]
    g = f["given_joint_angles"]
    t = f.get("given_robot_type")  # reports written before it was measured lack it
    tj, tb, ta = ("-", "-", "-") if t is None else (
        _fmt(t["joint_error_cm"], "cm"), _fmt(t["base_error_cm"], "cm"), f"{t['add_auc']:.3f}")  # fmt: skip
    lines = [
        "",
        "## Raw network output and the kinematic fit, side by side",
        "",
        "The last column fits with the true robot type, as `robloc predict --robot` does when the user says which."
        + (
            f" The fit weighs the robot's outline against the mask, {f['outline_weight']:g} times the keypoints "
            "(`--outline`)."
            if f.get("outline_weight")
            else ""
        ),
        "",
        "| Measure | raw | fitted | fitted, robot type given |",
        "|---|---|---|---|",
        f"| Joint position error | {_fmt(metrics['joint_error_cm'], 'cm')} | {_fmt(f['joint_error_cm'], 'cm')} "
        f"| {tj} |",
        f"| Base position error | {_fmt(metrics['base_error_cm'], 'cm')} | {_fmt(f['base_error_cm'], 'cm')} | {tb} |",
        f"| ADD AUC (0-10 cm) | {metrics['add_auc']:.3f} | {f['add_auc']:.3f} | {ta} |",
        f"| Robot type accuracy | {_fmt(metrics['type_accuracy'], '%')} | {_fmt(f.get('type_accuracy'), '%')} | - |",
        f"| Base rotation error, mean / median (the fit's gauge) | - | {_pair(f['base_rotation_error_deg'], 'deg')} "
        "| - |",
        f"| Fit residual, mean / median | - | {_pair(f['fit_residual_px'], 'px')} | - |",
        f"| Frames the fit could not take | - | {f['frames_not_fitted']} | - |",
        "",
        f"Joint angle error, mean / median (degrees; {_gauge_words(f)}):",
        "",
        "| joint | mean | median | 95th percentile |",
        "|---|---|---|---|",
    ]
    for name, d in f["joint_angle_error_deg"].items():
        lines.append(f"| {name} | - | - | - |" if d is None else
                     f"| {name} | {d['mean']:.1f} | {d['median']:.1f} | {d['p95']:.1f} |")  # fmt: skip
    lines += [
        "",
        f"With the joint angles given (hand-eye calibration from one image), mean / median: base rotation error "
        f"{_pair(g['rotation_error_deg'], 'deg')}, translation error {_pair(g['translation_error_cm'], 'cm')}"
        + (
            f"; DREAM's ADD AUC (its keypoints placed by that pose, 0-10 cm) {g['add_auc']:.3f}."
            if "add_auc" in g
            else "."
        ),
    ]
    los = (t or {}).get("line_of_sight")
    if los:
        lines += [
            "",
            f"Fitted with the robot type given, each frame's joints: {_fmt(t['joint_error_cm'], 'cm')} mean, "
            f"{_fmt(t['joint_error_cm_median'], 'cm')} median; along the camera's line of sight "
            f"{los['along_cm_mean']:.2f} / {los['along_cm_median']:.2f} cm, across it {los['across_cm_mean']:.2f} / "
            f"{los['across_cm_median']:.2f} cm (mean / median): {100 * los['along_share']:.0f} % of the squared "
            f"error lies along it. The fitted joints are {los['along_signed_cm_median']:+.2f} cm farther than the "
            f"truth (median; distance ratio {los['distance_ratio_median']:.3f}).",
        ]
    r = f.get("refined")
    if r is not None:
        lines += [
            "",
            "Render and compare (`--refine`): the answer's quality score orders the answers by their fitted joints' "
            f"error with a rank correlation of {r['quality_rank_correlation']:.2f} (1: exactly); the answer's "
            f"rendered silhouette has an IoU with the true mask of {_pair(r['silhouette_iou'], '')}, the close "
            f"look's mask {_pair(r['mask_iou'], '')} (mean / median, in the image's own pixels).",
        ]
    x = f.get("expected_error")
    if x is not None:
        lines += [
            "",
            f"How far off each answer says it is (`expected_error_m`, {_pair(x['expected_error_cm'], 'cm')}): it "
            f"orders the answers by their fitted joints' error with a rank correlation of {x['rank_correlation']:.2f}"
            f" (1: exactly); the true error is {x['true_over_expected_median']:.2f} times the expected one (median), "
            f"within a factor of two of it in {100 * x['within_2x']:.0f} % of the answers.",
        ]
    return lines


def _pair(d: dict[str, float] | None, unit: str) -> str:
    return "-" if d is None else f"{d['mean']:.2f} / {d['median']:.2f} {unit}"


def compare_reports(paths: list[str | Path]) -> str:
    """A markdown table of several reports' headline numbers: per report its raw network output and, where the
    report has it, the kinematic fit's."""
    keys = ["mask_accuracy", "mask_iou", "type_accuracy", "joint_error_cm", "base_error_cm", "add_auc", "pck_auc"]
    header = ["report", "model", "trained", "test data", "protocol", "frames", "output", *keys, "base_rotation_deg",
              "calib_rot_deg", "calib_trans_cm", "2D px mean / median (finder camera)", "robot found",
              "fitted, true type: joints / base cm"]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for p in paths:
        p = Path(p)
        path = p / "metrics.json" if p.is_dir() else p
        m = read_json(path, f"{p} holds no metrics.json: not a robloc evaluation report")
        if not isinstance(m, dict) or "context" not in m:
            raise InputError(f"{path} is not a robloc evaluation report")
        ctx = m["context"]
        data = f"{'/'.join(Path(str(ctx.get('data', '-'))).parts[-2:])} ({ctx.get('preset', '-')})"
        first = [str(p), str(ctx.get("architecture", "-")), str(ctx.get("trained", "-")), data,
                 f"{ctx.get('protocol')}/{ctx.get('part')}",
                 str(m.get("frames"))]  # fmt: skip
        if ctx.get("boxes", "").startswith("true"):
            first[1] += ", true boxes"
        c, found = m.get("keypoint_error_px_canonical"), m.get("robot_found")
        two_d = "-" if not c else f"{c['mean']:.2f} / {c['median']:.2f}"
        found_cell = "-" if not found else f"{found['found']}/{found['frames']}"
        lines.append("| " + " | ".join([*first, "raw"] + [_fmt(m.get(k), "f") for k in keys] + ["-"] * 3
                                       + [two_d, found_cell, "-"]) + " |")  # fmt: skip
        f = m.get("fitted")
        if f:
            values = [_fmt(m.get(k), "f") if k not in f else _fmt(f[k], "f") for k in keys]
            g, t = f["given_joint_angles"], f.get("given_robot_type")
            extra = [_median(f["base_rotation_error_deg"]), _median(g["rotation_error_deg"]),
                     _median(g["translation_error_cm"]), "-", found_cell,
                     "-" if not t else f"{t['joint_error_cm']:.2f} / {t['base_error_cm']:.2f}"]  # fmt: skip
            lines.append("| " + " | ".join([*first, "fitted", *values, *extra]) + " |")
    for name, paper in PAPER.items():
        cells = [name, "-", "-", "the paper's", "paper", "-", "-"] + [_fmt(paper.get(k), "f") for k in keys] + ["-"] * 6
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Rotation and calibration columns: medians in degrees and cm (base rotation in the fit's gauge)."]
    return "\n".join(lines)


def _median(d: dict[str, float] | None) -> str:
    return "-" if d is None else f"{d['median']:.2f}"


def read_training_logs(model_path: Path) -> tuple[list[dict], list[dict]] | None:
    """The run's ``log.csv`` and ``val.csv``, if the model came from a training run folder."""
    for folder in (model_path, model_path.parent):
        if (folder / "log.csv").is_file():
            with (folder / "log.csv").open(newline="") as f:
                train = list(csv.DictReader(f))
            val = []
            if (folder / "val.csv").is_file():
                with (folder / "val.csv").open(newline="") as f:
                    val = list(csv.DictReader(f))
            return train, val
    return None
