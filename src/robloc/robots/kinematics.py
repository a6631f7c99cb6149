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
        key = (type(like), like.dtype, getattr(like, "device", None))
        if key not in self._consts:
            torch = _torch_if_tensor(like)
            consts = []
            for f in self.frames:
                # the origin's rotation and offset, and with a joint the origin times its axis's cross-product
                # matrix K and K^2 (Rodrigues: R_o exp(q K) = R_o + sin q R_o K + (1 - cos q) R_o K^2)
                K = _skew(f.axis) if f.axis is not None else None
                R_o = f.R_parent_frame
                arrays = [R_o, f.p_parent_frame] + ([R_o @ K, R_o @ K @ K] if K is not None else [])
                if torch is not None:
                    arrays = [torch.as_tensor(a, dtype=like.dtype, device=like.device) for a in arrays]
                else:
                    arrays = [np.asarray(a, dtype=like.dtype) for a in arrays]
                # what a step may skip: an origin without a turn, or without an offset
                consts.append((*arrays, bool(np.array_equal(R_o, np.eye(3))),
                               not np.any(f.p_parent_frame)))  # fmt: skip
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
        sin, one_minus_cos = xp.sin(q)[..., None, None], 1 - xp.cos(q)[..., None, None]
        Rs: list[Any] = []
        ps: list[Any] = []
        for f, c in zip(self.frames, consts, strict=True):
            R_o, p_o, plain_turn, no_offset = c[0], c[1], c[-2], c[-1]
            if f.joint >= 0:  # the origin's turn, then the joint's about its axis
                R_o = R_o + sin[..., f.joint, :, :] * c[2] + one_minus_cos[..., f.joint, :, :] * c[3]
                plain_turn = False
            if f.parent < 0:
                R = R_o + 0 * q[..., :1, None]  # broadcast the constant root pose to q's batch shape
                p = p_o + 0 * q[..., :1]
            else:
                R_par, p_par = Rs[f.parent], ps[f.parent]
                R = R_par if plain_turn else R_par @ R_o
                p = p_par if no_offset else p_par + (R_par @ p_o[..., None])[..., 0]
            Rs.append(R)
            ps.append(p)
        return xp.stack(Rs, -3), xp.stack(ps, -2)


def _skew(a: np.ndarray) -> np.ndarray:
    x, y, z = a
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _torch_if_tensor(x: Any) -> Any:
    """The torch module if ``x`` is a tensor, else None (torch is only imported when it is already in use)."""
    if type(x).__module__.startswith("torch"):
        import torch

        return torch
    return None
