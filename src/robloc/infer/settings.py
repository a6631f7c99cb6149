"""How a model is run on an image, saved with the model: every inference knob in one frozen dataclass.

The two-stage path (``robloc.infer.stages``) has many small rules: how many close looks, which extra views vote
on the type, when to search inside the finder's box, how the next box is cut, how the fit discounts a keypoint.
Each was chosen for the model it was chosen with (on validation renders; a few on real-dev's photos:
docs/sim-to-real.md, "What real-dev chose"), so it belongs to that model: a model's
``model.json`` holds its ``"inference"`` settings, one complete set per named preset (``PRESETS``), and
``Localiser.load`` reads them back. The defaults below are what a model made today is given; retuning one changes
models made after, never an answer of a model that has its settings saved. Where each value was chosen, with its
deciding figure: docs/geometry.md (the section named beside each field) and docs/inference.md, "The speed
setting".
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from robloc.errors import InputError
from robloc.fit import FIT_ITERATIONS
from robloc.infer.quality import ErrorModel
from robloc.infer.stages import Gate
from robloc.refine import RefineSettings

# The named presets a model.json holds: the default path; the speed setting (no search inside the finder's box,
# no type vote; docs/inference.md, "The speed setting"); render and compare after the fit, with a crop grown
# where it cut the robot (docs/geometry.md, "Render and compare" and "A crop that holds the robot").
PRESETS = ("default", "fast", "refined")
SETTINGS_VERSION = 1
# What a setting a model.json lacks means, where that is not today's default: the behaviour the model was saved
# with, from before the setting existed (its answers do not change when robloc does)
ABSENT_MEANS: dict[str, Any] = {"type_vote_below": None, "fit_iterations": FIT_ITERATIONS}


@dataclass(frozen=True)
class InferenceSettings:
    """Every knob of the way a model answers an image. Two-stage models use all of them; a one-network model only
    the fit's (``fit_scale_of_crop`` needs a crop, so it too is a two-stage knob)."""

    # -- the finder: a robot is found when its mask has at least this many pixels in its canonical camera
    # (docs/geometry.md, "No robot in view")
    found_min_pixels: int = 12
    # -- the close look's crops: a crop's side is box_scale times the box's longer side (inside the range the
    # close look trained on), and at least min_crop_side_px in the user's image
    box_scale: float = 1.1
    min_crop_side_px: float = 24.0
    # close looks per image: the first on the finder's box, then each on the box the last one found
    # (docs/geometry.md, "The two-stage localiser")
    close_passes: int = 2
    # a first look less sure than this (mean keypoint confidence) searches inside the finder's box: squares of
    # (share of the box's longer side, tiles per axis), one batch, the surest look kept, unless its mask runs into
    # its crop's edge on more than search_max_edge of the edge's pixels (docs/geometry.md, "Searching the finder's
    # box"); 0 never searches
    search_below: float = 0.4
    search_tiles: tuple[tuple[float, int], ...] = ((0.7, 2), (0.85, 2))
    search_max_edge: float = 0.02
    # the next pass's box keeps the mask's parts touching a band this share of the crop's side around the keypoint
    # skeleton; 0 keeps the whole mask (docs/geometry.md, "The box along the skeleton")
    skeleton_band: float = 0.5
    # a crop grown where the last pass's mask runs into a side (more than grow_edge of its pixels) or a keypoint
    # lies within grow_keypoint_edge of it: by grow_share of its side, at most grow_tries times; 0 never grows
    # (docs/geometry.md, "A crop that holds the robot")
    grow_tries: int = 0
    grow_edge: float = 0.05
    grow_keypoint_edge: float = 0.02
    grow_share: float = 0.5
    # the type vote: the last box looked at again with crops these many times its side, and shifted by these
    # shares of its side (four looks each); the looks' mean type logits are the answer's (docs/geometry.md, "The
    # type vote")
    close_view_scales: tuple[float, ...] = (1.4, 1.6, 1.8)
    close_view_shifts: tuple[float, ...] = (0.06,)
    # ... only where the last pass is less sure of the type than this (its surest type's probability); None votes
    # always, as models saved before this setting do (``ABSENT_MEANS``; docs/geometry.md, "The type vote only
    # where the type is in doubt")
    type_vote_below: float | None = 0.9
    # the wrist pass, for a close look trained on distal crops (``robloc stack --distal``): one more look at the
    # box around the distal keypoints, its crop distal_view_scale times that box (docs/geometry.md, "The wrist pass")
    distal_pass: bool = False
    distal_view_scale: float = 1.75
    # the "no robot" gate on the close looks (``Gate``: chosen per model by ``robloc stack --gate-data``) and the
    # answer's mask: the crop's pixels whose logit is above mask_logit (docs/geometry.md, "The mask's threshold")
    gate: Gate = field(default_factory=Gate)
    mask_logit: float = 0.0
    # ... and the mask that ``robloc calibrate`` refines the camera's pose against (every image's silhouette at
    # once: ``robloc.refine.refine_camera``): the pixels above this logit, None the answer's mask_logit (docs/ros.md,
    # "Calibrate a fixed camera")
    calibration_mask_logit: float | None = None
    # ... looked at closer: the last crop cut into squares of (share of its side, squares per axis), each looked at
    # by the close look, their logits' weighted mean thresholded (``Localiser.fine_mask``); () the last look's mask
    calibration_mask_tiles: tuple[tuple[float, int], ...] = ()
    # ... how sure the calibration says it is (docs/ros.md, "Calibrate a fixed camera"): the keypoints' stacked
    # fit's 1-sigma times calibration_sigma_scale, the silhouettes' times calibration_silhouette_sigma_scale plus,
    # along the camera's ray through the base, calibration_silhouette_depth_sigma of its distance (this model's masks
    # read the robot a little thinner or fatter in every image alike); chosen so the true error lies within 1-sigma
    # in 60-75 % of rendered recordings (benchmarks/calibration_coverage.py)
    calibration_sigma_scale: float = 2.75
    calibration_silhouette_sigma_scale: float = 13.0
    calibration_silhouette_depth_sigma: float = 0.004
    # ... and a calibration whose robot, drawn at the answer, covers the images' masks under this median IoU is
    # doubtful (said, and written to the YAML)
    calibration_min_iou: float = 0.5
    # -- the fit: a close look's keypoint is discounted from this share of its crop's side in the user's pixels
    # (docs/geometry.md, "The fit's robust scale"), and the robot's outline against the mask weighs this much
    # (``robloc.fit``; 0: the keypoints alone)
    fit_scale_of_crop: float = 0.02
    # the fit's steps from its starts where the joint angles are not given (given: the fit's own 30, which the
    # camera pose needs): 10 fitted the validation renders' joints as well as 30, a millisecond sooner
    # (docs/geometry.md, "The fit's steps")
    fit_iterations: int = 10
    outline_weight: float = 0.0
    # -- render and compare after the fit (``robloc.refine``); None leaves it out
    refine: RefineSettings | None = None
    # -- how far off a fitted answer is likely to be (``Prediction.expected_error_m``): the model's own, fitted
    # on its validation renders (``robloc.infer.quality``; docs/geometry.md, "How far off an answer is"); None
    # gives no estimate
    error_model: ErrorModel | None = None

    def __post_init__(self) -> None:
        positive = ("box_scale", "min_crop_side_px", "distal_view_scale", "fit_scale_of_crop",
                    "calibration_sigma_scale", "calibration_silhouette_sigma_scale")  # fmt: skip
        for name in positive:
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"inference setting {name} must be a number > 0, got {getattr(self, name)}")
        at_least_zero = ("found_min_pixels", "search_below", "search_max_edge", "skeleton_band", "grow_tries",
                         "grow_edge", "grow_keypoint_edge", "grow_share", "outline_weight",
                         "calibration_silhouette_depth_sigma")  # fmt: skip
        for name in at_least_zero:
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InputError(f"inference setting {name} must be a number >= 0, got {getattr(self, name)}")
        if not (0 <= self.calibration_min_iou <= 1):
            raise InputError(f"inference setting calibration_min_iou must be in [0, 1], got {self.calibration_min_iou}")
        if self.fit_iterations < 1:
            raise InputError(f"inference setting fit_iterations must be >= 1, got {self.fit_iterations}")
        if self.close_passes < 1:
            raise InputError(f"inference setting close_passes must be >= 1, got {self.close_passes}")
        if self.type_vote_below is not None and not (0 < self.type_vote_below <= 1):
            raise InputError(f"inference setting type_vote_below must be in (0, 1] or null, got {self.type_vote_below}")
        if any(not (np.isfinite(s) and s > 0) for s in self.close_view_scales):
            raise InputError(f"close_view_scales must be positive numbers, got {self.close_view_scales}")
        for name in ("search_tiles", "calibration_mask_tiles"):
            if any(not (0 < share <= 1 and n >= 1) for share, n in getattr(self, name)):
                raise InputError(f"{name} must be (share in (0, 1], tiles >= 1) pairs, got {getattr(self, name)}")

    def configured(self, **changes: Any) -> InferenceSettings:
        """These settings with ``changes`` (field names; unknown ones refused in one line)."""
        unknown = sorted(set(changes) - {f.name for f in fields(self)})
        if unknown:
            names = ", ".join(f.name for f in fields(self))
            raise InputError(f"no inference setting {unknown[0]!r} (known: {names})")
        return replace(self, **changes)

    def preset(self, name: str) -> InferenceSettings:
        """The preset ``name`` (``PRESETS``) made from these default settings: what a model made today saves."""
        if name == "default":
            return self
        if name == "fast":
            return replace(self, close_view_scales=(), close_view_shifts=(), search_below=0.0)
        if name == "refined":  # the slower, surer path: the type vote on every image
            return replace(self, refine=self.refine or RefineSettings(), grow_tries=self.grow_tries or 2,
                           type_vote_below=None, fit_iterations=FIT_ITERATIONS)  # fmt: skip
        raise InputError(f"no inference preset {name!r} (known: {', '.join(PRESETS)})")

    def to_json(self) -> dict[str, Any]:
        """Plain JSON: every field, tuples as lists, the gate and render-and-compare as their own objects."""
        d = {f.name: _plain(getattr(self, f.name)) for f in fields(self)}
        d["gate"] = self.gate.to_json()
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> InferenceSettings:
        """Settings from ``to_json``'s form; a field it lacks (a model saved before the field existed) takes what
        ``ABSENT_MEANS`` says, else today's default; a field this robloc does not know is refused."""
        nested = {"gate": Gate.from_json,
                  "refine": lambda v: None if v is None else _dataclass_from_json(RefineSettings, v),
                  "error_model": lambda v: None if v is None else _dataclass_from_json(ErrorModel, v)}  # fmt: skip
        if isinstance(d, dict):
            d = {**{k: v for k, v in ABSENT_MEANS.items() if k not in d}, **d}
        return _dataclass_from_json(cls, d, nested)


def saved_presets(base: InferenceSettings) -> dict[str, dict[str, Any]]:
    """What a model.json's ``"inference"`` holds: every preset made from ``base``, each complete."""
    return {name: base.preset(name).to_json() for name in PRESETS}


def read_settings(model_json: dict[str, Any], preset: str = "default") -> InferenceSettings:
    """A model's settings for ``preset`` from its model.json: its saved ones; a model saved before settings were
    (its gate, mask threshold and wrist flag alone) gets today's defaults with those."""
    if preset not in PRESETS:
        raise InputError(f"no inference preset {preset!r} (known: {', '.join(PRESETS)})")
    saved = model_json.get("inference")
    if saved is not None:
        if not isinstance(saved, dict) or preset not in saved:
            raise InputError(f"the model.json's inference settings hold no preset {preset!r}")
        return InferenceSettings.from_json(saved[preset])
    base = InferenceSettings(
        gate=Gate.from_json(model_json.get("gate") or {}),
        mask_logit=float((model_json.get("mask") or {}).get("logit", InferenceSettings.mask_logit)),
        distal_pass=bool(model_json.get("distal_pass", False)),
        **ABSENT_MEANS,
    )
    return base.preset(preset)


def with_settings(model_json: dict[str, Any], **changes: Any) -> dict[str, Any]:
    """``model_json`` with every preset of its settings saved whole (``read_settings``), ``changes`` made in each:
    what a model.json holds once settings are chosen for it (``robloc stack``, a card written from its records)."""
    presets = {name: read_settings(model_json, name).configured(**changes).to_json() for name in PRESETS}
    return {**model_json, "inference": presets}


def changed_settings(
    model_json: dict[str, Any], changes: dict[str, Any], presets: Sequence[str] = PRESETS
) -> dict[str, Any]:
    """``model_json`` with ``changes`` (a field's name, or ``field.name`` inside render and compare's
    ``refine`` settings, -> its value in plain JSON) made in each of ``presets``, every other setting kept; each
    preset is read back as ``Localiser.load`` reads it, so a bad value is refused in one line before anything is
    written (``robloc settings --set``)."""
    known = {f.name for f in fields(InferenceSettings)}
    for name in changes:
        top, _, inner = name.partition(".")
        if top not in known or (inner and top != "refine"):
            raise InputError(f"no inference setting {name!r} (known: {', '.join(sorted(known))}; inside refine: "
                             f"refine.NAME)")  # fmt: skip
        if inner and inner not in {f.name for f in fields(RefineSettings)}:
            raise InputError(f"no render-and-compare setting {inner!r} (known: "
                             f"{', '.join(f.name for f in fields(RefineSettings))})")  # fmt: skip
    unknown = sorted(set(presets) - set(PRESETS))
    if unknown:
        raise InputError(f"no inference preset {unknown[0]!r} (known: {', '.join(PRESETS)})")
    saved = with_settings(model_json)["inference"]
    for preset in presets:
        d = dict(saved[preset])
        for name, value in changes.items():
            top, _, inner = name.partition(".")
            if not inner:
                d[top] = value
            elif d.get("refine") is None:
                raise InputError(f"preset {preset!r} has no render and compare: set refine whole (or on with "
                                 f"--preset refined) before {name}")  # fmt: skip
            else:
                d["refine"] = {**d["refine"], inner: value}
        try:
            saved[preset] = InferenceSettings.from_json(d).to_json()
        except (TypeError, ValueError) as e:  # a value of the wrong kind that the dataclass itself refused
            raise InputError(f"preset {preset!r}: {e}") from None
    return {**model_json, "inference": saved}


def copied_settings(
    model_json: dict[str, Any], other_json: dict[str, Any], names: Sequence[str], presets: Sequence[str] | None = None
) -> dict[str, Any]:
    """``model_json`` with the settings ``names`` taken from another model's (``other_json``), each preset of
    ``presets`` (default all) from the other's same preset: a retune made on one model carried to another."""
    other = with_settings(other_json)["inference"]
    for preset in presets or list(PRESETS):
        model_json = changed_settings(model_json, {name: other[preset].get(name) for name in names}, [preset])
    return model_json


def write_settings(folder: str | Path, model_json: dict[str, Any], out: str | Path | None = None) -> Path:
    """Write ``model_json`` (settings changed) as ``folder``'s own model.json, or with ``out`` into a new folder
    that is a copy of ``folder`` (copied whole, then renamed into place: never a half copy); returns the folder
    written."""
    from robloc.fileio import write_json

    if out is None:
        write_json(Path(folder) / "model.json", model_json)
        return Path(folder)
    target = Path(out)
    if target.exists():
        raise InputError(f"{target} exists: --out names a new folder for the model's copy")
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(folder, partial)
    write_json(partial / "model.json", model_json)
    partial.rename(target)
    return target


def settings_table(model_json: dict[str, Any]) -> str:
    """A model's settings as a person reads them: one line a field, its value in every preset (the fitted ones,
    the gate and the error model, summed up)."""
    saved = with_settings(model_json)["inference"]
    lines = [f"{'setting':<36}" + "".join(f"{p:<26}" for p in PRESETS)]
    for f in fields(InferenceSettings):
        cells = [_shown(f.name, saved[p][f.name]) for p in PRESETS]
        if all(c == cells[0] for c in cells):
            lines.append(f"{f.name:<36}{cells[0]}  (every preset)")
        else:
            lines.append(f"{f.name:<36}" + "".join(f"{c:<26}" for c in cells))
    return "\n".join(lines)


def _shown(name: str, value: Any) -> str:
    if name == "gate" and isinstance(value, dict):
        return f"fitted ({len(value.get('features') or [])} features, threshold {value.get('threshold')})"
    if name == "error_model" and isinstance(value, dict):
        return f"fitted ({', '.join(value.get('features') or [])})"
    return json.dumps(value, separators=(",", ":"))


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _dataclass_from_json(cls: type, d: dict[str, Any], nested: dict[str, Any] | None = None) -> Any:
    """A settings dataclass from JSON: unknown fields refused, each value as its field's type (``_typed``), the
    ``nested`` fields by their own readers."""
    if not isinstance(d, dict):
        raise InputError(f"a model.json's {cls.__name__} must be a JSON object")
    unknown = sorted(set(d) - {f.name for f in fields(cls)})
    if unknown:
        raise InputError(f"a model.json holds the {cls.__name__} field {unknown[0]!r}, unknown to this robloc")
    hints, nested = typing.get_type_hints(cls), nested or {}
    return cls(**{k: nested[k](v) if k in nested else _typed(hints[k], v, k) for k, v in d.items()})


def _typed(hint: Any, value: Any, name: str) -> Any:
    """A JSON value as the field's type: lists as (nested) tuples, numbers as int or float, None where allowed."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if value is None:
        if type(None) in args:
            return None
        raise InputError(f"inference setting {name} may not be null")
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _typed(inner[0], value, name)
    try:
        if origin is tuple:
            if not isinstance(value, (list, tuple)):
                raise TypeError
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_typed(args[0], v, name) for v in value)
            return tuple(_typed(a, v, name) for a, v in zip(args, value, strict=True))
        if hint is bool:
            if not isinstance(value, bool):
                raise TypeError
            return value
        if hint is int:
            if isinstance(value, bool) or float(value) != int(value):
                raise TypeError
            return int(value)
        if hint is float:
            if isinstance(value, bool):
                raise TypeError
            return float(value)
        if hint is str:
            if not isinstance(value, str):
                raise TypeError
            return value
    except (TypeError, ValueError):
        raise InputError(f"inference setting {name} has the wrong kind of value: {value!r}") from None
    return value
