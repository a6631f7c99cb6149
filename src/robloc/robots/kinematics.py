"""Forward kinematics of a serial tree of revolute and fixed joints, one definition for numpy and torch.

The same function runs on numpy arrays (data generation, labels) and torch tensors (training, model fitting,
batched and differentiable), so the two can never disagree: it only uses operations both libraries spell the
same way (``sin``, ``cos``, ``@``, broadcasting), and takes its constants in the input's dtype and device.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One frame of the tree, placed relative to its parent by a fixed origin and an optional revolute joint."""

    name: str
    parent: int  # index of the parent frame in the chain, -1 for the root
    R_parent_frame: np.ndarray  # (3, 3) joint origin rotation (URDF origin rpy)
    p_parent_frame: np.ndarray  # (3,) joint origin translation (URDF origin xyz)
    joint: int = -1  # index into q, -1 for a fixed joint
    axis: np.ndarray | None = None  # (3,) unit rotation axis in this frame, for revolute joints


@dataclass
class KinematicChain:
    """Frames in topological order (every parent before its children), the root's pose given in the output frame."""

    frames: list[Frame]
    n_joints: int
    _consts: dict[Any, tuple] = field(default_factory=dict, repr=False, compare=False)

    @property
    def frame_names(self) -> list[str]:
        return [f.name for f in self.frames]

    def index(self, name: str) -> int:
        return self.frame_names.index(name)

    def _constants(self, like: Any) -> tuple:
        """The chain's constants as arrays of ``like``'s library, dtype and device (cached): every frame's origin
        as a homogeneous transform (F, 4, 4), and for a frame with a joint its rotation block's ``R_o K`` and
        ``R_o K^2`` (K the axis's cross-product matrix; zero without a joint: Rodrigues, R_o exp(q K) = R_o +
        sin q R_o K + (1 - cos q) R_o K^2), which joint turns each frame (0 without one), and which frames hang
        from a fixed pose: those the joints do not move have theirs, and the first moving frame of a branch has
        that pose folded into its own constants, so neither needs a product in ``poses``."""
        key = (type(like), like.dtype, getattr(like, "device", None))
        if key not in self._consts:
            torch = _torch_if_tensor(like)
            F = len(self.frames)
            T_o, RK, RK2 = np.tile(np.eye(4), (F, 1, 1)), np.zeros((F, 4, 4)), np.zeros((F, 4, 4))
            fixed: list[np.ndarray | None] = []  # each frame's pose where no joint moves it, else None
            for i, f in enumerate(self.frames):
                T_o[i, :3, :3], T_o[i, :3, 3] = f.R_parent_frame, f.p_parent_frame
                if f.joint >= 0:
                    K = _skew(f.axis)
                    RK[i, :3, :3], RK2[i, :3, :3] = f.R_parent_frame @ K, f.R_parent_frame @ K @ K
                above = np.eye(4) if f.parent < 0 else fixed[f.parent]
                if above is not None:  # the parent's pose is a constant: folded in
                    T_o[i], RK[i], RK2[i] = above @ T_o[i], above @ RK[i], above @ RK2[i]
                fixed.append(T_o[i].copy() if above is not None and f.joint < 0 else None)
            arrays = [T_o, RK, RK2]
            if torch is not None:
                arrays = [torch.as_tensor(a, dtype=like.dtype, device=like.device) for a in arrays]
            else:
                arrays = [np.asarray(a, dtype=like.dtype) for a in arrays]
            joint = [max(f.joint, 0) for f in self.frames]
            # a frame's pose is its own constants where its parent's is fixed (folded in), or its parent's where
            # it neither turns nor moves
            own = [f.parent < 0 or fixed[f.parent] is not None for f in self.frames]
            same = [f.joint < 0 and bool(np.array_equal(T_o[i], np.eye(4))) for i, f in enumerate(self.frames)]
            self._consts[key] = (*arrays, joint, own, same)
        return self._consts[key]

    def poses(self, q: Any) -> tuple[Any, Any]:
        """Frame poses in the output frame for joint angles ``q`` ``(..., n_joints)``.

        Returns ``R`` ``(..., F, 3, 3)`` and ``p`` ``(..., F, 3)``, of q's type (numpy array or torch tensor).
        """
        torch = _torch_if_tensor(q)
        xp = torch if torch is not None else np
        if torch is None:
            q = np.asarray(q, dtype=np.result_type(np.asarray(q).dtype, np.float32))
        if q.shape[-1] != self.n_joints:
            raise ValueError(f"q must have shape (..., {self.n_joints}), got {tuple(q.shape)}")
        T_o, RK, RK2, joint, own, same = self._constants(q)
        # every frame relative to its parent at once (..., F, 4, 4): its origin, then its joint's turn (relative
        # to the base where the parent's pose is fixed)
        qf = q[..., joint]
        local = T_o + xp.sin(qf)[..., None, None] * RK + (1 - xp.cos(qf))[..., None, None] * RK2
        Ts: list[Any] = []
        for i, f in enumerate(self.frames):
            if own[i]:
                Ts.append(local[..., i, :, :])
            else:
                Ts.append(Ts[f.parent] if same[i] else Ts[f.parent] @ local[..., i, :, :])
        T = xp.stack(Ts, -3)
        return T[..., :3, :3], T[..., :3, 3]


def _skew(a: np.ndarray) -> np.ndarray:
    x, y, z = a
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _torch_if_tensor(x: Any) -> Any:
    """The torch module if ``x`` is a tensor, else None (torch is only imported when it is already in use)."""
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    return None
