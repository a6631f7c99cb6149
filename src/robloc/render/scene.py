"""The MuJoCo model of a scene: the robot built from its kinematic chain and meshes, plus floor, sky and lights,
and pools of spare objects, lights and textures that domain randomisation moves and repaints between frames.

MuJoCo's world frame is the robot's base frame, so a camera pose ``T_cam_base`` is a world pose. The robot's
bodies mirror ``Robot.chain`` frame by frame (same origins, same axes), so MuJoCo's kinematics and robloc's
are the same model; a test checks that they agree.

Everything a frame may change lives in the compiled model's arrays (geom type, size, pose, colour, material;
light pose and colour; texture pixels), so a data set of thousands of varied scenes is rendered from one model
per robot, never rebuilt. Spare objects are hidden (alpha 0) until used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from robloc.render.gl import import_mujoco
from robloc.robots import Robot
from robloc.robots.description import rpy_matrix
from robloc.robots.meshes import DEFAULT_FACE_BUDGET, visual_meshes

if TYPE_CHECKING:
    import mujoco

ROBOT_PREFIX = "robot/"
PROP_PREFIX = "prop"
TOOL_PREFIX = "tool_part"  # geoms on the robot's tool flange that are not the robot (its mask and keypoints)
TWIN_PREFIX = "twin/"  # a second copy of the robot: an arm in the scene that is not the one to find
FLOOR = "floor"
ROBOT_MATERIAL = "robot_material"

# Contact filter bits: robot collision shapes collide with each other and with the floor and props;
# props never collide with each other (they are placed, not simulated).
_ROBOT_BITS = (1, 3)  # contype, conaffinity
_PROP_BITS = (2, 1)
COLLISION_GROUP = 3  # geom group of robot collision shapes; not drawn (MuJoCo hides groups 3-5 by default)


@dataclass
class Light:
    pos: tuple[float, float, float]
    dir: tuple[float, float, float]
    diffuse: tuple[float, float, float] = (0.7, 0.7, 0.7)
    directional: bool = True


@dataclass
class SceneConfig:
    """A plain scene around the robot, and how many spare parts randomisation may use."""

    floor: bool = True
    floor_rgb: tuple[float, float, float] = (0.55, 0.55, 0.52)
    sky_top_rgb: tuple[float, float, float] = (0.85, 0.88, 0.92)
    sky_bottom_rgb: tuple[float, float, float] = (0.45, 0.47, 0.50)
    ambient: tuple[float, float, float] = (0.3, 0.3, 0.3)
    lights: list[Light] = field(
        default_factory=lambda: [
            Light(pos=(2.0, 2.0, 4.0), dir=(-0.4, -0.4, -1.0), diffuse=(0.6, 0.6, 0.6)),
            Light(pos=(-2.0, 1.0, 3.0), dir=(0.5, -0.2, -1.0), diffuse=(0.35, 0.35, 0.38)),
        ]
    )
    headlight: float = 0.15  # a light at the camera, so nothing facing the camera is black
    srgb_robot_colours: bool = True  # the DAE colours are linear (Blender); MuJoCo shades without gamma
    face_budget: int = DEFAULT_FACE_BUDGET
    collision: bool = False  # add the robot's collision shapes (for self- and scene-collision checks)
    spare_props: int = 0  # hidden primitive objects randomisation can place (walls, tables, distractors)
    spare_lights: int = 0  # extra lights randomisation can switch on
    textures: int = 0  # texture slots (each with its own material) randomisation can repaint
    texture_size: int = 128
    # Hidden primitive geoms on the robot's tool frame (``Robot.tool_frame``: tool0 for the URs) that randomisation
    # shapes into tools (grippers, vacuum cups, cameras, screwdrivers); drawn, never part of the robot's mask.
    tool_parts: int = 0
    # A second copy of the robot's meshes with its own joints, on a mocap body randomisation places (hidden far
    # below the floor otherwise): another arm in the lab, never part of the mask.
    twin: bool = False


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def _quat(R: np.ndarray) -> list[float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [w, x, y, z]  # MuJoCo's order


def build_spec(robot: Robot, config: SceneConfig, width: int, height: int) -> mujoco.MjSpec:
    """An ``MjSpec`` of the robot in the scene, with an offscreen buffer of ``width`` x ``height``."""
    mujoco = import_mujoco()
    spec = mujoco.MjSpec()
    spec.modelname = f"robloc_{robot.name}"
    spec.visual.global_.offwidth = int(width)
    spec.visual.global_.offheight = int(height)
    # No multisampling: antialiased edges would blend segmentation ids and make the mask inexact.
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.active = 1
    spec.visual.headlight.diffuse = [config.headlight] * 3
    spec.visual.headlight.ambient = list(config.ambient)
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.stat.extent = 4.0
    spec.stat.center = [0.0, 0.0, 0.5]

    spec.add_material(name=ROBOT_MATERIAL, specular=0.3, shininess=0.4, rgba=[1, 1, 1, 1])
    bodies = _add_robot(spec, robot, config, mujoco)
    flange = bodies[robot.tool_frame]  # the description's tool frame (tool0 for the URs)
    for i in range(config.tool_parts if robot.flange_tools else 0):  # none on an arm that carries its own
        flange.add_geom(
            name=f"{TOOL_PREFIX}{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.01, 0.01, 0.01],
            rgba=[0.5, 0.5, 0.5, 0.0],
            contype=0,
            conaffinity=0,
            density=0.0,
        )
    if config.twin:
        _add_twin(spec, robot, config, mujoco)
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=list(config.sky_top_rgb),
        rgb2=list(config.sky_bottom_rgb),
        width=64,
        height=64,
    )
    for i in range(config.textures):
        spec.add_texture(
            name=f"tex{i}",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT,
            rgb1=[0.5, 0.5, 0.5],
            width=config.texture_size,
            height=config.texture_size,
        )
        material = spec.add_material(name=f"mat{i}", rgba=[1, 1, 1, 1])
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"tex{i}"
    contype, conaffinity = _PROP_BITS
    # A thin box, not a plane: MuJoCo draws a plane as a grid of small quads (160k triangles at 20 m),
    # which costs Mesa's software rasteriser more than the robot itself.
    spec.worldbody.add_geom(
        name=FLOOR,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[20.0, 20.0, 0.01],
        pos=[0.0, 0.0, -0.011],  # top face a hair below the base so the base's underside never z-fights
        rgba=[*config.floor_rgb, 1.0 if config.floor else 0.0],
        contype=contype,
        conaffinity=conaffinity,
    )
    for i in range(config.spare_props):
        spec.worldbody.add_geom(
            name=f"{PROP_PREFIX}{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.1, 0.1, 0.1],
            pos=[0.0, 0.0, -50.0],
            rgba=[0.5, 0.5, 0.5, 0.0],
            contype=contype,
            conaffinity=conaffinity,
        )
    lights = list(config.lights) + [Light((0, 0, 3), (0, 0, -1), (0, 0, 0))] * config.spare_lights
    for i, light in enumerate(lights):
        spec.worldbody.add_light(
            name=f"light{i}",
            pos=list(light.pos),
            dir=list(light.dir),
            diffuse=list(light.diffuse),
            specular=[0.1, 0.1, 0.1],
            castshadow=False,
            active=i < len(config.lights),
            type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL if light.directional else mujoco.mjtLightType.mjLIGHT_SPOT,
        )
    return spec


def compile_scene(robot: Robot, config: SceneConfig, width: int, height: int) -> mujoco.MjModel:
    """Build and compile the scene. With collision shapes, pairs of links that already touch in the zero pose
    (neighbours whose convex hulls overlap by construction) are excluded, as MoveIt's SRDF does for the URs."""
    mujoco = import_mujoco()
    spec = build_spec(robot, config, width, height)
    model = spec.compile()
    if not config.collision:
        return model
    data = mujoco.MjData(model)
    mujoco.mj_fwdPosition(model, data)
    touching = set()
    for c in data.contact[: data.ncon]:
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        n1, n2 = model.body(b1).name, model.body(b2).name
        if n1.startswith(ROBOT_PREFIX) and n2.startswith(ROBOT_PREFIX):
            touching.add(tuple(sorted((n1, n2))))
    for n1, n2 in sorted(touching):
        spec.add_exclude(bodyname1=n1, bodyname2=n2)
    return spec.compile() if touching else model


def _add_robot(spec, robot: Robot, config: SceneConfig, mujoco) -> list:
    """The robot's bodies (one per chain frame, in chain order), meshes and collision shapes."""
    meshes_by_link: dict[str, list] = {}
    for i, vm in enumerate(visual_meshes(robot, config.face_budget)):
        name = f"{ROBOT_PREFIX}mesh{i}"
        spec.add_mesh(name=name, file=str(vm.file), inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
        meshes_by_link.setdefault(vm.link, []).append((name, vm))
    collisions_by_link: dict[str, list] = {}
    if config.collision:
        for i, c in enumerate(robot.description.collisions):
            name = f"{ROBOT_PREFIX}collision{i}"
            if c.shape is not None:  # a URDF primitive: MuJoCo's own shape, no mesh
                collisions_by_link.setdefault(c.link, []).append((name, c))
                continue
            spec.add_mesh(
                name=name,
                file=str(c.mesh_file),
                scale=list(c.scale),
                inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL,
            )
            collisions_by_link.setdefault(c.link, []).append((name, c))

    def collisions(body, frame) -> None:
        for name, c in collisions_by_link.get(frame.name, []):
            shape = {} if c.shape is None else _primitive_geom(*c.shape, mujoco)
            body.add_geom(
                name=name,
                **(shape or {"type": mujoco.mjtGeom.mjGEOM_MESH, "meshname": name}),
                pos=list(c.xyz),
                quat=_quat(rpy_matrix(c.rpy)),
                group=COLLISION_GROUP,
                contype=_ROBOT_BITS[0],
                conaffinity=_ROBOT_BITS[1],
                density=0.0,
            )

    return _add_chain(spec.worldbody, robot, config, mujoco, ROBOT_PREFIX, meshes_by_link, collisions)


def _primitive_geom(kind: str, sizes: tuple[float, ...], mujoco) -> dict:
    """A URDF primitive as MuJoCo geom fields (MuJoCo's sizes are half sizes; a cylinder's along z, as URDF's)."""
    if kind == "box":
        return {"type": mujoco.mjtGeom.mjGEOM_BOX, "size": [s / 2 for s in sizes]}
    if kind == "cylinder":
        return {"type": mujoco.mjtGeom.mjGEOM_CYLINDER, "size": [sizes[0], sizes[1] / 2, 0.0]}
    return {"type": mujoco.mjtGeom.mjGEOM_SPHERE, "size": [sizes[0], 0.0, 0.0]}


def _add_twin(spec, robot: Robot, config: SceneConfig, mujoco) -> None:
    """A second robot of the same meshes (``TWIN_PREFIX`` names), its root a mocap body, its joints free."""
    meshes_by_link: dict[str, list] = {}
    for i, vm in enumerate(visual_meshes(robot, config.face_budget)):
        meshes_by_link.setdefault(vm.link, []).append((f"{ROBOT_PREFIX}mesh{i}", vm))
    root = spec.worldbody.add_body(name=f"{TWIN_PREFIX}root", mocap=True, pos=[0.0, 0.0, -50.0])
    _add_chain(root, robot, config, mujoco, TWIN_PREFIX, meshes_by_link)


def _add_chain(root, robot: Robot, config: SceneConfig, mujoco, prefix: str, meshes_by_link: dict, extra=None) -> list:
    """A body per chain frame under ``root`` (names ``prefix`` + frame), its hinge joint and its visual meshes
    (``meshes_by_link``: mesh asset names, drawn as geoms named ``prefix`` + the asset's own suffix);
    ``extra(body, frame)`` adds more to each body."""
    bodies = []
    for f in robot.chain.frames:
        parent = root if f.parent < 0 else bodies[f.parent]
        body = parent.add_body(name=f"{prefix}{f.name}", pos=list(f.p_parent_frame), quat=_quat(f.R_parent_frame))
        # Explicit inertia: nothing is simulated, and decimated meshes need not be watertight.
        body.explicitinertial = True
        body.mass = 1.0
        body.inertia = [0.01, 0.01, 0.01]
        if f.joint >= 0:
            body.add_joint(name=f"{prefix}{robot.joint_names[f.joint]}", type=mujoco.mjtJoint.mjJNT_HINGE,
                           axis=list(f.axis))  # fmt: skip
        for name, vm in meshes_by_link.get(f.name, []):
            rgb = linear_to_srgb(vm.rgba[:3]) if config.srgb_robot_colours else np.asarray(vm.rgba[:3])
            body.add_geom(
                name=f"{prefix}{name[len(ROBOT_PREFIX) :]}",
                type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=name,
                material=ROBOT_MATERIAL,
                rgba=[*rgb.tolist(), 1.0],
                contype=0,
                conaffinity=0,
                density=0.0,
            )
        if extra is not None:
            extra(body, f)
        bodies.append(body)
    return bodies
