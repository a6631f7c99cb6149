"""Writing files that matter atomically: a crash leaves the old file or the new one, never half of one."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from robloc.errors import InputError

_UMASK = os.umask(0)
os.umask(_UMASK)  # reading the umask means setting it: put it straight back


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``, on error removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.is_file():  # mkstemp makes 0600 files; give the result the permissions open() would
            os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def read_text(path: str | Path, what: str) -> str:
    """A text file a user named (``what`` says which, for the error: "config", "intrinsics file")."""
    path = Path(path)
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read {what} {path}: {getattr(e, 'strerror', None) or e}") from None


def read_json(path: str | Path, missing: str) -> Any:
    """A JSON file's content; a missing file raises ``InputError(missing)``, a corrupt one says so."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(missing) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path} is corrupt ({e})") from None


def write_json(path: str | Path, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_image(path: str | Path, array: np.ndarray, **save_kwargs: Any) -> None:
    """Write an image (uint8 RGB, or bool / uint8 gray); the format follows the suffix."""
    a = np.asarray(array)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    with atomic_path(path) as tmp:
        fmt = {".jpg": "JPEG", ".jpeg": "JPEG", ".png": "PNG"}.get(Path(path).suffix.lower(), "PNG")
        Image.fromarray(a).save(tmp, format=fmt, **save_kwargs)


def cache_root() -> Path:
    """Where derived files are kept between runs (mesh cache, decoded images, ONNX exports):
    ``$ROBLOC_CACHE`` or ``~/.cache/robloc``."""
    env = os.environ.get("ROBLOC_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "robloc"
