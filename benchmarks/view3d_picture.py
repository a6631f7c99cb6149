"""The picture in docs/ros.md: what `robloc predict --rerun` puts in its 3D view, drawn with matplotlib for a few
frames of a data set (each frame's camera frustum, the fitted robot's meshes, the true keypoints' chain).

    .venv/bin/python benchmarks/view3d_picture.py --data out/model/test --frames 4 --out docs/figures/view3d.png
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import trimesh
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from robloc.dataset.format import Dataset
from robloc.infer import Localiser
from robloc.render.scene import linear_to_srgb
from robloc.robots import load_robot
from robloc.robots.meshes import visual_meshes


def frustum(ax, K, depth: float) -> None:
    corners = np.array([[-0.5, -0.5], [K.width - 0.5, -0.5], [K.width - 0.5, K.height - 0.5], [-0.5, K.height - 0.5]])
    rays = np.stack([(corners[:, 0] - K.cx) / K.fx, (corners[:, 1] - K.cy) / K.fy, np.ones(4)], 1) * depth
    for r in rays:
        ax.plot(*zip(np.zeros(3), r, strict=True), color="0.4", lw=0.8)
    ring = np.vstack([rays, rays[:1]])
    ax.plot(ring[:, 0], ring[:, 1], ring[:, 2], color="0.4", lw=0.8)


def robot_polys(name: str, q: np.ndarray, T: np.ndarray) -> tuple[list[np.ndarray], list]:
    robot = load_robot(name)
    R, t = robot.frame_poses(q)
    polys, colours = [], []
    for vm in visual_meshes(robot, 1500):
        mesh = trimesh.load_mesh(vm.file)
        i = robot.chain.index(vm.link)
        v = mesh.vertices @ R[i].T + t[i]
        v = v @ T[:3, :3].T + T[:3, 3]
        polys += list(v[mesh.faces])
        colours += [(*linear_to_srgb(vm.rgba[:3]), 0.6)] * len(mesh.faces)
    return polys, colours


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--model", default="default")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    data = Dataset(args.data)
    loc = Localiser.load(args.model)
    fig = plt.figure(figsize=(4 * args.frames, 8))
    for n, f in enumerate(data.frames[: args.frames]):
        rgb = data.rgb(f)
        p = loc.predict(rgb, data.intrinsics)
        ax_img = fig.add_subplot(2, args.frames, n + 1)
        ax_img.imshow(rgb)
        if p.robot_found:
            ax_img.plot(*p.keypoints_px.T, "o-", color="red", ms=3, lw=1)
        ax_img.plot(*data.intrinsics.project(f.keypoints_cam).T, "-", color="lime", lw=1)
        ax_img.set_title(f"frame {f.id}: {p.robot_type or 'no robot'} (truth {f.robot})", fontsize=9)
        ax_img.axis("off")
        ax = fig.add_subplot(2, args.frames, args.frames + n + 1, projection="3d")
        depth = float(np.max(f.keypoints_cam[:, 2])) * 1.1
        frustum(ax, data.intrinsics, depth)
        if p.robot_found and p.T_cam_base is not None:
            polys, colours = robot_polys(p.robot_type, p.joint_angles, p.T_cam_base)
            ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolor="none"))
        ax.plot(*f.keypoints_cam.T, "-o", color="green", ms=2, lw=1.5)
        pts = np.vstack([f.keypoints_cam, np.zeros((1, 3))])
        mid, half = pts.mean(0), np.ptp(pts, 0).max() / 2 + 0.1
        ax.set(xlim=(mid[0] - half, mid[0] + half), ylim=(mid[1] - half, mid[1] + half),
               zlim=(mid[2] - half, mid[2] + half), xlabel="x", ylabel="y", zlabel="z (forward)")  # fmt: skip
        ax.view_init(elev=-150, azim=-60)  # y points down in the camera frame: look from above and the side
        ax.tick_params(labelsize=6)
    fig.suptitle("the 3D view's content: camera frustum, fitted robot (meshes), true keypoints (green)", fontsize=11)
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
