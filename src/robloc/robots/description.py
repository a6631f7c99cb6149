"""Reading a robot description: a small YAML file that points at a URDF (or xacro), names the keypoints and
says everything else that is particular to the robot (docs/robots.md lists the fields).

Parsing stays apart from kinematics: this module turns URDF XML into plain data (joints, frames, visuals);
``kinematics`` knows nothing about XML. Adding a robot means adding one YAML file in ``descriptions/`` (or
giving its path: ``load_robot("/path/to/arm.yaml")``). A field a description leaves out gets a generic default
(``robloc.robots.Robot``); nothing outside ``robots/`` knows a robot by its name.
"""

from __future__ import annotations

import ast
import importlib.util
import itertools
import math
import operator
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

import numpy as np
import yaml

from robloc.errors import InputError

DESCRIPTIONS_DIR = Path(__file__).parent / "descriptions"


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str  # revolute, continuous, prismatic, fixed, ...
    parent: str
    child: str
    xyz: np.ndarray  # (3,)
    rpy: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit
    lower: float
    upper: float


@dataclass(frozen=True)
class UrdfVisual:
    link: str
    mesh_file: Path | None  # None for a primitive (``shape``)
    xyz: np.ndarray
    rpy: np.ndarray
    scale: np.ndarray
    # a URDF primitive instead of a mesh: ("box", (x, y, z) full sizes), ("cylinder", (radius, length)) along z,
    # ("sphere", (radius,)); with its material's colour where the URDF gives one
    shape: tuple[str, tuple[float, ...]] | None = None
    rgba: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class Description:
    """What a robot description file says, with its URDF read."""

    name: str
    display_name: str
    base_frame: str
    joint_names: list[str]
    keypoint_names: list[str]
    keypoint_frames: list[str]
    root_link: str
    links: list[str]
    joints: list[UrdfJoint]
    visuals: list[UrdfVisual]
    collisions: list[UrdfVisual]  # collision meshes (the same fields; colours unused)
    source_files: list[Path]  # everything the description depends on, for cache keys
    # What is particular to this robot beyond its URDF; None where the file says nothing (``Robot`` then gives a
    # generic default). Joint values are radians, in ``joint_names``' order.
    gauge_joints: list[str] | None = None  # joints the keypoints cannot see (the fit holds them at 0)
    fit_starts: list[list[float]] | None = None  # joint configurations the fit starts from
    sampling_low: list[float] | None = None  # the range data sets draw joint angles from
    sampling_high: list[float] | None = None
    redraw_from: str | None = None  # a blocked sweep keeps the joints before this one and redraws the rest
    elbow_joint: str | None = None  # the keypoints it turns are the distal ones (the close look's wrist pass)
    tool_frame: str | None = None  # where tools are mounted (the flange)
    view_pose: list[float] | None = None  # ``robloc render``'s pose without --q
    tripod_distance: dict[str, tuple[float, float]] | None = None  # metres, per preset name ("default": the rest)
    held_joints: dict[str, float] = field(default_factory=dict)  # joints kept at a value (metres or radians)
    flange_tools: bool = True  # whether presets may mount tools on the tool frame (not where it carries its own)
    program: str | None = None  # the controller's own language joint moves can be written in ("urscript")
    # what the field has published for this robot, for model cards to print beside their own figures: each a
    # method, its data and source, and measures by robloc's metric names (add_auc, pck_auc, ...)
    published: list[dict[str, Any]] = field(default_factory=list)


def available_descriptions() -> list[str]:
    return sorted(p.stem for p in DESCRIPTIONS_DIR.glob("*.yaml"))


@cache
def shipped_keypoint_names(name: str) -> tuple[str, ...]:
    """The keypoint names of a robot robloc ships, from its description file alone (no URDF read): what a model
    config for that robot predicts by default."""
    spec = yaml.safe_load((DESCRIPTIONS_DIR / f"{name}.yaml").read_text())
    return tuple(k["name"] for k in spec["keypoints"])


PROGRAMS = ("urscript",)  # robot languages ``robloc calibrate --suggest`` can write its moves in


def _program(spec: dict[str, Any], path: Path) -> str | None:
    program = spec.get("program")
    if program is not None and program not in PROGRAMS:
        raise InputError(f"robot description {path}: program {program!r} is not one robloc writes "
                         f"({', '.join(PROGRAMS)}); leave it out for none")  # fmt: skip
    return program


def read_description(name_or_path: str | Path) -> Description:
    """Read ``descriptions/<name>.yaml`` (or a YAML file given by path) and the URDF it points at."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = DESCRIPTIONS_DIR / f"{name_or_path}.yaml"
        if not path.is_file():
            raise InputError(
                f"unknown robot {str(name_or_path)!r}: choose one of {', '.join(available_descriptions())}, or give "
                "the path of a description file (name.yaml)"
            )
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise InputError(f"cannot read robot description {path}: {e}") from None
    urdf_text, package_root, source_files = _urdf_text(spec, path)
    links, joints, visuals, collisions = parse_urdf(urdf_text, package_root)
    ignored = set(spec.get("ignore_collision_links") or [])  # placeholders a simulator wants, not the robot's shape
    collisions = [c for c in collisions if c.link not in ignored]
    keypoints = spec["keypoints"]
    joint_names = list(spec["joints"])
    n = len(joint_names)
    sampling, fit = spec.get("sampling") or {}, spec.get("fit") or {}
    desc = Description(
        name=spec["name"],
        display_name=spec.get("display_name", spec["name"]),
        base_frame=spec["base_frame"],
        joint_names=joint_names,
        keypoint_names=[k["name"] for k in keypoints],
        keypoint_frames=[k["frame"] for k in keypoints],
        root_link=_root_link(links, joints),
        links=links,
        joints=joints,
        visuals=visuals,
        collisions=collisions,
        source_files=[path, *source_files, *(v.mesh_file for v in visuals if v.mesh_file is not None)],
        gauge_joints=_names(spec, "gauge_joints", joint_names, path),
        fit_starts=_starts(fit, n, path),
        sampling_low=_values(sampling, "low", n, path),
        sampling_high=_values(sampling, "high", n, path),
        redraw_from=_name(sampling, "redraw_from", joint_names, path),
        elbow_joint=_name(spec, "elbow_joint", joint_names, path),
        tool_frame=spec.get("tool_frame"),
        view_pose=_values(spec, "view_pose", n, path),
        tripod_distance=_distances(spec, path),
        held_joints=_held(spec, joints, joint_names, path),
        flange_tools=bool(spec.get("flange_tools", True)),
        program=_program(spec, path),
        published=_published(spec, path),
    )
    known = set(links)
    for frame in [desc.base_frame, *desc.keypoint_frames, *([desc.tool_frame] if desc.tool_frame else [])]:
        if frame not in known:
            raise InputError(f"robot description {path}: frame {frame!r} is not a link of its URDF")
    by_name = {j.name: j for j in joints}
    for jn in desc.joint_names:
        if jn not in by_name or by_name[jn].type not in ("revolute", "continuous"):
            raise InputError(f"robot description {path}: {jn!r} is not a revolute joint of its URDF")
    return desc


# -- the description's own fields ------------------------------------------------------------------------------
_OPERATORS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv}


def angle(value: Any, where: str = "") -> float:
    """A joint value as a description writes it: a number, or arithmetic on numbers and ``pi`` (``-pi/2 + 0.6``),
    evaluated exactly as Python would (so ``-pi`` is ``-math.pi`` to the last bit)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)

    def ev(node: ast.AST) -> float:
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return node.value
        if isinstance(node, ast.Name) and node.id == "pi":
            return math.pi
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            return -ev(node.operand) if isinstance(node.op, ast.USub) else ev(node.operand)
        if isinstance(node, ast.BinOp) and type(node.op) in _OPERATORS:
            return _OPERATORS[type(node.op)](ev(node.left), ev(node.right))
        raise ValueError

    try:
        return float(ev(ast.parse(str(value), mode="eval").body))
    except (SyntaxError, ValueError, ZeroDivisionError):
        raise InputError(f"{where}: {value!r} is not a number (numbers, pi, + - * / only)") from None


def _values(spec: dict, key: str, n: int, path: Path) -> list[float] | None:
    if spec.get(key) is None:
        return None
    values = [angle(v, f"robot description {path}, {key}") for v in spec[key]]
    if len(values) != n:
        raise InputError(f"robot description {path}: {key} has {len(values)} values for its {n} joints")
    return values


def _name(spec: dict, key: str, joint_names: list[str], path: Path) -> str | None:
    name = spec.get(key)
    if name is not None and name not in joint_names:
        raise InputError(
            f"robot description {path}: {key} {name!r} is not one of its joints ({', '.join(joint_names)})"
        )
    return name


def _names(spec: dict, key: str, joint_names: list[str], path: Path) -> list[str] | None:
    if spec.get(key) is None:
        return None
    return [_name({key: n}, key, joint_names, path) for n in spec[key]]


def _starts(fit: dict, n: int, path: Path) -> list[list[float]] | None:
    """``fit: {starts: [[q...], ...]}``, or ``fit: {start_grid: [[values of joint 1], ...]}``: every
    combination, the first joint's values the outer loop."""
    where = f"robot description {path}, fit"
    if fit.get("starts") is not None:
        starts = [[angle(v, where) for v in q] for q in fit["starts"]]
    elif fit.get("start_grid") is not None:
        grid = [[angle(v, where) for v in values] for values in fit["start_grid"]]
        if len(grid) != n:
            raise InputError(f"{where}: start_grid has {len(grid)} lists of values for its {n} joints")
        starts = [list(q) for q in itertools.product(*grid)]
    else:
        return None
    if not starts or any(len(q) != n for q in starts):
        raise InputError(f"{where}: every start needs {n} joint values")
    return starts


def _held(spec: dict, joints: list[UrdfJoint], joint_names: list[str], path: Path) -> dict[str, float]:
    """``held_joints: {name: value}``: URDF joints robloc keeps at a value, as if fixed (metres for a prismatic
    joint, radians for a revolute one)."""
    held = spec.get("held_joints") or {}
    known = {j.name for j in joints}
    for name in held:
        if name not in known or name in joint_names:
            raise InputError(f"robot description {path}: held joint {name!r} must be a URDF joint not in its joints")
    return {str(k): angle(v, f"robot description {path}, held_joints") for k, v in held.items()}


def _distances(spec: dict, path: Path) -> dict[str, tuple[float, float]] | None:
    d = spec.get("tripod_distance")
    if d is None:
        return None
    try:
        return {str(k): (float(v[0]), float(v[1])) for k, v in d.items()}
    except (AttributeError, TypeError, ValueError, IndexError):
        raise InputError(f"robot description {path}: tripod_distance maps preset names to [near, far] metres") from None


def _urdf_text(spec: dict[str, Any], desc_path: Path) -> tuple[str, Path, list[Path]]:
    """Expand the description's xacro (or read its URDF) with xacrodoc, resolving the ROS package."""
    src = spec["source"]
    if "python_package" in src:
        found = importlib.util.find_spec(src["python_package"])
        if found is None or not found.submodule_search_locations:
            raise InputError(
                f"robot {spec['name']!r} needs the Python package {src['python_package']!r}: pip install it"
            )
        package_root = Path(next(iter(found.submodule_search_locations))) / src["package_dir"]
    else:
        package_root = (desc_path.parent / src["package_dir"]).resolve()
    file = package_root / src.get("xacro", src.get("urdf", ""))
    if not file.is_file():
        raise InputError(f"robot {spec['name']!r}: {file} does not exist")
    from xacrodoc import XacroDoc, packages  # imported here: only needed when a robot is first loaded

    if "ros_package" in src:  # resolves $(find ...) and package:// URIs; a plain URDF with relative paths needs none
        packages.update_package_cache({src["ros_package"]: package_root})
    doc = XacroDoc.from_file(file, walk_up=False, subargs=src.get("xacro_args") or None)
    includes = sorted(package_root.glob("urdf/*.xacro"))
    return doc.to_urdf_string(), package_root, [file, *includes]


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if text is None:
        return np.full(n, default)
    values = [float(x) for x in text.split()]
    if len(values) != n:
        raise InputError(f"URDF value {text!r} should have {n} numbers")
    return np.array(values)


def _resolve_mesh_path(uri: str, package_root: Path) -> Path:
    if uri.startswith("package://"):
        rest = uri[len("package://") :]
        return package_root / rest.split("/", 1)[1]
    if uri.startswith("file://"):
        return Path(unquote(urlparse(uri).path))
    return Path(uri) if Path(uri).is_absolute() else package_root / uri  # relative: beside the URDF's package


def parse_urdf(text: str, package_root: Path) -> tuple[list[str], list[UrdfJoint], list[UrdfVisual], list[UrdfVisual]]:
    """Links, joints, visual and collision shapes (meshes, and boxes, cylinders, spheres) of a URDF document."""
    root = ET.fromstring(text)
    links = [link.get("name") for link in root.findall("link")]
    joints = []
    for j in root.findall("joint"):
        origin = j.find("origin")
        axis = j.find("axis")
        limit = j.find("limit")
        a = _floats(axis.get("xyz") if axis is not None else None, 3) if axis is not None else np.array([1.0, 0, 0])
        jtype = j.get("type")
        lower = float(limit.get("lower", -math.inf)) if limit is not None else -math.inf
        upper = float(limit.get("upper", math.inf)) if limit is not None else math.inf
        if jtype == "continuous":
            lower, upper = -math.inf, math.inf
        joints.append(
            UrdfJoint(
                name=j.get("name"),
                type=jtype,
                parent=j.find("parent").get("link"),
                child=j.find("child").get("link"),
                xyz=_floats(origin.get("xyz") if origin is not None else None, 3),
                rpy=_floats(origin.get("rpy") if origin is not None else None, 3),
                axis=a / np.linalg.norm(a),
                lower=lower,
                upper=upper,
            )
        )
    colours = {m.get("name"): m.find("color") for m in root.findall("material")}  # named materials
    shapes: dict[str, list[UrdfVisual]] = {"visual": [], "collision": []}
    for link in root.findall("link"):
        for kind, found in shapes.items():
            for element in link.findall(kind):
                origin = element.find("origin")
                xyz = _floats(origin.get("xyz") if origin is not None else None, 3)
                rpy = _floats(origin.get("rpy") if origin is not None else None, 3)
                mesh = element.find("geometry/mesh")
                if mesh is not None:
                    found.append(UrdfVisual(
                        link=link.get("name"), mesh_file=_resolve_mesh_path(mesh.get("filename"), package_root),
                        xyz=xyz, rpy=rpy, scale=_floats(mesh.get("scale"), 3, default=1.0),
                    ))  # fmt: skip
                    continue
                shape = _primitive(element.find("geometry"))
                if shape is not None:
                    found.append(UrdfVisual(link.get("name"), None, xyz, rpy, np.ones(3), shape,
                                            _colour(element.find("material"), colours)))  # fmt: skip
    return links, joints, shapes["visual"], shapes["collision"]


def _primitive(geometry) -> tuple[str, tuple[float, ...]] | None:
    """A URDF box, cylinder or sphere as (kind, sizes); None for anything else."""
    if geometry is None:
        return None
    if (box := geometry.find("box")) is not None:
        return "box", tuple(_floats(box.get("size"), 3).tolist())
    if (c := geometry.find("cylinder")) is not None:
        return "cylinder", (float(c.get("radius")), float(c.get("length")))
    if (sphere := geometry.find("sphere")) is not None:
        return "sphere", (float(sphere.get("radius")),)
    return None


def _colour(material, named: dict) -> tuple[float, float, float, float] | None:
    if material is None:
        return None
    color = material.find("color")
    if color is None:
        color = named.get(material.get("name"))
    return None if color is None else tuple(_floats(color.get("rgba"), 4).tolist())


def _root_link(links: list[str], joints: list[UrdfJoint]) -> str:
    children = {j.child for j in joints}
    roots = [link for link in links if link not in children]
    if len(roots) != 1:
        raise InputError(f"URDF must have exactly one root link, found {roots}")
    return roots[0]


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) as a rotation matrix."""
    # scipy.spatial takes 0.3 s to import: only reading a URDF pays it, not everything that imports robloc.robots
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", rpy).as_matrix()


def _published(spec: dict[str, Any], path: Path) -> list[dict[str, Any]]:
    """The description's ``published`` figures: a list of {method, data, source, <measure>: number, ...}."""
    entries = spec.get("published") or []
    ok = isinstance(entries, list) and all(
        isinstance(e, dict) and {"method", "data", "source"} <= set(e)
        and all(isinstance(v, (int, float)) for k, v in e.items() if k not in ("method", "data", "source"))
        for e in entries
    )  # fmt: skip
    if not ok:
        raise InputError(f"robot description {path}: published is a list of {{method, data, source, measure: "
                         "number, ...}}")  # fmt: skip
    return [dict(e) for e in entries]
