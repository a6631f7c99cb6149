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
from robloc.system import describe
from robloc.train.checkpoint import load_checkpoint, save_checkpoint
from robloc.train.config import TrainConfig
from robloc.train.data import backdrop, field_of_view_bands, photometric, robot_look, sensor_and_lens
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
    """From ``lr`` at step 0 to ``lr_end`` at the last step, as ``cfg.lr_decay`` says."""
    t = step / max(1, cfg.steps - 1)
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


def _prepare_run(out: Path, record: dict[str, Any], resume: bool) -> None:
    cfg_path = out / "config.json"
    if resume:
        old = read_json(cfg_path, f"{out} holds no training run to resume (no config.json)")
        if old != json.loads(json.dumps(record)):  # compare as stored: JSON has lists, not tuples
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
    data, *more = (Dataset(d) for d in dirs)
    env = _setup(cfg)
    torch.manual_seed(cfg.seed)
    new_layers: list[str] = []  # layers an --init run's overrides added, started fresh
    if init is not None:
        model = load_model(init)
        model_cfg = model.config
        if cfg.model_overrides:  # the same weights in a network configured otherwise (say, its depth units)
            model_cfg = ModelConfig.from_dict({**model_cfg.to_dict(), **cfg.model_overrides})
            weights, model = model.state_dict(), create_model(model_cfg)
            try:  # layers the overrides add start fresh; every other one must fit
                missing, unexpected = model.load_state_dict(
                    _widened(weights, model.state_dict(), len(model_cfg.robots)), strict=False
                )
            except RuntimeError as e:
                raise InputError(f"{init}: its weights do not fit the model with {cfg.model_overrides} "
                                 f"({str(e).splitlines()[0]})") from None  # fmt: skip
            if unexpected:
                raise InputError(f"{init}: the model with {cfg.model_overrides} has no place for {unexpected[:3]}")
            new_layers = sorted({k.rsplit(".", 2)[0] for k in missing})
            if hasattr(model, "start_new_layers"):  # new layers that start as copies of trained ones
                model.start_new_layers(sorted(missing))
    else:
        model_cfg = ModelConfig.from_dict({**model_config(cfg.model).to_dict(), **cfg.model_overrides})
        # the network learns this data's camera: that is the canonical camera inference warps images into
        # (a close-look network: the camera its crops were cut from, for the record)
        K = data.intrinsics if data.is_crops else data.intrinsics.scaled(*model_cfg.input_size)
        model_cfg.intrinsics = K.to_dict()
        model = create_model(model_cfg)
    # a pretrained backbone starts from its weights (a resumed run from its checkpoint, an --init from its model)
    backbone = getattr(model, "backbone", None)
    pretrained = None
    if init is None and (not resume or restart) and getattr(getattr(backbone, "widths", None), "pretrained", False):
        pretrained = backbone.load_pretrained()
    parts = []  # (data set, split, train ids) of each
    for d in [data, *more]:
        _check_fit(model_cfg, d)
        split, train_ids, val_part, val_ids = _split_parts(cfg, d)
        if not train_ids:
            raise InputError(f"{d.root}: split {split!r} part {cfg.train_part!r} has no frames to train on")
        parts.append((d, split, train_ids))
    if any(d.keypoint_names != data.keypoint_names for d in more):
        raise InputError("the data sets have other keypoints: train on one robot description's data")
    split, train_ids, val_part, val_ids = _split_parts(cfg, data)
    held = set(val_ids)  # validation scores the robot: frames drawn without it are left out
    val_ids = [f.id for f in data.split(split, val_part) if f.id in held and f.robot_visible]

    def described(d: Dataset, split: str | None) -> dict[str, Any]:
        return {"path": str(d.root.resolve()), "meta_hash": meta_hash(d.meta), "split": split}

    record = {
        "train": cfg.to_dict(),
        "model": model_cfg.to_dict(),
        "init": str(init) if init else None,
        **({"fresh_layers": new_layers} if new_layers else {}),
        **({"pretrained": pretrained} if pretrained else {}),
        "data": described(data, split),
        **({"more_data": [described(d, s) for d, s, _ in parts[1:]]} if more else {}),
    }
    trained_on = {k: record[k] for k in ("data", "more_data") if k in record}  # for model.json
    if env.main:
        _prepare_run(out, record, resume)
    if env.world > 1:
        dist.barrier()
    robots = list(model_cfg.robots)
    size = tuple(model_cfg.input_size)

    def decoded() -> tuple[DecodedSplit | JoinedSplits, DecodedSplit | None]:
        show = progress and env.main
        sets = [DecodedSplit(d, s, cfg.train_part, size, robots, ids, progress=show) for d, s, ids in parts]
        val_set = DecodedSplit(data, split, val_part, size, robots, val_ids, progress=show) if val_ids else None
        return sets[0] if len(sets) == 1 else JoinedSplits(sets), val_set

    if env.world > 1 and not env.main:
        dist.barrier()  # rank 0 decodes into the shared cache first; the others then just open it
    train_set, val_set = decoded()
    if env.world > 1 and env.main:
        dist.barrier()

    model = model.to(env.device).to(memory_format=torch.channels_last)
    if cfg.train_only:
        _train_only(model, cfg.train_only)
    optimizer = torch.optim.Adam(_param_groups(model, cfg), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, best, scaler_state, wall_before = 0, math.inf, None, 0.0
    timed_from = 0  # the first step whose time the record counts (a checkpoint before wall times: its step)
    if resume and not restart:
        meta = load_checkpoint(out / "checkpoint.safetensors", model, optimizer)
        start, best = int(meta["step"]), float(meta["extra"].get("best", math.inf))
        scaler_state = meta["extra"].get("scaler")
        if "wall_s" in meta["extra"]:  # the time of the steps the checkpoint kept, over every earlier session
            wall_before = float(meta["extra"]["wall_s"])
            timed_from = int(meta["extra"].get("wall_s_from_step", 0))
        else:
            timed_from = start
    if cfg.batch_size % env.world:
        raise InputError(f"batch_size {cfg.batch_size} does not split evenly over {env.world} processes")
    net = torch.nn.parallel.DistributedDataParallel(model) if env.world > 1 else model
    scaler = torch.amp.GradScaler(enabled=env.precision == "fp16")
    if resume and scaler_state:
        scaler.load_state_dict(scaler_state)
    logs = _Logs(out, env.main, start)
    per_rank = max(1, cfg.batch_size // env.world)
    bar = tqdm(total=cfg.steps, initial=start, unit="step", desc="train", disable=not (progress and env.main))
    t_last, images_seen = time.perf_counter(), 0
    t_start = t_last
    try:
        for step in range(start, cfg.steps):
            rng = np.random.default_rng([cfg.seed, step])
            picks = rng.choice(len(train_set), size=cfg.batch_size, replace=len(train_set) < cfg.batch_size)
            mine = np.sort(picks[env.rank * per_rank : (env.rank + 1) * per_rank])
            batch = train_set.batch(mine)
            generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
            batch["image"] = backdrop(batch["image"], batch["mask"], generator, cfg.backdrop)  # nothing drawn at 0
            batch["image"] = robot_look(batch["image"], batch["mask"], generator, cfg.robot_look)
            batch["image"] = photometric(batch["image"], generator, cfg.augment)
            batch["image"] = sensor_and_lens(batch["image"], generator, cfg.camera_effects)
            batch["image"] = field_of_view_bands(batch["image"], generator, cfg.fov_bands)
            batch = {k: v.to(env.device, non_blocking=True) for k, v in batch.items()}
            for group in optimizer.param_groups:
                group["lr"] = _lr(cfg, step) * group.get("lr_scale", 1.0)
            with _autocast(env):
                outputs = run_network(net, batch, env.device)
            losses = total_loss(outputs, batch, cfg.loss_weights, batch["camera"], cfg.no_robot_pixels)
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
            images_seen += len(mine) * env.world
            done = step + 1
            if env.main and (done % cfg.log_every == 0 or done == cfg.steps):
                now = time.perf_counter()
                rate = images_seen / max(1e-9, now - t_last)
                t_last, images_seen = now, 0
                values = {k: float(losses[k].detach()) for k in LOSS_NAMES if k in losses}
                logs.train(done, _lr(cfg, step), values, rate)
                bar.set_postfix(loss=f"{values['total']:.3f}", joints=f"{values['joints']:.3f}", img_s=f"{rate:.0f}")
            if val_set is not None and (done % cfg.val_every == 0 or done == cfg.steps):
                if env.main:
                    metrics = _validate(model, val_set, env, per_rank, cfg.val_max_frames)
                    logs.val(done, metrics)
                    score = metrics["joint_error_cm"] + metrics["base_error_cm"]
                    if score < best:
                        best = score
                        save_model(model, out / "best", extra={"step": done, "val": metrics, **trained_on})
                if env.world > 1:
                    dist.barrier()
            if env.main and (done % cfg.checkpoint_every == 0 or done == cfg.steps):
                extra = {"best": best, "scaler": scaler.state_dict() if scaler.is_enabled() else None,
                         "wall_s": wall_before + time.perf_counter() - t_start,
                         "wall_s_from_step": timed_from}  # fmt: skip
                save_checkpoint(out / "checkpoint.safetensors", model, optimizer, done, extra)
            bar.update()
    finally:
        bar.close()
        logs.close()
    if env.main:
        hardware = describe() if env.device.type == "cpu" else torch.cuda.get_device_name(env.device)
        trained = {"wall_s": round(wall_before + time.perf_counter() - t_start, 1), "hardware": hardware,
                   "processes": env.world, "precision": env.precision,
                   "resumed_at": start if resume and not restart else None}  # fmt: skip
        if timed_from:
            trained["wall_s_from_step"] = timed_from
        save_model(model, out / "model", extra={"step": cfg.steps, **trained_on, "trained": trained})
    if env.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return out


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
