"""Offscreen rendering of colour, exact robot mask and metric depth for a robot pose and a camera.

One ``Renderer`` serves many frames: the model, the GL context and the scene are built once, and each frame
only moves the joints and the camera. A frame costs one scene update and two passes: a shaded pass read out
as colour and depth together, and a flat segmentation pass whose ids give the mask and, per pixel, which link
is seen. (Three passes, as MuJoCo's ``Renderer`` does it for colour, depth and segmentation, cost a third more.)
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import ConvexHull

from robloc.camera import Intrinsics, check_transform, invert_transform
from robloc.errors import InputError
from robloc.render.gl import create_context, import_mujoco
from robloc.render.scene import COLLISION_GROUP, ROBOT_PREFIX, TOOL_PREFIX, TWIN_PREFIX, SceneConfig, compile_scene
from robloc.robots import Robot
from robloc.robots.meshes import link_vertices

HIDDEN_GROUP = 4  # a geom group MuJoCo's default options do not draw: the robot in a frame without it

NEAR = 0.02  # metres; the clipping planes of every render
FAR = 100.0


@dataclass
class RenderResult:
    """One rendered frame at the renderer's intrinsics."""

    rgb: np.ndarray  # (H, W, 3) uint8
    mask: np.ndarray  # (H, W) bool: a visible part of the robot
    depth: np.ndarray  # (H, W) float32: z in the camera frame, metres; inf where nothing was hit
    link: np.ndarray  # (H, W) int16: index into robot.chain.frames of the link seen, -1 elsewhere


class Renderer:
    """Renders one robot in a scene for one camera model.

    >>> with Renderer(load_robot("ur5"), Intrinsics.kinect_v2().scaled(256, 212)) as r:
    ...     frame = r.render(q, T_cam_base)
    """

    def __init__(self, robot: Robot, intrinsics: Intrinsics, scene: SceneConfig | None = None):
        self._ctx = None  # set first, so close() is safe even if __init__ raises below
        self._con = None
        mujoco = import_mujoco()
        self._mj = mujoco
        self.robot = robot
        self.intrinsics = intrinsics
        self.scene_config = scene or SceneConfig()
        # MuJoCo draws square pixels only; a camera with fx != fy is drawn at fy and resized across.
        self._draw = _square_pixel_intrinsics(intrinsics)
        w, h = self._draw.width, self._draw.height
        self.model = compile_scene(robot, self.scene_config, w, h)
        # The mid-phase's bounding-volume trees are built at compile time; props move afterwards, so collision
        # checks must test the geoms themselves.
        self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
        self.data = mujoco.MjData(self.model)
        self._ctx = create_context(w, h)
        self._con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(self.model, maxgeom=2000)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE"):
            self._scene.flags[getattr(mujoco.mjtRndFlag, flag)] = flag == "mjRND_SKYBOX"
        self._rect = mujoco.MjrRect(0, 0, w, h)
        self._rgb = np.empty((h, w, 3), np.uint8)
        self._seg = np.empty((h, w, 3), np.uint8)
        self._zbuf = np.empty((h, w), np.float32)
        self._qpos_index = np.array(
            [
                self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, ROBOT_PREFIX + n)]
                for n in robot.joint_names
            ]
        )
        # geom id -> robot link index (-1: not the robot)
        frame_index = {ROBOT_PREFIX + name: i for i, name in enumerate(robot.chain.frame_names)}
        body_link = np.array(
            [frame_index.get(self.model.body(b).name, -1) for b in range(self.model.nbody)], dtype=np.int16
        )
        self._geom_link = body_link[self.model.geom_bodyid]
        # the robot's drawn geoms, the tool it carries and any other arm in the room: what a frame without a
        # robot leaves out (an arm in view is a robot to find, whichever it is)
        drawn = self.model.geom_group != COLLISION_GROUP
        twin = np.array([self.model.body(b).name.startswith(TWIN_PREFIX) for b in self.model.geom_bodyid], bool)
        self._robot_geoms = np.nonzero(((self._geom_link >= 0) | twin) & drawn)[0]
        self._robot_groups = self.model.geom_group[self._robot_geoms].copy()
        for g in range(self.model.ngeom):  # a tool on the flange is seen, but it is not the robot
            if self.model.geom(g).name.startswith(TOOL_PREFIX):
                self._geom_link[g] = -1
        self._hulls = _link_hulls(robot, self.scene_config)
        self._robot_geom: np.ndarray | None = None  # per geom: whether it is the robot's (in_contact)

    # -- scene edits between frames ---------------------------------------------------------------------------
    def upload_texture(self, index: int, pixels: np.ndarray) -> None:
        """Repaint texture slot ``index`` with ``pixels`` (S, S, 3) uint8, S = ``SceneConfig.texture_size``."""
        mj = self._mj
        texid = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_TEXTURE, f"tex{index}")
        if texid < 0:
            raise IndexError(f"no texture slot {index}: the scene has {self.scene_config.textures}")
        adr = self.model.tex_adr[texid]
        size = self.model.tex_width[texid] * self.model.tex_height[texid] * self.model.tex_nchannel[texid]
        self.model.tex_data[adr : adr + size] = np.ascontiguousarray(pixels, dtype=np.uint8).ravel()
        self._ctx.make_current()
        mj.mjr_uploadTexture(self.model, self._con, texid)

    def in_contact(self) -> bool:
        """``bool(robot_contacts())``, without naming the pairs: whether the robot touches itself or anything."""
        mj = self._mj
        mj.mj_kinematics(self.model, self.data)
        mj.mj_collision(self.model, self.data)
        n = self.data.ncon
        if n == 0:
            return False
        c = self.data.contact
        if self._robot_geom is None:
            bodies = [self.model.body(b).name.startswith(ROBOT_PREFIX) for b in range(self.model.nbody)]
            self._robot_geom = np.asarray(bodies)[self.model.geom_bodyid]
        robot = self._robot_geom[c.geom1[:n]] | self._robot_geom[c.geom2[:n]]
        return bool(np.any(robot & (c.dist[:n] <= 0)))

    def robot_contacts(self) -> list[tuple[str, str]]:
        """Pairs (robot link, other) in contact at the current pose: self-collision, floor, props.

        Needs ``SceneConfig(collision=True)``; call after ``set_pose``.
        """
        mj = self._mj
        mj.mj_kinematics(self.model, self.data)  # props may have moved since the pose was set
        mj.mj_collision(self.model, self.data)
        pairs = []
        for c in self.data.contact[: self.data.ncon]:
            if c.dist > 0:
                continue
            n1 = self.model.body(self.model.geom_bodyid[c.geom1]).name
            n2 = self.model.body(self.model.geom_bodyid[c.geom2]).name
            g1, g2 = self.model.geom(c.geom1).name, self.model.geom(c.geom2).name
            if n1.startswith(ROBOT_PREFIX) or n2.startswith(ROBOT_PREFIX):
                a = n1 if n1.startswith(ROBOT_PREFIX) else n2
                b = n2 if a is n1 else n1
                other = b[len(ROBOT_PREFIX) :] if b.startswith(ROBOT_PREFIX) else (g2 if a is n1 else g1)
                pairs.append((a[len(ROBOT_PREFIX) :], other))
        return pairs

    # -- lifetime -------------------------------------------------------------------------------------------
    def close(self) -> None:
        if self._con is not None and self._ctx is not None:
            self._ctx.make_current()
            self._con.free()
        self._con = None
        if self._ctx is not None:
            self._ctx.free()
        self._ctx = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        # At interpreter shutdown the GL bindings may be torn down already.
        with contextlib.suppress(Exception):
            self.close()

    # -- rendering ------------------------------------------------------------------------------------------
    def set_pose(self, q: np.ndarray) -> None:
        """Move the robot to joint angles ``q`` and update MuJoCo's kinematics."""
        q = self.robot.check_q(q)
        if q.ndim != 1:
            raise InputError(f"render one configuration at a time; got q of shape {q.shape}")
        self.data.qpos[self._qpos_index] = q
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_camlight(self.model, self.data)  # light poses, which mjv_updateScene reads

    def render(
        self, q: np.ndarray, T_cam_base: np.ndarray, intrinsics: Intrinsics | None = None, robot: bool = True
    ) -> RenderResult:
        """Colour, mask, depth and per-pixel link of the robot at ``q`` seen from ``T_cam_base``.

        ``intrinsics`` (the renderer's own by default) may be any camera of the same image size: a zoomed crop
        camera (``Intrinsics.crop``) renders a close view at full resolution for what a frame of its size costs.
        ``robot=False`` draws the same scene without the robot, its tool and any other arm (an empty mask): what
        a camera sees where there is no robot to find.
        """
        if self._con is None:
            raise RuntimeError("render() called after close()")
        T_cam_base = check_transform(T_cam_base)
        draw = self._draw
        if intrinsics is not None:
            if intrinsics.size != self.intrinsics.size:
                raise InputError(
                    f"this renderer draws {self.intrinsics.width}x{self.intrinsics.height} images; a "
                    f"{intrinsics.width}x{intrinsics.height} camera needs a renderer of that size"
                )
            draw = _square_pixel_intrinsics(intrinsics)
            if draw.size != self._draw.size:
                raise InputError("a camera with another pixel aspect ratio needs a renderer of its own")
        self.set_pose(q)
        self._check_camera_outside_robot(q, T_cam_base)
        mj = self._mj
        self._ctx.make_current()
        if not robot:  # a group MuJoCo does not draw (3-5 are hidden by default), for this frame only
            self.model.geom_group[self._robot_geoms] = HIDDEN_GROUP
        try:
            mj.mjv_updateScene(
                self.model, self.data, self._option, None, self._camera, mj.mjtCatBit.mjCAT_ALL, self._scene
            )
        finally:
            self.model.geom_group[self._robot_geoms] = self._robot_groups
        self._set_gl_camera(T_cam_base, draw)
        flags = self._scene.flags
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = False
        flags[mj.mjtRndFlag.mjRND_IDCOLOR] = False
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._con)
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mj.mjtRndFlag.mjRND_IDCOLOR] = True
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._seg, None, self._rect, self._con)
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = False
        flags[mj.mjtRndFlag.mjRND_IDCOLOR] = False

        # GL rows run bottom-up.
        rgb = self._rgb[::-1].copy()
        depth = _linear_depth(self._zbuf[::-1])
        seg = self._seg[::-1].astype(np.int32)
        segid = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)  # 0 is background, else scene geom + 1
        lut = np.full(self._scene.ngeom + 1, -1, dtype=np.int16)
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.objtype == mj.mjtObj.mjOBJ_GEOM and g.segid >= 0:
                lut[g.segid + 1] = self._geom_link[g.objid]
        link = lut[np.clip(segid, 0, self._scene.ngeom)]
        depth[segid == 0] = np.inf  # only the sky is drawn there, and the sky is not a surface
        if self._draw.width != self.intrinsics.width:
            size = (self.intrinsics.width, self.intrinsics.height)
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_LINEAR)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
            link = cv2.resize(link, size, interpolation=cv2.INTER_NEAREST_EXACT)
        return RenderResult(rgb=rgb, mask=link >= 0, depth=depth, link=link)

    def _set_gl_camera(self, T_cam_base: np.ndarray, k: Intrinsics) -> None:
        """Put MuJoCo's GL camera exactly at the pinhole camera ``k``: pose, principal point and focal length."""
        T_base_cam = invert_transform(T_cam_base)
        R, eye = T_base_cam[:3, :3], T_base_cam[:3, 3]
        # OpenCV pixel centres are integers, so the image spans -0.5 .. W-0.5 (GL: pixel i spans i .. i+1).
        left = (-0.5 - k.cx) / k.fx
        right = (k.width - 0.5 - k.cx) / k.fx
        top = (k.cy + 0.5) / k.fy  # GL's y points up, OpenCV's down
        bottom = -(k.height - 0.5 - k.cy) / k.fy
        for cam in self._scene.camera:
            cam.pos[:] = eye
            cam.forward[:] = R[:, 2]
            cam.up[:] = -R[:, 1]
            cam.frustum_near = NEAR
            cam.frustum_far = FAR
            cam.frustum_center = NEAR * (left + right) / 2  # the half-width follows from the aspect ratio
            cam.frustum_width = NEAR * (right - left) / 2
            cam.frustum_top = NEAR * top
            cam.frustum_bottom = NEAR * bottom
            cam.orthographic = 0

    def link_around_camera(self, q: np.ndarray, T_cam_base: np.ndarray) -> int | None:
        """The index of the robot's frame whose link (its convex hull) holds the camera at pose q, or None."""
        eye = invert_transform(T_cam_base)[:3, 3]
        R, p = self.robot.frame_poses(q)
        for index, (A, b) in self._hulls.items():
            if np.all(A @ (R[index].T @ (eye - p[index])) + b < 0):
                return index
        return None

    def camera_inside_robot(self, poses: tuple[np.ndarray, np.ndarray], T_cam_base: np.ndarray) -> np.ndarray:
        """For many poses at once (``Robot.frame_poses`` of ``(N, n_joints)``): whether a link holds the camera."""
        eye = invert_transform(T_cam_base)[:3, 3]
        R, p = poses
        inside = np.zeros(len(p), dtype=bool)
        for index, (A, b) in self._hulls.items():
            local = np.einsum("nji,nj->ni", R[:, index], eye - p[:, index])  # R.T @ (eye - p), per pose
            inside |= np.all(local @ A.T + b < 0, axis=-1)
        return inside

    def _check_camera_outside_robot(self, q: np.ndarray, T_cam_base: np.ndarray) -> None:
        index = self.link_around_camera(q, T_cam_base)
        if index is not None:
            eye = invert_transform(T_cam_base)[:3, 3]
            raise InputError(
                f"the camera at {np.round(eye, 3).tolist()} m (robot base frame) is inside the robot's "
                f"{self.robot.chain.frames[index].name}: move it further away"
            )


def _linear_depth(zbuf: np.ndarray) -> np.ndarray:
    """MuJoCo's reversed-Z depth buffer (1 at near, 0 at far) -> z in metres; inf where nothing was drawn."""
    d = zbuf.astype(np.float64)
    with np.errstate(divide="ignore"):
        z = NEAR * FAR / (NEAR + d * (FAR - NEAR))
    z = np.where(d <= 0.0, np.inf, z)
    return z.astype(np.float32)


def _square_pixel_intrinsics(k: Intrinsics) -> Intrinsics:
    if abs(k.fx - k.fy) <= 1e-9 * k.fy:
        return k
    width = max(1, round(k.width * k.fy / k.fx))
    sx = width / k.width
    return Intrinsics(fx=k.fx * sx, fy=k.fy, cx=(k.cx + 0.5) * sx - 0.5, cy=k.cy, width=width, height=k.height)


def _link_hulls(robot: Robot, config: SceneConfig) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Convex hull (A, b with A x + b <= 0 inside) of each link's visual meshes, in the link frame."""
    hulls = {}
    for link, vertices in link_vertices(robot, config.face_budget).items():
        hull = ConvexHull(vertices)
        hulls[robot.chain.index(link)] = (hull.equations[:, :3], hull.equations[:, 3])
    return hulls
