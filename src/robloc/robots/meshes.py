"""Visual meshes of a robot, converted once from the vendor's DAE files (or the URDF's boxes, cylinders and
spheres) into a cache the renderer loads fast.

The DAE files carry the real colours per sub-mesh (housing, caps, rings, tubes), so each sub-mesh is kept
apart with its own colour. Sub-meshes are decimated to a triangle budget: Mesa's software rasteriser spends
its time on vertices, and the vendor meshes (about 95k triangles for a UR5) would cost 12 ms per render pass
at 256x212, against about 3 ms at 20k, with no visible difference at that size. The cache is a folder of
binary STL files and a ``meshes.json`` index, written atomically (temporary folder, then rename); its name
holds a hash of the source files and the settings, so a changed source or budget makes a new cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from robloc.fileio import cache_root
from robloc.robots.description import rpy_matrix

if TYPE_CHECKING:
    import trimesh

    from robloc.robots import Robot

CACHE_FORMAT = 1
DEFAULT_FACE_BUDGET = 20_000  # triangles per robot
_MIN_FACES = 150  # small sub-meshes (rings, screws) are kept whole below this


@dataclass(frozen=True)
class VisualMesh:
    """One sub-mesh of one link: vertices already placed in the link frame."""

    link: str
    file: Path  # binary STL
    rgba: tuple[float, float, float, float]  # the DAE's diffuse colour (linear RGB, as Blender wrote it)
    faces: int


def _cache_key(robot: Robot, face_budget: int) -> str:
    h = hashlib.sha256(f"format={CACHE_FORMAT};budget={face_budget};robot={robot.name}".encode())
    for v in robot.description.visuals:
        if v.shape is not None:  # a URDF primitive: its kind, sizes and colour
            h.update(repr((v.shape, v.rgba)).encode())
        else:
            h.update(v.mesh_file.name.encode())
            h.update(v.mesh_file.read_bytes())
        h.update(np.concatenate([v.xyz, v.rpy, v.scale]).tobytes())
    return h.hexdigest()[:16]


def visual_meshes(robot: Robot, face_budget: int = DEFAULT_FACE_BUDGET) -> list[VisualMesh]:
    """The robot's visual sub-meshes from the cache, converting the DAE files first if needed."""
    folder = cache_root() / "meshes" / f"{robot.name}-{_cache_key(robot, face_budget)}"
    index = folder / "meshes.json"
    if not index.is_file():
        _convert(robot, face_budget, folder)
    entries = json.loads(index.read_text())["meshes"]
    return [VisualMesh(e["link"], folder / e["file"], tuple(e["rgba"]), e["faces"]) for e in entries]


def link_vertices(robot: Robot, face_budget: int = DEFAULT_FACE_BUDGET) -> dict[str, np.ndarray]:
    """Every visual vertex of each link, in the link's frame: (N, 3) per link name."""
    import trimesh

    out: dict[str, list[np.ndarray]] = {}
    for vm in visual_meshes(robot, face_budget):
        out.setdefault(vm.link, []).append(trimesh.load(vm.file).vertices)
    return {link: np.concatenate(v) for link, v in out.items()}


def surface_points(robot: Robot, per_link: int, face_budget: int = DEFAULT_FACE_BUDGET) -> dict[int, np.ndarray]:
    """About ``per_link`` points on each link's visual surface (every n-th vertex of its meshes), in the link's
    frame, keyed by the link's chain frame index: the robot's extent where boxes and outlines need it, without the
    cost of every vertex."""
    return {
        robot.chain.index(link): v[:: max(1, len(v) // per_link)]
        for link, v in link_vertices(robot, face_budget).items()
    }


def _convert(robot: Robot, face_budget: int, folder: Path) -> None:
    import trimesh  # imported here: only the first load of a robot converts meshes

    parts = []  # (link, trimesh.Trimesh, rgba)
    for vis in robot.description.visuals:
        T_link_visual = np.eye(4)
        T_link_visual[:3, :3] = rpy_matrix(vis.rpy)
        T_link_visual[:3, 3] = vis.xyz
        if vis.shape is not None:
            mesh = primitive_mesh(*vis.shape)
            mesh.apply_transform(T_link_visual)
            parts.append((vis.link, mesh, vis.rgba or (0.7, 0.7, 0.7, 1.0)))
            continue
        scene = trimesh.load(vis.mesh_file, force="scene")
        for node in scene.graph.nodes_geometry:
            T_visual_node, geom_name = scene.graph[node]
            mesh = scene.geometry[geom_name]
            rgba = _diffuse_rgba(mesh)
            mesh = trimesh.Trimesh(mesh.vertices * vis.scale, mesh.faces, process=True)
            mesh.apply_transform(T_link_visual @ T_visual_node)
            parts.append((vis.link, mesh, rgba))
    total = sum(len(m.faces) for _, m, _ in parts)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    try:
        entries = []
        for i, (link, mesh, rgba) in enumerate(parts):
            target = max(_MIN_FACES, round(face_budget * len(mesh.faces) / total))
            if len(mesh.faces) > target:
                mesh = mesh.simplify_quadric_decimation(face_count=target)
            name = f"{i:02d}_{link}.stl"
            mesh.export(tmp / name, file_type="stl")
            entries.append({"link": link, "file": name, "rgba": list(rgba), "faces": len(mesh.faces)})
        (tmp / "meshes.json").write_text(
            json.dumps({"format": CACHE_FORMAT, "robot": robot.name, "meshes": entries}, indent=1)
        )
        try:
            os.replace(tmp, folder)
        except OSError:  # another process finished the same cache first: keep theirs
            if not (folder / "meshes.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def primitive_mesh(kind: str, sizes: tuple[float, ...]) -> trimesh.Trimesh:
    """A URDF primitive as a triangle mesh in its own frame (a cylinder along z, centred, as URDF places it)."""
    import trimesh

    if kind == "box":
        return trimesh.creation.box(extents=sizes)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=sizes[0], height=sizes[1], sections=32)
    return trimesh.creation.icosphere(subdivisions=2, radius=sizes[0])


def _diffuse_rgba(mesh) -> tuple[float, float, float, float]:
    """The sub-mesh's material colour, 0-1, as the DAE gives it."""
    visual = mesh.visual
    material = getattr(visual, "material", None)
    if material is not None:
        color = getattr(material, "main_color", None)
        if color is not None:
            c = np.asarray(color, dtype=np.float64) / 255.0
            return (float(c[0]), float(c[1]), float(c[2]), 1.0)
    if getattr(visual, "kind", None) == "vertex" and len(visual.vertex_colors):
        c = np.asarray(visual.vertex_colors, dtype=np.float64).mean(axis=0) / 255.0
        return (float(c[0]), float(c[1]), float(c[2]), 1.0)
    return (0.7, 0.7, 0.7, 1.0)
