"""Pinhole camera geometry, the one definition used by rendering, labels, training and inference.

Convention (OpenCV): camera x right, y down, z forward, metres; pixel (0, 0) is the centre of the top-left
pixel. Transforms are named by their frames: ``T_cam_base`` maps points in the robot base frame to the camera
frame, ``p_cam = T_cam_base @ p_base``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from robloc.errors import InputError, RoblocWarning
from robloc.fileio import read_text

# libfreenect2's default IR intrinsics of the Kinect V2, the camera the paper recorded with.
_KINECT_V2 = dict(fx=365.456, fy=365.456, cx=254.878, cy=205.395, width=512, height=424)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a rectified image (no distortion)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"focal length {name}={value} must be a positive number of pixels")
        for name in ("cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"principal point {name}={getattr(self, name)} must be finite")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InputError(f"image {name}={value} must be a positive whole number of pixels")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def kinect_v2(cls) -> Intrinsics:
        """The paper's camera at its native 512x424."""
        return cls(**_KINECT_V2)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resampled to ``width`` x ``height`` (e.g. the network's 256x212).

        Pixel centres move with the resampling: the image edge (-0.5) stays the image edge.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    def crop(self, box: np.ndarray | tuple[float, float, float, float], size: int | tuple[int, int]) -> Intrinsics:
        """The virtual camera whose ``size`` image is exactly ``box`` = (u0, v0, u1, v1) of this one.

        Same centre and orientation (so 3D points keep their camera-frame coordinates), focal lengths scaled and
        the principal point shifted: a zoom. The box is in pixel-edge coordinates (the whole image is
        (-0.5, -0.5, W - 0.5, H - 0.5)); it may reach outside the image (the crop then sees what this camera
        did not). A pixel maps between the two by ``robloc.warp.canonical_warp``.
        """
        u0, v0, u1, v1 = (float(x) for x in box)
        if not (u1 > u0 and v1 > v0) or not all(math.isfinite(x) for x in (u0, v0, u1, v1)):
            raise InputError(f"a crop box must have u1 > u0 and v1 > v0, got {[u0, v0, u1, v1]}")
        w, h = (size, size) if isinstance(size, int) else size
        sx, sy = w / (u1 - u0), h / (v1 - v0)
        return Intrinsics(
            fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx - u0) * sx - 0.5, cy=(self.cy - v0) * sy - 0.5,
            width=w, height=h,
        )  # fmt: skip

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(..., 3)`` -> pixels ``(..., 2)``; points at or behind the camera give NaN."""
        p_cam = np.asarray(p_cam, dtype=np.float64)
        _check_last_dim(p_cam, 3, "p_cam")
        z = p_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_safe = np.where(z > 1e-9, z, np.nan)
            u = self.fx * p_cam[..., 0] / z_safe + self.cx
            v = self.fy * p_cam[..., 1] / z_safe + self.cy
        return np.stack([u, v], axis=-1)

    def unproject(self, px: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` and depths ``(...)`` (z, metres) -> camera-frame points ``(..., 3)``."""
        px = np.asarray(px, dtype=np.float64)
        _check_last_dim(px, 2, "px")
        z = np.asarray(depth, dtype=np.float64)
        x = (px[..., 0] - self.cx) / self.fx * z
        y = (px[..., 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=-1)

    def in_image(self, px: np.ndarray) -> np.ndarray:
        """Whether pixels ``(..., 2)`` fall inside the image (NaN counts as outside)."""
        px = np.asarray(px, dtype=np.float64)
        u, v = px[..., 0], px[..., 1]
        with np.errstate(invalid="ignore"):
            return (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Intrinsics:
        try:
            return cls(**{k: d[k] for k in ("fx", "fy", "cx", "cy", "width", "height")})
        except KeyError as e:
            raise InputError(f"intrinsics lack {e.args[0]!r}; need fx, fy, cx, cy, width, height") from None
        except TypeError as e:
            raise InputError(f"intrinsics are malformed: {e}") from None

    # -- camera_info YAML ---------------------------------------------------------------------------------
    @classmethod
    def from_yaml(cls, path: str | Path) -> Intrinsics:
        """Read a ROS ``camera_info`` YAML (as written by ``camera_calibration``, ROS 1 or ROS 2 field
        names) or an OpenCV FileStorage YAML with ``camera_matrix``/``K`` and the image size."""
        path = Path(path)
        text = read_text(path, "intrinsics file")
        try:
            d = _load_camera_yaml(text)
        except yaml.YAMLError as e:
            raise InputError(f"intrinsics file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
        if not isinstance(d, dict):
            raise InputError(f"intrinsics file {path} holds no camera_info mapping")
        try:
            return _intrinsics_from_camera_info(d)
        except InputError as e:
            raise InputError(f"intrinsics file {path}: {e}") from None

    def to_yaml(self, path: str | Path, camera_name: str = "camera") -> None:
        """Write a ROS ``camera_info`` YAML (no distortion: images are rectified)."""
        fx, fy, cx, cy = self.fx, self.fy, self.cx, self.cy
        d = {
            "image_width": self.width,
            "image_height": self.height,
            "camera_name": camera_name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]},
            "projection_matrix": {
                "rows": 3,
                "cols": 4,
                "data": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            },
        }
        Path(path).write_text(yaml.safe_dump(d, sort_keys=False, default_flow_style=None))


def pixels_to_json(px: np.ndarray, digits: int = 3) -> list[list[float | None]]:
    """Pixels (K, 2) as JSON lists, ``None`` where a point had no pixel (behind the camera)."""
    return [[None if not np.isfinite(v) else round(float(v), digits) for v in row] for row in np.asarray(px)]


def _check_last_dim(a: np.ndarray, n: int, name: str) -> None:
    if a.ndim == 0 or a.shape[-1] != n:
        raise InputError(f"{name} must have shape (..., {n}), got {a.shape}")


class _OpenCVLoader(yaml.SafeLoader):
    """SafeLoader that also reads OpenCV FileStorage's ``!!opencv-matrix`` tags."""


def _opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict[str, Any]:
    return loader.construct_mapping(node, deep=True)


_OpenCVLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix)


def _load_camera_yaml(text: str) -> Any:
    if text.lstrip().startswith("%YAML:1.0"):  # OpenCV's directive is not valid YAML 1.1
        text = text.split("\n", 1)[1] if "\n" in text else ""
    return yaml.load(text, Loader=_OpenCVLoader)


def _matrix_values(value: Any, name: str, count: int) -> list[float]:
    data = value.get("data") if isinstance(value, dict) else value
    if not isinstance(data, (list, tuple)) or len(data) != count:
        raise InputError(f"{name} must hold {count} numbers")
    try:
        return [float(x) for x in data]
    except (TypeError, ValueError):
        raise InputError(f"{name} must hold numbers") from None


def _first(d: dict[str, Any], *names: str) -> Any:
    for n in names:
        if n in d:
            return d[n]
    return None


def _intrinsics_from_camera_info(d: dict[str, Any]) -> Intrinsics:
    width = _first(d, "image_width", "width")
    height = _first(d, "image_height", "height")
    if width is None or height is None:
        raise InputError("no image size (image_width and image_height)")
    if all(k in d for k in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (d[k] for k in ("fx", "fy", "cx", "cy"))
    else:
        K = _first(d, "camera_matrix", "K", "k", "cameraMatrix")
        if K is None:
            raise InputError("no camera matrix (camera_matrix, K, or fx/fy/cx/cy)")
        k = _matrix_values(K, "camera_matrix", 9)
        fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    dist = _first(d, "distortion_coefficients", "D", "d", "dist_coeffs")
    data = dist.get("data") if isinstance(dist, dict) else dist
    distorted = False
    if isinstance(data, (list, tuple)):
        try:
            distorted = any(abs(float(x)) > 1e-12 for x in data)
        except (TypeError, ValueError):
            raise InputError("distortion coefficients must be numbers") from None
    P = _first(d, "projection_matrix", "P", "p")
    if distorted and P is not None:  # rectified images follow the projection matrix, not K
        p = _matrix_values(P, "projection_matrix", 12)
        fx, fy, cx, cy = p[0], p[5], p[2], p[6]
    elif distorted:
        warnings.warn(
            "the camera has lens distortion; robloc assumes rectified images: undistort them first",
            RoblocWarning,
            stacklevel=3,
        )
    try:
        return Intrinsics(fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), width=width, height=height)
    except (TypeError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"camera values are not numbers: {e}") from None


def square_box(box: np.ndarray, scale: float = 1.0, min_side: float = 1.0) -> np.ndarray:
    """The square (u0, v0, u1, v1) with ``box``'s centre and ``scale`` times its longer side (at least
    ``min_side``)."""
    u0, v0, u1, v1 = np.asarray(box, dtype=np.float64)
    side = max(min_side, scale * max(u1 - u0, v1 - v0))
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    return np.array([cu - side / 2, cv - side / 2, cu + side / 2, cv + side / 2])


def points_box(px: np.ndarray) -> np.ndarray | None:
    """The pixel-edge box (u0, v0, u1, v1) around the finite pixels ``(N, 2)``, or None where there are none."""
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    px = px[np.isfinite(px).all(-1)]
    if not len(px):
        return None
    return np.array([px[:, 0].min() - 0.5, px[:, 1].min() - 0.5, px[:, 0].max() + 0.5, px[:, 1].max() + 0.5])


# A focus box's sides are at least this share of the longer side of the box around all the keypoints: about a
# third of the robot, the wrist's housings and the forearm's end with room around them.
FOCUS_MIN_SHARE = 0.3


def focus_box(px: np.ndarray, chosen: tuple[int, ...], min_share: float = FOCUS_MIN_SHARE) -> np.ndarray | None:
    """The box (u0, v0, u1, v1) around the keypoints ``chosen`` of ``px`` (K, 2), each side grown about its
    centre to at least ``min_share`` times the longer side of the box around all of them: where a close look
    zooms in on part of a robot (the wrist's keypoints, close together), its training crops and inference's
    take the part's box the same way. None where no chosen keypoint is finite."""
    part, whole = points_box(np.asarray(px)[list(chosen)]), points_box(px)
    if part is None:
        return None
    least = min_share * max(whole[2] - whole[0], whole[3] - whole[1])
    u0, v0, u1, v1 = part
    du, dv = max(0.0, least - (u1 - u0)) / 2, max(0.0, least - (v1 - v0)) / 2
    return np.array([u0 - du, v0 - dv, u1 + du, v1 + dv])


# -- extrinsics ---------------------------------------------------------------------------------------------
def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """``T_cam_base`` (4, 4) of a camera at ``eye`` looking at ``target`` (both in the base frame, metres).

    ``up`` is the world direction that appears up in the image; ``roll`` (radians) turns the camera about its
    viewing axis (positive: the image's right side dips towards the image's bottom).
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    forward = target - eye
    dist = np.linalg.norm(forward)
    if not np.isfinite(dist) or dist < 1e-9:
        raise InputError(f"camera eye {eye.tolist()} and target {target.tolist()} must differ")
    z = forward / dist
    x = np.cross(z, up)  # image right = forward x up (y is down)
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`: any right vector will do
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
    R_base_cam = np.stack([x, y, z], axis=1)
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = R_base_cam
    T_base_cam[:3, 3] = eye
    return invert_transform(T_base_cam)


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Points ``(..., N, 3)`` in frame b -> frame a, with ``T_a_b`` (4, 4) or ``(..., 4, 4)``."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    p_b = np.asarray(p_b, dtype=np.float64)
    return np.einsum("...ij,...nj->...ni", T_a_b[..., :3, :3], p_b) + T_a_b[..., None, :3, 3]


def check_transform(T: Any, name: str = "T_cam_base") -> np.ndarray:
    """Validate a rigid transform (4x4, finite, orthonormal rotation) and return it as float64."""
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a 4x4 matrix of numbers") from None
    if T.shape != (4, 4):
        raise InputError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} holds NaN or infinite values")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError(f"{name} rotation is not a proper rotation matrix")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(f"{name} last row must be [0, 0, 0, 1]")
    return T
