"""A model folder ready to hand to someone: the trained weights, and a model card written from the records the
run and its evaluation left behind (never typed by hand), so that re-running the command that made it gives the
same card with the same numbers."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from robloc.errors import InputError
from robloc.fileio import atomic_path, read_json, write_json
from robloc.infer.settings import InferenceSettings, with_settings
from robloc.model import stage_weights, write_weights
from robloc.weights import model_folder, read_model_json, record_weights, stage_folders

DEPTH_WORDS = {  # ModelConfig.depth_units
    "metres": "in metres",
    "robot": "in units of the robot's reach, in metres by the type predict settles on",
    "type": "read once per robot type, predict taking its type's",
}
KEYPOINT_TYPE_WORDS = ", the type read from its pooled features and at its keypoints"  # CropHeadWidths.keypoint_type
TYPE_BRANCH_WORDS = ", the type read by a branch of its own (the backbone's late blocks, copied)"  # ... .type_branch
ARCH_WORDS = {
    "mocnn": "The paper's multi-objective CNN",
    "kpnet": "A keypoint network: per keypoint a heatmap and a depth map, lifted to 3D with the camera model",
    "cropnet": "The close look: per keypoint a heatmap, a depth in the crop's zoom and a trained confidence, on a "
    "crop around the robot cut through the crop camera",
}


def _read(path: Path, what: str) -> dict[str, Any]:
    d = read_json(path, f"{path.parent} holds no {path.name}: not {what}")
    if not isinstance(d, dict):
        raise InputError(f"{path} is not {what}")
    return d


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def _wall(trained: dict[str, Any]) -> str:
    """A run's training time as recorded (a run resumed from a checkpoint older than wall times: from then on)."""
    if "wall_s" not in trained:
        return "not recorded"
    since = trained.get("wall_s_from_step")
    return _hours(trained["wall_s"]) + (f" (from step {since} on; the steps before were not timed)" if since else "")


def write_model_card(
    run: str | Path,
    report: str | Path,
    out: str | Path,
    command: str,
    real_report: str | Path | None = None,
    chain: list[str] | None = None,
) -> Path:
    """Copy the final model of training run ``run`` into ``out`` with ``MODEL_CARD.md``; ``report`` is the
    ``robloc evaluate`` report on a test set the run never saw, ``real_report`` (optional) one on labelled real
    photographs, ``command`` the one that reproduces it all and ``chain`` the commands it runs, in order."""
    run, report, out = Path(run), Path(report), Path(out)
    record, folder, meta, metrics, train_data, test_data = _records(run, report)
    trained = meta.get("trained") or {}
    cfg = record["train"]
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "model.safetensors") as tmp:
        shutil.copyfile(folder / "model.safetensors", tmp)
    card = {
        "command": command,
        **_chain(chain),
        "train_data": _data_summary(train_data, record["data"]["split"]),
        "test_data": {
            **_data_summary(test_data, metrics["context"]["part"]),
            **(
                {"held_out_of_split": record["data"]["split"], "test_frames": metrics["frames"]}
                if _held_out(record, metrics)
                else {}
            ),
        },
        "steps": cfg["steps"],
        "batch_size": cfg["batch_size"],
        "trained": trained,
        "evaluation": _evaluation(metrics),
    }
    if record.get("init"):  # the run continued another model's weights: say which and how it was made
        card["started_from"] = _started_from(Path(record["init"]))
    if real_report is not None:
        card["real_photos"] = _real_photos(Path(real_report))
    record_weights(out, _no_absolute_paths({**{k: v for k, v in meta.items() if k != "card"}, "card": card}))
    real = _for_real_photos(train_data.get("config", {}).get("randomisation", {}), cfg)
    (out / "MODEL_CARD.md").write_text(
        _card_markdown(card, cfg, meta, (report / "report.md").read_text(), real, name=out.name)
    )
    return out


HEADLINE = ("mask_accuracy", "mask_iou", "type_accuracy", "joint_error_cm", "base_error_cm", "add_auc", "pck_auc")


def _evaluation(metrics: dict[str, Any]) -> dict[str, float]:
    """A card's headline figures from a report's metrics, and DREAM's ADD (the keypoints placed by the camera
    fitted from the true joint angles) where the report has it."""
    out = {k: metrics[k] for k in HEADLINE}
    dream = metrics.get("fitted", {}).get("given_joint_angles", {}).get("add_auc")
    if dream is not None:
        out["add_auc_given_joint_angles"] = dream
    return out


def _held_out(record: dict[str, Any], metrics: dict[str, Any]) -> bool:
    """Whether the report scores the test part of the very split the run trained on (frames it never saw of its
    own data set: the paper's protocol)."""
    ctx = metrics["context"]
    return (
        Path(ctx["data"]).resolve() == Path(record["data"]["path"]).resolve()
        and ctx.get("protocol") == record["data"].get("split")
        and ctx.get("part") == "test"
        and record["train"].get("train_part", "train") != "test"
    )


def _records(run: Path, report: Path) -> tuple[dict, Path, dict, dict, dict, dict]:
    """A run's record, its final model folder and model.json, the report's metrics, the training and the test
    data's meta.json; refuses a test set made with the training data's seed."""
    record = _read(run / "config.json", "a robloc training run")
    folder = model_folder(run)
    meta = read_model_json(folder)
    metrics = _read(report / "metrics.json", "a robloc evaluation report")
    train_data = _read(Path(record["data"]["path"]) / "meta.json", "a robloc data set")
    test_data = _read(Path(metrics["context"]["data"]) / "meta.json", "a robloc data set")
    held_out = _held_out(record, metrics)
    same_seed = test_data.get("seed") == train_data.get("seed") and test_data.get("preset") == train_data.get("preset")
    if same_seed and not held_out:
        raise InputError(f"the test set {metrics['context']['data']} has the training data's seed: not unseen data")
    return record, folder, meta, metrics, train_data, test_data


def _real_photos(real_report: Path) -> dict[str, Any]:
    """The card's summary of an evaluation on labelled real photographs."""
    real_metrics = _read(real_report / "metrics.json", "a robloc evaluation report")
    real_data = _read(Path(real_metrics["context"]["data"]) / "meta.json", "a robloc data set")
    return {
        "data": Path(real_metrics["context"]["data"]).name,
        "frames": real_data["frames"],
        "image_size": real_data["image_size"],
        **{k: real_metrics[k] for k in HEADLINE},
    }


def _data_summary(meta: dict[str, Any], part: str) -> dict[str, Any]:
    photos = meta.get("backgrounds")
    return {
        "preset": meta["preset"],
        "seed": meta["seed"],
        "frames": meta["frames"],
        "image_size": meta["image_size"],
        "part": part,
        "photos": photos,
    }


def _evaluated_on(te: dict[str, Any]) -> str:
    size = f"{te['image_size'][0]}x{te['image_size'][1]}"
    if te.get("held_out_of_split"):  # the paper's protocol
        return (f"`robloc evaluate` on the test part of the training data's `{te['held_out_of_split']}` split "
                f"({te['test_frames']} of the `{te['preset']}` seed-{te['seed']} set's {te['frames']} frames at "
                f"{size}, none of them trained on: the paper's protocol), photos: {_photos(te)}.")  # fmt: skip
    return (f"`robloc evaluate` on a `{te['preset']}` test set generated with seed {te['seed']} (training never saw "
            f"it): {te['frames']} frames at {size}, photos: {_photos(te)}.")  # fmt: skip


def _decay(cfg: dict[str, Any]) -> str:
    """How a run's learning rate fell (runs recorded before the knob decayed exponentially)."""
    return "along half a cosine" if cfg.get("lr_decay") == "cosine" else "exponentially"


def _photos(d: dict[str, Any]) -> str:
    p = d["photos"]
    return "none (procedural textures only)" if not p else f"{p['photos']} photos, sha256 `{p['sha256'][:16]}...`"


def _for_real_photos(r: dict[str, Any], cfg: dict[str, Any]) -> list[str]:
    """What the training data and augmentation did for real photographs, from their recorded settings."""
    if not r:
        return []

    def span(key: str) -> str:
        lo, hi = r[key]
        return f"{lo:g}-{hi:g}"

    return [
        f"- Robot mounts: {', '.join(r['support_kinds'])} "
        f"(weights {', '.join(f'{w:g}' for w in r['support_weights'])})",
        f"- Clutter: {span('distractors')} distractor objects, {span('furniture')} pieces of furniture, "
        f"{span('walls')} walls; an occluder in front of the robot in {100 * r['occluder_probability']:.0f} % of "
        "frames",
        f"- Surfaces: {100 * r['textured_share']:.0f} % textured, {100 * r['photo_share']:.0f} % of those with "
        "the background photos; backdrops from the photos",
        *(
            [
                f"- Lab clutter: {span('racks')} open metal racks; blown-out windows with mullions and glow behind "
                f"the robot, the rest of the room darkened, in {100 * r['window_probability']:.0f} % of frames"
            ]
            if r.get("racks", (0, 0))[1] > 0 or r.get("window_probability", 0) > 0
            else []
        ),
        f"- Light and camera: {span('lights')} lights, exposure {span('exposure')}, gamma {span('gamma')}, glare "
        f"in {100 * r['glare_probability']:.0f} % of frames, robot brightness {span('robot_brightness')}",
        f"- Training: photometric augmentation {cfg['augment']:g}; grey field-of-view bands (what a 16:9 camera "
        f"looks like after the warp) on {100 * cfg.get('fov_bands', 0.0):.0f} % of images",
    ]


def _real_section(real: dict[str, Any] | None) -> list[str]:
    if not real:
        return []
    w, h = real["image_size"]
    return [
        "## On real photographs",
        "",
        f"`robloc evaluate` on `{real['data']}`: {real['frames']} labelled real photographs at {w}x{h} (never "
        "trained on; warped into the model's camera like any user's image).",
        "",
        "| mask acc. | mask IoU | type | joints cm | base cm | PCK AUC |",
        "|---|---|---|---|---|---|",
        f"| {100 * real['mask_accuracy']:.1f} % | {real['mask_iou']:.3f} | {100 * real['type_accuracy']:.1f} % | "
        f"{real['joint_error_cm']:.2f} | {real['base_error_cm']:.2f} | {real['pck_auc']:.3f} |",
        "",
    ]


def _card_markdown(
    card: dict[str, Any],
    cfg: dict[str, Any],
    meta: dict[str, Any],
    report_md: str,
    real: list[str],
    name: str = "default",
) -> str:
    tr, te, t = card["train_data"], card["test_data"], card["trained"]
    model = meta["config"]
    body = report_md.split("\n", 1)[1] if report_md.startswith("# ") else report_md
    body = body.split("\n## Figures")[0].replace("\n## ", "\n### ")  # the figures stay with the report
    wall = _wall(t)
    lines = [
        f"# Model card: robloc {name} model",
        "",
        f"{ARCH_WORDS.get(model['arch'], model['arch'])} (`{model['arch']}`, input {model['input_size'][0]}x"
        f"{model['input_size'][1]}, the Kinect V2 camera model scaled to it), for {', '.join(model['robots'])}. It "
        "predicts the robot mask, the robot type, and the 3D positions of the base and of the "
        f"{len(model['keypoint_names']) - 1} keypoints after it, "
        "in the camera frame; `robloc.fit` turns them into joint angles and the camera-to-base pose. Any other "
        "calibrated camera is served by warping its image into this one (`robloc.warp`).",
        "",
        "## How it was made",
        "",
        *_command_lines(card),
        f"- Training data: `{tr['preset']}` preset, seed {tr['seed']}, {tr['frames']} frames at "
        f"{tr['image_size'][0]}x{tr['image_size'][1]}, its split `{tr['part']}`: trained on its train part, "
        "validation only logged (the final weights are shipped, not the best on validation)",
        f"- Background photos: {_photos(tr)}",
        f"- Schedule: {card['steps']} steps of batch {card['batch_size']}, Adam, learning rate {cfg['lr']:g} decaying "
        f"{_decay(cfg)} to {cfg['lr_end']:g}; loss weights {cfg['loss_weights']}; photometric augmentation "
        f"{cfg['augment']}, camera effects on {100 * cfg.get('camera_effects', 0):.0f} % of images each; seed "
        f"{cfg['seed']}",
        *_started_lines(card.get("started_from"), "The first schedule"),
        f"- Wall time: {wall} on {t.get('hardware', 'unknown hardware')} ({t.get('processes', 1)} process, "
        f"{t.get('precision', '?')})",
        "",
        "## For real photographs",
        "",
        *(real or ["- nothing recorded"]),
        "",
        "## Evaluation on unseen data",
        "",
        _evaluated_on(te),
        "",
        body.strip(),
        "",
        *_real_section(card.get("real_photos")),
        "## Limits",
        "",
        "- Trained on renders only; real photographs differ (see the sim-to-real measurements in the docs).",
        "- Depth from one image comes from apparent size, and a small robot near looks like a large one far: the "
        "type and the distance are confused together where the scene gives no scale.",
        f"- {_only(model['robots'])}, on the keypoints named in `model.json`.",
        *(f"- {limit}" for limit in card.get("limits", [])),
        "",
    ]
    return "\n".join(lines)


# -- two stages -------------------------------------------------------------------------------------------------
def write_two_stage_card(
    finder: str | Path,
    close_run: str | Path,
    report: str | Path,
    out: str | Path,
    command: str,
    real_report: str | Path | None = None,
    chain: list[str] | None = None,
) -> Path:
    """A two-stage model folder in ``out``: ``finder/`` (a whole-frame model folder or run, with its own card),
    ``close/`` (the close look's training run, its final model), ``model.json`` naming them and ``MODEL_CARD.md``
    written from the records: the close look's training, ``report`` (``robloc evaluate`` of the two stages on
    unseen data) and ``real_report`` on labelled real photographs."""
    finder, close_run, report, out = model_folder(finder), Path(close_run), Path(report), Path(out)
    finder_meta = read_model_json(finder)
    record, close, close_meta, metrics, train_data, test_data = _records(close_run, report)
    # read everything first: ``finder`` may be the very folder being replaced (the shipped default)
    finder_card = (finder / "MODEL_CARD.md").read_text() if (finder / "MODEL_CARD.md").is_file() else None
    weights = {"finder": stage_weights(finder), "close": stage_weights(close)}  # as robloc stack stores them
    for name, files in weights.items():
        write_weights(out / name, files)
    record_weights(out / "finder", _no_absolute_paths(finder_meta))  # the half-precision weights' own sha256
    (out / "model.safetensors").unlink(missing_ok=True)  # a one-network model this folder held before
    if finder_card is not None:
        (out / "finder" / "MODEL_CARD.md").write_text(finder_card)
    cfg = record["train"]
    card = {
        "command": command,
        **_chain(chain),
        "close_train_data": _data_summary(train_data, record["data"]["split"]),
        "test_data": _data_summary(test_data, metrics["context"]["part"]),
        "close_steps": cfg["steps"],
        "close_batch_size": cfg["batch_size"],
        "close_trained": close_meta.get("trained") or {},
        "finder_trained": finder_meta.get("trained") or {},
        "evaluation": _evaluation(metrics),
    }
    if record.get("init"):  # the close look continued another run's weights: say which and how it was made
        card["close_started_from"] = _started_from(Path(record["init"]))
    pretrained = _pretrained(record, card.get("close_started_from"))
    if pretrained:  # the weights its first run started from (ImageNet's, with their licence)
        card["close_pretrained"] = pretrained
    if record.get("more_data"):  # other data sets it trained on beside the first
        card["close_more_data"] = [_more_data(d) for d in record["more_data"]]
    try:  # the "no robot" gate and mask threshold of the two-stage folder the report scored (robloc stack)
        scored = read_model_json(model_folder(Path(metrics["context"]["model"])))
    except InputError:
        scored = {}
    gate, mask = scored.get("gate"), scored.get("mask")
    inference = with_settings(scored)["inference"]  # the settings it was scored with, every preset saved whole
    if real_report is not None:
        card["real_photos"] = _real_photos(Path(real_report))
        real_body = _report_body((Path(real_report) / "report.md").read_text())
    else:
        real_body = None
    close_card = {k: card[k] for k in card if "close" in k}
    record_weights(out / "close", _no_absolute_paths({**close_meta, "card": close_card}))
    write_json(out / "model.json", {"format": finder_meta["format"], "version": finder_meta["version"],
                                    "stages": {"finder": "finder", "close": "close"}, "card": card,
                                    **({"gate": gate} if gate else {}),
                                    **({"mask": mask} if mask else {}), "inference": inference})  # fmt: skip
    card["gate"], card["mask"] = gate, mask
    card["inference"] = inference["default"]
    real = _for_real_photos(train_data.get("config", {}).get("randomisation", {}), cfg)
    md = _two_stage_markdown(out.name, card, cfg, finder_meta, close_meta, train_data,
                             (report / "report.md").read_text(), real, real_body)  # fmt: skip
    (out / "MODEL_CARD.md").write_text(md)
    return out


def _more_data(d: dict[str, Any]) -> dict[str, Any]:
    """A further training data set of a run, in the card's words (its folder's name, no path)."""
    meta = read_json(Path(d["path"]) / "meta.json", "a robloc data set")
    config = meta.get("config") or {}
    out = {"data": Path(d["path"]).name, **_data_summary(meta, d["split"]), "no_robot": config.get("no_robot", 0.0)}
    if "negatives" in config:  # hard negatives (robloc.pipeline.negatives): which robot-free frames they came from
        out["negatives_of"] = [{k: s[k] for k in ("preset", "seed", "frames")} for s in config["negatives"]["sources"]]
    if (config.get("crop") or {}).get("focus", "robot") != "robot":  # crops around part of the robot
        out["focus"] = config["crop"]["focus"]
    return out


def _more_data_lines(more: list[dict[str, Any]] | None) -> list[str]:
    lines = []
    for m in more or []:
        empty = f", {100 * m['no_robot']:.0f} % of them drawn without the robot (they teach 'no robot')"
        w, h = m["image_size"]
        if m.get("negatives_of"):  # hard negatives: the finder's boxes on robot-free frames
            frames = " and ".join(f"{s['frames']} `{s['preset']}` frames (seed {s['seed']})" for s in m["negatives_of"])
            lines.append(f"- Also trained on `{m['data']}`: {m['frames']} hard negatives of {w}x{h}, the "
                         f"finder's boxes on {frames} drawn without the robot, cut as the close look sees them "
                         "(`robloc dataset negatives`)")  # fmt: skip
            continue
        focus = (f", cut around the robot's {m['focus']} keypoints (the wrist pass's crops, `--crop-focus "
                 f"{m['focus']}`)") if m.get("focus") else ""  # fmt: skip
        lines.append(f"- Also trained on `{m['data']}`: `{m['preset']}` preset, seed {m['seed']}, {m['frames']} "
                     f"images of {w}x{h}{focus}{empty if m['no_robot'] else ''}")  # fmt: skip
    return lines


WRIST_WORDS = (
    ", and once more on the box around its distal keypoints (the wrist pass: those keypoints are taken from it "
    "where it is surer of them)"
)
GATE_LINE = '- "No robot" gate:'  # how the card's lines on the gate, the mask and the wall time begin
MASK_LINE = "- Mask: the close look's crop pixels"
WALL_LINE = "- Wall time:"


def _chain(chain: list[str] | None) -> dict[str, list[str]]:
    """The record of the commands the card's command runs (``robloc model-card --chain``), where given."""
    return {"chain": [str(c) for c in chain]} if chain else {}


def _command_lines(card: dict[str, Any]) -> list[str]:
    """The command that makes the model, then the chain of commands it runs, in order (inits included)."""
    chain = card.get("chain") or []
    if not chain:
        return [f"- Command: `{card['command']}`"]
    return [
        f"- Command: `{card['command']}`, which runs these {len(chain)} commands in order (run again, each "
        "continues where it stopped):",
        *(f"  {i}. `{c}`" for i, c in enumerate(chain, 1)),
    ]


def _gate_lines(gate: dict[str, Any] | None) -> list[str]:
    if not gate:
        return []
    on = ", ".join(f"`{g['data']}` ({g['preset']}, seed {g['seed']})" for g in gate["chosen_on"])
    from robloc.infer.stages import Gate

    g = Gate.from_json(gate)  # either format: one feature from before gates had several, or the fitted one
    if g.features == Gate().features:
        rule = f"at a mean keypoint confidence of {g.threshold:g} or more"
    else:
        rule = (f"where a logistic regression of {', '.join(g.features)} (robots against frames drawn without "
                f"one) scores {g.threshold:g} or more")  # fmt: skip
    looks = "first look and its last pass's look confirm" if g.reads_last else "first look confirms"
    line = (f"{GATE_LINE} the close look's {looks} the finder's robot {rule}, chosen on {on} "
            f"to keep {100 * gate['keep']:.0f} % of the robots the finder found there ({gate['confirmed']} of "
            f"{gate['found_by_finder']})")  # fmt: skip
    if gate.get("frames_without_robot"):
        line += (
            f'; on their frames without a robot it said "no robot" on {gate["said_no_robot"]} of '
            f"{gate['frames_without_robot']}"
        )
        alone = gate.get("confidence_alone")
        if alone:
            line += f" (the mean keypoint confidence alone, {alone['threshold']:.4g}: {alone['said_no_robot']})"
    return [line]


def _mask_lines(mask: dict[str, Any] | None) -> list[str]:
    if not mask:
        return []
    on = ", ".join(f"`{g['data']}` ({g['preset']}, seed {g['seed']})" for g in mask["chosen_on"])
    iou = mask["mean_iou"]
    return [f"{MASK_LINE} with a mask logit above {mask['logit']:g}, the threshold with the "
            f"best mean mask IoU on {on} ({iou[format(mask['logit'], 'g')]}; at logit 0: {iou.get('0', '-')}; "
            f"{mask['robot_frames']} robot frames)"]  # fmt: skip


def _started_from(init: Path, depth: int = 0) -> dict[str, Any]:
    """What an ``--init`` run was: its schedule, data and time (relative paths only), and what it started from
    in turn while those runs are at hand. A model folder without its run (a shipped model's copy) says what its
    own card recorded."""
    run = init if (init / "config.json").is_file() else init.parent
    record = read_json(run / "config.json", f"{run} has no config.json") if (run / "config.json").is_file() else {}
    meta = read_model_json(model_folder(init))
    cfg = record.get("train", {})
    own = meta.get("card") or {}
    if not record and "close_steps" in own:  # a shipped close look's copy: its two-stage card's own record
        own = {"steps": own["close_steps"], "batch_size": own.get("close_batch_size"),
               "train_data": own.get("close_train_data", {}), "started_from": own.get("close_started_from"),
               "close_pretrained": own.get("close_pretrained")}  # fmt: skip
    data = Path(record["data"]["path"]).name if "data" in record else own.get("train_data", {}).get("preset", "?")
    if not record:
        run = init
    out = {
        "run": os.path.relpath(run) if run.is_absolute() else str(run),
        "steps": cfg.get("steps", own.get("steps")), "batch_size": cfg.get("batch_size", own.get("batch_size")),
        "lr": cfg.get("lr"), "lr_end": cfg.get("lr_end"), "loss_weights": cfg.get("loss_weights"), "data": data,
        "trained": meta.get("trained") or {},
    }  # fmt: skip
    if cfg.get("train_only"):  # a run that trained some layers alone
        out["train_only"] = cfg["train_only"]
    pretrained = record.get("pretrained") or own.get("close_pretrained")  # a shipped close look's card keeps it
    if pretrained:
        out["pretrained"] = pretrained
    earlier = Path(record["init"]) if record.get("init") else None
    if earlier is not None and depth < 8 and (earlier.exists() or (earlier.parent / "config.json").is_file()):
        out["started_from"] = _started_from(earlier, depth + 1)
    elif not record and own.get("started_from"):  # the runs before a shipped copy, as its card recorded them
        out["started_from"] = own["started_from"]
    return out


def _pretrained(record: dict[str, Any], started: dict[str, Any] | None) -> str | None:
    """The pretrained weights (and their licence) a run, or the first of the runs it continued, started from."""
    while started and not record.get("pretrained"):
        record, started = started, started.get("started_from")
    return record.get("pretrained")


def _pretrained_lines(pretrained: str | None) -> list[str]:
    if not pretrained:
        return []
    return [f"- The close look's encoder started from the weights of {pretrained}; the shipped weights are trained "
            "on from them"]  # fmt: skip


def _robot_look(cfg: dict[str, Any]) -> str:
    share = cfg.get("robot_look", 0.0)
    return f", the robot's own brightness and tint changed on {100 * share:.0f} %" if share else ""


def _started_lines(started: dict[str, Any] | None, what: str) -> list[str]:
    if not started:
        return []
    t = started["trained"]
    wall = _wall(t)
    lr = f", learning rate {started['lr']:g} to {started['lr_end']:g}" if started.get("lr") is not None else ""
    weights = f", loss weights {started['loss_weights']}" if started.get("loss_weights") else ""
    only = f", training only {', '.join(started['train_only'])}" if started.get("train_only") else ""
    return [
        f"- {what}, which the one above continued (`--init {started['run']}`): {started['steps']} steps of batch "
        f"{started['batch_size']} on `{started['data']}`{lr}{weights}{only}; {wall} on "
        f"{t.get('hardware', 'unknown hardware')} ({t.get('precision', '?')})",
        *_started_lines(started.get("started_from"), "The schedule before it"),
    ]


def _only(robots: list[str]) -> str:
    """The robots a model knows, as its card's limits say it: "UR3, UR5 and UR10 only"."""
    names = [name.upper() if name.lower().startswith("ur") else name for name in robots]
    return f"{', '.join(names[:-1])} and {names[-1]} only" if len(names) > 1 else f"{names[0]} only"


def _tools(data_meta: dict[str, Any]) -> str:
    share = ((data_meta.get("config") or {}).get("randomisation") or {}).get("tool_probability", 0.0)
    if not share:
        return "no tool on the flange in training"
    return f"tools on the flange in {100 * share:.0f} % of the close look's training crops, made of simple shapes"


def _no_absolute_paths(meta: dict[str, Any]) -> dict[str, Any]:
    """A shipped model's record, with the training data's paths (``data`` and each of ``more_data``) relative to
    the working directory (the project root under ``make model``), not this machine's absolute ones."""

    def portable(data: Any) -> Any:
        if not isinstance(data, dict) or not isinstance(data.get("path"), str) or not Path(data["path"]).is_absolute():
            return data
        path = Path(data["path"])
        try:
            rel = str(path.relative_to(Path.cwd().resolve()))
        except ValueError:
            rel = path.name
        return {**data, "path": rel}

    out = {**meta}
    if "data" in meta:
        out["data"] = portable(meta["data"])
    if isinstance(meta.get("more_data"), list):
        out["more_data"] = [portable(d) for d in meta["more_data"]]
    return out


def _report_body(report_md: str) -> str:
    body = report_md.split("\n", 1)[1] if report_md.startswith("# ") else report_md
    return body.split("\n## Figures")[0].replace("\n## ", "\n### ").strip()


def _evaluation_lines(card: dict[str, Any], report_md: str, real_body: str | None) -> list[str]:
    """A two-stage card's measured part: the evaluation on unseen renders and, where given, on real photographs
    (everything from its "Evaluation on unseen data" heading to its "Limits")."""
    te = card["test_data"]
    lines = [
        "## Evaluation on unseen data",
        "",
        f"`robloc evaluate` of both stages on a `{te['preset']}` test set generated with seed {te['seed']} "
        f"(training never saw it): {te['frames']} frames at {te['image_size'][0]}x{te['image_size'][1]}, photos: "
        f"{_photos(te)}. Every number is what `robloc predict` returns on those images.",
        "",
        _report_body(report_md),
        "",
    ]
    if real_body:
        r = card["real_photos"]
        lines += ["## On real photographs", "", f"`robloc evaluate` on `{r['data']}`: {r['frames']} labelled real "
                  f"photographs at {r['image_size'][0]}x{r['image_size'][1]} (never trained on, but measured while "
                  "inference's settings were chosen, so not unseen: docs/sim-to-real.md).", "",
                  real_body, ""]  # fmt: skip
    return lines


def remeasure_two_stage_card(model: str | Path, report: str | Path, real_report: str | Path | None = None) -> Path:
    """Measure a two-stage model folder again (another test set, another machine's latency, inference changed
    since it was made) when the runs that trained it are gone: ``report`` (and ``real_report``) must score this
    very folder; the card's record of how it was made stays as it is, its evaluation and ``model.json``'s
    ``card`` take the new reports'. Nothing is written unless both reports read."""
    folder, report = Path(model), Path(report)
    top = _read(folder / "model.json", "a robloc model folder")
    card = top.get("card")
    md_path = folder / "MODEL_CARD.md"
    if "stages" not in top or not isinstance(card, dict) or not md_path.is_file():
        raise InputError(f"{folder} is not a two-stage model folder with a card (robloc model-card --close-run)")
    reports = [report, *([Path(real_report)] if real_report else [])]
    metrics, *_ = scored = [_read(rep / "metrics.json", "a robloc evaluation report") for rep in reports]
    for rep, m in zip(reports, scored, strict=True):
        if model_folder(m["context"]["model"]).resolve() != folder.resolve():
            raise InputError(f"{rep} scored {m['context']['model']}, not {folder}: measure the folder itself")
    test_data = _read(Path(metrics["context"]["data"]) / "meta.json", "a robloc data set")
    tr = card["close_train_data"]
    if test_data.get("seed") == tr.get("seed") and test_data.get("preset") == tr.get("preset"):
        raise InputError(f"the test set {metrics['context']['data']} has the training data's seed: not unseen data")
    top = with_settings(top)  # its settings saved whole, as it was scored with them
    card = {**card, "test_data": _data_summary(test_data, metrics["context"]["part"]),
            "evaluation": _evaluation(metrics), "inference": top["inference"]["default"]}  # fmt: skip
    real_body = None
    if real_report is not None:
        card["real_photos"] = _real_photos(Path(real_report))
        real_body = _report_body((Path(real_report) / "report.md").read_text())
    md = md_path.read_text()
    start, end = md.find("## Evaluation on unseen data"), md.find("## Limits")
    if start < 0 or end < start:
        raise InputError(f"{md_path} has no evaluation section to replace")
    measured = "\n".join(_evaluation_lines(card, (report / "report.md").read_text(), real_body))
    # the gate's and the mask's lines say the settings the folder holds now (``robloc stack --model`` may have
    # chosen them again): in their place, before the wall time
    lines = [line for line in md[:start].split("\n") if not line.startswith((GATE_LINE, MASK_LINE))]
    stages = stage_folders(folder)
    if stages is not None:  # the description of inference as its settings say (they may have been changed)
        f_cfg, c_cfg = (read_model_json(f)["config"] for f in stages)
        lines = [_two_stage_description(card, f_cfg, c_cfg) if line.startswith("For ") else line for line in lines]
    at = next((i for i, line in enumerate(lines) if line.startswith(WALL_LINE)), len(lines))
    lines[at:at] = [*_gate_lines(top.get("gate")), *_mask_lines(top.get("mask"))]
    head = "\n".join(lines)
    new_md = head + measured + "\n" + md[end:]
    write_json(folder / "model.json", {**top, "card": card})
    with atomic_path(md_path) as tmp:
        tmp.write_text(new_md)
    return folder


def _two_stage_markdown(name, card, cfg, finder_meta, close_meta, train_data, report_md, real, real_body) -> str:
    tr, t, ft = card["close_train_data"], card["close_trained"], card["finder_trained"]
    f_cfg, c_cfg = finder_meta["config"], close_meta["config"]
    crop = train_data["config"].get("crop") or {}
    wall = _wall(t)
    f_wall = _wall(ft)
    lines = [
        f"# Model card: robloc {name} model (two stages)",
        "",
        _two_stage_description(card, f_cfg, c_cfg),
        "",
        "## How it was made",
        "",
        *_command_lines(card),
        f"- Close look: `{tr['preset']}` preset as {crop.get('size', '?')}x{crop.get('size', '?')} crops rendered "
        f"with the crop camera (box side x {crop.get('scale')}, centre shifted up to {crop.get('shift')} of the "
        f"side, native resolution {crop.get('native_resolution')}), seed {tr['seed']}, {tr['frames']} crops of "
        f"{tr['image_size'][0]}x{tr['image_size'][1]}, split `{tr['part']}`; background photos: {_photos(tr)}",
        f"- Close look's schedule: {card['close_steps']} steps of batch {card['close_batch_size']}, Adam, learning "
        f"rate {cfg['lr']:g} decaying {_decay(cfg)} to {cfg['lr_end']:g}; loss weights {cfg['loss_weights']}; "
        f"photometric augmentation {cfg['augment']}, camera effects on {100 * cfg.get('camera_effects', 0):.0f} % "
        f"of crops each{_robot_look(cfg)}"
        f"{'; training only ' + ', '.join(cfg['train_only']) if cfg.get('train_only') else ''}; seed {cfg['seed']}",
        *_more_data_lines(card.get("close_more_data")),
        *_started_lines(card.get("close_started_from"), "The close look's schedule before it"),
        *_pretrained_lines(card.get("close_pretrained")),
        *_gate_lines(card.get("gate")),
        *_mask_lines(card.get("mask")),
        f"{WALL_LINE} close look {wall} on {t.get('hardware', 'unknown hardware')} ({t.get('processes', 1)} "
        f"process, {t.get('precision', '?')}); finder {f_wall} on {ft.get('hardware', 'unknown hardware')} "
        f"({ft.get('precision', '?')})",
        "",
        "## For real photographs",
        "",
        *(real or ["- nothing recorded"]),
        "",
        *_evaluation_lines(card, report_md, real_body),
        *_published_lines(card, c_cfg["robots"]),
        "## Limits",
        "",
        "- Trained on renders only; real photographs differ (see docs/sim-to-real measurements).",
        f"- {_only(c_cfg['robots'])}, on the keypoints named in `model.json`; {_tools(train_data)}.",
        *(f"- {limit}" for limit in card.get("limits", [])),
        "",
    ]
    return "\n".join(lines)


def _published_lines(card: dict[str, Any], robots: list[str]) -> list[str]:
    """The figures the field has published for the model's robots (their descriptions' ``published``), beside this
    model's on its test set: DREAM's measures (ADD AUC with the joint angles given, PCK AUC)."""
    from robloc.robots import load_robot

    rows = [(r, e) for r in robots for e in load_robot(r).description.published]
    if not rows:
        return []
    ev, te = card["evaluation"], card["test_data"]
    ours = ev.get("add_auc_given_joint_angles")

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    lines = [
        "## Beside published figures for this robot",
        "",
        "Not the same data: the published figures are their authors' on their own images (the source says which); "
        "robloc's are on the test renders above. ADD AUC as DREAM measures it: the robot's keypoints at the true "
        "joint angles, placed by the camera pose fitted from them (0-10 cm); PCK AUC: 2D keypoints inside the "
        "image, 0-20 px at each data set's own resolution.",
        "",
        "| method | data | ADD AUC (joint angles given) | PCK AUC |",
        "|---|---|---|---|",
        f"| robloc (this model) | `{te['preset']}` renders, seed {te['seed']}, {te['image_size'][0]}x"
        f"{te['image_size'][1]} | {fmt(ours)} | {fmt(ev.get('pck_auc'))} |",
    ]
    lines += [f"| {e['method']} ({e['source']}) | {e['data']} | {fmt(e.get('add_auc'))} | {fmt(e.get('pck_auc'))} |"
              for _, e in rows]  # fmt: skip
    return [*lines, ""]


def _two_stage_description(card: dict, f_cfg: dict, c_cfg: dict) -> str:
    """The card's first paragraph: the two networks and how inference uses them (its passes and views as its
    own default settings say: ``card["inference"]``, ``robloc.infer.settings``)."""
    s = InferenceSettings.from_json(card["inference"])

    return (
        f"For {', '.join(c_cfg['robots'])}. Stage 1, the finder (`finder/`, its own card beside it): "
        f"{ARCH_WORDS.get(f_cfg['arch'], f_cfg['arch'])} (`{f_cfg['arch']}`, {f_cfg['input_size'][0]}x"
        f"{f_cfg['input_size'][1]} in the Kinect V2 camera model), on the whole image warped into its camera: the "
        "robot's mask and keypoints give its box, or say there is no robot. Stage 2, the close look (`close/`): "
        f"{ARCH_WORDS['cropnet']} (`{c_cfg['arch']}`, {c_cfg['input_size'][0]}x{c_cfg['input_size'][1]}, "
        f"backbone `{c_cfg['widths'].get('backbone', 'plain')}`, "
        f"depth {DEPTH_WORDS[c_cfg.get('depth_units', 'metres')]}"
        f"{KEYPOINT_TYPE_WORDS if c_cfg['widths'].get('keypoint_type') else ''}"
        f"{TYPE_BRANCH_WORDS if c_cfg['widths'].get('type_branch') else ''}), "
        "cut from the user's image at its own resolution, "
        f"{s.close_passes} times (each time on the box the last look found), "
        + (
            f"then on that box with {len(s.close_view_scales)} more crop size(s)"
            f"{f' and {4 * len(s.close_view_shifts)} crops shifted' if s.close_view_shifts else ''}, the looks "
            "voting on the type"
            + (
                f" where the last pass is less sure of it than {s.type_vote_below:g}"
                if s.type_vote_below is not None
                else ""
            )
            if len(c_cfg["robots"]) > 1
            else "with no type vote (one robot type)"
        )
        + f"{WRIST_WORDS if s.distal_pass else ''}. `robloc.fit` fits the chain "
        "of the close look's robot type (or the one the user gives) to its "
        f"keypoints and depths, in at most {s.fit_iterations} steps where the joint angles are not given. See "
        "docs/geometry.md."
    )
