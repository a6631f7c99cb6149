"""Writing files that matter atomically: a crash leaves the old file or the new one, never half of one."""

from __future__ import annotations

import contextlib
import json
import os
import socket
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


LOCK_FILE = ".robloc.lock"


@contextlib.contextmanager
def folder_lock(folder: str | Path, what: str) -> Iterator[None]:
    """One writer at a time in ``folder`` (``what``: the command, for the message): a lock file holds the owner's
    pid and host; a second writer is refused with who holds it; a lock whose process is gone (killed, say) is
    stale and taken over, and the temporaries its writer left half-written are removed. Removed when the writer
    is done."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--out {folder} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot write to {folder}: {e.strerror or e}") from None
    lock = folder / LOCK_FILE
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": what}
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666 & ~_UMASK)
        except FileExistsError:
            owner = _lock_owner(lock)
            if owner is not None and _alive(owner):
                raise InputError(f"{folder} is being written by another robloc {owner.get('command', '')} (pid "
                                 f"{owner.get('pid')} on {owner.get('host')}): wait for it to end, or stop it "
                                 "first") from None  # fmt: skip
            lock.unlink(missing_ok=True)  # stale: its writer is gone
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    else:
        raise InputError(f"{folder}: could not take its lock file {lock}")
    try:
        for tmp in folder.rglob(".*.tmp*"):  # what a writer killed mid-file left (atomic_path's temporaries)
            if tmp.is_file():
                tmp.unlink(missing_ok=True)
        yield
    finally:
        if _lock_owner(lock) == me:
            lock.unlink(missing_ok=True)


def _lock_owner(lock: Path) -> dict[str, Any] | None:
    try:
        owner = json.loads(lock.read_text())
    except (OSError, ValueError):
        return None  # gone, or half-written by a writer killed while taking it: stale
    return owner if isinstance(owner, dict) else None


def _alive(owner: dict[str, Any]) -> bool:
    """Whether a lock's owner still runs: its pid alive, on this host (another host's lock is taken as held)."""
    if owner.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(owner["pid"]), 0)
    except (KeyError, TypeError, ValueError, ProcessLookupError):
        return False
    except PermissionError:  # another user's process
        return True
    return True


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
