"""Choosing a two-stage model's settings on validation data: its "no robot" gate (a score of the finder, the first close
look and the last pass's look, and the threshold that keeps a chosen share of the robots the finder found) and its
mask's threshold (the logit with the best mean mask IoU). Confidences and logits are the close look's own (each close
look trained anew has others), so both are chosen per model and written into its ``model.json`` (``robloc stack``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize
from tqdm import tqdm

from robloc.dataset.format import Dataset
from robloc.errors import InputError
from robloc.infer.api import Localiser
from robloc.infer.stages import CLOSE_MIN_MASK_SHARE, GATE_FEATURES, Gate
from robloc.metrics import mask_iou

# The close look's mask thresholds chosen among: logits on a grid around 0 (probability one half) wide enough that
# the best lies inside it (the shipped close look's: 1.5; docs/geometry.md, "The mask's threshold")
MASK_LOGITS = (-1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0)

KEEP = 0.99  # of the robots the finder found, the share the gate lets through
# With frames drawn without the robot among the validation data (at least MIN_EMPTY of them where the finder saw
# one), the gate weighs these features by a logistic regression of robots against those frames; without, it is
# the close look's mean keypoint confidence alone. Chosen on lab seed 11 + 17 and freecam seed 13 + 19 (the
# default's close look), each trained on one preset and scored on the other at the 99 % gate (robots kept /
# robot-free frames said "no robot"): the confidence alone 0.987 / 0.806 and 0.991 / 0.807, the first look's five
# and the last pass's four beside them 0.975 / 0.994 and 0.996 / 0.984 (docs/geometry.md, "The gate reads the
# last pass too", which has the first look's five alone and the seed-7 test's counts).
FITTED_FEATURES = ("confidence_log_odds", "mask_probability_log_odds", "mask_share_log_odds", "sure_share_log_odds",
                   "finder_peak_logit", "last_confidence_log_odds", "last_mask_probability_log_odds",
                   "last_mask_share_log_odds", "last_sure_share_log_odds")  # fmt: skip
MIN_EMPTY = 20
L2 = 0.01  # on the standardised features' weights: a handful of features, a few hundred frames


def fit_gate(robots: np.ndarray, empties: np.ndarray, features: tuple[str, ...], keep: float = KEEP) -> Gate:
    """The gate of ``features`` (the rows of ``robots`` and ``empties``: their values on frames with and without a
    robot) whose score is a logistic regression's log-odds of a robot (the two kinds weighed equally), and whose
    threshold keeps ``keep`` of ``robots``."""
    x = np.concatenate([robots, empties])
    y = np.concatenate([np.ones(len(robots)), np.zeros(len(empties))])
    mean, scale = x.mean(0), x.std(0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    z = (x - mean) / scale
    weight = np.where(y == 1, 0.5 / len(robots), 0.5 / len(empties))

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        s = z @ w[:-1] + w[-1]
        p = 1.0 / (1.0 + np.exp(-s))
        value = float((weight * (np.logaddexp(0.0, s) - y * s)).sum() + L2 * (w[:-1] ** 2).sum())
        g = weight * (p - y)
        return value, np.concatenate([z.T @ g + 2 * L2 * w[:-1], [g.sum()]])

    w = minimize(loss, np.zeros(x.shape[1] + 1), jac=True, method="L-BFGS-B").x
    gate = Gate(threshold=0.0, features=features, weights=tuple(map(float, w[:-1])), mean=tuple(map(float, mean)),
                scale=tuple(map(float, scale)), bias=float(w[-1]))  # fmt: skip
    return replace(gate, threshold=float(np.quantile(gate.scores(robots), 1.0 - keep)))


def choose_gate(loc: Localiser, data_dirs: list[str | Path], keep: float = KEEP, progress: bool = True) -> dict:
    """The gate that keeps ``keep`` of the robots found on every frame showing one in ``data_dirs`` (labelled
    data sets, validation seeds; each looked at to the end, ``Localiser.gate_evidence``): FITTED_FEATURES
    weighed against the frames drawn without the robot where there are MIN_EMPTY of them, else the mean keypoint
    confidence alone; how often it then answers "no robot" where there is none, and how often the confidence
    alone would have."""
    if not 0.0 < keep <= 1.0:
        raise InputError(f"the share of robots to keep must be in (0, 1], got {keep}")
    robots, empties, sets, unseen, robot_frames = [], [], [], 0, 0
    every = tuple(GATE_FEATURES)
    for d in data_dirs:
        data = Dataset(d)
        sets.append({"data": Path(d).name, "preset": data.meta.get("preset"), "seed": data.meta.get("seed")})
        for f in tqdm(data.frames, desc=f"gate {Path(d).name}", unit="frame", disable=not progress):
            robot_frames += bool(f.robot_visible)
            evidence = loc.gate_evidence(data.rgb(f), data.frame_intrinsics(f))
            if evidence is None or evidence[1].crop_mask.mean() < CLOSE_MIN_MASK_SHARE:  # "no robot" whatever
                unseen += not f.robot_visible  # the gate
                continue
            values = [GATE_FEATURES[name](*evidence) for name in every]
            (robots if f.robot_visible else empties).append(values)
    if not robots:
        raise InputError("the finder found no robot in the data given: no gate can be chosen from them")
    r = np.array(robots)
    e = np.array(empties).reshape(-1, len(every))
    confidence = r[:, every.index("confidence")]
    alone = Gate(threshold=float(np.quantile(confidence, 1.0 - keep)))
    if len(e) >= MIN_EMPTY:
        columns = [every.index(name) for name in FITTED_FEATURES]
        gate = fit_gate(r[:, columns], e[:, columns], FITTED_FEATURES, keep)
    else:
        gate = alone

    def passes(g: Gate, rows: np.ndarray) -> np.ndarray:
        return g.scores(rows[:, [every.index(name) for name in g.features]]) >= g.threshold

    out: dict[str, Any] = {**gate.to_json(), "keep": keep, "chosen_on": sets, "robot_frames": robot_frames,
                           "found_by_finder": len(r), "confirmed": int(passes(gate, r).sum())}  # fmt: skip
    empty_frames = len(e) + unseen
    if empty_frames:
        out["frames_without_robot"] = empty_frames
        out["said_no_robot"] = unseen + int((~passes(gate, e)).sum())
        if gate is not alone:
            out["confidence_alone"] = {"threshold": round(alone.threshold, 6),
                                       "said_no_robot": unseen + int((~passes(alone, e)).sum())}  # fmt: skip
    return out


def choose_mask_logit(
    loc: Localiser, data_dirs: list[str | Path], logits: tuple[float, ...] = MASK_LOGITS, progress: bool = True
) -> dict:
    """The close look's mask threshold (``mask_logit``): of ``logits``, the one whose masks, as ``predict`` answers
    them, have the best mean IoU with the true masks of the frames showing a robot in ``data_dirs`` (labelled
    validation sets; at each image's own resolution; frames where no robot was found count as 0 whatever the
    threshold), with the mean IoU each threshold gave."""
    if not logits:
        raise InputError("no mask thresholds to choose from")
    if not loc.two_stage:
        raise InputError("a mask threshold is chosen for a two-stage model's close look: this model has none")
    ious, sets = [], []
    for d in data_dirs:
        data = Dataset(d)
        sets.append({"data": Path(d).name, "preset": data.meta.get("preset"), "seed": data.meta.get("seed")})
        frames = [f for f in data.frames if f.robot_visible]
        for f in tqdm(frames, desc=f"mask {Path(d).name}", unit="frame", disable=not progress):
            reading = loc.read(data.rgb(f), data.frame_intrinsics(f))
            if reading.look is None:
                ious.append([0.0] * len(logits))
                continue
            true = data.mask(f)[None]
            ious.append([mask_iou(reading.look.mask(reading.user, t)[None], true) for t in logits])
    if not ious:
        raise InputError("the data given show no robot: no mask threshold can be chosen from them")
    mean = np.mean(ious, axis=0)
    # the best mean IoU; among equal ones the threshold nearest 0, probability one half (equal masks at every one)
    best = min(range(len(logits)), key=lambda i: (-round(float(mean[i]), 12), abs(logits[i])))
    return {"logit": float(logits[best]), "chosen_on": sets, "robot_frames": len(ious),
            "mean_iou": {f"{t:g}": round(float(m), 4) for t, m in zip(logits, mean, strict=True)}}  # fmt: skip


def choose_settings(folder: str | Path, gate_data: list[str | Path]) -> tuple[dict[str, Any], dict[str, Any]]:
    """A two-stage folder's "no robot" gate (``choose_gate``), then its mask threshold behind that gate
    (``choose_mask_logit``, on the answers predict will give), chosen on ``gate_data`` and written into its
    model.json: the records of the choice (``gate``, ``mask``, returned) and every preset of its inference
    settings (``robloc.infer.settings``); everything else there is kept."""
    from robloc.fileio import write_json
    from robloc.infer.settings import with_settings
    from robloc.weights import read_model_json

    folder = Path(folder)
    top = read_model_json(folder)
    if "stages" not in top:
        raise InputError(f"{folder} is not a two-stage model folder: a gate is a two-stage model's")
    gate = choose_gate(Localiser.load(folder), gate_data)
    top = {**with_settings(top, gate=Gate.from_json(gate)), "gate": gate}
    write_json(folder / "model.json", top)
    mask = choose_mask_logit(Localiser.load(folder), gate_data)
    write_json(folder / "model.json", {**with_settings(top, mask_logit=float(mask["logit"])), "mask": mask})
    return gate, mask
