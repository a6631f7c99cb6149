"""Networks, built by name from a config dataclass, and saved as safetensors weights beside a JSON config.

A model file says everything needed to rebuild and feed it (architecture and widths, input size, the camera it
was trained for, robot types, keypoint names): ``load_model(path)`` needs nothing else and unpickles nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save, save_file
from torch import nn

from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.fileio import atomic_path, write_json
from robloc.model.cropnet import TYPE_BRANCH_LAYERS, CropHeadWidths, CropNet
from robloc.model.kpnet import KeypointNet, KpnetWidths
from robloc.model.mocnn import MocnnWidths, MultiObjectiveCNN
from robloc.robots import ROBOT_NAMES, load_robot
from robloc.robots.description import shipped_keypoint_names
from robloc.weights import (
    MODEL_FORMAT,
    MODEL_VERSION,
    TYPE_WEIGHTS_FILE,
    WEIGHTS_FILE,
    WEIGHTS_FILES,
    check_weights,
    model_folder,
    read_model_json,
    record_weights,
    stage_folders,
    weights_files,
)

NETWORK_SIZE = (256, 212)
DEPTH_UNITS = ("metres", "robot", "type")


@dataclass
class ModelConfig:
    """What builds a network and what it expects: rebuilt from ``model.json``."""

    arch: str = "mocnn"
    widths: dict[str, Any] = field(default_factory=dict)  # architecture-specific (mocnn: MocnnWidths fields)
    input_size: tuple[int, int] = NETWORK_SIZE  # width, height
    intrinsics: dict[str, Any] = field(default_factory=lambda: Intrinsics.kinect_v2().scaled(*NETWORK_SIZE).to_dict())
    robots: tuple[str, ...] = ROBOT_NAMES
    # the default robots' keypoints, as their descriptions name them (a UR's: base, shoulder_pan .. flange)
    keypoint_names: tuple[str, ...] = shipped_keypoint_names(ROBOT_NAMES[0])
    # the close look's depth: "metres"; "robot" (in units of each robot type's reach) or "type" (one reading per
    # robot type), turned into metres by the type predict settles on (robloc.model.cropnet)
    depth_units: str = "metres"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        for k in ("input_size", "robots", "keypoint_names"):
            if k in known:
                known[k] = tuple(known[k])
        if "widths" in known:  # JSON turns tuples into lists; keep configs comparable after a round trip
            known["widths"] = {k: tuple(v) if isinstance(v, list) else v for k, v in known["widths"].items()}
        return cls(**known)


def _build_mocnn(cfg: ModelConfig) -> nn.Module:
    w = MocnnWidths(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.widths.items()})
    return MultiObjectiveCNN(w, tuple(cfg.input_size), n_joints=len(cfg.keypoint_names) - 1, n_types=len(cfg.robots))


def _build_kpnet(cfg: ModelConfig) -> nn.Module:
    w = KpnetWidths(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.widths.items()})
    return KeypointNet(w, cfg.intrinsics, tuple(cfg.input_size), len(cfg.keypoint_names), len(cfg.robots))


def _build_cropnet(cfg: ModelConfig) -> nn.Module:
    w = dict(cfg.widths)
    backbone, backbone_widths = w.pop("backbone", "plain"), dict(w.pop("backbone_widths", {}))
    if cfg.depth_units not in DEPTH_UNITS:
        raise InputError(f"depth_units must be one of {', '.join(DEPTH_UNITS)}, got {cfg.depth_units!r}")
    sizes = tuple(load_robot(name).reach for name in cfg.robots) if cfg.depth_units == "robot" else None
    return CropNet(backbone, backbone_widths, CropHeadWidths(**w), tuple(cfg.input_size), len(cfg.keypoint_names),
                   len(cfg.robots), type_sizes=sizes, per_type_depths=cfg.depth_units == "type")  # fmt: skip


ARCHITECTURES: dict[str, Callable[[ModelConfig], nn.Module]] = {
    "mocnn": _build_mocnn, "kpnet": _build_kpnet, "cropnet": _build_cropnet,
}  # fmt: skip
CROP_ARCHS = ("cropnet",)  # networks that take a crop and its camera (the close look)
CROP_SIZE = (160, 160)  # the close look's input: see docs/geometry.md for why this size

# Named configs: "mocnn" is the paper's network, "kpnet" the keypoint network lifted by the camera model;
# the "_tiny" ones are the same networks, narrow, for tests.
MODELS: dict[str, ModelConfig] = {
    "mocnn": ModelConfig(arch="mocnn"),
    "mocnn_tiny": ModelConfig(
        arch="mocnn",
        widths={"shared": (8, 8), "mask": 8, "regression": (8, 16, 16), "fc": 32},
    ),
    "kpnet": ModelConfig(arch="kpnet"),
    # the finder on an ImageNet-pretrained EfficientNet-Lite0, as cropnet_efflite0 is the close look on it
    "kpnet_efflite0": ModelConfig(arch="kpnet", widths={"backbone": "efflite0", "backbone_widths": {"decoder": 48}}),
    "kpnet_tiny": ModelConfig(arch="kpnet", widths={"stem": 8, "encoder": (8, 16, 16), "decoder": 8, "fc": 16}),
    # the close look of the two-stage localiser (robloc.model.cropnet): a backbone by name, then its heads
    "cropnet": ModelConfig(arch="cropnet", widths={"backbone": "plain"}, input_size=CROP_SIZE),
    # the same close look on an ImageNet-pretrained EfficientNet-Lite0 (robloc.model.backbone, efflite0)
    "cropnet_efflite0": ModelConfig(
        arch="cropnet", widths={"backbone": "efflite0", "backbone_widths": {"decoder": 48}}, input_size=CROP_SIZE
    ),
    # deeper: EfficientNet-Lite1 (about 1.3 times the work of a crop)
    "cropnet_efflite1": ModelConfig(
        arch="cropnet", widths={"backbone": "efflite1", "backbone_widths": {"decoder": 48}}, input_size=CROP_SIZE
    ),
    "cropnet_tiny": ModelConfig(
        arch="cropnet",
        widths={"backbone": "plain", "backbone_widths": {"stem": 8, "encoder": (8, 16, 16), "decoder": 8}, "fc": 16},
        input_size=(64, 64),
    ),
}


def model_config(name: str) -> ModelConfig:
    if name not in MODELS:
        raise InputError(f"unknown model {name!r}: choose one of {', '.join(MODELS)}")
    return ModelConfig.from_dict(MODELS[name].to_dict())


def create_model(config: ModelConfig | str) -> nn.Module:
    """The network of ``config`` (or of a named config), freshly initialised."""
    cfg = model_config(config) if isinstance(config, str) else config
    if cfg.arch not in ARCHITECTURES:
        raise InputError(f"unknown architecture {cfg.arch!r}: choose one of {', '.join(ARCHITECTURES)}")
    model = ARCHITECTURES[cfg.arch](cfg)
    model.config = cfg  # travels with the module, for saving
    return model


def save_model(model: nn.Module, folder: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``folder/model.safetensors`` and ``folder/model.json`` (config plus ``extra``, and the weights'
    sha256), atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    module = model.module if hasattr(model, "module") else model  # DDP wraps the network
    state = {k: v.detach().to("cpu").contiguous() for k, v in module.state_dict().items()}
    with atomic_path(folder / WEIGHTS_FILE) as tmp:
        save_file(state, str(tmp), metadata={"format": MODEL_FORMAT, "version": str(MODEL_VERSION)})
    meta = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "config": module.config.to_dict(), **(extra or {})}
    record_weights(folder, meta)
    return folder


# The layers a two-stage folder stores in half precision: the close look's type branch, which only the type reads
# (2.4 M of its 5.5 M parameters: 21.7 -> 17.4 MB). Every other weight stays float32: the keypoints, depths and
# mask feed discrete choices (the passes, the search, the gate) that magnify rounding; all in float16 moved the
# real-dev photos' fitted joints 9.15 -> 10.38 cm (seed-7 renders unchanged within noise), these layers alone
# changed nothing there (docs/inference.md, "Half-precision weights").
HALF_PRECISION_LAYERS = TYPE_BRANCH_LAYERS


def half_precision_weights(path: str | Path, layers: tuple[str, ...] = HALF_PRECISION_LAYERS) -> bytes:
    """The safetensors file ``path`` with the floating-point tensors of ``layers`` (name prefixes) stored as
    float16, everything else and the metadata kept. ``load_model`` casts them back to the network's float32
    (float16's rounding, about 5e-4 of each weight), so whatever scores or gates a two-stage folder scores these
    very weights. Converting twice gives the same tensors. A two-stage folder keeps them apart (``stage_weights``)."""
    state, metadata = _read_weights(Path(path))
    return save(_halved(state, layers), metadata=metadata)


def stage_weights(folder: str | Path, layers: tuple[str, ...] = HALF_PRECISION_LAYERS) -> dict[str, bytes]:
    """The weights files a two-stage folder's stage holds, from the model folder ``folder`` (one file or split):
    ``layers``' floating-point tensors in float16 (``half_precision_weights``) in ``TYPE_WEIGHTS_FILE`` where the
    network has any, every other tensor as it is in ``WEIGHTS_FILE``; the metadata kept."""
    state: dict[str, torch.Tensor] = {}
    metadata = None
    for path in weights_files(folder):
        part, meta = _read_weights(path)
        state.update(part)
        metadata = metadata or meta
    if not state:
        raise InputError(f"{folder} has no {WEIGHTS_FILE}")
    halved = _halved(state, layers)
    typed = {k for k, v in state.items() if v.is_floating_point() and k.startswith(layers)}
    files = {WEIGHTS_FILE: save({k: v for k, v in halved.items() if k not in typed}, metadata=metadata)}
    if typed:
        files[TYPE_WEIGHTS_FILE] = save({k: halved[k] for k in typed}, metadata=metadata)
    return files


def _read_weights(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str] | None]:
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()  # noqa: SIM118 (safe_open has no __iter__)
    except (SafetensorError, OSError, ValueError) as e:
        raise InputError(f"{path} is not a readable safetensors file: {e}") from None


def _halved(state: dict[str, torch.Tensor], layers: tuple[str, ...]) -> dict[str, torch.Tensor]:
    return {k: v.to(torch.float16) if v.is_floating_point() and k.startswith(layers) else v for k, v in state.items()}


def write_weights(folder: str | Path, files: dict[str, bytes]) -> None:
    """Write ``files`` (a name of ``WEIGHTS_FILES`` -> its bytes) into ``folder``, each atomically, and remove the
    weights files a network before them left there; its model.json (``record_weights``) comes after."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        with atomic_path(folder / name) as tmp:
            tmp.write_bytes(data)
    for name in set(WEIGHTS_FILES) - set(files):
        (folder / name).unlink(missing_ok=True)


def save_two_stage(finder: str | Path, close: str | Path, out: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """A two-stage model folder: ``out/finder`` and ``out/close`` (copies of the two model folders) and a
    ``model.json`` that names them (``robloc.infer.stages``). A two-stage folder given for either (``default``,
    say) gives its own stage of that name. The type branch's weights are stored in half precision, in a file of
    their own (``stage_weights``)."""
    out = Path(out)
    for i, (name, src) in enumerate((("finder", finder), ("close", close))):
        src = model_folder(src)
        read_model_json(src)  # refuse anything that is not a model
        stages = stage_folders(src)
        if stages is not None:
            src = stages[i]
        dst = out / name
        write_weights(dst, stage_weights(src))
        record_weights(dst, read_model_json(src))  # with its own weights' sha256: the half-precision ones
    write_json(out / "model.json", {"format": MODEL_FORMAT, "version": MODEL_VERSION,
                                    "stages": {"finder": "finder", "close": "close"}, **(extra or {})})  # fmt: skip
    return out


def load_model(path: str | Path, map_location: str = "cpu") -> nn.Module:
    """Rebuild a saved model from ``model_folder(path)``."""
    folder = model_folder(path)
    meta = read_model_json(folder)
    model = create_model(ModelConfig.from_dict(meta["config"]))
    check_weights(folder, meta)
    if not (folder / WEIGHTS_FILE).is_file():
        raise InputError(f"{folder} has model.json but no model.safetensors")
    state = {}
    for path in weights_files(folder):  # the type branch's own file too, where the folder has one
        try:
            state.update(load_file(str(path), device=map_location))
        except (SafetensorError, OSError, ValueError) as e:
            raise InputError(f"{path} is corrupt: {e}") from None
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise InputError(f"{folder}: the weights do not fit the {model.config.arch} it describes ({first})") from None
    return model


def check_data_fits(cfg: ModelConfig, keypoint_names: list[str], robots: list[str]) -> None:
    """Refuse data whose keypoints or robots the model does not predict (training and evaluation alike)."""
    if tuple(keypoint_names) != tuple(cfg.keypoint_names):
        raise InputError(
            f"the data's keypoints {list(keypoint_names)} differ from the model's {list(cfg.keypoint_names)}"
        )
    unknown = sorted(set(robots) - set(cfg.robots))
    if unknown:
        raise InputError(f"the data has robots {unknown} that the model does not know (it knows {list(cfg.robots)})")
