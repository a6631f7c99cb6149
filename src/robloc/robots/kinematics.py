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
        """The chain's constant matrices as arrays of ``like``'s library, dtype and device (cached)."""
        torch = _torch_if_tensor(like)
        key = (type(like), str(like.dtype), str(getattr(like, "device", "cpu")))
        if key not in self._consts:
            consts = []
            for f in self.frames:
                K = _skew(f.axis) if f.axis is not None else None
                arrays = [f.R_parent_frame, f.p_parent_frame] + ([K, K @ K] if K is not None else [])
                if torch is not None:
                    arrays = [torch.as_tensor(a, dtype=like.dtype, device=like.device) for a in arrays]
                else:
                    arrays = [np.asarray(a, dtype=like.dtype) for a in arrays]
                consts.append(arrays)
            self._consts[key] = tuple(consts)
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
        consts = self._constants(q)
        Rs: list[Any] = []
        ps: list[Any] = []
        for f, c in zip(self.frames, consts, strict=True):
            R_o, p_o = c[0], c[1]
            if f.parent < 0:
                R = R_o + 0 * q[..., :1, None]  # broadcast the constant root pose to q's batch shape
                p = p_o + 0 * q[..., :1]
            else:
                R_par, p_par = Rs[f.parent], ps[f.parent]
                R = R_par @ R_o
                p = p_par + (R_par @ p_o[..., None])[..., 0]
            if f.joint >= 0:  # Rodrigues: rotation by q about the joint axis
                K, K2 = c[2], c[3]
                angle = q[..., f.joint, None, None]
                R = R @ (xp.sin(angle) * K + (1 - xp.cos(angle)) * K2 + _eye_like(K, xp))
            Rs.append(R)
            ps.append(p)
        return xp.stack(Rs, -3), xp.stack(ps, -2)


def _skew(a: np.ndarray) -> np.ndarray:
    x, y, z = a
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _eye_like(K: Any, xp: Any) -> Any:
    if xp is np:
        return np.eye(3, dtype=K.dtype)
    return xp.eye(3, dtype=K.dtype, device=K.device)


def _torch_if_tensor(x: Any) -> Any:
    """The torch module if ``x`` is a tensor, else None (torch is only imported when it is already in use)."""
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    return None
