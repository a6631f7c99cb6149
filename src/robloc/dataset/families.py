"""Scene families: whole kinds of scene content kept out of training, so that a validation set stands for a lab
the model has never seen.

Renders cannot be real, but they can be unseen. Scene content falls into families along a few axes (the
background photos, what the robot stands on, the tool it carries, the light, the clutter, the camera's rig); a
data set drawn on the ``in`` side never shows a held-out family, one drawn on the ``held-out`` side shows only
held-out families on every axis that holds one out. A model trained on ``in`` data and scored on both sides
shows how far what it learned carries to content it never saw: the gap between the two scores is what chooses
settings (docs/sim-to-real.md, "Held-out scene families").

Families only restrict what a preset draws: an axis the preset does not vary (a ``freecam`` scene has no racks,
windows or tools) stays as the preset has it on both sides. The restriction is written into the generator's
config (support weights, tool kinds, window and rack counts, camera elevations), so a data set's meta.json says
exactly what it was drawn from; the photos' share is applied where the photo folder is read.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from robloc.errors import InputError
from robloc.render.randomise import TOOLS

if TYPE_CHECKING:
    from robloc.dataset.presets import GeneratorConfig
    from robloc.render.textures import PhotoLibrary

PHOTO_PARTS = 5  # the photo folder in fifths, in file order (a folder sorted by what it shows keeps kinds together)
HIGH_CAMERA = 45.0  # degrees above the horizon where the "high" camera rig begins
AXES: dict[str, tuple[str, ...]] = {
    "photos": tuple(str(k + 1) for k in range(PHOTO_PARTS)),
    "support": ("floor", "pedestal", "table", "cart"),
    "tool": TOOLS,
    "lighting": ("indoor", "windows"),  # windows: blown-out windows behind the robot
    "clutter": ("plain", "racks"),  # racks: open metal shelving
    "camera": ("level", "high"),  # high: the camera at HIGH_CAMERA degrees or more above the look-at point
}
# The project's held-out families: a fifth of the photos, mobile bases, two of the five tools, windows, racks and
# high cameras. The in side keeps four fifths of every axis's content or more.
DEFAULT_HELD_OUT = (
    "photos:5",
    "support:cart",
    "tool:screwdriver",
    "tool:column",
    "lighting:windows",
    "clutter:racks",
    "camera:high",
)
SIDES = ("in", "held-out")


@dataclass(frozen=True)
class Families:
    """Which side of the held-out families a data set is drawn from (``side``: ``in`` or ``held-out``), and
    which families are held out (``held_out``: ``axis:value`` names from ``AXES``). ``axes`` (the held-out side
    only): the axes that draw their held-out families, the others drawing the in side's (empty: every axis), so
    that one set holds out one kind of content and shows what that kind alone costs a model."""

    side: str = "in"
    held_out: tuple[str, ...] = DEFAULT_HELD_OUT
    axes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise InputError(f"--families must be one of {', '.join(SIDES)}, got {self.side!r}")
        for axis in self.axes:
            if axis not in AXES:
                raise InputError(f"--held-out-axes: unknown axis {axis!r} (one of {', '.join(AXES)})")
            if not any(name.partition(":")[0] == axis for name in self.held_out):
                raise InputError(f"--held-out-axes: the {axis} axis holds no family out")
        if self.axes and self.side != "held-out":
            raise InputError("--held-out-axes chooses what the held-out side holds out: give --families held-out")
        for name in self.held_out:
            axis, _, value = name.partition(":")
            if axis not in AXES or value not in AXES[axis]:
                known = "; ".join(f"{a}: {', '.join(v)}" for a, v in AXES.items())
                raise InputError(f"--held-out: unknown family {name!r} (axis:value, one of {known})")
        for axis, values in AXES.items():
            if all(f"{axis}:{v}" in self.held_out for v in values):
                raise InputError(f"--held-out holds out every {axis} family: the in side would have none")

    def values(self, axis: str) -> tuple[str, ...]:
        """The families of ``axis`` this side draws from: the held-out ones on the held-out side (all, where the
        axis holds none out), the others on the in side."""
        held = tuple(v for v in AXES[axis] if f"{axis}:{v}" in self.held_out)
        if self.side == "held-out" and (not self.axes or axis in self.axes):
            return held or AXES[axis]
        return tuple(v for v in AXES[axis] if v not in held)

    def apply(self, cfg: GeneratorConfig) -> GeneratorConfig:
        """``cfg`` restricted to this side's families (and carrying them, for the photos)."""
        if cfg.camera_mode != "per_frame":
            raise InputError(f"--families: the {cfg.preset} preset's recordings are fixed; choose freecam, lab, "
                             "workcell or tiny")  # fmt: skip
        r = cfg.randomisation
        supports = self.values("support")
        weights = tuple(
            w if kind in supports else 0.0 for kind, w in zip(r.support_kinds, r.support_weights, strict=True)
        )
        if sum(weights) <= 0:
            raise InputError(f"--families {self.side}: the {cfg.preset} preset stands the robot on none of "
                             f"{', '.join(supports)}")  # fmt: skip
        tools = self.values("tool")
        changes = {"support_weights": weights, "tool_kinds": tuple(k for k in r.tool_kinds if k in tools)}
        if not changes["tool_kinds"]:
            raise InputError(f"--families {self.side}: the preset's tools include none of {', '.join(tools)}")
        lighting, clutter = self.values("lighting"), self.values("clutter")
        if r.window_probability > 0:  # an axis the preset varies; one it does not stays as it is
            if "windows" not in lighting:
                changes["window_probability"] = 0.0
            elif "indoor" not in lighting:
                changes["window_probability"] = 1.0
        if r.racks[1] > 0:
            if "racks" not in clutter:
                changes["racks"] = (0, 0)
            elif "plain" not in clutter:
                changes["racks"] = (max(1, r.racks[0]), r.racks[1])
        low, high = cfg.camera.elevation
        rigs = self.values("camera")
        if "level" not in rigs:
            low = max(low, HIGH_CAMERA)
        if "high" not in rigs:
            high = min(high, HIGH_CAMERA)
        if low >= high:
            raise InputError(f"--families {self.side}: the {cfg.preset} preset's cameras ({cfg.camera.elevation[0]:g}"
                             f"-{cfg.camera.elevation[1]:g} deg) are none of {', '.join(rigs)}")  # fmt: skip
        return replace(
            cfg,
            randomisation=replace(r, **changes),
            camera=replace(cfg.camera, elevation=(low, high)),
            families=self,
        )

    def photos(self, library: PhotoLibrary) -> PhotoLibrary:
        """The share of ``library`` this side draws from: its photos in ``PHOTO_PARTS`` parts in file order."""
        parts = {int(v) - 1 for v in self.values("photos")}
        n = len(library)
        keep = [i for i in range(n) if i * PHOTO_PARTS // n in parts]
        if not keep:
            raise InputError(f"--families {self.side}: the photo folder's {n} photos leave none in parts "
                             f"{', '.join(self.values('photos'))}")  # fmt: skip
        return library.subset(keep)

    def to_dict(self) -> dict:
        d = {"side": self.side, "held_out": list(self.held_out)}
        if self.axes:  # data sets drawn before axes were keep their meta.json
            d["axes"] = list(self.axes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Families:
        return cls(side=d["side"], held_out=tuple(d["held_out"]), axes=tuple(d.get("axes", ())))


def _names(text: str, empty: str) -> tuple[str, ...]:
    """A comma-separated list's names, each once, in order; ``empty``: the error if it names none."""
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise InputError(empty)
    return names


def parse_axes(text: str | None) -> tuple[str, ...]:
    """``--held-out-axes``'s comma-separated axis names (None: every axis)."""
    if text is None:
        return ()
    return _names(text, "--held-out-axes names no axis (comma-separated: " + ", ".join(AXES) + ")")


def parse_held_out(text: str | None) -> tuple[str, ...]:
    """``--held-out``'s comma-separated ``axis:value`` names (None: the project's ``DEFAULT_HELD_OUT``)."""
    if text is None:
        return DEFAULT_HELD_OUT
    return _names(text, "--held-out names no family (axis:value, comma-separated)")
