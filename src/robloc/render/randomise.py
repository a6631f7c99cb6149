"""Domain randomisation: what stands under and around the robot, the light, the robot's look, and the camera.

Every knob is a field of ``RandomisationConfig`` with its range, the shapes and looks behind them in its frozen
groups (``SupportShapes`` ... ``EffectShapes``), so that meta.json and its hash say what was drawn from; a preset
sets them, and only structural constants (a full turn, a coin's half) stay in the code. All draws come from the
frame's own random generator, in a fixed order, and every pooled part of the scene (objects, lights,
textures) is set or hidden on every frame, so a frame depends on its seed alone, never on the frame before.

Scale cues are deliberate: the robot stands on the floor, a pedestal, a table or a mobile cart of ordinary
height, among walls and furniture of ordinary size, so that a UR3 and a UR10 at the same image size can be
told apart by their surroundings, as in a real lab.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from robloc.camera import invert_transform
from robloc.render.renderer import Renderer
from robloc.render.scene import FLOOR, PROP_PREFIX, ROBOT_MATERIAL, ROBOT_PREFIX, TOOL_PREFIX, TWIN_PREFIX, SceneConfig
from robloc.render.textures import PhotoLibrary, backdrop, procedural_texture, random_colour

Range = tuple[float, float]
TOOLS = ("gripper", "vacuum", "camera", "screwdriver", "column")  # the kinds of flange tool (``sample_tool``)
Ranges3 = tuple[Range, Range, Range]

# The shapes and looks behind RandomisationConfig's knobs, grouped by what they draw (frozen: change one with
# dataclasses.replace). Sizes in metres, half-sizes and radii as MuJoCo takes them; angles in degrees;
# probabilities of a plain uniform draw.


@dataclass(frozen=True)
class SupportShapes:
    """What the robot stands on (``sample_room``), beyond its height: a pedestal, a table or a mobile cart."""

    pedestal_radius: Range = (0.1, 0.2)  # a round column's radius, a square one's half-side
    round_pedestal: float = 0.5  # probability of a round column (else square)
    pedestal_plate: Range = (0.15, 0.3)  # half-side of the plate the robot is bolted to
    table_length: Range = (0.4, 0.8)  # the top's half-sizes
    table_width: Range = (0.3, 0.5)
    table_thickness: Range = (0.015, 0.025)
    table_leg: Range = (0.02, 0.03)  # half-side of a square leg
    cart_length: Range = (0.3, 0.45)  # the body's half-sizes
    cart_width: Range = (0.25, 0.4)
    base_inset: float = 0.15  # the robot's base stands at least this far inside a table's or cart's edge
    wheel_radius: Range = (0.05, 0.08)
    wheel_clearance: Range = (0.0, 0.05)  # between the wheels' tops and the cart's body
    handle_height: Range = (0.1, 0.35)  # the push handle above the cart's top


@dataclass(frozen=True)
class SurroundingShapes:
    """Walls, furniture and open racks (``SceneRandomiser.place_surroundings``): their direction from the robot
    (degrees either side of the camera's view past it), distance and size."""

    wall_angle: Range = (-75.0, 75.0)
    wall_half_height: Range = (1.2, 1.8)
    wall_half_width: Range = (3.0, 6.0)
    furniture_angle: Range = (-110.0, 110.0)
    furniture_distance: Range = (0.5, 3.5)  # beyond the robot's reach
    furniture_size: Ranges3 = ((0.2, 0.6), (0.2, 0.4), (0.35, 1.0))  # half-sizes
    rack_angle: Range = (-120.0, 120.0)
    rack_distance: Range = (0.3, 2.5)  # beyond the robot's reach
    rack_length: Range = (0.3, 0.7)  # half-sizes
    rack_depth: Range = (0.2, 0.35)
    rack_height: Range = (1.2, 2.0)
    rack_post: Range = (0.008, 0.02)  # radius of posts and bars
    rack_plates: float = 0.5  # probability that a rack's shelves are plates (else pairs of bars)
    rack_shelves: tuple[int, int] = (2, 4)
    rack_shelf_height: Range = (0.1, 0.97)  # share of the rack's height


@dataclass(frozen=True)
class ClutterShapes:
    """Small objects around the robot, and the occluders between it and the camera."""

    distractor_size: Range = (0.03, 0.2)  # each half-size (a capsule's radius is half the first)
    capsule_length: Range = (0.03, 0.15)  # a capsule's half-length
    on_top: float = 0.5  # probability that a distractor stands on the table's or cart's top, where there is one
    distractor_distance: Range = (0.3, 1.5)  # from the base: from the first to the second beyond the reach
    occluder_position: Range = (0.35, 0.75)  # share of the way from the camera to the point it hides
    occluder_size: Range = (0.3, 1.0)  # share of occluder_angle
    occluder_angle: float = 0.12  # the largest half-size per metre from the camera (about 7 degrees across)
    floating: float = 0.5  # probability of a floating occluder (else a post standing on the floor)
    occluder_offset: Range = (-1.5, 1.5)  # off the line of sight, in the occluder's half-sizes (a post's radii)
    occluder_aspect: Range = (0.5, 1.5)  # a floating box's depth over its width
    post_top: Range = (-0.2, 0.4)  # a post's top above the line of sight


@dataclass(frozen=True)
class TwinShapes:
    """Where the second arm stands (``twin_probability``) and how its colours differ from the robot's."""

    distance: Range = (0.0, 2.5)  # from the base, beyond 1.2 reaches + 0.3 m
    on_pedestal: float = 0.6  # probability of a pedestal of its own (else the floor)
    pedestal_height: Range = (0.3, 0.9)
    pedestal_radius: Range = (0.08, 0.16)
    brightness: Range = (0.6, 1.15)  # gain on the robot's colours
    tint: float = 0.05  # per-channel spread (standard deviation) of that gain


@dataclass(frozen=True)
class ToolShapes:
    """A flange tool's finish and sizes, per kind (``sample_tool``; z out of the flange)."""

    finish: tuple[float, float] = (0.4, 0.7)  # a draw below the first: black anodised, below the second: aluminium
    black: Range = (0.04, 0.16)  # grey levels
    aluminium: Range = (0.55, 0.85)
    maker_saturation: Range = (0.3, 0.9)  # the rest: a maker's colour
    dark: Range = (0.03, 0.2)  # fingers, cups, camera bodies, feet
    metal: Range = (0.5, 0.8)  # adapter plates, bits
    plate_thickness: Range = (0.004, 0.012)  # the gripper's and camera's adapter plate: half-thickness, radius
    plate_radius: Range = (0.032, 0.05)
    gripper_height: Range = (0.02, 0.06)  # the gripper's body, half-sizes
    gripper_width: Range = (0.03, 0.06)
    gripper_depth: Range = (0.02, 0.04)
    finger: Ranges3 = ((0.005, 0.012), (0.008, 0.02), (0.015, 0.05))
    vacuum_stem: tuple[Range, Range] = ((0.008, 0.025), (0.03, 0.12))  # radius, half-length
    vacuum_cup: tuple[Range, Range] = ((0.012, 0.04), (0.004, 0.015))
    camera_body: Ranges3 = ((0.015, 0.05), (0.01, 0.02), (0.01, 0.02))
    camera_offset: Range = (0.045, 0.08)  # sideways from the flange's axis, either side
    dark_camera: float = 0.6  # probability of a dark camera body (else the main colour)
    screwdriver_motor: tuple[Range, Range] = ((0.022, 0.045), (0.04, 0.11))  # radius, half-length
    screwdriver_offset: Range = (0.0, 0.03)
    screwdriver_bit: tuple[Range, Range] = ((0.003, 0.008), (0.02, 0.06))
    column: Ranges3 = ((0.015, 0.04), (0.015, 0.04), (0.08, 0.2))
    column_foot: float = 0.5  # probability of a foot at the column's end
    foot: Ranges3 = ((0.03, 0.07), (0.02, 0.04), (0.005, 0.015))


@dataclass(frozen=True)
class SurfaceShapes:
    """Plain and textured surfaces (``textured_share``, ``photo_share`` choose the textures themselves)."""

    floor_textured: float = 0.8  # probability that the floor shows a texture (else a plain colour)
    floor_saturation: Range = (0.0, 0.3)  # a plain floor's colour
    metal_support: float = 0.5  # probability that a support is bare metal
    metal_grey: Range = (0.35, 0.8)  # grey level of bare metal
    texture_repeat: Range = (0.3, 2.5)  # a texture's repeats per metre, each axis


@dataclass(frozen=True)
class LightingShapes:
    """The directional lights (``lights``, ``light_intensity`` and ``light_tint`` set how many and how bright)."""

    elevation: Range = (20.0, 90.0)  # above the horizon, any azimuth
    specular: Range = (0.05, 0.4)


@dataclass(frozen=True)
class WindowShapes:
    """Blown-out windows behind the robot (``window_probability``; ``window_light``, ``bright_windows``); sizes
    and positions as shares of the image."""

    behind: Range = (0.3, 3.0)  # the windows' plane beyond the robot's farthest pixel (m)
    count: tuple[int, int] = (1, 3)
    width: Range = (0.12, 0.5)
    height: Range = (0.25, 0.75)
    left_overhang: float = 0.1  # a window's left edge from this far left of the image (its right half stays in)
    top: Range = (-0.15, 0.6)  # its top edge
    brightness: Range = (0.85, 1.0)
    mullion: Range = (0.01, 0.04)  # a bar's width, share of the window's
    panes_across: tuple[int, int] = (1, 4)
    panes_down: tuple[int, int] = (1, 3)
    room_exposure: Range = (0.45, 0.9)  # the gain an auto-exposing camera leaves the rest of the room
    glow_size: Range = (0.01, 0.06)  # the glow's blur, share of the image's width
    glow: Range = (0.3, 0.9)  # its strength
    blue: Range = (0.0, 0.08)  # daylight's blue cast


@dataclass(frozen=True)
class EffectShapes:
    """The camera's rarer effects (``overexposure_probability``, ``glare_probability`` say how often)."""

    overexposure: Range = (1.5, 2.2)  # extra gain of a frame blown out towards white
    glare_centre: Range = (-0.1, 1.1)  # share of the image, each axis
    glare_radius: Range = (0.1, 0.5)  # share of the image's width
    glare: Range = (0.3, 1.0)  # strength, share of white


@dataclass(frozen=True)
class PeopleShapes:
    """People walking through a fixed camera's view (``people_passing``; ``sample_walks``): a figure of two
    legs, two arms (capsules), a body (a box) and a head (a sphere), crossing the view on a straight line in
    front of the robot or behind it, its legs and arms swinging."""

    height: Range = (1.55, 1.95)
    walk_frames: tuple[int, int] = (3, 8)  # the frames one walk through the view spans
    in_front: float = 0.5  # share of walks between the camera and the robot (where there is room)
    nearest: float = 0.8  # no nearer the camera than this (m)
    clearance: Range = (0.3, 1.5)  # how far beyond the robot's reach a walk passes (m), in front or behind
    swing: Range = (12.0, 30.0)  # the legs' and arms' swing either way (degrees)
    skin: Ranges3 = ((0.3, 0.95), (0.2, 0.8), (0.15, 0.7))  # the head's colour


@dataclass
class RandomisationConfig:
    """The knobs of domain randomisation, each a range or a probability."""

    # What the robot stands on, and its height (m, floor to the robot's base).
    support_kinds: tuple[str, ...] = ("floor", "pedestal", "table", "cart")
    support_weights: tuple[float, ...] = (0.15, 0.3, 0.3, 0.25)
    pedestal_height: Range = (0.3, 0.9)
    table_height: Range = (0.7, 0.95)
    cart_height: Range = (0.5, 1.0)
    # Walls behind the robot (as seen from the camera): how many, how far from the base (m).
    walls: tuple[int, int] = (0, 3)
    wall_distance: Range = (1.5, 5.0)
    # Furniture of ordinary size (cabinets, shelves, desks: 0.7-2 m tall) around the robot.
    furniture: tuple[int, int] = (0, 4)
    # Open metal shelving (thin posts and shelves, as in most labs), and blown-out windows behind the robot:
    # the lab clutter real photographs show and plain props do not. Off unless a preset turns them on.
    racks: tuple[int, int] = (0, 0)
    window_probability: float = 0.0
    # Small objects on the support and the floor, and objects between camera and robot (partial occlusion).
    distractors: tuple[int, int] = (1, 8)
    occluder_probability: float = 0.35
    occluders: tuple[int, int] = (1, 2)
    # Surfaces: share of textured (not plain) surfaces; share of textures cut from photos when given.
    textured_share: float = 0.6
    photo_share: float = 0.6
    # Light: directional lights, their intensity and colour spread; ambient and camera headlight.
    lights: tuple[int, int] = (1, 4)
    light_intensity: Range = (0.15, 0.8)
    light_tint: float = 0.15  # per-channel spread around white
    ambient: Range = (0.05, 0.45)
    headlight: Range = (0.0, 0.3)
    # The robot's own look around the real UR colours.
    robot_brightness: Range = (0.85, 1.15)
    robot_tint: float = 0.04
    robot_specular: Range = (0.1, 0.6)
    robot_shininess: Range = (0.1, 0.8)
    # Camera effects, applied to the finished image (JPEG quality is applied when the image is stored).
    exposure: Range = (0.65, 1.5)  # gain, drawn log-uniformly
    gamma: Range = (0.8, 1.25)
    white_balance: float = 0.08  # per-channel gain spread
    glare_probability: float = 0.2  # a bright bloom, like sun through a window
    overexposure_probability: float = 0.08  # a frame blown out towards white
    blur_probability: float = 0.3
    blur_sigma: Range = (0.3, 1.5)  # pixels at 512 wide
    noise_sigma: Range = (0.0, 6.0)  # 8-bit units
    jpeg_quality: tuple[int, int] = (60, 95)
    # What real labs' robots carry and stand among, the things real photos had the network mistake for the
    # robot: a tool on the flange (``tool_parts``: gripper, vacuum cup, camera, screwdriver, column; seen, never
    # in the mask or the keypoints) and a second arm of the robot's own model elsewhere in the room. Off unless a
    # preset turns them on; off, they are left out of meta.json and draw nothing, so older data sets keep their
    # bytes.
    tool_probability: float = 0.0
    twin_probability: float = 0.0
    # What changes while a fixed camera records (recordings whose looks stay): the lights' slow drift (each
    # recording's lights, ambient and headlight swing by up to this share of their intensity: a cloud, a lamp
    # switched on) and people walking through the view (about this share of a recording's frames shows one,
    # ``PeopleShapes``). Off unless a preset turns them on; off, left out of meta.json.
    light_drift: float = 0.0
    people_passing: float = 0.0
    # Which tools a tool is drawn from (``TOOLS``; the held-out scene families, robloc.dataset.families, keep some
    # out). Left out of meta.json while all of them, so older data sets keep their bytes.
    tool_kinds: tuple[str, ...] = TOOLS
    # Spare capacity of the scene model (the most any frame may use).
    max_props: int = 32
    max_lights: int = 4
    texture_slots: int = 8
    # The shapes and looks behind the knobs above, one group per thing drawn (see _SHAPE_GROUPS).
    support: SupportShapes = field(default_factory=SupportShapes)
    surroundings: SurroundingShapes = field(default_factory=SurroundingShapes)
    clutter: ClutterShapes = field(default_factory=ClutterShapes)
    twin: TwinShapes = field(default_factory=TwinShapes)
    tool: ToolShapes = field(default_factory=ToolShapes)
    surfaces: SurfaceShapes = field(default_factory=SurfaceShapes)
    lighting: LightingShapes = field(default_factory=LightingShapes)
    windows: WindowShapes = field(default_factory=WindowShapes)
    effects: EffectShapes = field(default_factory=EffectShapes)
    people: PeopleShapes = field(default_factory=PeopleShapes)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["people_passing"] == 0.0:  # nobody walks: the shapes of people draw nothing
            del d["people"]
        for knob in _NEWER_KNOBS:  # data sets made before a knob keep their meta.json while it is off
            if d[knob] == 0.0:
                del d[knob]
        if tuple(d["tool_kinds"]) == TOOLS:
            del d["tool_kinds"]
        if shape_groups_hash(d) == INLINE_SHAPES_HASH:  # ... and before the shape groups, while they are as then
            for group in _SHAPE_GROUPS:
                del d[group]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RandomisationConfig:
        """The config ``to_dict`` wrote; shape groups it left out are as they were then (the defaults)."""
        d = {k: _tuples(v) for k, v in d.items()}
        for group, kind in {**_SHAPE_GROUPS, "people": PeopleShapes}.items():
            if group in d:
                d[group] = kind(**d[group])
        return cls(**d)

    def scene_config(self) -> SceneConfig:
        """The scene model these knobs need: collision shapes and the pools."""
        return SceneConfig(
            lights=[],
            collision=True,
            spare_props=self.max_props + (PERSON_PARTS if self.people_passing > 0 else 0),
            spare_lights=self.max_lights,
            textures=self.texture_slots,
            tool_parts=TOOL_PARTS if self.tool_probability > 0 else 0,
            twin=self.twin_probability > 0,
        )


_NEWER_KNOBS = ("tool_probability", "twin_probability", "light_drift", "people_passing")
_SHAPE_GROUPS = {
    "support": SupportShapes,
    "surroundings": SurroundingShapes,
    "clutter": ClutterShapes,
    "twin": TwinShapes,
    "tool": ToolShapes,
    "surfaces": SurfaceShapes,
    "lighting": LightingShapes,
    "windows": WindowShapes,
    "effects": EffectShapes,
}
# The shape groups' hash while they hold the values that were literals in the code up to GENERATOR_VERSION 2.
# While it matches, meta.json leaves the groups out, so the data sets made before them keep their meta.json and
# meta_hash (what decode caches, resumed runs and evaluate's seen-frames check compare); any other value of any
# of them writes them all, and so changes meta_hash. Never update it to make a changed default match: that
# change must reach meta.json.
INLINE_SHAPES_HASH = "e55005943b37e741"


def shape_groups_hash(d: dict) -> str:
    """A short hash of the shape groups of a ``RandomisationConfig`` as ``dataclasses.asdict`` gives it."""
    groups = {group: d[group] for group in _SHAPE_GROUPS}
    return hashlib.sha256(json.dumps(groups, sort_keys=True).encode()).hexdigest()[:16]


def _tuples(value):
    """JSON's lists back to the tuples the configs hold, at any depth."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


TOOL_PARTS = 4  # the most primitives one tool is made of
PERSON_PARTS = 6  # a walking person's primitives (``SceneRandomiser.place_person``), beyond the props' pool


@dataclass(frozen=True)
class Walk:
    """One person's walk through a fixed camera's view (``sample_walks``): from frame ``start`` for ``frames``
    frames, across the view on a line ``clearance`` beyond the robot's reach (in front of the robot where
    ``in_front`` and there is room, else behind it), left to right or back (``direction``)."""

    start: int
    frames: int
    in_front: bool
    depth: float  # where in the room in front of the robot the line runs (0: nearest the camera, 1: the robot)
    clearance: float
    direction: int  # +1 or -1
    height: float
    swing: float  # degrees
    clothes: tuple[tuple[float, float, float], tuple[float, float, float]]  # top, trousers
    skin: tuple[float, float, float]

    def shows(self, k: int) -> bool:
        """Whether frame ``k`` of the recording is one of this walk's."""
        return self.start <= k < self.start + self.frames


def sample_walks(rng: np.random.Generator, shapes: PeopleShapes, share: float, frames: int) -> list[Walk]:
    """The walks through one recording of ``frames`` frames, so that about ``share`` of its frames show a person
    (none at 0), each at its own time, in its own clothes."""
    if share <= 0 or frames < 1:
        return []
    walks = []
    for _ in range(max(1, round(share * frames / np.mean(shapes.walk_frames)))):
        length = min(frames, int(rng.integers(shapes.walk_frames[0], shapes.walk_frames[1] + 1)))
        walks.append(Walk(
            start=int(rng.integers(0, frames - length + 1)), frames=length,
            in_front=bool(rng.uniform() < shapes.in_front), depth=float(rng.uniform()),
            clearance=_uniform(rng, shapes.clearance), direction=int(rng.choice([-1, 1])),
            height=_uniform(rng, shapes.height), swing=_uniform(rng, shapes.swing),
            clothes=(tuple(random_colour(rng)), tuple(random_colour(rng) * rng.uniform(0.3, 0.8))),
            skin=tuple(float(rng.uniform(*r)) for r in shapes.skin),
        ))  # fmt: skip
    return walks


def light_drift(rng: np.random.Generator, amount: float, frames: int) -> np.ndarray:
    """Each frame's light as a share of the recording's own (``frames`` values): a slow swing of up to ``amount``
    either way, a part of a cycle to a cycle and a half over the recording (ones where ``amount`` is 0)."""
    if amount <= 0:
        return np.ones(frames)
    a, cycles, phase = rng.uniform(0.3, 1.0) * amount, rng.uniform(0.3, 1.5), rng.uniform(0, 2 * np.pi)
    return 1 + a * np.sin(2 * np.pi * cycles * np.arange(frames) / max(1, frames) + phase)


@dataclass
class Prop:
    kind: str  # box, cylinder, sphere, capsule
    size: tuple[float, float, float]  # MuJoCo sizes (half-sizes for boxes)
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    role: str = "distractor"  # support, wall, furniture, distractor, occluder
    metal: bool = False  # painted as bare metal (grey), never textured


@dataclass
class Room:
    """What does not depend on the camera: the support under the robot and the floor height."""

    support: str
    height: float  # floor z = -height
    props: list[Prop] = field(default_factory=list)
    top: tuple[float, float, float, float] | None = None  # x0, x1, y0, y1 of a free top surface at z = 0


_GEOM_TYPES = {"box": 6, "cylinder": 5, "sphere": 2, "capsule": 3}  # mjtGeom values


def sample_tool(
    rng: np.random.Generator, shapes: ToolShapes, kinds: tuple[str, ...] = TOOLS
) -> list[tuple[Prop, np.ndarray]]:
    """A tool as the robot's flange carries one, from at most ``TOOL_PARTS`` primitives with their colours, in
    the flange's frame (z points out of the flange): a parallel gripper, a vacuum cup on a stem, a wrist camera
    beside an adapter plate, a screwdriver, or a long column (a lifting or dispensing tool): one of ``kinds``."""
    t = shapes
    kind = kinds[int(rng.integers(len(kinds)))]
    shade = rng.uniform()
    if shade < t.finish[0]:  # black anodised
        main = np.full(3, rng.uniform(*t.black))
    elif shade < t.finish[1]:  # bare aluminium
        main = np.full(3, rng.uniform(*t.aluminium))
    else:  # a maker's colour
        main = random_colour(rng, t.maker_saturation)
    dark = np.full(3, rng.uniform(*t.dark))
    metal = np.full(3, rng.uniform(*t.metal))
    parts: list[tuple[Prop, np.ndarray]] = []
    z = 0.0

    def add(kind_: str, size: tuple[float, float, float], pos: tuple[float, float, float], colour: np.ndarray) -> None:
        parts.append((Prop(kind_, size, pos, role="tool"), colour))

    if kind in ("gripper", "camera"):
        plate = rng.uniform(*t.plate_thickness)
        r = rng.uniform(*t.plate_radius)
        add("cylinder", (r, plate, 0.0), (0.0, 0.0, plate), metal if kind == "camera" else main)
        z = 2 * plate
    if kind == "gripper":
        h = rng.uniform(*t.gripper_height)
        w = rng.uniform(*t.gripper_width)
        add("box", (w, rng.uniform(*t.gripper_depth), h), (0.0, 0.0, z + h), main)
        z += 2 * h
        finger = _draws(rng, t.finger)
        opening = rng.uniform(0.0, w - finger[0])
        for side in (-1, 1):
            add("box", finger, (side * (opening + finger[0]), 0.0, z + finger[2]), dark)
    elif kind == "vacuum":
        stem = (*_draws(rng, t.vacuum_stem), 0.0)
        add("cylinder", stem, (0.0, 0.0, stem[1]), main)
        cup = (*_draws(rng, t.vacuum_cup), 0.0)
        add("cylinder", cup, (0.0, 0.0, 2 * stem[1] + cup[1]), dark)
    elif kind == "camera":
        body = _draws(rng, t.camera_body)
        side = rng.uniform(*t.camera_offset) * (1 if rng.uniform() < 0.5 else -1)
        add("box", body, (side, 0.0, z + body[2]), dark if rng.uniform() < t.dark_camera else main)
        add("box", (abs(side) / 2, 0.006, 0.004), (side / 2, 0.0, z + 0.004), metal)
    elif kind == "screwdriver":
        motor = (*_draws(rng, t.screwdriver_motor), 0.0)
        offset = rng.uniform(*t.screwdriver_offset)
        add("cylinder", motor, (offset, 0.0, motor[1]), main)
        bit = (*_draws(rng, t.screwdriver_bit), 0.0)
        add("cylinder", bit, (offset, 0.0, 2 * motor[1] + bit[1]), metal)
    else:  # a column
        half = _draws(rng, t.column)
        add("box", half, (0.0, 0.0, half[2]), main)
        if rng.uniform() < t.column_foot:
            foot = _draws(rng, t.foot)
            add("box", foot, (0.0, 0.0, 2 * half[2] + foot[2]), dark)
    return parts[:TOOL_PARTS]


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _uniform(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1]))


def _count(rng: np.random.Generator, r: tuple[int, int]) -> int:
    return int(rng.integers(r[0], r[1] + 1))


def _draws(rng: np.random.Generator, ranges: tuple[Range, ...]) -> tuple[float, ...]:
    """One uniform draw per range, in order."""
    return tuple(rng.uniform(lo, hi) for lo, hi in ranges)


def sample_room(rng: np.random.Generator, cfg: RandomisationConfig) -> Room:
    """The support under the robot (floor, pedestal, table or cart) with its parts."""
    s, inset = cfg.support, cfg.support.base_inset
    weights = np.asarray(cfg.support_weights, dtype=np.float64)
    kind = cfg.support_kinds[int(rng.choice(len(weights), p=weights / weights.sum()))]
    if kind == "floor":
        return Room("floor", 0.0)
    if kind == "pedestal":
        h = _uniform(rng, cfg.pedestal_height)
        r = rng.uniform(*s.pedestal_radius)
        column = (
            Prop("cylinder", (r, h / 2, 0), (0, 0, -h / 2 - 0.02), role="support")
            if rng.uniform() < s.round_pedestal
            else Prop("box", (r, r, h / 2), (0, 0, -h / 2 - 0.02), _yaw_quat(rng.uniform(0, np.pi)), "support")
        )
        plate = rng.uniform(*s.pedestal_plate)
        return Room("pedestal", h, [column, Prop("box", (plate, plate, 0.01), (0, 0, -0.011), role="support")])
    if kind == "table":
        h = _uniform(rng, cfg.table_height)
        hx, hy, t = rng.uniform(*s.table_length), rng.uniform(*s.table_width), rng.uniform(*s.table_thickness)
        cx, cy = rng.uniform(-(hx - inset), hx - inset), rng.uniform(-(hy - inset), hy - inset)
        props = [Prop("box", (hx, hy, t), (cx, cy, -0.001 - t), role="support")]
        leg = rng.uniform(*s.table_leg)
        leg_h = (h - 2 * t) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                pos = (cx + sx * (hx - 0.05), cy + sy * (hy - 0.05), -h + leg_h)
                props.append(Prop("box", (leg, leg, leg_h), pos, role="support"))
        return Room("table", h, props, top=(cx - hx, cx + hx, cy - hy, cy + hy))
    # a mobile cart: a body on four wheels, with a push handle at one end
    h = _uniform(rng, cfg.cart_height)
    hx, hy = rng.uniform(*s.cart_length), rng.uniform(*s.cart_width)
    cx, cy = rng.uniform(-(hx - inset), hx - inset), rng.uniform(-(hy - inset), hy - inset)
    wheel = rng.uniform(*s.wheel_radius)
    clearance = wheel * 2 + rng.uniform(*s.wheel_clearance)
    body_h = (h - clearance) / 2
    props = [Prop("box", (hx, hy, body_h), (cx, cy, -0.001 - body_h), role="support")]
    wheel_quat = tuple(Rotation.from_euler("x", 90, degrees=True).as_quat()[[3, 0, 1, 2]])
    for sx in (-1, 1):
        for sy in (-1, 1):
            pos = (cx + sx * (hx - wheel), cy + sy * (hy - 0.02), -h + wheel)
            props.append(Prop("cylinder", (wheel, 0.02, 0), pos, wheel_quat, "support"))
    side = rng.choice([-1, 1])
    handle_z = rng.uniform(*s.handle_height)
    hx_pos = cx + side * (hx + 0.03)
    for sy in (-1, 1):
        props.append(
            Prop("cylinder", (0.012, handle_z / 2, 0), (hx_pos, cy + sy * 0.8 * hy, handle_z / 2), role="support")
        )
    bar_quat = wheel_quat
    props.append(Prop("cylinder", (0.015, 0.8 * hy, 0), (hx_pos, cy, handle_z), bar_quat, "support"))
    return Room("cart", h, props, top=(cx - hx, cx + hx, cy - hy, cy + hy))


class SceneRandomiser:
    """Applies rooms, surroundings, light and looks to one renderer's scene model."""

    def __init__(self, renderer: Renderer, cfg: RandomisationConfig, photos: PhotoLibrary | None = None):
        mj = renderer._mj
        self.renderer = renderer
        self.cfg = cfg
        self.photos = photos
        m = renderer.model
        self._mj = mj
        spare = cfg.scene_config().spare_props  # the props' pool, and a person's parts beyond it
        self._props = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, f"{PROP_PREFIX}{i}") for i in range(spare)]
        self._floor = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, FLOOR)
        self._robot_geoms = np.array(
            [
                g
                for g in range(m.ngeom)
                if m.body(m.geom_bodyid[g]).name.startswith(ROBOT_PREFIX)
                and m.geom_group[g] == 0
                and not m.geom(g).name.startswith(TOOL_PREFIX)
            ]
        )
        self._tool = [g for g in range(m.ngeom) if m.geom(g).name.startswith(TOOL_PREFIX)]
        # The compiler marks a geom that sits at its body's frame (or turned as it) so that its pose is copied
        # from the body's and its own geom_pos / geom_quat are never read again: props and tool parts are moved
        # and turned here after compiling, so they must be posed from their own.
        for g in (*self._props, *self._tool):
            m.geom_sameframe[g] = mj.mjtSameFrame.mjSAMEFRAME_NONE
        twin_root = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, f"{TWIN_PREFIX}root")
        self._twin_mocap = int(m.body_mocapid[twin_root]) if twin_root >= 0 else -1
        self._twin_geoms = np.array(
            [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith(TWIN_PREFIX)], dtype=np.int64
        )
        self._twin_rgba = m.geom_rgba[self._twin_geoms].copy()
        self._twin_qpos = np.array(
            [m.jnt_qposadr[j] for j in range(m.njnt) if m.joint(j).name.startswith(TWIN_PREFIX)], dtype=np.int64
        )
        self._robot_rgba = m.geom_rgba[self._robot_geoms].copy()
        self._robot_material = mj.mj_name2id(m, mj.mjtObj.mjOBJ_MATERIAL, ROBOT_MATERIAL)
        self._materials = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_MATERIAL, f"mat{i}") for i in range(cfg.texture_slots)]
        for mat in self._materials:
            m.mat_texuniform[mat] = 1
        self._used: list[tuple[int, Prop]] = []
        self.floor_z = 0.0

    # -- the room -------------------------------------------------------------------------------------------
    def set_room(self, room: Room) -> None:
        """Hide every prop, then place the room's support and floor."""
        m = self.renderer.model
        for g in self._props:
            m.geom_rgba[g, 3] = 0.0
            m.geom_pos[g] = (0.0, 0.0, -50.0)
        self._used = []
        self.floor_z = -room.height
        m.geom_pos[self._floor] = (0.0, 0.0, self.floor_z - 0.011)
        for p in room.props:
            self._place(p)

    def _place(self, p: Prop, spare: bool = False) -> int | None:
        """Show prop ``p`` with the next geom of the pool (``max_props`` of them; ``spare``: the person's parts
        beyond it too); None where the pool is used up."""
        if len(self._used) >= (len(self._props) if spare else self.cfg.max_props):
            return None
        g = self._props[len(self._used)]
        m = self.renderer.model
        m.geom_type[g] = _GEOM_TYPES[p.kind]
        m.geom_size[g] = p.size
        m.geom_pos[g] = p.pos
        m.geom_quat[g] = p.quat
        m.geom_rgba[g] = (0.5, 0.5, 0.5, 1.0)
        m.geom_matid[g] = -1
        # Collision uses the bounding sphere and box: keep them right after changing the shape.
        r, a, _ = p.size
        half = {"box": p.size, "cylinder": (r, r, a), "sphere": (r, r, r), "capsule": (r, r, a + r)}[p.kind]
        m.geom_aabb[g] = (0.0, 0.0, 0.0, *half)
        m.geom_rbound[g] = float(np.linalg.norm(half))
        self._used.append((g, p))
        return g

    def inside_prop(self, point: np.ndarray, margin: float = 0.05) -> bool:
        """Whether ``point`` (base frame) lies inside, or within ``margin`` of, a placed prop's bounding box."""
        m = self.renderer.model
        for g, _ in self._used:
            if m.geom_rgba[g, 3] == 0.0:
                continue
            R = Rotation.from_quat(np.roll(m.geom_quat[g], -1)).as_matrix()  # MuJoCo's w-first to scipy's w-last
            local = R.T @ (np.asarray(point) - m.geom_pos[g])
            if np.all(np.abs(local) <= m.geom_aabb[g, 3:] + margin):
                return True
        return False

    # -- around the robot, given the camera --------------------------------------------------------------------
    def place_surroundings(
        self,
        rng: np.random.Generator,
        room: Room,
        T_cam_base: np.ndarray,
        points_of_interest: np.ndarray,
        reach: float,
        bare: bool = False,
    ) -> None:
        """Walls, furniture, distractors and occluders placed for this camera: none between camera and robot
        but the occluders, which are placed on lines of sight to ``points_of_interest`` (N, 3). Props the
        robot passes through are hidden. Call after ``set_room`` and ``Renderer.set_pose``. ``bare``: none of
        them, nor a second arm (the room's support and floor alone)."""
        cfg, shapes = self.cfg, self.cfg.surroundings
        if bare:
            if self._twin_mocap >= 0:
                self.renderer.data.mocap_pos[self._twin_mocap] = (0.0, 0.0, -50.0)
            return
        eye = invert_transform(T_cam_base)[:3, 3]
        away = math.atan2(-eye[1], -eye[0])  # horizontal direction from the camera past the robot
        floor = self.floor_z
        for _ in range(_count(rng, cfg.walls)):
            angle = away + math.radians(rng.uniform(*shapes.wall_angle))
            d = max(reach + 0.3, _uniform(rng, cfg.wall_distance))
            half_h = rng.uniform(*shapes.wall_half_height)
            pos = (d * math.cos(angle), d * math.sin(angle), floor + half_h)
            self._place(
                Prop("box", (0.05, rng.uniform(*shapes.wall_half_width), half_h), pos, _yaw_quat(angle), "wall")
            )
        for _ in range(_count(rng, cfg.furniture)):
            angle = away + math.radians(rng.uniform(*shapes.furniture_angle))
            d = reach + rng.uniform(*shapes.furniture_distance)
            size = _draws(rng, shapes.furniture_size)
            pos = np.array([d * math.cos(angle), d * math.sin(angle), floor + size[2]])
            if _segment_distance(pos, eye, np.zeros(3)) > np.linalg.norm(size[:2]) + 0.2:
                self._place(Prop("box", size, tuple(pos), _yaw_quat(rng.uniform(0, np.pi)), "furniture"))
        for _ in range(_count(rng, cfg.racks) if cfg.racks[1] > 0 else 0):
            for p in self._rack(rng, eye, away, reach):
                self._place(p)
        for _ in range(_count(rng, cfg.distractors)):
            self._place(self._distractor(rng, room, reach))
        if rng.uniform() < cfg.occluder_probability:
            for _ in range(_count(rng, cfg.occluders)):
                p = self._occluder(rng, eye, points_of_interest[rng.integers(len(points_of_interest))])
                if p is not None:
                    self._place(p)
        if self._twin_mocap >= 0:
            self._place_twin(rng, eye, reach)
        self._drop_props_touching_robot()

    def set_looks(self, rng: np.random.Generator, steady: bool = False) -> None:
        """Surfaces (textures, colours), light, and the robot's own colours and shine. ``steady``: ``rng`` is a
        recording's, the same for all its frames, so a prop hidden in this frame (the robot passes through it)
        draws its looks all the same: the props after it keep theirs."""
        self._surfaces(rng, every_prop=steady)
        self._lights(rng)
        self._robot_look(rng)
        if self._tool:
            self._mount_tool(rng)

    def dim_lights(self, factor: float) -> None:
        """The lights as ``set_looks`` set them, times ``factor`` (a recording's drift, ``light_drift``)."""
        m = self.renderer.model
        m.light_diffuse[:] = np.clip(m.light_diffuse * factor, 0, 1)
        m.vis.headlight.ambient[:] = np.clip(np.asarray(m.vis.headlight.ambient) * factor, 0, 1)
        m.vis.headlight.diffuse[:] = np.clip(np.asarray(m.vis.headlight.diffuse) * factor, 0, 1)
        self._mj.mj_camlight(m, self.renderer.data)

    def place_person(self, walk: Walk, k: int, T_cam_base: np.ndarray, half_fov: float, reach: float) -> None:
        """Frame ``k`` of ``walk``: the person where the walk has got to, crossing the view of a camera at
        ``T_cam_base`` whose view is ``half_fov`` (radians) either side, beyond ``reach`` of the robot's base.
        Call after ``set_looks`` (the person's colours are its walk's, never the frame's draws)."""
        eye = invert_transform(T_cam_base)[:3, 3]
        ahead = -eye[:2] / max(1e-6, float(np.linalg.norm(eye[:2])))  # across the floor, camera to base
        distance = float(np.linalg.norm(eye[:2]))
        room = distance - reach - walk.clearance - self.cfg.people.nearest  # in front of the robot
        if walk.in_front and room > 0:
            d = self.cfg.people.nearest + walk.depth * room
        else:  # behind it
            d = distance + reach + walk.clearance
        across = np.array([-ahead[1], ahead[0]])
        half = d * math.tan(half_fov) + 0.6  # from just outside the view to just outside its other side
        t = (k - walk.start + 0.5) / walk.frames
        feet = eye[:2] + ahead * d + across * walk.direction * half * (2 * t - 1)
        forward = across * walk.direction
        yaw = math.atan2(forward[1], forward[0])
        h, swing = walk.height, math.radians(walk.swing) * (1 if k % 2 else -1)
        hip, shoulder, head = 0.52 * h, 0.8 * h, 0.065 * h
        leg, arm = hip / 2, 0.17 * h  # half a leg's length (hip to floor), an arm's
        top, trousers = walk.clothes
        parts = [  # (kind, size, centre in the person's frame: x forward, y left, z up from the feet; tilt, colour)
            ("capsule", (0.065, leg - 0.065, 0), (0.0, 0.09, hip), swing, trousers),
            ("capsule", (0.065, leg - 0.065, 0), (0.0, -0.09, hip), -swing, trousers),
            ("box", (0.11, 0.19, (shoulder - hip) / 2 + 0.03), (0.0, 0.0, (hip + shoulder) / 2 + 0.03), 0.0, top),
            ("sphere", (head, 0, 0), (0.0, 0.0, h - head), 0.0, walk.skin),
            ("capsule", (0.045, arm - 0.045, 0), (0.0, 0.245, shoulder), -swing, top),
            ("capsule", (0.045, arm - 0.045, 0), (0.0, -0.245, shoulder), swing, top),
        ]
        turn = Rotation.from_euler("z", yaw)
        m = self.renderer.model
        for kind, size, (x, y, z), tilt, colour in parts:
            # legs and arms hang from the hip and the shoulder, turned about the person's left axis
            turned = turn * Rotation.from_euler("y", tilt)
            hang = np.array([0.0, 0.0, -(size[1] + size[0])]) if kind == "capsule" else np.zeros(3)
            centre = turn.apply([x, y, 0.0]) + np.array([0, 0, z]) + turned.apply(hang)
            pos = (feet[0] + centre[0], feet[1] + centre[1], self.floor_z + centre[2])
            g = self._place(Prop(kind, size, pos, tuple(np.roll(turned.as_quat(), 1)), "person"), spare=True)
            if g is not None:
                m.geom_rgba[g] = (*np.clip(colour, 0, 1), 1.0)

    def _mount_tool(self, rng: np.random.Generator) -> None:
        """Hide the flange's tool parts, then, with ``tool_probability``, shape and paint a tool from them."""
        m = self.renderer.model
        for g in self._tool:
            m.geom_rgba[g, 3] = 0.0
        if rng.uniform() >= self.cfg.tool_probability:
            return
        for g, (p, colour) in zip(self._tool, sample_tool(rng, self.cfg.tool, self.cfg.tool_kinds), strict=False):
            m.geom_type[g] = _GEOM_TYPES[p.kind]
            m.geom_size[g] = p.size
            m.geom_pos[g] = p.pos
            m.geom_quat[g] = p.quat
            m.geom_rgba[g] = (*np.clip(colour, 0, 1), 1.0)
            m.geom_matid[g] = -1

    def _place_twin(self, rng: np.random.Generator, eye: np.ndarray, reach: float) -> None:
        """With ``twin_probability``, a second arm of the robot's model in the room: beyond the robot's reach, on
        the floor or on a pedestal of its own, off the line of sight from the camera to the robot, any pose, the
        robot's colours a little changed. Hidden far below the floor otherwise."""
        m, data, shapes = self.renderer.model, self.renderer.data, self.cfg.twin
        data.mocap_pos[self._twin_mocap] = (0.0, 0.0, -50.0)
        if rng.uniform() >= self.cfg.twin_probability:
            return
        for _ in range(5):
            angle, d = rng.uniform(0, 2 * np.pi), 1.2 * reach + 0.3 + rng.uniform(*shapes.distance)
            pos = np.array([d * math.cos(angle), d * math.sin(angle), self.floor_z])
            if _segment_distance(pos + [0.0, 0.0, reach / 2], eye, np.zeros(3)) > reach:
                break
        else:
            return
        if rng.uniform() < shapes.on_pedestal:
            height = rng.uniform(*shapes.pedestal_height)
            r = rng.uniform(*shapes.pedestal_radius)
            if self._place(Prop("cylinder", (r, height / 2, 0.0), tuple(pos + [0.0, 0.0, height / 2]), role="support")):
                pos[2] += height  # on it (no spare prop left: on the floor)
        data.mocap_pos[self._twin_mocap] = pos
        data.mocap_quat[self._twin_mocap] = _yaw_quat(rng.uniform(0, 2 * np.pi))
        low, high = self.renderer.robot.joint_limits.T
        data.qpos[self._twin_qpos] = rng.uniform(np.maximum(low, -np.pi), np.minimum(high, np.pi))
        gain = rng.uniform(*shapes.brightness) * (1 + rng.normal(0, shapes.tint, 3))
        rgba = self._twin_rgba.copy()
        rgba[:, :3] = np.clip(rgba[:, :3] * gain, 0, 1)
        m.geom_rgba[self._twin_geoms] = rgba
        self._mj.mj_kinematics(m, data)

    def _rack(self, rng: np.random.Generator, eye: np.ndarray, away: float, reach: float) -> list[Prop]:
        """Open metal shelving beside or behind the robot: four thin posts and two to four shelves, each shelf
        a thin plate or a pair of bars. Nothing if it would stand on the line of sight to the robot."""
        s = self.cfg.surroundings
        angle = away + math.radians(rng.uniform(*s.rack_angle))
        d = reach + rng.uniform(*s.rack_distance)
        hx, hy, height = rng.uniform(*s.rack_length), rng.uniform(*s.rack_depth), rng.uniform(*s.rack_height)
        centre = np.array([d * math.cos(angle), d * math.sin(angle), self.floor_z])
        if _segment_distance(centre + [0, 0, height / 2], eye, np.zeros(3)) < math.hypot(hx, hy) + 0.2:
            return []
        yaw = rng.uniform(0, np.pi)
        turn = Rotation.from_euler("z", yaw)
        post = rng.uniform(*s.rack_post)
        props = []
        for sx in (-1, 1):
            for sy in (-1, 1):
                x, y, _ = centre + turn.apply([sx * hx, sy * hy, 0.0])
                props.append(
                    Prop(
                        "cylinder",
                        (post, height / 2, 0),
                        (x, y, self.floor_z + height / 2),
                        role="furniture",
                        metal=True,
                    )
                )
        bar_quat = tuple((turn * Rotation.from_euler("y", 90, degrees=True)).as_quat()[[3, 0, 1, 2]])
        plates = rng.uniform() < s.rack_plates
        for z in np.sort(rng.uniform(*s.rack_shelf_height, _count(rng, s.rack_shelves))) * height:
            if plates:
                pos = (centre[0], centre[1], self.floor_z + z)
                props.append(Prop("box", (hx, hy, 0.008), pos, _yaw_quat(yaw), "furniture"))
                continue
            for sy in (-1, 1):
                x, y, _ = centre + turn.apply([0.0, sy * hy, 0.0])
                props.append(Prop("cylinder", (post, hx, 0), (x, y, self.floor_z + z), bar_quat, "furniture", True))
        return props

    def _distractor(self, rng: np.random.Generator, room: Room, reach: float) -> Prop:
        c = self.cfg.clutter
        kind = ("box", "cylinder", "sphere", "capsule")[rng.integers(4)]
        s = rng.uniform(*c.distractor_size)
        # every kind's sizes are drawn (four draws, whichever the kind), as they always were
        size = {
            "box": (s, rng.uniform(*c.distractor_size), rng.uniform(*c.distractor_size)),
            "cylinder": (s, rng.uniform(*c.distractor_size), 0),
            "sphere": (s, 0, 0),
            "capsule": (s * 0.5, rng.uniform(*c.capsule_length), 0),
        }[kind]
        half_h = {"box": size[2], "cylinder": size[1], "sphere": size[0], "capsule": size[0] + size[1]}[kind]
        if room.top is not None and rng.uniform() < c.on_top:
            x0, x1, y0, y1 = room.top
            x, y, z = rng.uniform(x0, x1), rng.uniform(y0, y1), half_h
        else:
            angle, d = (
                rng.uniform(0, 2 * np.pi),
                rng.uniform(c.distractor_distance[0], reach + c.distractor_distance[1]),
            )
            x, y, z = d * math.cos(angle), d * math.sin(angle), self.floor_z + half_h
        return Prop(kind, size, (x, y, z), _yaw_quat(rng.uniform(0, 2 * np.pi)), "distractor")

    def _occluder(self, rng: np.random.Generator, eye: np.ndarray, point: np.ndarray) -> Prop | None:
        """Something on the line of sight to ``point``, small enough in the image (at most about 7 degrees
        across) to hide part of the robot, not all of it."""
        c = self.cfg.clutter
        t = rng.uniform(*c.occluder_position)
        x = eye + t * (point - eye)
        distance = float(np.linalg.norm(x - eye))
        view = (point - eye) / max(1e-6, np.linalg.norm(point - eye))
        side = np.cross(view, [0.0, 0.0, 1.0])
        side /= max(1e-6, np.linalg.norm(side))
        s = rng.uniform(*c.occluder_size) * c.occluder_angle * distance  # half-size
        if rng.uniform() < c.floating:  # a floating object
            x = x + side * rng.uniform(*c.occluder_offset) * s
            kind = ("box", "sphere", "cylinder")[rng.integers(3)]
            size = {"box": (s, s * rng.uniform(*c.occluder_aspect), s), "sphere": (s, 0, 0), "cylinder": (s, s, 0)}[
                kind
            ]
            prop = Prop(kind, size, tuple(x), _yaw_quat(rng.uniform(0, 2 * np.pi)), "occluder")
        else:  # a post standing on the floor, up to a little above the line of sight
            r = 0.5 * s
            x = x + side * rng.uniform(*c.occluder_offset) * r
            top = x[2] + rng.uniform(*c.post_top)
            if top <= self.floor_z + 0.05:
                return None
            half = (top - self.floor_z) / 2
            prop = Prop("cylinder", (r, half, 0), (x[0], x[1], self.floor_z + half), role="occluder")
        if distance < s + 0.15:
            return None  # too close to the lens
        return prop

    def _drop_props_touching_robot(self) -> None:
        """Hide surroundings the robot passes through (the pose is fixed; supports were checked with it)."""
        names = {self.renderer.model.geom(g).name: g for g, _ in self._used}
        for _, other in self.renderer.robot_contacts():
            g = names.get(other)
            if g is not None:
                self.renderer.model.geom_rgba[g, 3] = 0.0
                self.renderer.model.geom_pos[g] = (0.0, 0.0, -50.0)

    # -- looks --------------------------------------------------------------------------------------------------
    def _surfaces(self, rng: np.random.Generator, every_prop: bool = False) -> None:
        """Colours and textures: first which surface shows which texture slot, then paint only the slots in use
        (a slot no surface shows this frame keeps old pixels, which nothing sees). ``every_prop``: hidden props
        draw as shown ones do (their slots painted too), so that what the others draw does not depend on them."""
        cfg, m, r = self.cfg, self.renderer.model, self.renderer
        s = cfg.surfaces
        used_slots: set[int] = set()
        floor_slot = 0 if rng.uniform() < s.floor_textured else -1
        m.geom_rgba[self._floor] = (*random_colour(rng, s.floor_saturation), 1.0)
        m.geom_matid[self._floor] = self._materials[floor_slot] if floor_slot >= 0 else -1
        if floor_slot >= 0:
            m.geom_rgba[self._floor] = (1.0, 1.0, 1.0, 1.0)
            used_slots.add(floor_slot)
        slots_by_role = {
            "wall": (1, 2),
            "support": (3,),
            "furniture": (4, 5),
            "distractor": (5, 6, 7),
            "occluder": (6, 7),
        }
        for g, p in self._used:
            hidden = bool(m.geom_rgba[g, 3] == 0.0)
            if hidden and not every_prop:
                continue
            metal = p.metal or (p.role == "support" and rng.uniform() < s.metal_support)
            colour = np.full(3, rng.uniform(*s.metal_grey)) if metal else random_colour(rng)
            if not hidden:
                m.geom_rgba[g] = (*colour, 1.0)
                m.geom_matid[g] = -1
            if p.metal:
                continue
            choices = [c for c in slots_by_role[p.role] if c < cfg.texture_slots]
            if choices and rng.uniform() < cfg.textured_share:
                slot = choices[int(rng.integers(len(choices)))]
                if not hidden:
                    m.geom_matid[g] = self._materials[slot]
                    m.geom_rgba[g] = (1.0, 1.0, 1.0, 1.0)
                used_slots.add(slot)
        size = r.scene_config.texture_size
        for slot in sorted(used_slots):
            if self.photos is not None and rng.uniform() < cfg.photo_share:
                pixels = self.photos.crop(rng, size, size)
            else:
                pixels = procedural_texture(rng, size)
            r.upload_texture(slot, pixels)
            m.mat_texrepeat[self._materials[slot]] = rng.uniform(*s.texture_repeat, 2)

    def _lights(self, rng: np.random.Generator) -> None:
        cfg, m = self.cfg, self.renderer.model
        n = min(_count(rng, cfg.lights), m.nlight)
        for i in range(m.nlight):
            m.light_active[i] = i < n
            if i >= n:
                continue
            az, el = rng.uniform(0, 2 * np.pi), math.radians(rng.uniform(*cfg.lighting.elevation))
            direction = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            m.light_dir[i] = direction
            m.light_pos[i] = -3 * direction
            tint = 1 + rng.uniform(-cfg.light_tint, cfg.light_tint, 3)
            m.light_diffuse[i] = np.clip(_uniform(rng, cfg.light_intensity) * tint, 0, 1)
            m.light_specular[i] = rng.uniform(*cfg.lighting.specular)
        ambient = _uniform(rng, cfg.ambient) * (1 + rng.uniform(-cfg.light_tint, cfg.light_tint, 3))
        m.vis.headlight.ambient[:] = np.clip(ambient, 0, 1)
        m.vis.headlight.diffuse[:] = _uniform(rng, cfg.headlight)
        self._mj.mj_camlight(m, self.renderer.data)

    def _robot_look(self, rng: np.random.Generator) -> None:
        cfg, m = self.cfg, self.renderer.model
        gain = _uniform(rng, cfg.robot_brightness) * (1 + rng.normal(0, cfg.robot_tint, 3))
        rgba = self._robot_rgba.copy()
        rgba[:, :3] = np.clip(rgba[:, :3] * gain, 0, 1)
        m.geom_rgba[self._robot_geoms] = rgba
        m.mat_specular[self._robot_material] = _uniform(rng, cfg.robot_specular)
        m.mat_shininess[self._robot_material] = _uniform(rng, cfg.robot_shininess)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(1e-12, np.dot(ab, ab)), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))


# -- the finished image -----------------------------------------------------------------------------------------
def composite_backdrop(
    rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator, photos: PhotoLibrary | None
) -> np.ndarray:
    """Fill the pixels where nothing was drawn (the sky) with a photo or a procedural backdrop."""
    empty = ~np.isfinite(depth)
    if not empty.any():
        return rgb
    h, w = depth.shape
    out = rgb.copy()
    out[empty] = backdrop(rng, w, h, photos)[empty]
    return out


def window_light(
    depth: np.ndarray,
    mask: np.ndarray,
    rng: np.random.Generator,
    robot_far: float | None = None,
    shapes: WindowShapes | None = None,
) -> np.ndarray:
    """Brightness (0-1, HxW) of one to three windows with mullions on a plane beyond the robot's farthest pixel
    (``robot_far`` if given: a frame drawn without its robot): zero on the robot and on whatever stands in front
    of that plane. ``shapes``: the windows' (``RandomisationConfig.windows``; its defaults where None)."""
    s = WindowShapes() if shapes is None else shapes
    h, w = depth.shape
    if robot_far is None:
        robot = mask & np.isfinite(depth)
        robot_far = float(depth[robot].max()) if robot.any() else 0.0
    plane = robot_far + rng.uniform(*s.behind)
    light = np.zeros((h, w), np.float32)
    for _ in range(_count(rng, s.count)):
        ww, wh = rng.uniform(*s.width) * w, rng.uniform(*s.height) * h
        x0, y0 = rng.uniform(-s.left_overhang * w, w - 0.5 * ww), rng.uniform(s.top[0] * h, s.top[1] * h)
        x1, y1, x2, y2 = int(max(0, x0)), int(max(0, y0)), int(min(w, x0 + ww)), int(min(h, y0 + wh))
        if x2 <= x1 or y2 <= y1:
            continue
        pane = np.zeros((h, w), np.float32)
        pane[y1:y2, x1:x2] = rng.uniform(*s.brightness)
        bar = max(1, int(rng.uniform(*s.mullion) * ww))
        edges = int(rng.integers(s.panes_across[0] + 1, s.panes_across[1] + 2))  # one more than the panes
        for x in np.linspace(x0, x0 + ww, edges)[1:-1]:
            left = max(0, int(x) - bar // 2)
            pane[y1:y2, left : left + bar] = 0
        for y in np.linspace(y0, y0 + wh, _count(rng, s.panes_down) + 1)[1:-1]:
            top = max(0, int(y) - bar // 2)
            pane[top : top + bar, x1:x2] = 0
        light = np.maximum(light, pane)
    light[~(depth > plane)] = 0  # inf (nothing drawn) is behind
    light[mask] = 0
    return light


def bright_windows(
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    rng: np.random.Generator,
    cfg: RandomisationConfig,
    robot_far: float | None = None,
) -> np.ndarray:
    """Sometimes, windows blown out to white behind the robot (``window_light``), with a glow that spills over
    their edges and the rest of the room darker, as an auto-exposing camera sees a lab by day."""
    if cfg.window_probability <= 0 or rng.uniform() >= cfg.window_probability:
        return rgb
    s = cfg.windows
    light = window_light(depth, mask, rng, robot_far, s)
    if not light.any():
        return rgb
    w = depth.shape[1]
    room = rng.uniform(*s.room_exposure)  # the exposure the camera chose for the bright windows
    glow = cv2.GaussianBlur(light, (0, 0), rng.uniform(*s.glow_size) * w) * rng.uniform(*s.glow)
    tint = 1.0 - rng.uniform(*s.blue) * np.array([0.6, 0.2, 0.0])  # daylight is bluish
    out = rgb.astype(np.float32) * room + 255 * glow[..., None] * tint
    out = np.where(light[..., None] > 0, 255 * (0.9 + 0.1 * light[..., None]) * tint, out)
    return np.clip(out, 0, 255).astype(np.uint8)


def camera_effects(rgb: np.ndarray, rng: np.random.Generator, cfg: RandomisationConfig) -> np.ndarray:
    """Exposure, white balance and gamma (one lookup table), glare, blur and sensor noise, in that order."""
    h, w = rgb.shape[:2]
    gain = math.exp(rng.uniform(math.log(cfg.exposure[0]), math.log(cfg.exposure[1])))
    if rng.uniform() < cfg.overexposure_probability:
        gain *= rng.uniform(*cfg.effects.overexposure)
    balance = 1 + rng.uniform(-cfg.white_balance, cfg.white_balance, 3)
    gamma = _uniform(rng, cfg.gamma)
    levels = np.arange(256, dtype=np.float64)[:, None] / 255.0
    lut = (np.clip(levels * gain * balance, 0, 1) ** gamma * 255 + 0.5).astype(np.uint8)
    img = cv2.LUT(np.ascontiguousarray(rgb, dtype=np.uint8), lut.reshape(256, 1, 3))
    if rng.uniform() < cfg.glare_probability:  # a bloom, drawn small and enlarged (it is smooth anyway)
        sh, sw = max(2, h // 8), max(2, w // 8)
        cy, cx = rng.uniform(*cfg.effects.glare_centre) * sh, rng.uniform(*cfg.effects.glare_centre) * sw
        radius = rng.uniform(*cfg.effects.glare_radius) * sw
        yy, xx = np.mgrid[0:sh, 0:sw].astype(np.float32)
        bloom = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * radius**2)) * (255 * rng.uniform(*cfg.effects.glare))
        bloom = cv2.resize(bloom, (w, h), interpolation=cv2.INTER_LINEAR)
        tint = np.array([1.0, 0.98, 0.92], np.float32)
        img = cv2.add(img, np.clip(bloom[..., None] * tint, 0, 255).astype(np.uint8))
    if rng.uniform() < cfg.blur_probability:
        img = cv2.GaussianBlur(img, (0, 0), _uniform(rng, cfg.blur_sigma) * w / 512)
    sigma = _uniform(rng, cfg.noise_sigma)
    if sigma > 0.5:
        bank = _noise_bank(h, w)
        dy, dx = int(rng.integers(0, h)), int(rng.integers(0, w))
        noise = cv2.multiply(bank[dy : dy + h, dx : dx + w], sigma / _BANK_SCALE, dtype=cv2.CV_16S)
        img = np.clip(cv2.add(img.astype(np.int16), noise, dtype=cv2.CV_16S), 0, 255).astype(np.uint8)
    return img


_BANK_SCALE = 32.0
_BANKS: dict[tuple[int, int], np.ndarray] = {}


def _noise_bank(h: int, w: int) -> np.ndarray:
    """Gaussian noise twice the image size, made once per process from a fixed seed; a frame takes a window at a
    random offset. Drawing 650k normal numbers per 512x424 frame would cost 7 ms, more than the rest together."""
    if (h, w) not in _BANKS:
        normal = np.random.default_rng(20181).standard_normal((2 * h, 2 * w, 3))
        _BANKS[(h, w)] = np.clip(normal * _BANK_SCALE, -32767, 32767).astype(np.int16)
    return _BANKS[(h, w)]
