"""The training loop: one engine for one CPU, several processes (``torchrun``, gloo) and GPUs (NCCL).

Every batch follows from ``(seed, step)`` alone (which frames, which augmentation), so a run resumed from a
checkpoint takes the same steps as one that never stopped, whatever the number of processes. Rank 0 writes
the run folder: ``config.json`` (the resolved config and the data it trained on), ``log.csv`` (every loss),
``val.csv`` (validation metrics), TensorBoard events in ``tb/``, ``checkpoint.safetensors`` (the last one),
``best/`` (the best model on validation) and ``model/`` (the final model).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from robloc.camera import Intrinsics
from robloc.dataset.decoded import DecodedSplit, JoinedSplits
from robloc.dataset.format import Dataset, meta_hash
from robloc.errors import InputError, RoblocError
from robloc.fileio import folder_lock, read_json, write_json
from robloc.metrics import Predictions, Targets, paper_metrics
from robloc.model import CROP_ARCHS, ModelConfig, check_data_fits, create_model, load_model, model_config, save_model
from robloc.robots import load_robot
from robloc.system import describe
from robloc.train.checkpoint import load_checkpoint, save_checkpoint
from robloc.train.config import TrainConfig
from robloc.train.data import (
    backdrop,
    field_of_view_bands,
    fourier_style,
    photo_spectra,
    photometric,
    robot_look,
    sensor_and_lens,
)
from robloc.train.losses import total_loss

# after the paper's four: terms of networks that find keypoints in the image (kpnet, cropnet)
LOSS_NAMES = ("total", "mask", "joints", "base", "type", "pixels", "heatmap", "depth", "confidence")


class TrainingError(RoblocError):
    """Training stopped: the loss became NaN or infinite."""


@dataclass
class Environment:
    rank: int
    world: int
    device: torch.device
    precision: str

    @property
    def main(self) -> bool:
        return self.rank == 0


def native_bf16_cpu() -> bool:
    """Whether this CPU computes bf16 natively (AVX512-BF16 or AMX); elsewhere bf16 is emulated and slow."""
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in checks)


def pick_precision(requested: str, device: torch.device) -> str:
    if requested != "auto":
        return requested
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if native_bf16_cpu() else "fp32"


def _setup(cfg: TrainConfig) -> Environment:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True)
    return Environment(rank, world, device, pick_precision(cfg.precision, device))


def _autocast(env: Environment):
    if env.precision == "fp32":
        return nullcontext()
    dtype = torch.bfloat16 if env.precision == "bf16" else torch.float16
    return torch.autocast(env.device.type, dtype=dtype)


def _widened(weights: dict[str, torch.Tensor], like: dict[str, torch.Tensor], times: int) -> dict[str, torch.Tensor]:
    """``weights`` for a network shaped ``like``: an output layer made ``times`` times wider (a head that now
    answers once per robot type) starts as that many copies of the one it replaces; any other change of shape is
    left to fail."""
    out = dict(weights)
    for k, w in weights.items():
        target = like.get(k)
        if target is not None and w.ndim and target.shape[1:] == w.shape[1:] and target.shape[0] == times * w.shape[0]:
            out[k] = w.repeat(times, *([1] * (w.ndim - 1)))
    return out


def _train_only(model: torch.nn.Module, prefixes: list[str]) -> None:
    """Freeze every parameter whose name starts with none of ``prefixes``, and keep the batch statistics of the
    layers left wholly frozen (in evaluation mode: ``_hold_frozen``)."""
    names = [n for n, _ in model.named_parameters()]
    unknown = [p for p in prefixes if not any(n.startswith(p) for n in names)]
    if unknown:
        raise InputError(f"train_only names no parameter of this network: {unknown}")
    for name, p in model.named_parameters():
        p.requires_grad_(any(name.startswith(prefix) for prefix in prefixes))
    _hold_frozen(model)


def _hold_frozen(model: torch.nn.Module) -> None:
    """Batch-norm layers with nothing to train keep their statistics (after any ``model.train()``)."""
    for m in model.modules():
        params = list(m.parameters(recurse=False))
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and params and not any(p.requires_grad for p in params):
            m.eval()


def _param_groups(model: torch.nn.Module, cfg: TrainConfig) -> list[dict[str, Any]]:
    """The parameters to train (frozen ones left out), the backbone's at ``backbone_lr`` times the rate: its
    pretrained encoder's where it says which that is, else all of it."""
    backbone = getattr(model, "backbone", None)
    inside: set[int] = set()
    if backbone is not None and cfg.backbone_lr != 1.0:
        scaled = backbone.encoder_parameters() if hasattr(backbone, "encoder_parameters") else backbone.parameters()
        inside = {id(p) for p in scaled}
    trainable = [p for p in model.parameters() if p.requires_grad]
    groups: list[dict[str, Any]] = [{"params": [p for p in trainable if id(p) not in inside]}]  # at lr
    if inside:
        groups.append({"params": [p for p in trainable if id(p) in inside], "lr_scale": cfg.backbone_lr})
    return groups


def _lr(cfg: TrainConfig, step: int) -> float:
    """From ``lr`` at step 0 to ``lr_end`` at the last step, as ``cfg.lr_decay`` says (before an
    ``early_schedule``'s step, along that schedule's length instead)."""
    early = cfg.early_schedule
    steps = early[1] if early and step < early[0] else cfg.steps
    t = step / max(1, steps - 1)
    if cfg.lr_decay == "cosine":
        return cfg.lr_end + (cfg.lr - cfg.lr_end) * 0.5 * (1.0 + math.cos(math.pi * t))
    return cfg.lr * (cfg.lr_end / cfg.lr) ** t


def run_network(model: torch.nn.Module, batch: dict[str, torch.Tensor], device: torch.device) -> dict:
    """The network on a batch: the image, and for a close-look network also each crop's camera."""
    image = batch["image"].to(device)
    if getattr(model.module if hasattr(model, "module") else model, "takes_camera", False):
        return model(image, batch["camera"][:, :4].to(device))
    return model(image)


def _check_fit(model_cfg: ModelConfig, data: Dataset) -> None:
    """Refuse data the model cannot learn from, before any work is done."""
    check_data_fits(model_cfg, data.keypoint_names, data.meta["robots"])
    crop_net = model_cfg.arch in CROP_ARCHS
    if crop_net != data.is_crops:
        have = "close-look crops" if data.is_crops else "whole frames"
        raise InputError(f"{data.root} holds {have}; a {model_cfg.arch} network needs the other kind")
    if crop_net:
        return  # each crop has its own camera, given to the network with it
    w, h = data.meta["image_size"]
    mw, mh = model_cfg.input_size
    if abs((w / h) / (mw / mh) - 1) > 0.01:
        raise InputError(f"the data's images are {w}x{h}; the model takes {mw}x{mh}, another aspect ratio")
    ours = Intrinsics.from_dict(model_cfg.intrinsics)
    theirs = data.intrinsics.scaled(*model_cfg.input_size)
    if any(abs(a - b) > 0.01 * ours.fx for a, b in zip(
        (ours.fx, ours.fy, ours.cx, ours.cy), (theirs.fx, theirs.fy, theirs.cx, theirs.cy), strict=True
    )):  # fmt: skip
        raise InputError(
            f"the data's camera ({theirs.fx:.1f}, {theirs.fy:.1f}, {theirs.cx:.1f}, {theirs.cy:.1f} at the model's "
            f"size) is not the model's ({ours.fx:.1f}, {ours.fy:.1f}, {ours.cx:.1f}, {ours.cy:.1f}): start a new model"
        )


def _split_parts(cfg: TrainConfig, data: Dataset) -> tuple[str | None, list[int], str | None, list[int]]:
    """(split, train ids, validation part, validation ids): a ``val`` part if the split has one, else a held-out
    share of ``train`` drawn with the seed."""
    split = cfg.split or (next(iter(data.splits)) if data.splits else None)
    train_ids = [f.id for f in data.split(split, cfg.train_part)]
    parts = data.splits.get(split, {}) if split else {}
    if cfg.val_part in parts:
        return split, train_ids, cfg.val_part, [f.id for f in data.split(split, cfg.val_part)]
    rng = np.random.default_rng([cfg.seed, 99])
    n_val = max(1, round(cfg.val_fraction * len(train_ids))) if len(train_ids) > 1 else 0
    held = set(rng.choice(train_ids, size=n_val, replace=False).tolist()) if n_val else set()
    return split, [i for i in train_ids if i not in held], cfg.train_part, sorted(held)


def _paths_resolved(record: dict[str, Any]) -> dict[str, Any]:
    """``record`` as stored (JSON has lists, not tuples) with its paths absolute: a record written with absolute
    paths (before they were relative) compares equal to today's relative one."""
    out = json.loads(json.dumps(record))
    for d in [out.get("data"), *out.get("more_data", [])]:
        if isinstance(d, dict) and isinstance(d.get("path"), str):
            d["path"] = str(Path(d["path"]).resolve())
    if isinstance(out.get("init"), str):
        out["init"] = str(Path(out["init"]).resolve())
    return out


def _prepare_run(out: Path, record: dict[str, Any], resume: bool) -> None:
    cfg_path = out / "config.json"
    if resume:
        old = read_json(cfg_path, f"{out} holds no training run to resume (no config.json)")
        # what the backbone started from is the first session's to say: a resumed run starts from its checkpoint
        if _paths_resolved({**old, "pretrained": None}) != _paths_resolved({**record, "pretrained": None}):
            raise InputError(f"{out} was made with another config or other data: resume it with the same ones")
        return
    if (out / "checkpoint.safetensors").exists() or cfg_path.exists():
        raise InputError(f"{out} already holds a training run: pass --resume to continue it, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json(cfg_path, record)


def _validate(
    model: torch.nn.Module, val: DecodedSplit, env: Environment, batch_size: int, max_frames: int
) -> dict[str, float]:
    model.eval()
    n = min(len(val), max_frames)
    masks, types, bases, joints = [], [], [], []
    with torch.no_grad(), _autocast(env):
        for start in range(0, n, batch_size):
            b = val.batch(np.arange(start, min(n, start + batch_size)))
            out = run_network(model, b, env.device)
            masks.append((out["mask_logits"][:, 0] > 0).cpu().numpy())
            types.append(out["type_logits"].argmax(1).cpu().numpy())
            bases.append(out["base"].float().cpu().numpy())
            joints.append(out["joints"].float().cpu().numpy())
    model.train()
    _hold_frozen(model)
    pred = Predictions(np.concatenate(masks), np.concatenate(types), np.concatenate(bases), np.concatenate(joints))
    gt = Targets(val.masks[:n] > 0, val.types[:n], val.keypoints[:n, 0], val.keypoints[:n, 1:])
    return paper_metrics(pred, gt)


def train(
    cfg: TrainConfig,
    data_dir: str | Path | list[str | Path],
    out: str | Path,
    resume: bool = False,
    init: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Train (or resume) a model on the data set in ``data_dir`` (or several, as one: the first one's validation
    part is the run's); returns the run folder. One run at a time in ``out`` (``folder_lock``)."""
    cfg.validate()
    if int(os.environ.get("RANK", "0")) != 0:  # torchrun's other processes: the first one holds the lock
        return _train(cfg, data_dir, Path(out), resume, init, progress)
    with folder_lock(out, "train"):
        return _train(cfg, data_dir, Path(out), resume, init, progress)


def _train(
    cfg: TrainConfig, data_dir: str | Path | list[str | Path], out: Path, resume: bool, init: str | Path | None,
    progress: bool,
) -> Path:  # fmt: skip
    dirs = [data_dir] if isinstance(data_dir, (str, Path)) else list(data_dir)
    if not dirs:
        raise InputError("give at least one data set to train on")
    # a run killed before its first checkpoint resumes from its start (its config still checked against it)
    restart = resume and not (out / "checkpoint.safetensors").is_file() and (out / "config.json").is_file()
    datasets = [Dataset(d) for d in dirs]
    env = _setup(cfg)
    torch.manual_seed(cfg.seed)
    model, model_cfg, new_layers = _build_model(cfg, init, datasets)
    # a pretrained backbone starts from its weights (a resumed run from its checkpoint, an --init from its model)
    backbone = getattr(model, "backbone", None)
    pretrained = None
    if init is None and (not resume or restart) and getattr(getattr(backbone, "widths", None), "pretrained", False):
        pretrained = backbone.load_pretrained()
    frames = _choose_frames(cfg, model_cfg, datasets)
    spectra = _style_spectra(cfg, model_cfg, datasets[0])  # before the run folder: a missing folder stops it at once
    record = _run_record(cfg, model_cfg, init, new_layers, pretrained, frames)
    trained_on = {k: record[k] for k in ("data", "more_data") if k in record}  # for model.json
    if env.main:
        _prepare_run(out, record, resume)
    if env.world > 1:
        dist.barrier()
    train_set, val_set = _decode(cfg, model_cfg, frames, env, progress)

    model = model.to(env.device).to(memory_format=torch.channels_last)
    if cfg.train_only:
        _train_only(model, cfg.train_only)
    optimizer = torch.optim.Adam(_param_groups(model, cfg), lr=cfg.lr, weight_decay=cfg.weight_decay)
    resumed = resume and not restart
    state = _resume(out / "checkpoint.safetensors", model, optimizer) if resumed else _Progress()
    if cfg.batch_size % env.world:
        raise InputError(f"batch_size {cfg.batch_size} does not split evenly over {env.world} processes")
    net = torch.nn.parallel.DistributedDataParallel(model) if env.world > 1 else model
    scaler = torch.amp.GradScaler(enabled=env.precision == "fp16")
    if resume and state.scaler:
        scaler.load_state_dict(state.scaler)
    logs = _Logs(out, env.main, state.start)
    bar = tqdm(total=cfg.steps, initial=state.start, unit="step", desc="train", disable=not (progress and env.main))
    t_last, images_seen = time.perf_counter(), 0
    t_start = t_last
    try:
        for step in range(state.start, cfg.steps):
            batch = _batch(train_set, cfg, step, env, spectra)
            losses = _step(net, optimizer, scaler, batch, cfg, step, env, out)
            images_seen += len(batch["id"]) * env.world
            done = step + 1
            if env.main and (done % cfg.log_every == 0 or done == cfg.steps):
                now = time.perf_counter()
                rate = images_seen / max(1e-9, now - t_last)
                t_last, images_seen = now, 0
                values = {k: float(losses[k].detach()) for k in LOSS_NAMES if k in losses}
                logs.train(done, _lr(cfg, step), values, rate)
                bar.set_postfix(loss=f"{values['total']:.3f}", joints=f"{values['joints']:.3f}", img_s=f"{rate:.0f}")
            if val_set is not None and (done % cfg.val_every == 0 or done == cfg.steps):
                state.best = _validate_and_keep_best(model, val_set, env, cfg, done, state.best, logs, trained_on, out)
            if env.main and (done % cfg.checkpoint_every == 0 or done == cfg.steps):
                _checkpoint(out / "checkpoint.safetensors", model, optimizer, scaler, done, state, t_start)
            bar.update()
    finally:
        bar.close()
        logs.close()
    if env.main:
        _save_final(out / "model", model, cfg, env, state, trained_on, resumed, t_start)
    if env.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return out


def _build_model(
    cfg: TrainConfig, init: str | Path | None, datasets: list[Dataset]
) -> tuple[torch.nn.Module, ModelConfig, list[str]]:
    """The network to train, its config, and the layers that start fresh in an ``init`` run: an ``init`` model's
    weights (in a network configured otherwise where ``cfg.model_overrides`` say, or carried over to the data's
    robot: ``_robot_of_data``), or a new network of ``cfg.model`` that learns the data's camera and robot."""
    data = datasets[0]
    if init is None:
        settings = overridden(model_config(cfg.model).to_dict(), cfg.model_overrides)
        model_cfg = ModelConfig.from_dict({**settings, **_robot_of_data(settings, datasets, cfg.model_overrides)})
        # the network learns this data's camera: that is the canonical camera inference warps images into
        # (a close-look network: the camera its crops were cut from, for the record)
        K = data.intrinsics if data.is_crops else data.intrinsics.scaled(*model_cfg.input_size)
        model_cfg.intrinsics = K.to_dict()
        return create_model(model_cfg), model_cfg, []
    model = load_model(init)
    carried = _robot_of_data(model.config.to_dict(), datasets, cfg.model_overrides)
    if not cfg.model_overrides and not carried:
        return model, model.config, []
    # the same weights in a network configured otherwise (say, its depth units, or another robot's keypoints)
    model_cfg = ModelConfig.from_dict({**overridden(model.config.to_dict(), cfg.model_overrides), **carried})
    weights, model = model.state_dict(), create_model(model_cfg)
    like = model.state_dict()
    weights = _widened(weights, like, len(model_cfg.robots))
    if carried:  # another robot: the layers its keypoints and types shape start fresh, every other one carries over
        weights = {k: w for k, w in weights.items() if k in like and like[k].shape == w.shape}
    try:  # layers the overrides add start fresh; every other one must fit
        missing, unexpected = model.load_state_dict(weights, strict=False)
    except RuntimeError as e:
        raise InputError(f"{init}: its weights do not fit the model with {cfg.model_overrides} "
                         f"({str(e).splitlines()[0]})") from None  # fmt: skip
    if unexpected:
        raise InputError(f"{init}: the model with {cfg.model_overrides} has no place for {unexpected[:3]}")
    if hasattr(model, "start_new_layers"):  # new layers that start as copies of trained ones
        model.start_new_layers(sorted(missing))
    return model, model_cfg, sorted({k.rsplit(".", 2)[0] for k in missing})


def overridden(settings: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``settings`` with the fields ``overrides`` name changed and no other: a table in both (a model's ``widths``)
    is changed field by field, so ``widths = {type_branch = true}`` adds a type branch to whichever backbone the
    network has."""
    out = dict(settings)
    for key, value in overrides.items():
        both = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = overridden(out[key], value) if both else value
    return out


def _robot_of_data(settings: dict[str, Any], datasets: list[Dataset], overrides: dict[str, Any]) -> dict[str, Any]:
    """The robots and keypoints a network takes from its data, where the data is of another robot description
    than ``settings`` name (other keypoints) and the overrides name neither: the data sets' robot types, in the
    order they first appear, and their keypoints (a close look's type branch left out for a single type). Empty
    where the data's robot is the network's."""
    names = list(datasets[0].keypoint_names)
    if "keypoint_names" in overrides or "robots" in overrides or names == list(settings["keypoint_names"]):
        return {}
    robots = list(dict.fromkeys(r for d in datasets for r in d.meta["robots"]))
    if any(list(load_robot(r).keypoint_names) != names for r in robots):
        return {}  # keypoints that are not its robots' own: the data is refused as it is (``check_data_fits``)
    out: dict[str, Any] = {"robots": robots, "keypoint_names": names}
    widths = settings.get("widths") or {}
    if len(robots) == 1 and widths.get("type_branch"):  # one type: nothing for a type branch to tell apart
        out["widths"] = {**widths, "type_branch": False}
    return out


@dataclass
class _Frames:
    """The frames a run trains on, per data set, and the first data set's frames it validates on."""

    parts: list[tuple[Dataset, str | None, list[int]]]  # (data set, split, train frame ids) of each
    val_part: str | None
    val_ids: list[int]  # frames that show the robot (validation scores the robot)

    @property
    def data(self) -> Dataset:
        return self.parts[0][0]

    @property
    def split(self) -> str | None:
        return self.parts[0][1]


def _choose_frames(cfg: TrainConfig, model_cfg: ModelConfig, datasets: list[Dataset]) -> _Frames:
    """Each data set's training frames and the first one's validation frames, refusing data the model cannot
    learn from."""
    parts = []
    for d in datasets:
        _check_fit(model_cfg, d)
        split, train_ids, _, _ = _split_parts(cfg, d)
        if not train_ids:
            raise InputError(f"{d.root}: split {split!r} part {cfg.train_part!r} has no frames to train on")
        parts.append((d, split, train_ids))
    data = datasets[0]
    if any(d.keypoint_names != data.keypoint_names for d in datasets[1:]):
        raise InputError("the data sets have other keypoints: train on one robot description's data")
    split, _, val_part, val_ids = _split_parts(cfg, data)
    held = set(val_ids)  # validation scores the robot: frames drawn without it are left out
    return _Frames(parts, val_part, [f.id for f in data.split(split, val_part) if f.id in held and f.robot_visible])


def _relative(path: str | Path) -> str:
    """``path`` relative to the working directory (the project root under ``make``), as a run folder's files
    record it: the model card reads it from there, and no machine's absolute paths travel with a run."""
    try:
        return os.path.relpath(Path(path).resolve(), Path.cwd())
    except ValueError:  # another drive (Windows): no relative path leads there
        return str(Path(path).resolve())


def _run_record(
    cfg: TrainConfig, model_cfg: ModelConfig, init: str | Path | None, new_layers: list[str], pretrained: str | None,
    frames: _Frames,
) -> dict[str, Any]:  # fmt: skip
    """What ``config.json`` says of the run: its config, its model's, where it started and the data it trains on."""
    data = [{"path": _relative(d.root), "meta_hash": meta_hash(d.meta), "split": s} for d, s, _ in frames.parts]
    return {
        "train": cfg.to_dict(),
        "model": model_cfg.to_dict(),
        "init": (_relative(init) if Path(init).exists() else str(init)) if init else None,
        **({"fresh_layers": new_layers} if new_layers else {}),
        **({"pretrained": pretrained} if pretrained else {}),
        "data": data[0],
        **({"more_data": data[1:]} if len(data) > 1 else {}),
    }


def _decode(
    cfg: TrainConfig, model_cfg: ModelConfig, frames: _Frames, env: Environment, progress: bool
) -> tuple[DecodedSplit | JoinedSplits, DecodedSplit | None]:
    """The training frames decoded at the network's size (several data sets joined as one), and the validation
    frames (None where there are none). Rank 0 decodes into the shared cache first; the others then open it."""
    robots, size, show = list(model_cfg.robots), tuple(model_cfg.input_size), progress and env.main
    if env.world > 1 and not env.main:
        dist.barrier()
    sets = [DecodedSplit(d, s, cfg.train_part, size, robots, ids, progress=show) for d, s, ids in frames.parts]
    val_set = None
    if frames.val_ids:
        val_set = DecodedSplit(frames.data, frames.split, frames.val_part, size, robots, frames.val_ids, progress=show)
    if env.world > 1 and env.main:
        dist.barrier()
    return sets[0] if len(sets) == 1 else JoinedSplits(sets), val_set


@dataclass
class _Progress:
    """Where a run stands, beside its weights and optimiser: what a checkpoint keeps."""

    start: int = 0  # the next step to take
    best: float = math.inf  # the best validation score so far (joint + base error, cm)
    scaler: dict[str, Any] | None = None  # the fp16 loss scaler's state
    wall_before: float = 0.0  # seconds the steps before ``start`` took, over every earlier session
    timed_from: int = 0  # the first step whose time the record counts (a checkpoint before wall times: its step)


def _resume(path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> _Progress:
    """Load the checkpoint at ``path`` into ``model`` and ``optimizer``; where the run stood."""
    meta = load_checkpoint(path, model, optimizer)
    extra = meta["extra"]
    state = _Progress(int(meta["step"]), float(extra.get("best", math.inf)), extra.get("scaler"))
    if "wall_s" in extra:  # the time of the steps the checkpoint kept, over every earlier session
        state.wall_before = float(extra["wall_s"])
        state.timed_from = int(extra.get("wall_s_from_step", 0))
    else:
        state.timed_from = state.start
    return state


STYLE_PHOTOS = 256  # how many photo crops fourier_style draws its amplitudes from


def _style_spectra(cfg: TrainConfig, model_cfg: ModelConfig, data: Dataset) -> torch.Tensor | None:
    """The photos' amplitude spectra ``fourier_style`` mixes toward (None where it is off). A data set drawn from
    one side of the held-out scene families gives that side's photos only, so held-out photos stay unseen."""
    if cfg.fourier_style <= 0:
        return None
    from robloc.dataset.families import Families
    from robloc.render.textures import PhotoLibrary

    if not Path(cfg.style_photos).is_dir():
        raise InputError(f"style_photos {cfg.style_photos} is not a folder (the photos fourier_style mixes toward)")
    photos = PhotoLibrary(cfg.style_photos)
    families = data.meta.get("config", {}).get("families")
    if families is not None:
        photos = Families.from_dict(families).photos(photos)
    return photo_spectra(photos, STYLE_PHOTOS, tuple(model_cfg.input_size), cfg.seed)


def _batch(
    train_set: DecodedSplit | JoinedSplits, cfg: TrainConfig, step: int, env: Environment,
    spectra: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """This process's share of step ``step``'s batch, augmented, on its device: the frames and the augmentation
    follow from ``(seed, step)`` alone, so a resumed run takes the very batches of one that never stopped."""
    per_rank = max(1, cfg.batch_size // env.world)
    rng = np.random.default_rng([cfg.seed, step])
    picks = rng.choice(len(train_set), size=cfg.batch_size, replace=len(train_set) < cfg.batch_size)
    mine = np.sort(picks[env.rank * per_rank : (env.rank + 1) * per_rank])
    batch = train_set.batch(mine)
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    batch["image"] = backdrop(batch["image"], batch["mask"], generator, cfg.backdrop)  # nothing drawn at 0
    batch["image"] = robot_look(batch["image"], batch["mask"], generator, cfg.robot_look)
    batch["image"] = fourier_style(batch["image"], spectra, generator, cfg.fourier_style)
    batch["image"] = photometric(batch["image"], generator, cfg.augment)
    batch["image"] = sensor_and_lens(batch["image"], generator, cfg.camera_effects)
    batch["image"] = field_of_view_bands(batch["image"], generator, cfg.fov_bands)
    return {k: v.to(env.device, non_blocking=True) for k, v in batch.items()}


def _step(
    net: torch.nn.Module, optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler,
    batch: dict[str, torch.Tensor], cfg: TrainConfig, step: int, env: Environment, out: Path,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """One optimisation step on ``batch`` at step ``step``'s learning rate; its losses. A loss that is not finite
    on any process stops every process before the weights take it."""
    for group in optimizer.param_groups:
        group["lr"] = _lr(cfg, step) * group.get("lr_scale", 1.0)
    with _autocast(env):
        outputs = run_network(net, batch, env.device)
    losses = total_loss(outputs, batch, cfg.loss_weights, batch["camera"], cfg.no_robot_pixels, cfg.mask_options())
    finite = torch.isfinite(losses["total"]).float()
    if env.world > 1:
        dist.all_reduce(finite, op=dist.ReduceOp.MIN)
    if finite.item() < 1:
        raise TrainingError(
            f"the loss became {losses['total'].item()} at step {step}: stopped; the last good checkpoint "
            f"is {out / 'checkpoint.safetensors'} (lower lr, or check the data)"
        )
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(losses["total"]).backward()
    scaler.step(optimizer)
    scaler.update()
    return losses


def _validate_and_keep_best(
    model: torch.nn.Module, val_set: DecodedSplit, env: Environment, cfg: TrainConfig, done: int, best: float,
    logs: _Logs, trained_on: dict[str, Any], out: Path,
) -> float:  # fmt: skip
    """Score the validation frames after ``done`` steps (rank 0; the others wait) and keep the model in
    ``out/best`` where it beats ``best``; the best score now."""
    if env.main:
        metrics = _validate(model, val_set, env, max(1, cfg.batch_size // env.world), cfg.val_max_frames)
        logs.val(done, metrics)
        score = metrics["joint_error_cm"] + metrics["base_error_cm"]
        if score < best:
            best = score
            save_model(model, out / "best", extra={"step": done, "val": metrics, **trained_on})
    if env.world > 1:
        dist.barrier()
    return best


def _checkpoint(
    path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler, done: int,
    state: _Progress, t_start: float,
) -> None:  # fmt: skip
    """The checkpoint after ``done`` steps: weights, optimiser, and where the run stands (``_Progress``)."""
    extra = {"best": state.best, "scaler": scaler.state_dict() if scaler.is_enabled() else None,
             "wall_s": state.wall_before + time.perf_counter() - t_start,
             "wall_s_from_step": state.timed_from}  # fmt: skip
    save_checkpoint(path, model, optimizer, done, extra)


def _save_final(
    folder: Path, model: torch.nn.Module, cfg: TrainConfig, env: Environment, state: _Progress,
    trained_on: dict[str, Any], resumed: bool, t_start: float,
) -> None:  # fmt: skip
    """The final model, with the data it trained on and how long it took on what."""
    hardware = describe() if env.device.type == "cpu" else torch.cuda.get_device_name(env.device)
    trained = {"wall_s": round(state.wall_before + time.perf_counter() - t_start, 1), "hardware": hardware,
               "processes": env.world, "precision": env.precision,
               "resumed_at": state.start if resumed else None}  # fmt: skip
    if state.timed_from:
        trained["wall_s_from_step"] = state.timed_from
    save_model(model, folder, extra={"step": cfg.steps, **trained_on, "trained": trained})


class _Logs:
    """CSV files (every loss; validation metrics) and TensorBoard events, on rank 0 only."""

    def __init__(self, out: Path, active: bool, start: int):
        self.active = active
        self._tb = None
        if not active:
            return
        self._train = self._open(out / "log.csv", start, ["step", "lr", *LOSS_NAMES, "images_per_s"])
        self._val = self._open(
            out / "val.csv",
            start,
            ["step", "mask_accuracy", "mask_iou", "type_accuracy", "joint_error_cm", "base_error_cm"],
        )
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(out / "tb"), purge_step=start or None)
        except ImportError:  # TensorBoard is optional: the CSV files hold the same numbers
            self._tb = None

    @staticmethod
    def _open(path: Path, start: int, header: list[str]):
        rows = []
        if path.exists() and start > 0:  # keep what was logged before the checkpoint, drop what came after
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start]
        f = path.open("w", newline="")
        writer = csv.DictWriter(f, fieldnames=header)
        writer.writeheader()
        writer.writerows(rows)
        f.flush()
        return f, writer

    def train(self, step: int, lr: float, losses: dict[str, float], rate: float) -> None:
        f, w = self._train
        w.writerow(
            {
                "step": step,
                "lr": f"{lr:.3e}",
                **{k: f"{v:.6f}" for k, v in losses.items()},
                "images_per_s": f"{rate:.1f}",
            }
        )
        f.flush()
        if self._tb:
            for k, v in losses.items():
                self._tb.add_scalar(f"loss/{k}", v, step)
            self._tb.add_scalar("lr", lr, step)
            self._tb.add_scalar("images_per_s", rate, step)

    def val(self, step: int, metrics: dict[str, float]) -> None:
        f, w = self._val
        w.writerow({"step": step, **{k: f"{v:.6f}" for k, v in metrics.items()}})
        f.flush()
        if self._tb:
            for k, v in metrics.items():
                self._tb.add_scalar(f"val/{k}", v, step)

    def close(self) -> None:
        if not self.active:
            return
        self._train[0].close()
        self._val[0].close()
        if self._tb:
            self._tb.close()
