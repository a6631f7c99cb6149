"""Reading a robot description: a small YAML file that points at a URDF (or xacro) and names the keypoints.

Parsing stays apart from kinematics: this module turns URDF XML into plain data (joints, frames, visuals);
``kinematics`` knows nothing about XML. Adding a robot means adding one YAML file in ``descriptions/``.
"""

from __future__ import annotations

import importlib.util
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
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
    mesh_file: Path
    xyz: np.ndarray
    rpy: np.ndarray
    scale: np.ndarray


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


def available_descriptions() -> list[str]:
    return sorted(p.stem for p in DESCRIPTIONS_DIR.glob("*.yaml"))


def read_description(name_or_path: str | Path) -> Description:
    """Read ``descriptions/<name>.yaml`` (or a YAML file given by path) and the URDF it points at."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = DESCRIPTIONS_DIR / f"{name_or_path}.yaml"
        if not path.is_file():
            raise InputError(
                f"unknown robot {str(name_or_path)!r}: choose one of {', '.join(available_descriptions())}"
            )
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise InputError(f"cannot read robot description {path}: {e}") from None
    urdf_text, package_root, source_files = _urdf_text(spec, path)
    links, joints, visuals, collisions = parse_urdf(urdf_text, package_root)
    keypoints = spec["keypoints"]
    desc = Description(
        name=spec["name"],
        display_name=spec.get("display_name", spec["name"]),
        base_frame=spec["base_frame"],
        joint_names=list(spec["joints"]),
        keypoint_names=[k["name"] for k in keypoints],
        keypoint_frames=[k["frame"] for k in keypoints],
        root_link=_root_link(links, joints),
        links=links,
        joints=joints,
        visuals=visuals,
        collisions=collisions,
        source_files=[path, *source_files, *(v.mesh_file for v in visuals)],
    )
    known = set(links)
    for frame in [desc.base_frame, *desc.keypoint_frames]:
        if frame not in known:
            raise InputError(f"robot description {path}: frame {frame!r} is not a link of its URDF")
    by_name = {j.name: j for j in joints}
    for jn in desc.joint_names:
        if jn not in by_name or by_name[jn].type not in ("revolute", "continuous"):
            raise InputError(f"robot description {path}: {jn!r} is not a revolute joint of its URDF")
    return desc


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
    return Path(uri)


def parse_urdf(text: str, package_root: Path) -> tuple[list[str], list[UrdfJoint], list[UrdfVisual], list[UrdfVisual]]:
    """Links, joints, mesh visuals and mesh collision shapes of a URDF document."""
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
    shapes: dict[str, list[UrdfVisual]] = {"visual": [], "collision": []}
    for link in root.findall("link"):
        for kind, found in shapes.items():
            for element in link.findall(kind):
                mesh = element.find("geometry/mesh")
                if mesh is None:
                    continue  # only meshes are used; primitives are rare in vendor URDFs
                origin = element.find("origin")
                found.append(
                    UrdfVisual(
                        link=link.get("name"),
                        mesh_file=_resolve_mesh_path(mesh.get("filename"), package_root),
                        xyz=_floats(origin.get("xyz") if origin is not None else None, 3),
                        rpy=_floats(origin.get("rpy") if origin is not None else None, 3),
                        scale=_floats(mesh.get("scale"), 3, default=1.0),
                    )
                )
    return links, joints, shapes["visual"], shapes["collision"]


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
