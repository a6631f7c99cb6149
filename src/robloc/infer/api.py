"""The public API (``robloc.infer.api``): load a model, give it photos from any calibrated camera, get the robot back.

>>> loc = Localiser.load("runs/freecam")
>>> p = loc.predict("photo.jpg", intrinsics=Intrinsics.from_yaml("camera.yaml"))
>>> p.robot_type, p.base_cam, p.keypoints_cam, p.keypoints_px, p.mask

The network was trained for one camera (its ``model.json`` says which: the Kinect V2 model at 256x212). A
user's image is warped into that canonical camera first: both are pinhole cameras at the same place looking
the same way, so the warp is a scale and a shift per axis, padding with grey where the user's field of view
is smaller. The 3D answers are then already in the user's camera frame; pixels and the mask are mapped back
into the user's image.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from robloc.camera import Intrinsics, focus_box, pixels_to_json, square_box
from robloc.errors import InputError, RoblocError
from robloc.fit import FIT_ITERATIONS, FitResult, Observation, TooFewKeypoints, fit_candidates
from robloc.images import check_intrinsics, read_image, reduced, reduction
from robloc.infer.onnx import _cached_onnx, _onnx_session, _part_sessions, graph_parts
from robloc.infer.quality import answer_features
from robloc.infer.settings import PRESETS, InferenceSettings, read_settings
from robloc.infer.stages import (
    CloseLook,
    Found,
    box_of,
    cut_share,
    find_robot,
    grown_box,
    look_at_boxes,
    look_closely,
    search_boxes,
    shifted_boxes,
    surest,
    tiled_mask,
    types_at_boxes,
    voted,
    with_distal,
)
from robloc.model import load_model
from robloc.model.fold import fold_batch_norms
from robloc.refine import Evidence, RefineSettings, refine
from robloc.render.silhouette import silhouette_renderer
from robloc.robots import load_robot
from robloc.warp import unwarp_mask, warp_image
from robloc.weights import WEIGHTS_DIR, model_folder, read_model_json, shipped_model_dir, stage_folders


@dataclass
class Prediction:
    """What the model says about one image; arrays in the user's camera frame (metres) and pixels.

    ``keypoints_cam``, ``base_cam`` and ``keypoints_px`` are the kinematic fit's (``robloc.fit``): a robot the
    chain can actually make, with ``joint_angles`` and ``T_cam_base``; the network's own guesses are kept in
    ``raw_keypoints_cam`` and ``raw_keypoints_px``. Without given joint angles, the robot's gauge joints are 0 (a
    UR's q1 and q6) and the base gauge joint's turn (a UR's shoulder pan) is in ``T_cam_base`` (keypoints cannot
    tell them apart; see ``robloc.fit``). With ``fit=False`` the
    fitted fields are the raw ones and ``joint_angles`` / ``T_cam_base`` / ``fit_residual_px`` are None; so they are
    when the network gives too few keypoints in front of the camera to fit.

    ``robot_found`` False: the finder saw no robot. ``robot_type`` is then None, the mask empty and every
    position NaN (``to_json`` writes nulls); nothing is invented.
    """

    robot_type: str | None
    type_probs: dict[str, float]
    mask: np.ndarray  # (H, W) bool, at the input image's resolution
    base_cam: np.ndarray  # (3,)
    keypoints_cam: np.ndarray  # (K, 3), base first
    keypoints_px: np.ndarray  # (K, 2) in the user's image
    keypoint_names: list[str]
    time_ms: float
    intrinsics: Intrinsics
    intrinsics_assumed: bool  # no intrinsics given: the canonical field of view was assumed
    keypoint_confidence: np.ndarray  # (K,) in [0, 1] (1 for networks that do not say)
    raw_keypoints_cam: np.ndarray  # (K, 3) the network's output
    raw_keypoints_px: np.ndarray  # (K, 2)
    joint_angles: np.ndarray | None = None  # (n_joints,) radians
    T_cam_base: np.ndarray | None = None  # (4, 4): base frame -> camera frame
    fit_residual_px: float | None = None  # RMS reprojection error of the fit: large means do not trust it
    joint_angles_given: bool = False
    robot_type_given: bool = False  # the user said which robot it is; ``type_probs`` are still the network's
    source: str | None = None
    robot_found: bool = True
    box: np.ndarray | None = None  # (4,) u0, v0, u1, v1: the close look's crop in the user's image (two stages)
    # render and compare (``refine=True``; ``robloc.refine``): the answer's own silhouette (H, W) bool, often a
    # better mask than the close look's; one quality score in (0, 1] (larger: the image explains the answer
    # better; low answers are the ones to drop); which keypoints (K,) the answer explains
    silhouette: np.ndarray | None = None
    quality: float | None = None
    trusted_keypoints: np.ndarray | None = None
    # how far off the fitted joints are likely to be, their mean error in metres, from what the answer itself shows
    # (the model's ``error_model``: ``robloc.infer.quality``); None without a fit or without an error model
    expected_error_m: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def in_camera(self, intrinsics: Intrinsics) -> Prediction:
        """The same answer in pixels of ``intrinsics``, the same camera at another resolution (the 3D does not
        change): a photo looked at reduced, answered in its own pixels."""
        sx, sy = intrinsics.width / self.intrinsics.width, intrinsics.height / self.intrinsics.height
        scale = np.array([sx, sy])

        def px(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else (np.asarray(a, dtype=np.float64).reshape(-1, 2) + 0.5) * scale - 0.5

        def image(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            size = (intrinsics.width, intrinsics.height)
            return cv2.resize(a.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(a.dtype)

        box = None if self.box is None else px(self.box).reshape(4)
        return replace(self, mask=image(self.mask), keypoints_px=px(self.keypoints_px),
                       raw_keypoints_px=px(self.raw_keypoints_px), box=box, silhouette=image(self.silhouette),
                       intrinsics=intrinsics, extra=dict(self.extra))  # fmt: skip

    def to_json(self) -> dict[str, Any]:
        if not self.robot_found:
            return {
                "source": self.source,
                "robot_found": False,
                "robot_type": None,
                "type_probs": {k: round(v, 6) for k, v in self.type_probs.items()},
                "keypoint_names": list(self.keypoint_names),
                "mask_fraction": 0.0,
                "time_ms": round(self.time_ms, 3),
                "intrinsics": self.intrinsics.to_dict(),
                "intrinsics_assumed": self.intrinsics_assumed,
                **self.extra,
            }
        d = {
            "source": self.source,
            "robot_found": True,
            "robot_type": self.robot_type,
            "type_probs": {k: round(v, 6) for k, v in self.type_probs.items()},
            "base_cam": np.round(self.base_cam, 6).tolist(),
            "keypoint_names": list(self.keypoint_names),
            "keypoints_cam": np.round(self.keypoints_cam, 6).tolist(),
            "keypoints_px": pixels_to_json(self.keypoints_px),
            "keypoint_confidence": np.round(self.keypoint_confidence, 4).tolist(),
            "joint_angles": None if self.joint_angles is None else np.round(self.joint_angles, 6).tolist(),
            "joint_angles_given": self.joint_angles_given,
            "robot_type_given": self.robot_type_given,
            "T_cam_base": None if self.T_cam_base is None else np.round(self.T_cam_base, 6).tolist(),
            "T_cam_base_translation": None,
            "T_cam_base_quaternion_xyzw": None,
            "fit_residual_px": None if self.fit_residual_px is None else round(self.fit_residual_px, 3),
            "raw_keypoints_cam": np.round(self.raw_keypoints_cam, 6).tolist(),
            "raw_keypoints_px": pixels_to_json(self.raw_keypoints_px),
            "mask_fraction": round(float(self.mask.mean()), 6),
            "time_ms": round(self.time_ms, 3),
            "intrinsics": self.intrinsics.to_dict(),
            "intrinsics_assumed": self.intrinsics_assumed,
            "box": None if self.box is None else np.round(self.box, 2).tolist(),
            "quality": None if self.quality is None else round(self.quality, 4),
            "expected_error_m": None if self.expected_error_m is None else round(self.expected_error_m, 4),
            "trusted_keypoints": None if self.trusted_keypoints is None else self.trusted_keypoints.tolist(),
            "silhouette_fraction": None if self.silhouette is None else round(float(self.silhouette.mean()), 6),
            **self.extra,
        }
        if self.T_cam_base is not None:
            d["T_cam_base_translation"] = np.round(self.T_cam_base[:3, 3], 6).tolist()
            quat = Rotation.from_matrix(self.T_cam_base[:3, :3]).as_quat()
            d["T_cam_base_quaternion_xyzw"] = np.round(quat, 6).tolist()
        return d


def _bones(robots: list[str], keypoint_names: list[str]) -> list[tuple[int, int]]:
    """The keypoint skeleton of a model's robots (``Robot.bones``) as indices of the model's keypoints: the bones
    all its robots have, between keypoints the model has."""
    index = {name: k for k, name in enumerate(keypoint_names)}
    common = None
    for name in robots:
        robot = load_robot(name)
        named = {tuple(robot.keypoint_names[k] for k in bone) for bone in robot.bones}
        common = named if common is None else common & named
    return sorted(tuple(sorted((index[a], index[b]))) for a, b in common or () if a in index and b in index)


class Localiser:
    """A loaded model and everything needed to run it on images from any calibrated camera: one whole-frame
    network, or two stages (a whole-frame finder, then a close look at the robot: ``robloc.infer.stages``)."""

    def __init__(
        self,
        model: torch.nn.Module,
        backend: str = "torch",
        onnx_path: str | Path | None = None,
        close: torch.nn.Module | None = None,
        close_onnx_path: str | Path | None = None,
        settings: InferenceSettings | None = None,
        presets: dict[str, InferenceSettings] | None = None,
    ):
        # the networks run as eval-mode copies with their batch norms folded into their convolutions (the same
        # function, about a tenth less CPU time: ``robloc.model.fold``); the modules given are left as they are
        self.model = fold_batch_norms(model)
        # how the model answers (``robloc.infer.settings``): its model.json's presets, and the one in use
        base = settings if settings is not None else InferenceSettings()
        self.presets = dict(presets) if presets else {name: base.preset(name) for name in PRESETS}
        self.settings = base
        self.config = model.config
        self.close = fold_batch_norms(close) if close is not None else None
        # a close look loaded alone (a cropnet run): each image is taken as its crop, e.g. crop data sets
        self.close_alone = close is None and getattr(model, "takes_camera", False)
        self.canonical = Intrinsics.from_dict(self.config.intrinsics)
        self.keypoint_names = list(self.config.keypoint_names)
        self.robots = list(self.config.robots)
        self.bones = _bones(self.robots, self.keypoint_names)
        if close is not None and (
            list(close.config.robots) != self.robots or list(close.config.keypoint_names) != self.keypoint_names
        ):
            raise InputError("the two stages were trained for different robots or keypoints")
        if backend not in ("torch", "onnx"):
            raise InputError(f"backend must be torch or onnx, got {backend!r}")
        self.backend = backend
        self._session = self._close_session = None
        self._close_parts: dict = {}  # the close look's graphs that compute less ("untyped", "type"), where found
        if backend == "onnx":
            self._session = _onnx_session(onnx_path)
            if close is not None:
                self._close_session = _onnx_session(close_onnx_path)
                self._close_parts = _part_sessions(close, close_onnx_path)

    @property
    def two_stage(self) -> bool:
        return self.close is not None

    @property
    def preset(self) -> str | None:
        """The name of the model's preset the settings in use are (``PRESETS``), None where they were changed."""
        return next((name for name, s in self.presets.items() if s == self.settings), None)

    @property
    def fast(self) -> bool:
        """Whether the localiser runs the model's speed setting (no search, no type vote)."""
        return self.two_stage and self.preset == "fast"

    @property
    def votes_on_type(self) -> bool:
        """Whether the last box is looked at again for the type vote: not by a model of one robot type."""
        return len(self.robots) > 1

    @property
    def distal(self) -> tuple[int, ...]:
        """The keypoints the wrist pass looks at again (the robot's distal ones), () where it is off."""
        return load_robot(self.robots[0]).distal_keypoints if self.settings.distal_pass else ()

    def use(self, preset: str) -> Localiser:
        """Run as the model's saved preset ``preset`` (``robloc.infer.settings.PRESETS``); returns the localiser."""
        if preset not in self.presets:
            raise InputError(f"no inference preset {preset!r} (known: {', '.join(self.presets)})")
        self.settings = self.presets[preset]
        return self

    def configure(self, **changes: Any) -> Localiser:
        """The settings in use with ``changes`` (``InferenceSettings`` field names); returns the localiser."""
        self.settings = self.settings.configured(**changes)
        return self

    def make_fast(self) -> Localiser:
        """The speed setting (the model's ``fast`` preset): the close look's passes alone (no search, no type
        vote), the type and the 3D a little worse; returns the localiser. A one-network model has nothing to
        leave out."""
        return self.use("fast")

    def make_refined(self, settings: RefineSettings | None = None) -> Localiser:
        """Render and compare after the fit (``robloc.refine``; the model's ``refined`` preset, with ``settings``
        for its comparison where given): every fitted answer checked against the image, with a quality score and
        its silhouette, and the close look's crop grown where it cut the robot (``grow_tries``); returns the
        localiser."""
        if not self.two_stage:
            raise InputError("render and compare needs a two-stage model (its close look's mask and crop)")
        self.use("refined")
        if settings is not None:
            self.configure(refine=settings)
        return self

    @classmethod
    def load(cls, path: str | Path, backend: str = "torch", fast: bool = False, refine: bool = False) -> Localiser:
        """A training run folder, a model folder (one network, or two stages: ``model.json`` naming a ``finder``
        and a ``close`` folder) or a shipped model's name; with ``backend="onnx"``, each network's ``model.onnx``
        (written by ``robloc export``) runs under onnxruntime. A shipped model has none: it is exported once into
        the cache (``~/.cache/robloc/onnx``). The settings are the model's own (its model.json's ``"inference"``
        presets: ``robloc.infer.settings``): ``fast``, the speed setting (``make_fast``); ``refine``, render and
        compare (``make_refined``)."""
        folder = model_folder(path)
        stages = stage_folders(folder)
        saved = read_model_json(folder)
        presets = {name: read_settings(saved, name) for name in PRESETS}
        if stages is None:
            model = load_model(folder)
            loc = cls(model, backend=backend, onnx_path=_onnx_file(model, folder, path, backend),
                      settings=presets["default"], presets=presets)  # fmt: skip
        else:
            finder, close = (load_model(f) for f in stages)
            loc = cls(
                finder, backend=backend, onnx_path=_onnx_file(finder, stages[0], path, backend), close=close,
                close_onnx_path=_onnx_file(close, stages[1], path, backend), settings=presets["default"],
                presets=presets,
            )  # fmt: skip
        if fast:
            loc.make_fast()
        return loc.make_refined() if refine else loc

    @classmethod
    def from_pretrained(
        cls, name: str = "default", backend: str = "torch", fast: bool = False, refine: bool = False
    ) -> Localiser:
        """The model shipped inside the package (no download): ``default`` is described in its MODEL_CARD.md."""
        return cls.load(shipped_model_dir(name), backend=backend, fast=fast, refine=refine)

    # -- the networks -----------------------------------------------------------------------------------------
    def user_intrinsics(self, rgb: np.ndarray, intrinsics: Intrinsics | None) -> tuple[Intrinsics, bool]:
        """The image's intrinsics (checked against its size; the canonical field of view where not given), and
        whether they were assumed."""
        h, w = rgb.shape[:2]
        if intrinsics is None:
            return self.canonical.scaled(w, h), True
        check_intrinsics(intrinsics, w, h)
        return intrinsics, False

    def preprocess(self, rgb: np.ndarray, intrinsics: Intrinsics | None) -> tuple[np.ndarray, Intrinsics, bool]:
        """(the finder's input (3, h, w) float32, the user's intrinsics, whether they were assumed)."""
        intrinsics, assumed = self.user_intrinsics(rgb, intrinsics)
        warped = warp_image(rgb, intrinsics, self.canonical)
        return warped.transpose(2, 0, 1).astype(np.float32) / 255.0, intrinsics, assumed

    def forward(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """The whole-frame network's outputs for a batch (B, 3, h, w) float32."""
        return _run(self.model, self._session, {"image": batch})

    def forward_close(self, crops: np.ndarray, cameras: np.ndarray, type_needed: bool = True) -> dict[str, np.ndarray]:
        """The close look's outputs for crops (B, 3, S, S) float32 and their cameras (B, 4): fx, fy, cx, cy.
        ``type_needed=False`` lets a close look with a type branch skip it under torch (its type logits are then
        the trunk's: for looks whose type is not read)."""
        return _run(self.close, self._close_session, {"image": crops, "camera": cameras}, type_needed)

    @property
    def _skips_type(self) -> bool:
        """Looks whose type is not read skip the close look's type branch: a torch close look that has one, or an
        onnx one with its "untyped" graph (``robloc.infer.onnx.CLOSE_PARTS``)."""
        if self._close_session is not None:
            return "untyped" in self._close_parts
        return getattr(self.close, "type_blocks", None) is not None

    def _untyped_close(self, crops: np.ndarray, cameras: np.ndarray) -> dict[str, np.ndarray]:
        if "untyped" in self._close_parts:
            return _run(self.close, self._close_parts["untyped"], {"image": crops, "camera": cameras})
        return self.forward_close(crops, cameras, type_needed=False)

    def close_types(self, crops: np.ndarray, cameras: np.ndarray) -> np.ndarray:
        """The close look's type logits (B, T) alone for crops and their cameras, as ``forward_close`` gives them;
        a close look with a type branch runs only what the branch reads (``CropNet.type_logits``; under onnx its
        "type" graph)."""
        if "type" in self._close_parts:
            return _run(self.close, self._close_parts["type"], {"image": crops})["type_logits"]
        if self._close_session is not None or "type" not in graph_parts(self.close):
            return self.forward_close(crops, cameras)["type_logits"]
        with torch.no_grad():
            image = torch.from_numpy(crops).contiguous(memory_format=torch.channels_last)
            return self.close.type_logits(image).float().numpy()

    # -- the public call --------------------------------------------------------------------------------------
    def predict(
        self,
        image: Any,
        intrinsics: Intrinsics | None = None,
        joint_angles: np.ndarray | None = None,
        fit: bool = True,
        robot: str | None = None,
    ) -> Prediction | list[Prediction | RoblocError]:
        """Predict for one image (a path, an (H, W, 3) uint8 array or a PIL image).

        ``joint_angles`` (radians, read from the robot's controller) make the fit solve only for ``T_cam_base``:
        marker-free hand-eye calibration from one image. ``fit=False`` skips the kinematic fit (raw network output).
        ``robot`` (one of the model's robot types) says which robot it is: the fit then uses that robot's
        kinematics whatever the network's type guess, which fixes the scale the image alone leaves open.

        One image: its ``Prediction``, or an ``InputError`` raised for bad input (see ``read_image``).
        A list of images: a list as long, holding a ``Prediction`` per good image and, in the place of a bad one,
        the ``RoblocError`` it raised (nothing is lost to one bad file; check with ``isinstance``).
        """
        if robot is not None and robot not in self.robots:  # a bad argument, not a bad image: raised once
            raise InputError(f"robot {robot!r} is not one this model knows ({', '.join(self.robots)})")
        if isinstance(image, (list, tuple)):
            results: list[Prediction | RoblocError] = []
            for im in image:
                try:
                    results.append(self.predict(im, intrinsics, joint_angles, fit, robot))
                except RoblocError as e:
                    results.append(e)
            return results
        t0 = time.perf_counter()
        rgb = read_image(image)
        h, w = rgb.shape[:2]
        factor = reduction(w, h)
        if factor == 1:
            p = self.answer(self.read(rgb, intrinsics, typed=robot is None), joint_angles, fit, robot)
        else:  # a photo too large to look at whole: reduced, the camera with it; the answer in its own pixels
            if intrinsics is not None:
                check_intrinsics(intrinsics, w, h)
            small = reduced(rgb, factor)
            k_small = None if intrinsics is None else intrinsics.scaled(small.shape[1], small.shape[0])
            p = self.answer(self.read(small, k_small, typed=robot is None), joint_angles, fit, robot)
            p = p.in_camera(intrinsics if intrinsics is not None else p.intrinsics.scaled(w, h))
            p.extra["reduced_to"] = [small.shape[1], small.shape[0]]
        p.source = str(image) if isinstance(image, (str, Path)) else None
        p.time_ms = (time.perf_counter() - t0) * 1000
        return p

    def read(
        self,
        rgb: np.ndarray,
        intrinsics: Intrinsics | None = None,
        box: np.ndarray | None = None,
        typed: bool = True,
        type_branch: bool = True,
    ) -> Reading:
        """What the networks say about one (H, W, 3) uint8 image, before any fit (``predict`` = ``read`` then
        ``answer``; evaluation calls them apart, to fit one reading several ways). ``box`` (u0, v0, u1, v1 in the
        user's image; two stages only) replaces the finder's box: evaluation's true boxes show the finder's share.
        ``typed=False``: the type is known (``predict(robot=...)``), so the type vote's views are not looked at
        (they change the type's logits alone). ``type_branch=False``: no look reads the type at all (a tracked
        video frame, whose type is held from frames read whole): every pass skips the close look's type branch, no
        vote, and the reading's type logits are NaN."""
        return self._read(rgb, intrinsics, box, typed=typed and type_branch, type_branch=type_branch)[0]

    def gate_evidence(
        self, rgb: np.ndarray, intrinsics: Intrinsics | None = None
    ) -> tuple[Found, CloseLook, CloseLook] | None:
        """Two stages: what the "no robot" gate reads of one image, the gate itself left out: what the finder
        found, the first close look on its box and the last pass's look (None: the finder saw none). What the gate
        is chosen from (``robloc.pipeline.gate``)."""
        if self.close is None:
            raise InputError("the gate's evidence needs a two-stage model")
        return self._read(rgb, intrinsics, None, evidence_only=True)[1]

    def _read(
        self, rgb: np.ndarray, intrinsics: Intrinsics | None, box: np.ndarray | None, evidence_only: bool = False,
        typed: bool = True, type_branch: bool = True,
    ) -> tuple[Reading | None, tuple[Found, CloseLook, CloseLook] | None]:  # fmt: skip
        """``read``, and what the gate reads of it (None for one stage, a given box, or no robot found); with
        ``evidence_only`` the gate is left out, every robot the finder found is looked at through the passes, and
        only what the gate reads is answered (no reading: the type vote's views are not looked at)."""
        if self.close_alone:
            return self._read_as_crop(rgb, intrinsics), None
        s = self.settings
        given_box = box
        if box is not None and self.close is not None:  # the box given: the finder has nothing to say
            user, assumed = self.user_intrinsics(rgb, intrinsics)
            found = Found(True, np.asarray(box, dtype=np.float64), 0)
            logits = np.zeros(len(self.robots), np.float32)
        else:
            x, user, assumed = self.preprocess(rgb, intrinsics)
            out = self.forward(x[None])
            logits = out["type_logits"][0]
            raw = np.concatenate([out["base"][0][None], out["joints"][0]]).astype(np.float64)
            confidence = out.get("keypoint_confidence", np.ones((1, len(raw))))[0].astype(np.float64)
            raw_px = user.project(raw)
            if self.close is None:
                mask = unwarp_mask((out["mask_logits"][0, 0] > 0).astype(np.uint8), user, self.canonical)
                return Reading(user, assumed, True, logits, raw, raw_px, confidence, mask), None
            found = find_robot(out["mask_logits"][0, 0], raw_px, user, self.canonical, s.found_min_pixels)
        nothing = Reading(user, assumed, False, logits, None, None, None, None, None, found.mask_pixels)
        if not found.robot_found:
            return nothing, None
        box, look, first, size = found.box, None, None, self.close.config.input_size[0]
        passes = s.close_passes
        for n in range(passes):  # then again on the box the close look found
            # only the last pass's type is read (the type vote): the others may skip a type branch
            untyped = (n < passes - 1 or not type_branch) and self._skips_type
            network = self._untyped_close if untyped else self.forward_close
            look = self._look(network, rgb, user, box, size)
            if n == 0 and given_box is None:  # the finder's robot confirmed, then looked for inside its box
                first = look
                if not evidence_only and not self._confirms(found, look):
                    return nothing, None
                look, box = self._search(rgb, user, box, look, network)
            looked_at, box = box, box_of(look, user, self.bones, s.skeleton_band)
            if box is None:
                break
        if n < passes - 1 and self._skips_type and type_branch and not evidence_only:  # ended early: type it
            look = replace(look, type_logits=self._look(self.forward_close, rgb, user, looked_at, size).type_logits)
        evidence = None if first is None else (found, first, look)
        if evidence_only:
            return None, evidence
        if evidence is not None and not self._confirms_last(*evidence):
            return nothing, evidence  # a gate that reads the last pass's look
        look, looked_at = self._hold_robot(rgb, user, look, looked_at, size)
        # the last box again at other crop sizes and shifted (the looks vote on the type), and the wrist pass
        # (not where the type is known: ``typed``)
        boxes, scales = [], []
        if self.votes_on_type and typed and self._unsure_of_type(look):
            shifted = shifted_boxes(looked_at, s.close_view_shifts)
            boxes = [looked_at] * len(s.close_view_scales) + shifted
            scales = [*s.close_view_scales, *[s.box_scale] * len(shifted)]
        # the wrist pass's box is cut as its training crops were (``focus_box``)
        wrist = focus_box(look.keypoints_px, self.distal) if self.distal else None
        if wrist is not None:
            wrist_look = self._look(self.forward_close, rgb, user, wrist, size, s.distal_view_scale)
            look = with_distal(look, wrist_look, self.distal)
        if boxes:  # the type's views: their type alone (under torch the trunk's finer maps are skipped)
            types = types_at_boxes(self.close_types, rgb, user, boxes, size, tuple(scales), s.min_crop_side_px)
            look = voted(look, list(types))
        # the close view's type: it sees what tells a UR5 from a UR10 (none where no look read it)
        type_logits = look.type_logits if type_branch else np.full(len(self.robots), np.nan, np.float32)
        reading = Reading(user, assumed, True, type_logits, look.keypoints_cam, look.keypoints_px,
                          look.confidence, look.mask(user, s.mask_logit), look.box, found.mask_pixels,
                          look.keypoints_cam_by_type, look, type_views=len(boxes))  # fmt: skip
        if s.refine is not None and look.crop_logits is not None:  # what render and compare checks against
            reading.evidence = Evidence.from_crop(look.crop, look.crop_logits, rgb, user, s.refine)
        return reading, evidence

    def find(self, rgb: np.ndarray, intrinsics: Intrinsics | None = None) -> tuple[Found, Intrinsics]:
        """Two stages: what the finder alone says of one image (a robot or not, its box in the user's image), and
        the user's intrinsics (assumed where not given). What hard negatives are cut from
        (``robloc.pipeline.negatives``)."""
        if self.close is None:
            raise InputError("the finder alone needs a two-stage model")
        x, user, _ = self.preprocess(rgb, intrinsics)
        out = self.forward(x[None])
        raw = np.concatenate([out["base"][0][None], out["joints"][0]]).astype(np.float64)
        found = find_robot(out["mask_logits"][0, 0], user.project(raw), user, self.canonical,
                           self.settings.found_min_pixels)  # fmt: skip
        return found, user

    def first_look(self, rgb: np.ndarray, intrinsics: Intrinsics | None = None) -> tuple[Found, CloseLook] | None:
        """Two stages: what the finder found and the close look on its box, before the gate confirms the robot
        (None: the finder saw none)."""
        if self.close is None:
            raise InputError("a first close look needs a two-stage model")
        found, user = self.find(rgb, intrinsics)
        if not found.robot_found:
            return None
        return found, self._look(self.forward_close, rgb, user, found.box, self.close.config.input_size[0])

    def fine_mask(self, rgb: np.ndarray, reading: Reading, logit: float | None = None) -> np.ndarray | None:
        """The robot's mask (H, W) bool in the user's image, looked at closer than the answer's: the reading's last
        crop cut into the squares of the settings' ``calibration_mask_tiles`` (``search_boxes``), each looked at by
        the close look (one batch, the type branch skipped), their logits' mean (each weighted away from its
        tile's sides) above ``logit`` (``tiled_mask``);
        without tiles, the last look's own pixels above it. ``logit``: the settings' ``calibration_mask_logit``,
        else ``mask_logit``. The reading's own mask where it has no close look's logits; None where it found no
        robot. What ``robloc calibrate`` refines the camera's pose against."""
        if not reading.robot_found:
            return None
        s = self.settings
        if logit is None:
            logit = s.mask_logit if s.calibration_mask_logit is None else s.calibration_mask_logit
        look = reading.look
        if look is None or look.crop_logits is None:
            return reading.mask
        if not s.calibration_mask_tiles:
            return look.mask(reading.user, logit)
        boxes = search_boxes(look.box, s.calibration_mask_tiles)
        network = self._untyped_close if self._skips_type else self.forward_close
        looks = look_at_boxes(network, rgb, reading.user, boxes, self.close.config.input_size[0],
                              (1.0,) * len(boxes), s.min_crop_side_px)  # fmt: skip
        return tiled_mask(looks, reading.user, logit)

    def _look(
        self, network: Any, rgb: np.ndarray, user: Intrinsics, box: np.ndarray, size: int, scale: float | None = None
    ) -> CloseLook:
        """The close look (``network``) on the crop around ``box``, its square grown ``scale`` times (the
        settings' ``box_scale`` where not given), as the settings cut crops."""
        scale = self.settings.box_scale if scale is None else scale
        return look_closely(network, rgb, user, box, size, scale, self.settings.min_crop_side_px)

    def _confirms(self, found: Found, look: CloseLook) -> bool:
        """Whether the first close ``look`` on the finder's box confirms its robot (the settings' ``gate``; a gate
        that reads the last pass's look answers for the first look's part here, and the rest once the passes are
        done)."""
        return self.settings.gate.sees_robot(found, look)

    def _confirms_last(self, found: Found, first: CloseLook, last: CloseLook) -> bool:
        """Whether a gate that reads the last pass's look confirms the robot with it (True for any other)."""
        gate = self.settings.gate
        return not gate.reads_last or gate.sees_robot(found, first, last)

    def _search(
        self, rgb: np.ndarray, user: Intrinsics, box: np.ndarray, look: CloseLook, network: Any = None
    ) -> tuple[CloseLook, np.ndarray]:
        """The first close ``look``, on the finder's ``box``, and that box; if it is unsure (``search_below``), the
        surest of it and the looks inside the box (``search_boxes``, one batch of ``network``, the close look by
        default) and the box that one looked at."""
        s = self.settings
        if float(look.confidence.mean()) >= s.search_below or not s.search_tiles:
            return look, box
        boxes = search_boxes(box, s.search_tiles)
        network = network or self.forward_close
        scales = (s.box_scale,) * len(boxes)
        size = self.close.config.input_size[0]
        looks = [look, *look_at_boxes(network, rgb, user, boxes, size, scales, s.min_crop_side_px)]
        best = surest(looks, s.search_max_edge)
        return looks[best], [box, *boxes][best]

    def _unsure_of_type(self, look: CloseLook) -> bool:
        """Whether the type vote looks again (the settings' ``type_vote_below``: the last pass's surest type less
        probable than that; always where it is None)."""
        below = self.settings.type_vote_below
        return below is None or float(softmax(look.type_logits).max()) < below

    def _hold_robot(
        self, rgb: np.ndarray, user: Intrinsics, look: CloseLook, box: np.ndarray, size: int
    ) -> tuple[CloseLook, np.ndarray]:
        """A crop that holds the robot: while the ``look``'s mask runs into its crop's sides (``grown_box``), up to
        ``grow_tries`` looks at the crop grown there, each kept where it cuts the robot less and the close look is at
        least as sure of its keypoints; the look and the box
        it looked at (the square crop, as the next looks cut it)."""
        s = self.settings
        for _ in range(s.grow_tries):
            grown = grown_box(look, user, s.grow_share, s.grow_edge, s.grow_keypoint_edge)
            if grown is None:
                break
            wider = self._look(self.forward_close, rgb, user, grown, size, 1.0)
            edge = s.grow_keypoint_edge
            if cut_share(wider, user, edge) >= cut_share(look, user, edge) or (
                wider.confidence.mean() < look.confidence.mean()
            ):
                break
            # the looks after this one (the type vote's) grow their crops from a box as the passes' were cut
            look, box = wider, square_box(grown, 1.0 / s.box_scale)
        return look, box

    def _read_as_crop(self, rgb: np.ndarray, intrinsics: Intrinsics | None) -> Reading:
        """A close look alone on the whole image (its square, not grown): the crop data it was trained on."""
        h, w = rgb.shape[:2]
        if intrinsics is None:
            raise InputError("a close-look model alone needs the image's intrinsics (its crop camera)")
        check_intrinsics(intrinsics, w, h)
        whole = np.array([-0.5, -0.5, w - 0.5, h - 0.5])

        def network(crops: np.ndarray, cameras: np.ndarray) -> dict[str, np.ndarray]:
            return _run(self.model, self._session, {"image": crops, "camera": cameras})

        look = self._look(network, rgb, intrinsics, whole, self.config.input_size[0], 1.0)
        return Reading(intrinsics, False, True, look.type_logits, look.keypoints_cam, look.keypoints_px,
                       look.confidence, look.mask(intrinsics, self.settings.mask_logit), look.box,
                       keypoints_cam_by_type=look.keypoints_cam_by_type)  # fmt: skip

    def answer(
        self,
        reading: Reading,
        joint_angles: np.ndarray | None = None,
        fit: bool = True,
        robot: str | None = None,
        start: FitResult | None = None,
        iterations: int | None = None,
    ) -> Prediction:
        """The ``Prediction`` from a ``read``: the robot type, and the kinematic fit unless ``fit=False``. With
        ``start`` (a fit of the same robot type: the previous frame's, in a video), the fit follows one solution
        from it instead of its starts (``robloc.fit.fit_candidates``), for at most ``iterations`` steps (None: the
        settings' ``fit_iterations`` from the starts with the angles unknown, else the fit's own)."""
        r = reading
        if not r.robot_found:
            return self._nothing(r, joint_angles, robot)
        if robot is None and not np.all(np.isfinite(r.type_logits)):
            raise InputError("this reading read no type (read(type_branch=False)): say which robot it is (robot=)")
        probs = softmax(r.type_logits)
        robot_type = robot or self.robots[int(probs.argmax())]
        raw_cam = r.keypoints_as(self.robots.index(robot_type))  # depths in the type's metres
        kp_cam, kp_px, q, T, residual = raw_cam, r.keypoints_px, None, None, None
        silhouette = quality = trusted = expected = None
        if fit:
            try:
                refined = None
                s = self.settings
                if s.refine is not None and r.evidence is not None:
                    obs = self.observation(r, self.robots.index(robot_type), with_mask=True)
                    refined = refine(load_robot(robot_type), obs, r.user, r.evidence, q=joint_angles,
                                     settings=s.refine)  # fmt: skip
                    result = refined.fit
                else:  # from the robot's starts, or from ``start`` alone
                    obs = self.observation(r, self.robots.index(robot_type))
                    if iterations is None:
                        free = joint_angles is None and start is None
                        iterations = s.fit_iterations if free else FIT_ITERATIONS
                    result = fit_candidates(load_robot(robot_type), obs, r.user, q=joint_angles, iterations=iterations,
                                            outline_weight=s.outline_weight, start=start)[0]  # fmt: skip
                kp_cam, kp_px, q, T, residual = (
                    result.keypoints_cam, result.keypoints_px, result.q, result.T_cam_base, result.residual_px,
                )  # fmt: skip
                if refined is not None:
                    quality, trusted = refined.quality, refined.trusted
                    silhouette = silhouette_renderer(robot_type).render(q, T, r.user)
                if s.error_model is not None:
                    size = (r.user.width, r.user.height)
                    features = answer_features(residual, r.box, size, r.confidence, float(probs.max()), T)
                    expected = s.error_model.expected_error_m(features)
            except TooFewKeypoints:  # the raw output stands, marked unfitted
                pass
        return Prediction(
            robot_type=robot_type,
            type_probs={name: float(p) for name, p in zip(self.robots, probs, strict=True)},
            mask=r.mask,
            base_cam=kp_cam[0],
            keypoints_cam=kp_cam,
            keypoints_px=kp_px,
            keypoint_names=self.keypoint_names,
            time_ms=0.0,
            intrinsics=r.user,
            intrinsics_assumed=r.assumed,
            keypoint_confidence=r.confidence,
            raw_keypoints_cam=raw_cam,
            raw_keypoints_px=r.keypoints_px,
            joint_angles=q,
            T_cam_base=T,
            fit_residual_px=residual,
            joint_angles_given=joint_angles is not None,
            robot_type_given=robot is not None,
            box=r.box,
            silhouette=silhouette,
            quality=quality,
            trusted_keypoints=trusted,
            expected_error_m=expected,
        )

    def observation(self, r: Reading, type_index: int, with_mask: bool = False) -> Observation:
        """What the fit takes from a reading where a robot was found, its depths read as robot type
        ``type_index``'s; the mask with it when the fit weighs the outline (``outline_weight``) or ``with_mask``;
        a close look's keypoints discounted as outliers from a share of its crop's side (``fit_scale_of_crop``)."""
        s = self.settings
        mask = r.mask if s.outline_weight > 0 or with_mask else None
        scale = None if r.box is None else s.fit_scale_of_crop * float(r.box[2] - r.box[0])
        return Observation.from_network(r.keypoints_as(type_index), r.user, r.confidence, mask=mask, scale_px=scale)

    def _nothing(self, r: Reading, joint_angles: np.ndarray | None, robot: str | None) -> Prediction:
        """The answer for an image where the finder saw no robot: said so, nothing invented."""
        k = len(self.keypoint_names)
        probs = softmax(r.type_logits)
        return Prediction(
            robot_type=None,
            type_probs={name: float(p) for name, p in zip(self.robots, probs, strict=True)},
            mask=np.zeros((r.user.height, r.user.width), bool),
            base_cam=np.full(3, np.nan),
            keypoints_cam=np.full((k, 3), np.nan),
            keypoints_px=np.full((k, 2), np.nan),
            keypoint_names=self.keypoint_names,
            time_ms=0.0,
            intrinsics=r.user,
            intrinsics_assumed=r.assumed,
            keypoint_confidence=np.zeros(k),
            raw_keypoints_cam=np.full((k, 3), np.nan),
            raw_keypoints_px=np.full((k, 2), np.nan),
            joint_angles_given=joint_angles is not None,
            robot_type_given=robot is not None,
            robot_found=False,
            extra={"finder_mask_pixels": r.finder_mask_pixels},
        )


@dataclass
class Reading:
    """The networks' answer on one image before any fit, in the user's image and camera frame."""

    user: Intrinsics
    assumed: bool  # the intrinsics were assumed
    robot_found: bool
    type_logits: np.ndarray  # (T,)
    keypoints_cam: np.ndarray | None  # (K, 3)
    keypoints_px: np.ndarray | None  # (K, 2)
    confidence: np.ndarray | None  # (K,)
    mask: np.ndarray | None  # (H, W) bool
    box: np.ndarray | None = None  # the close look's crop (two stages)
    finder_mask_pixels: int | None = None  # two stages: what the finder's mask covered, in its camera
    # (T, K, 3): the keypoints in each type's metres (a close look whose depth depends on the type), else None
    keypoints_cam_by_type: np.ndarray | None = None
    look: CloseLook | None = None  # two stages: the last close look (its mask's logits, to choose a threshold on)
    evidence: Evidence | None = None  # what render and compare checks the answer against (``Localiser.refine``)
    type_views: int = 0  # two stages: how many more views voted on the type (0: the last pass's type stood)

    def keypoints_as(self, type_index: int) -> np.ndarray | None:
        """The keypoints (K, 3) in the camera frame with the depths of robot type ``type_index``: the network's
        own where its depths are in metres whatever the type."""
        if self.keypoints_cam_by_type is None:
            return self.keypoints_cam
        return self.keypoints_cam_by_type[type_index]


def _run(
    model: torch.nn.Module, session: Any, inputs: dict[str, np.ndarray], type_needed: bool = True
) -> dict[str, np.ndarray]:
    if session is not None:
        names = [o.name for o in session.get_outputs()]
        wanted = {i.name for i in session.get_inputs()}
        values = session.run(None, {k: v for k, v in inputs.items() if k in wanted})
        return dict(zip(names, values, strict=True))
    with torch.no_grad():
        args = [torch.from_numpy(inputs["image"]).contiguous(memory_format=torch.channels_last)]
        if getattr(model, "takes_camera", False):
            args.append(torch.from_numpy(inputs["camera"]))
        kwargs = {} if type_needed or getattr(model, "type_blocks", None) is None else {"type_needed": False}
        return {k: v.float().numpy() for k, v in model(*args, **kwargs).items()}


def _onnx_file(model: torch.nn.Module, folder: Path, path: str | Path, backend: str) -> Path | None:
    if backend != "onnx":
        return None
    onnx_path = folder / "model.onnx"
    if not onnx_path.is_file() and WEIGHTS_DIR in folder.resolve().parents:
        onnx_path = _cached_onnx(model, folder)
    if not onnx_path.is_file():
        raise InputError(f"{folder} has no model.onnx: write it with `robloc export --model {path}`")
    return onnx_path


def softmax(x: np.ndarray) -> np.ndarray:
    """Class probabilities from logits."""
    e = np.exp(x - x.max())
    return e / e.sum()
