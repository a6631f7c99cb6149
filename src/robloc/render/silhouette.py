"""The robot's silhouette in any pinhole camera, rasterised on the CPU from its meshes: what render-and-compare
checks an answer with (``robloc.refine``).

MuJoCo renders the whole scene (colours, lights, the scene's clutter) and costs a GL context and tens of
milliseconds a frame; a silhouette needs only which pixels the robot covers, for many candidate poses an image,
at a close look's resolution. The visual meshes, decimated to a small triangle budget (a few thousand: edges
within a fraction of a pixel at 160 px a side), are moved by the forward kinematics, projected, and filled one
triangle at a time with OpenCV's convex-polygon fill in fixed point (sub-pixel vertices). No depth test is
needed: a silhouette is the union of every triangle in front of the camera. Of a closed surface the triangles
facing the camera alone cover it (those facing away lie behind them), so of each link whose meshes show it (drawn alone
from 14 directions, its front faces cover what all do) only those are filled: about half the fill's work.
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np

from robloc.camera import Intrinsics, look_at, transform_points
from robloc.robots import Robot, load_robot
from robloc.robots.meshes import visual_meshes

FACE_BUDGET = 4000  # the visual meshes' triangle budget (``robots.meshes`` decimates to it once, and caches it)
# ... then their vertices are merged on a grid of this share of the robot's reach (1 cm on a UR5): a silhouette
# needs the outline to a pixel, not the surface's detail, and the fill's cost is per triangle
CLUSTER_SHARE = 0.012
NEAR_M = 0.02  # triangles with a vertex nearer the camera than this are left out (no clipping)
SUPERSAMPLE = 2  # the fill is drawn this many times finer per axis, then averaged into coverage
_SHIFT = 4  # fixed-point bits for the fill: vertices at 1/16 pixel
# a link's back faces are left out where, drawn alone from each of 14 directions (the axes and the diagonals),
# its front faces cover at least this IoU of what all its faces do (a closed, consistently wound surface)
CULL_MIN_IOU = 0.99


class SilhouetteRenderer:
    """One robot's meshes, ready to be drawn as a silhouette: vertices in their links' frames, triangles."""

    def __init__(self, robot: Robot, face_budget: int = FACE_BUDGET, cluster_share: float = CLUSTER_SHARE):
        import trimesh  # only a renderer loads meshes

        cell = cluster_share * robot.reach
        verts, frames, faces, offset = [], [], [], 0
        for vm in visual_meshes(robot, face_budget):
            mesh = trimesh.load(vm.file)
            v, f = _clustered(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, np.int64), cell)
            verts.append(v)
            frames.append(np.full(len(v), robot.chain.index(vm.link)))
            faces.append(f + offset)
            offset += len(v)
        self.robot = robot
        self.local = np.concatenate(verts)  # (V, 3) in each vertex's link frame
        self.frames = np.concatenate(frames)  # (V,) chain frame index
        self.faces = np.concatenate(faces)  # (F, 3)
        # (F,): its link's back faces may be left out (its meshes together closed: CULL_MIN_IOU)
        link_of_face = self.frames[self.faces[:, 0]]
        self.cullable = np.zeros(len(self.faces), bool)
        for link in np.unique(link_of_face):
            mine = link_of_face == link
            self.cullable[mine] = _front_faces_cover(self.local, self.faces[mine])

    def vertices_cam(self, q: np.ndarray, T_cam_base: np.ndarray) -> np.ndarray:
        """Every mesh vertex (V, 3) in the camera frame for joint angles ``q`` (n_joints,) and ``T_cam_base``."""
        R, p = self.robot.frame_poses(np.asarray(q, dtype=np.float64))
        base = np.einsum("vij,vj->vi", R[self.frames], self.local) + p[self.frames]
        return base @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]

    def render(self, q: np.ndarray, T_cam_base: np.ndarray, camera: Intrinsics) -> np.ndarray:
        """The robot's silhouette (H, W) bool in ``camera``: the pixels it covers at least half of."""
        return self.coverage(self.vertices_cam(q, T_cam_base), camera) >= 0.5

    def coverage(self, vertices_cam: np.ndarray, camera: Intrinsics, supersample: int = SUPERSAMPLE) -> np.ndarray:
        """The share (H, W) float32 of each pixel of ``camera`` the robot covers, from mesh vertices already in
        the camera frame (``vertices_cam``): drawn ``supersample`` times finer, then averaged, over the pixels
        around the robot only (a big image costs what the robot's box costs)."""
        n = max(1, int(supersample))
        out = np.zeros((camera.height, camera.width), np.float32)
        front = vertices_cam[vertices_cam[:, 2] > NEAR_M]
        if not len(front):
            return out
        u = camera.fx * front[:, 0] / front[:, 2] + camera.cx
        v = camera.fy * front[:, 1] / front[:, 2] + camera.cy
        u0, v0 = max(0, int(np.floor(u.min()))), max(0, int(np.floor(v.min())))
        u1, v1 = min(camera.width, int(np.ceil(u.max())) + 1), min(camera.height, int(np.ceil(v.max())) + 1)
        if u1 <= u0 or v1 <= v0:
            return out
        w, h = u1 - u0, v1 - v0
        # the pixels u0..u1-1, v0..v1-1, each n x n finer
        fine = Intrinsics(camera.fx * n, camera.fy * n, (camera.cx - u0 + 0.5) * n - 0.5,
                          (camera.cy - v0 + 0.5) * n - 0.5, w * n, h * n)  # fmt: skip
        drawn = self.draw(vertices_cam, fine).astype(np.float32)
        out[v0:v1, u0:u1] = drawn.reshape(h, n, w, n).mean((1, 3)) if n > 1 else drawn
        return out

    def draw(self, vertices_cam: np.ndarray, camera: Intrinsics) -> np.ndarray:
        """The triangles' fill (H, W) uint8 in ``camera`` (every pixel a triangle touches: a little fat at its
        edges, which ``coverage`` draws finer to undo), from mesh vertices already in the camera frame."""
        return _fill(vertices_cam, self.faces, camera, self.cullable)


def _fill(vertices_cam: np.ndarray, faces: np.ndarray, camera: Intrinsics, cullable: np.ndarray | bool) -> np.ndarray:
    """Every pixel (H, W) uint8 of ``camera`` the triangles ``faces`` touch, those ``cullable`` that face away
    from the camera left out."""
    out = np.zeros((camera.height, camera.width), np.uint8)
    z = vertices_cam[:, 2]
    zs = np.maximum(z, NEAR_M)
    u = camera.fx * vertices_cam[:, 0] / zs + camera.cx
    v = camera.fy * vertices_cam[:, 1] / zs + camera.cy
    tri_u, tri_v = u[faces], v[faces]  # (F, 3)
    keep = (z[faces] > NEAR_M).all(1)
    # only triangles that reach into the image (pixel centres at 0 .. size - 1)
    keep &= (tri_u.max(1) >= -0.5) & (tri_u.min(1) <= camera.width - 0.5)
    keep &= (tri_v.max(1) >= -0.5) & (tri_v.min(1) <= camera.height - 0.5)
    if np.any(cullable):  # a triangle faces the camera where its normal (the winding's) points toward it
        a, b, c = (vertices_cam[faces[:, i]] for i in range(3))
        keep &= ~np.asarray(cullable) | ((np.cross(b - a, c - a) * a).sum(1) < 0)
    if not keep.any():
        return out
    # far outside the image a vertex is pulled in (a fill of a huge triangle is still exact inside it)
    lim = 8.0 * max(camera.width, camera.height)
    pts = np.stack([np.clip(tri_u[keep], -lim, lim), np.clip(tri_v[keep], -lim, lim)], -1)
    pts = np.round(pts * (1 << _SHIFT)).astype(np.int32)
    for tri in pts:
        cv2.fillConvexPoly(out, tri, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return out


def _front_faces_cover(vertices: np.ndarray, faces: np.ndarray, size: int = 64) -> bool:
    """Whether the triangles ``faces`` (of one link's meshes) that face the camera cover what all of them do (IoU
    >= CULL_MIN_IOU), drawn alone from each of 14 directions: true of a closed, consistently wound surface, false
    of an open one or one wound inside out, whose back faces must then be drawn too."""
    if not len(faces):
        return False
    used = np.unique(faces)
    vertices, faces = vertices[used], np.searchsorted(used, faces)
    centre = (vertices.min(0) + vertices.max(0)) / 2
    radius = max(float(np.linalg.norm(vertices - centre, axis=1).max()), 1e-6)
    camera = Intrinsics(size, size, (size - 1) / 2, (size - 1) / 2, size, size)  # 90 deg across, the mesh inside
    axes = np.eye(3)
    diagonals = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / np.sqrt(3)
    for d in np.concatenate([axes, -axes, diagonals]):
        cam = transform_points(look_at(centre + 3 * radius * d, centre), vertices)
        every, front = _fill(cam, faces, camera, False) > 0, _fill(cam, faces, camera, True) > 0
        union = (every | front).sum()
        if union and (every & front).sum() / union < CULL_MIN_IOU:
            return False
    return True


def _clustered(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """A mesh simplified by vertex clustering: vertices in one ``cell``-sized grid cell merged into their mean,
    triangles that collapse (two corners in one cell) or repeat dropped. Keeps the outline to about a cell."""
    keys = np.floor(vertices / cell).astype(np.int64)
    _, index, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    index = index.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, index, vertices)
    merged /= counts[:, None]
    f = index[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return merged, f[np.sort(first)]


@cache
def silhouette_renderer(name: str, face_budget: int = FACE_BUDGET) -> SilhouetteRenderer:
    """The silhouette renderer of robot ``name``, built once per process."""
    return SilhouetteRenderer(load_robot(name), face_budget)
