"""Frames per second of the renderer (RGB + mask + depth per frame), and where the time goes.

    .venv/bin/python benchmarks/render_speed.py [--frames 200] [--robot ur5]

Prints ms/frame and frames/s at 256x212 and 512x424 for the default scene (decimated meshes, no shadows), then
the same frame with the vendor meshes as they come and with shadows on, and a split of one frame into its parts.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from robloc.camera import Intrinsics, look_at
from robloc.render import Renderer, SceneConfig
from robloc.render.sample import orbit_eye
from robloc.robots import load_robot
from robloc.system import cpu_name


def workload(robot, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    lo, hi = np.maximum(robot.joint_limits[:, 0], -np.pi), np.minimum(robot.joint_limits[:, 1], np.pi)
    qs = rng.uniform(lo, hi, (n, 6))
    cams = []
    for _ in range(n):
        target = np.array([0, 0, 0.3 * robot.reach]) + rng.uniform(-0.2, 0.2, 3)
        cams.append(look_at(orbit_eye(target, rng.uniform(0, 360), rng.uniform(5, 60), rng.uniform(1.2, 3.0)), target))
    return qs, cams


def time_frames(renderer: Renderer, qs, cams) -> float:
    for q, T in zip(qs[:5], cams[:5], strict=True):  # warm up
        renderer.render(q, T)
    t0 = time.perf_counter()
    for q, T in zip(qs, cams, strict=True):
        renderer.render(q, T)
    return (time.perf_counter() - t0) / len(qs)


def split_one_frame(r: Renderer, q, T, repeats: int = 50) -> dict[str, float]:
    mj = r._mj
    flags = r._scene.flags
    parts = {}

    def clock(name, fn):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        parts[name] = (time.perf_counter() - t0) / repeats * 1000

    clock("kinematics + camera check", lambda: (r.set_pose(q), r._check_camera_outside_robot(q, T)))
    clock(
        "scene update",
        lambda: mj.mjv_updateScene(r.model, r.data, r._option, None, r._camera, mj.mjtCatBit.mjCAT_ALL, r._scene),
    )
    r._set_gl_camera(T)

    def shaded():
        mj.mjr_render(r._rect, r._scene, r._con)
        mj.mjr_readPixels(r._rgb, r._zbuf, r._rect, r._con)

    def segmentation():
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = flags[mj.mjtRndFlag.mjRND_IDCOLOR] = True
        mj.mjr_render(r._rect, r._scene, r._con)
        mj.mjr_readPixels(r._seg, None, r._rect, r._con)
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = flags[mj.mjtRndFlag.mjRND_IDCOLOR] = False

    clock("shaded pass + read colour and depth", shaded)
    clock("segmentation pass + read ids", segmentation)
    clock("whole frame (render())", lambda: r.render(q, T))
    parts["decoding + flips (rest)"] = parts["whole frame (render())"] - sum(
        v for k, v in parts.items() if k != "whole frame (render())"
    )
    return parts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--robot", default="ur5")
    args = parser.parse_args()
    robot = load_robot(args.robot)
    qs, cams = workload(robot, args.frames)
    print(f"robloc render benchmark: {robot.name}, {args.frames} random poses and cameras")
    print(
        f"CPU: {cpu_name()}, {os.cpu_count()} cores; MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}, "
        f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')}"
    )
    kinect = Intrinsics.kinect_v2()
    rows = [
        ("256x212, default scene", kinect.scaled(256, 212), SceneConfig(), False),
        ("512x424, default scene", kinect, SceneConfig(), False),
        ("256x212, vendor meshes as they come", kinect.scaled(256, 212), SceneConfig(face_budget=10**7), False),
        ("256x212, shadows on", kinect.scaled(256, 212), SceneConfig(), True),
    ]
    for label, intr, scene, shadows in rows:
        with Renderer(robot, intr, scene) as r:
            if shadows:
                r._scene.flags[r._mj.mjtRndFlag.mjRND_SHADOW] = True
                for i in range(r.model.nlight):
                    r.model.light_castshadow[i] = True
            n = args.frames if not shadows and scene.face_budget < 10**6 else max(20, args.frames // 4)
            dt = time_frames(r, qs[:n], cams[:n])
            faces = sum(int(r.model.mesh_facenum[i]) for i in range(r.model.nmesh))
            print(f"  {label:40s} {dt * 1000:6.1f} ms/frame  {1 / dt:6.1f} frames/s  ({faces} robot triangles)")
    with Renderer(robot, kinect.scaled(256, 212)) as r:
        print("one 256x212 frame, by part (ms):")
        for name, ms in split_one_frame(r, qs[0], cams[0]).items():
            print(f"  {name:40s} {ms:6.2f}")


if __name__ == "__main__":
    main()
