"""The one on-disk dataset format: one writer and one reader (documented in docs/dataset-format.md).

    DIR/meta.json      what the data set is and how it was made (format version, robots, keypoints, image
                       size, intrinsics, preset, full generator config, seed, photos used, complete or not)
    DIR/rgb/NNNNNN.jpg colour images
    DIR/mask/NNNNNN.png robot masks (8-bit, 0 or 255)
    DIR/labels.jsonl   one JSON object per frame, in id order
    DIR/splits.json    named splits, each a mapping of part name (train/val/test) to frame ids

While a data set is being written, each finished frame also has ``.parts/NNNNNN.json``, written last and
atomically, so a frame counts as done only when all its files are whole; ``finalize`` gathers the parts into
``labels.jsonl`` and marks ``meta.json`` complete.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from robloc import __version__
from robloc.camera import Intrinsics
from robloc.errors import InputError
from robloc.fileio import atomic_path, read_json, write_json
from robloc.robots import remember_descriptions

FORMAT_NAME = "robloc-dataset"
FORMAT_VERSION = 1
META = "meta.json"
LABELS = "labels.jsonl"
SPLITS = "splits.json"
PARTS = ".parts"
OWN_ENTRIES = (META, LABELS, SPLITS, PARTS, "rgb", "mask")  # what --overwrite may delete, nothing else


def rgb_name(frame_id: int) -> str:
    return f"rgb/{frame_id:06d}.jpg"


def mask_name(frame_id: int) -> str:
    return f"mask/{frame_id:06d}.png"


def make_meta(
    *,
    preset: str,
    seed: int | None,
    robots: list[str],
    keypoint_names: list[str],
    intrinsics: Intrinsics,
    frames: int,
    image_size: tuple[int, int] | None = None,
    recordings: list[dict[str, Any]],
    config: dict[str, Any],
    backgrounds: dict[str, Any] | None = None,
    shard: tuple[int, int] | None = None,
    generator: int | None = None,
) -> dict[str, Any]:
    """The content of ``meta.json``. Nothing in it depends on the machine or the time, so two runs of the same
    command write the same file. ``generator``: the renderer's version for generated data
    (``robloc.dataset.generate.GENERATOR_VERSION``; left out where None, as in data sets made before it)."""
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "preset": preset,
        "seed": seed,
        "robots": list(robots),
        "keypoint_names": list(keypoint_names),
        "image_size": list(image_size or (intrinsics.width, intrinsics.height)),
        "intrinsics": intrinsics.to_dict(),
        "frames": frames,
        "recordings": recordings,
        "config": config,
        "backgrounds": backgrounds,
        "shard": list(shard) if shard else None,
        "complete": False,
        "robloc_version": __version__,
    }
    if generator is not None:
        meta["generator"] = generator
    return meta


def meta_hash(meta: dict[str, Any], leave_out: tuple[str, ...] = ()) -> str:
    """A short hash of what defines a data set (its meta without the completion flag, and without ``leave_out``):
    training records it."""
    core = {k: v for k, v in meta.items() if k != "complete" and k not in leave_out}
    return hashlib.sha256(json.dumps(core, sort_keys=True).encode()).hexdigest()[:16]


# Every robloc version that has written data sets. meta.json records the package's version, and so its hash does;
# what draws the frames is the generator's version, so the same settings under another release are the same frames.
RELEASES = ("0.1.0", "0.2.0", "0.3.0", "0.4.0", "0.5.0", "0.6.0", "0.7.0", "0.8.0", "0.9.0", "0.9.1", "0.9.2", "0.9.3")


def same_frames_hashes(meta: dict[str, Any]) -> set[str]:
    """Every hash a record of these very frames may carry (a run's ``meta_hash``): taken under any robloc release,
    and before the generator's version entered meta.json."""
    metas = [meta, *({**meta, "robloc_version": v} for v in RELEASES)]
    return {meta_hash(m, leave_out) for m in metas for leave_out in ((), ("generator",))}


def meta_differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the settings two metas disagree on (a key only one has counts), so a refusal can say which."""
    out = []
    for key in sorted(set(old) | set(new)):
        if key == "complete" and not prefix:
            continue
        a, b = old.get(key), new.get(key)
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out += meta_differences(a, b, name + ".")
        elif key not in old or key not in new or a != b:
            out.append(name)
    return out


def read_meta(root: Path) -> dict[str, Any]:
    path = Path(root) / META
    meta = read_json(path, f"{root} is not a robloc data set: it has no {META}")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise InputError(f"{path} is not a robloc data set's meta.json")
    if meta.get("version") != FORMAT_VERSION:
        raise InputError(f"{path} has format version {meta.get('version')}; this robloc reads {FORMAT_VERSION}")
    # a robot of one's own, given to generate by its description file: known by its name wherever the data set is read
    remember_descriptions((meta.get("config") or {}).get("robots", []))
    return meta


class DatasetWriter:
    """Writes frames of one data set; refuses to mix data sets made with different configs."""

    def __init__(self, root: str | Path, meta: dict[str, Any], overwrite: bool = False):
        self.root = Path(root)
        self.meta = meta
        self._prepare(overwrite)

    def _prepare(self, overwrite: bool) -> None:
        root = self.root
        self.already_complete = False
        if root.exists() and not root.is_dir():
            raise InputError(f"--out {root} exists and is not a folder")
        if (root / META).exists() and not overwrite:
            try:
                old = read_meta(root)
            except InputError as e:
                raise InputError(f"{e}; pass --overwrite to replace it") from None
            self.already_complete = bool(old.get("complete"))
            if meta_hash(old, ("robloc_version",)) != meta_hash(self.meta, ("robloc_version",)):  # a release: the same
                differ = meta_differences(old, self.meta)
                shown = ", ".join(differ[:4]) + (f" and {len(differ) - 4} more" if len(differ) > 4 else "")
                raise InputError(
                    f"{root} holds a data set made with another config (preset {old.get('preset')!r}, "
                    f"seed {old.get('seed')}; differs in {shown}); pass --overwrite to replace it, or write elsewhere"
                )
        elif overwrite:
            for name in OWN_ENTRIES:
                p = root / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        try:
            for sub in ("rgb", "mask", PARTS):
                (root / sub).mkdir(parents=True, exist_ok=True)
            if not (root / META).exists() or overwrite:
                write_json(root / META, self.meta)
        except OSError as e:
            raise InputError(f"cannot write to {root}: {e.strerror or e}") from None

    def is_done(self, frame_id: int) -> bool:
        return all(
            (self.root / p).is_file() for p in (f"{PARTS}/{frame_id:06d}.json", rgb_name(frame_id), mask_name(frame_id))
        )

    def write_frame(
        self, frame_id: int, rgb: np.ndarray, mask: np.ndarray, record: dict[str, Any], jpeg_quality: int = 95
    ) -> None:
        write_frame(self.root, frame_id, rgb, mask, record, jpeg_quality)

    def finalize(self, frame_ids: list[int], splits: dict[str, dict[str, list[int]]] | None) -> None:
        """Gather the frames' records into labels.jsonl, write splits.json, mark the data set complete."""
        records = [json.loads((self.root / PARTS / f"{i:06d}.json").read_text()) for i in sorted(frame_ids)]
        write_labels(self.root, records)
        if splits is not None:
            write_json(self.root / SPLITS, splits)
        write_json(self.root / META, {**self.meta, "complete": True})
        shutil.rmtree(self.root / PARTS, ignore_errors=True)


def write_frame(
    root: Path, frame_id: int, rgb: np.ndarray, mask: np.ndarray, record: dict[str, Any], jpeg_quality: int = 95
) -> None:
    """Write one frame's image, mask and label record (each atomically); the record goes last and marks the
    frame done. Safe to call from several processes for different frames of one data set."""
    root = Path(root)
    with atomic_path(root / rgb_name(frame_id)) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(tmp, format="JPEG", quality=int(jpeg_quality))
    with atomic_path(root / mask_name(frame_id)) as tmp:
        Image.fromarray(mask.astype(np.uint8) * 255).save(tmp, format="PNG", compress_level=1)
    record = {"id": frame_id, "rgb": rgb_name(frame_id), "mask": mask_name(frame_id), **record}
    write_json(root / PARTS / f"{frame_id:06d}.json", record)


def write_labels(root: Path, records: list[dict[str, Any]]) -> None:
    with atomic_path(Path(root) / LABELS) as tmp, tmp.open("w") as f:
        for r in records:
            f.write(json.dumps(r, allow_nan=False) + "\n")


@dataclass
class Frame:
    """One frame's labels as arrays (camera frame, metres; pixels at the data set's image size)."""

    id: int
    recording: str
    robot: str
    rgb: str
    mask: str
    q: np.ndarray
    T_cam_base: np.ndarray
    keypoints_cam: np.ndarray
    keypoints_px: np.ndarray
    in_image: np.ndarray
    occluded: np.ndarray
    mask_fraction: float
    intrinsics: Intrinsics | None = None  # a crop's own camera (close-look data); None: the data set's
    box: np.ndarray | None = None  # a crop's robot box (u0, v0, u1, v1) in the data set's camera
    robot_visible: bool = True  # False: drawn without the robot (the labels say where it would be)

    @property
    def base_cam(self) -> np.ndarray:
        return self.keypoints_cam[0]

    @classmethod
    def from_record(cls, r: dict[str, Any]) -> Frame:
        px = np.array([[np.nan if v is None else v for v in row] for row in r["keypoints_px"]], dtype=np.float64)
        return cls(
            id=int(r["id"]),
            recording=str(r.get("recording", "")),
            robot=str(r["robot"]),
            rgb=r["rgb"],
            mask=r["mask"],
            q=np.asarray(r["q"], dtype=np.float64),
            T_cam_base=np.asarray(r["T_cam_base"], dtype=np.float64),
            keypoints_cam=np.asarray(r["keypoints_cam"], dtype=np.float64),
            keypoints_px=px,
            in_image=np.asarray(r["in_image"], dtype=bool),
            occluded=np.asarray(r["occluded"], dtype=bool),
            mask_fraction=float(r["mask_fraction"]),
            intrinsics=Intrinsics.from_dict(r["intrinsics"]) if "intrinsics" in r else None,
            box=np.asarray(r["box"], dtype=np.float64) if "box" in r else None,
            robot_visible=bool(r.get("robot_visible", True)),
        )


class Dataset:
    """A complete data set on disk: ``Dataset(path).frames``, ``.split("random", "test")``, ``.rgb(frame)``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"data set folder {self.root} does not exist")
        self.meta = read_meta(self.root)
        if not self.meta.get("complete"):
            raise InputError(f"{self.root} is not complete: run the same generate command again to finish it")
        self.records = read_labels(self.root)
        self.frames = [Frame.from_record(r) for r in self.records]
        self._by_id = {f.id: i for i, f in enumerate(self.frames)}
        splits_path = self.root / SPLITS
        try:
            self.splits: dict[str, dict[str, list[int]]] = (
                json.loads(splits_path.read_text()) if splits_path.exists() else {}
            )
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"{splits_path} is corrupt: {e}") from None
        self.intrinsics = Intrinsics.from_dict(self.meta["intrinsics"])
        self.keypoint_names: list[str] = list(self.meta["keypoint_names"])

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def is_crops(self) -> bool:
        """Whether the frames are close-look crops, each with its own camera (``Frame.intrinsics``)."""
        return self.meta.get("config", {}).get("crop") is not None

    def frame_intrinsics(self, frame: Frame) -> Intrinsics:
        """The camera of one frame's image."""
        return frame.intrinsics if frame.intrinsics is not None else self.intrinsics

    def frame(self, frame_id: int) -> Frame:
        return self.frames[self._by_id[frame_id]]

    def split(self, name: str | None = None, part: str = "test") -> list[Frame]:
        """Frames of one part of a named split; ``name=None`` takes the data set's first split."""
        if not self.splits:
            if part in ("all", "test"):
                return list(self.frames)
            raise InputError(f"{self.root} has no splits")
        name = name or next(iter(self.splits))
        if name not in self.splits:
            raise InputError(f"{self.root} has no split {name!r}: it has {', '.join(self.splits)}")
        parts = self.splits[name]
        if part == "all":
            return list(self.frames)
        if part not in parts:
            raise InputError(f"split {name!r} of {self.root} has no part {part!r}: it has {', '.join(parts)}")
        return [self.frame(i) for i in parts[part]]

    def rgb(self, frame: Frame) -> np.ndarray:
        with Image.open(self.root / frame.rgb) as im:
            return np.asarray(im.convert("RGB"))

    def mask(self, frame: Frame) -> np.ndarray:
        with Image.open(self.root / frame.mask) as im:
            return np.asarray(im.convert("L")) > 127


def read_labels(root: Path) -> list[dict[str, Any]]:
    path = Path(root) / LABELS
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError(f"{root} has no {LABELS}") from None
    records = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise InputError(f"{path} line {n} is not valid JSON: {e.msg}") from None
    return records
