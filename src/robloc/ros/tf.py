"""A bag's TF tree (``/tf`` and ``/tf_static``) and the transform between two of its frames at a time: where a
recording's own calibration says the robot's base was in the camera (``robloc dataset import --bag --tf-frames``).
Static transforms hold at every time; a moving one is taken from its sample nearest in time (within a tolerance).
"""

from __future__ import annotations

from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from robloc.errors import InputError
from robloc.ros.messages import stamp_ns

TF_TOPICS = ("/tf", "/tf_static")
TF_TOLERANCE_S = 0.1


class TfGap(InputError):
    """A moving transform has no sample close enough in time."""


@dataclass
class TfTree:
    """Edges parent -> child, each a list of (time ns, 4x4 child pose in the parent) sorted by time; static
    edges have one sample at time None."""

    edges: dict[tuple[str, str], list[tuple[int | None, np.ndarray]]] = field(default_factory=lambda: defaultdict(list))

    def add(self, parent: str, child: str, t_ns: int | None, T: np.ndarray) -> None:
        self.edges[(parent.lstrip("/"), child.lstrip("/"))].append((t_ns, T))

    def frames(self) -> list[str]:
        return sorted({f for edge in self.edges for f in edge})

    def lookup(self, target: str, source: str, t_ns: int, tolerance_s: float = TF_TOLERANCE_S) -> np.ndarray:
        """``T_target_source``: the pose of frame ``source`` in frame ``target`` at ``t_ns``."""
        target, source = target.lstrip("/"), source.lstrip("/")
        neighbours = defaultdict(list)
        for parent, child in self.edges:
            neighbours[parent].append((child, (parent, child), False))
            neighbours[child].append((parent, (parent, child), True))
        # breadth-first from target to source; each step's transform maps the next frame into the current one
        previous: dict[str, tuple[str, tuple[str, str], bool] | None] = {target: None}
        queue = deque([target])
        while queue and source not in previous:
            frame = queue.popleft()
            for nxt, edge, inverted in neighbours[frame]:
                if nxt not in previous:
                    previous[nxt] = (frame, edge, inverted)
                    queue.append(nxt)
        if source not in previous:
            raise InputError(
                f"the bag's TF has no chain from {target!r} to {source!r} (its frames: {', '.join(self.frames())})"
            )
        T = np.eye(4)
        frame = source
        while previous[frame] is not None:
            before, edge, inverted = previous[frame]
            step = self._at(edge, t_ns, tolerance_s)  # the child's pose in the parent
            T = (np.linalg.inv(step) if inverted else step) @ T
            frame = before
        return T

    def _at(self, edge: tuple[str, str], t_ns: int, tolerance_s: float) -> np.ndarray:
        samples = self.edges[edge]
        static = [T for t, T in samples if t is None]
        if static:
            return static[-1]
        times = np.array([t for t, _ in samples])
        i = int(np.argmin(np.abs(times - t_ns)))
        if abs(int(times[i]) - t_ns) > tolerance_s * 1e9:
            raise TfGap(f"TF {edge[0]} -> {edge[1]} has no sample within {tolerance_s:g} s of t = {t_ns / 1e9:.3f} s")
        return samples[i][1]


def read_tf(bag) -> TfTree:
    """Every transform of the bag's ``/tf`` (timed) and ``/tf_static`` (for all times) topics."""
    tree = TfTree()
    for topic in TF_TOPICS:
        if topic not in bag.topics:
            continue
        for _, msg, _ in bag.messages(topic):
            for ts in msg.transforms:
                tr, rot = ts.transform.translation, ts.transform.rotation
                T = np.eye(4)
                try:
                    T[:3, :3] = Rotation.from_quat([rot.x, rot.y, rot.z, rot.w]).as_matrix()
                except ValueError:
                    raise InputError(
                        f"{bag.path}: {topic} holds a transform {ts.header.frame_id} -> {ts.child_frame_id} whose "
                        "rotation is not a quaternion (all zeros?)"
                    ) from None
                T[:3, 3] = [tr.x, tr.y, tr.z]
                t = None if topic == "/tf_static" else stamp_ns(ts.header)
                tree.add(str(ts.header.frame_id), str(ts.child_frame_id), t, T)
    for samples in tree.edges.values():
        samples.sort(key=lambda s: -1 if s[0] is None else s[0])
    if not tree.edges:
        raise InputError(f"{bag.path} has no /tf or /tf_static transforms")
    return tree
