"""Model folders on disk, without torch: where the shipped ones are (this package's folders ``default/``,
``paper/`` and ``panda/``), which folder a path means, what its ``model.json`` says, and whether its weights are
whole. Light, so that a command can refuse a wrong ``--model`` before the networks' libraries load."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from robloc.errors import InputError
from robloc.fileio import read_json, write_json

MODEL_FORMAT = "robloc-model"
MODEL_VERSION = 1
WEIGHTS_FILE = "model.safetensors"  # beside model.json, whose "sha256" says what it must hash to
# A two-stage folder's close look keeps the layers it stores in half precision (its type branch) in a file of their
# own, so that each file stays within the 20 MB the repository allows one tracked file (an EfficientNet-Lite1 close
# look whole is 21.5 MB); a network's weights are the tensors of every one of these files present
TYPE_WEIGHTS_FILE = "model-type.safetensors"
WEIGHTS_FILES = (WEIGHTS_FILE, TYPE_WEIGHTS_FILE)


def weights_digest(path: str | Path) -> str:
    """The sha256 of a weights file, hex."""
    with Path(path).open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def weights_files(folder: str | Path) -> list[Path]:
    """The weights files of a model folder (``WEIGHTS_FILES``) that are there, in that order."""
    return [Path(folder) / name for name in WEIGHTS_FILES if (Path(folder) / name).is_file()]


def weights_id(folder: str | Path) -> str:
    """One sha256 for a folder's weights: its one file's, or that of its files' sha256 together."""
    digests = [weights_digest(p) for p in weights_files(folder)]
    return digests[0] if len(digests) == 1 else hashlib.sha256(" ".join(digests).encode()).hexdigest()


def record_weights(folder: str | Path, meta: dict[str, Any] | None = None) -> None:
    """Write ``folder/model.json``, ``meta`` (None: the one there) with the sha256 of each weights file beside it
    (``load_model`` checks them): how everything that writes a model folder's weights writes its model.json, last."""
    folder = Path(folder)
    meta = read_model_json(folder) if meta is None else meta
    write_json(folder / "model.json", {**meta, "sha256": {p.name: weights_digest(p) for p in weights_files(folder)}})


def check_weights(folder: Path, meta: dict[str, Any]) -> None:
    """Refuse weights whose sha256 is not the one their model.json records (a download cut short, a disk's
    damage), or a weights file it records that is not there; folders written before robloc recorded it are taken
    as they are."""
    for name, expected in (meta.get("sha256") or {}).items():
        path = folder / name
        if name != WEIGHTS_FILE and not path.is_file():
            raise InputError(f"{path} is missing: {folder / 'model.json'} records it; copy or download the model "
                             "folder again")  # fmt: skip
        if path.is_file() and weights_digest(path) != expected:
            raise InputError(f"{path} is damaged: its sha256 is not the one {folder / 'model.json'} records; copy "
                             "or download the model folder again")  # fmt: skip


def stage_folders(folder: Path) -> tuple[Path, Path] | None:
    """The finder's and the close look's folders of a two-stage model folder (``save_two_stage``), or None for a
    one-network model folder."""
    meta = read_model_json(folder)
    stages = meta.get("stages")
    if stages is None:
        return None
    try:
        return folder / stages["finder"], folder / stages["close"]
    except (KeyError, TypeError):
        raise InputError(f"{folder / 'model.json'}: 'stages' must name a finder and a close folder") from None


def read_model_json(folder: Path) -> dict[str, Any]:
    path = folder / "model.json"
    meta = read_json(path, f"{folder} holds no model.json: not a robloc model")
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise InputError(f"{path} is not a robloc model file")
    version = meta.get("version", 1)
    if not isinstance(version, int) or version > MODEL_VERSION:
        raise InputError(f"{path} was written by a newer robloc (model format version {version}; this one reads "
                         f"up to {MODEL_VERSION}): upgrade robloc to load it")  # fmt: skip
    return meta


SHIPPED_MODELS = ("default", "paper", "panda")  # in the package: robloc/weights/NAME (see its MODEL_CARD.md)
WEIGHTS_DIR = Path(__file__).resolve().parent


def shipped_model_dir(name: str = "default") -> Path:
    """The folder of a model that ships inside the package."""
    if name not in SHIPPED_MODELS:
        raise InputError(f"no shipped model is called {name!r}: the package has {', '.join(SHIPPED_MODELS)}")
    folder = WEIGHTS_DIR / name
    if not (folder / "model.json").is_file():
        raise InputError(f"the shipped model {name!r} is missing from this installation ({folder})")
    return folder


def model_folder(path: str | Path) -> Path:
    """The model folder meant by ``path``: a model folder, one of its files, a training run folder (its final
    model), or the name of a shipped model (``default``) or of one of its stages (``default/close``) where no
    such file or folder exists."""
    path = Path(path)
    if not path.exists() and str(path) in SHIPPED_MODELS:
        return shipped_model_dir(str(path))
    if not path.exists() and len(path.parts) == 2 and path.parts[0] in SHIPPED_MODELS:
        stages = stage_folders(shipped_model_dir(path.parts[0]))
        named = {s.name: s for s in stages or ()}
        if path.parts[1] not in named:
            raise InputError(f"the shipped model {path.parts[0]!r} has no stage {path.parts[1]!r}"
                             + (f" (its stages: {', '.join(named)})" if named else ": it is one network"))  # fmt: skip
        return named[path.parts[1]]
    folder = path.parent if path.suffix in (".safetensors", ".json") else path
    if (folder / "model" / "model.json").is_file() and not (folder / "model.json").is_file():
        folder = folder / "model"  # a training run folder: its final model
    return folder
