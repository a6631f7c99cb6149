"""The public API: load a model, give it photos from any calibrated camera, get the robot back.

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

import copy
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from robloc.camera import Intrinsics, pixels_to_json
from robloc.errors import InputError, RenderBackendError, RoblocError
from robloc.fileio import atomic_path, cache_root, write_image, write_json
from robloc.fit import Observation, TooFewKeypoints, fit_robot
from robloc.model import WEIGHTS_DIR, load_model, model_folder, shipped_model_dir
from robloc.robots import load_robot
from robloc.system import cpu_name
from robloc.warp import unwarp_mask, warp_image

MAX_IMAGE_PIXELS = 50_000_000  # refuse larger images (a 8K photo has 33 M)
MIN_IMAGE_SIDE = 16


@dataclass
class Prediction:
    """What the model says about one image; arrays in the user's camera frame (metres) and pixels.

    ``keypoints_cam``, ``base_cam`` and ``keypoints_px`` are the kinematic fit's (``robloc.fit``): a robot the
    chain can actually make, with ``joint_angles`` and ``T_cam_base``; the network's own guesses are kept in
    ``raw_keypoints_cam`` and ``raw_keypoints_px``. Without given joint angles, q1 and q6 are 0 and the shoulder
    pan is in ``T_cam_base``'s yaw (keypoints cannot tell them apart; see ``robloc.fit``). With ``fit=False`` the
    fitted fields are the raw ones and ``joint_angles`` / ``T_cam_base`` / ``fit_residual_px`` are None; so they are
    when the network gives too few keypoints in front of the camera to fit (an image without a robot, say).
    """

    robot_type: str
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
    joint_angles: np.ndarray | None = None  # (6,) radians
    T_cam_base: np.ndarray | None = None  # (4, 4): base frame -> camera frame
    fit_residual_px: float | None = None  # RMS reprojection error of the fit: large means do not trust it
    joint_angles_given: bool = False
    robot_type_given: bool = False  # the user said which robot it is; ``type_probs`` are still the network's
    source: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = {
            "source": self.source,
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
            **self.extra,
        }
        if self.T_cam_base is not None:
            d["T_cam_base_translation"] = np.round(self.T_cam_base[:3, 3], 6).tolist()
            quat = Rotation.from_matrix(self.T_cam_base[:3, :3]).as_quat()
            d["T_cam_base_quaternion_xyzw"] = np.round(quat, 6).tolist()
        return d


def read_image(image: Any) -> np.ndarray:
    """A path, a PIL image or an (H, W, 3) uint8 array -> (H, W, 3) uint8 RGB.

    The network saw 8-bit colour photographs only, so anything else is refused with an ``InputError`` that
    says what it is, rather than guessed at: grey (one channel), an alpha channel (what is behind a transparent
    pixel?), 16-bit or float samples (which range is white?). Palette and CMYK images are colour and converted.
    """
    name = "the image"
    if isinstance(image, (str, Path)):
        path = Path(image)
        name = str(path)
        try:
            with Image.open(path) as im:
                if im.width * im.height > MAX_IMAGE_PIXELS:
                    raise InputError(f"{path} is {im.width}x{im.height}: larger than {MAX_IMAGE_PIXELS} pixels")
                image = _from_pil(im, str(path))
        except FileNotFoundError:
            raise InputError(f"{path} does not exist") from None
        except IsADirectoryError:
            raise InputError(f"{path} is a folder, not an image") from None
        except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as e:
            raise InputError(f"{path} is not a readable image ({str(e).splitlines()[0]})") from None
    elif isinstance(image, Image.Image):
        image = _from_pil(image, "the image")
    else:
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise InputError(f"an image array must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    h, w = image.shape[:2]
    if min(h, w) < MIN_IMAGE_SIDE:
        raise InputError(f"{name} is {w}x{h}: too small to find a robot in (at least {MIN_IMAGE_SIDE} px a side)")
    if h * w > MAX_IMAGE_PIXELS:
        raise InputError(f"{name} is {w}x{h}: larger than {MAX_IMAGE_PIXELS} pixels")
    return np.ascontiguousarray(image)


_REFUSED_MODES = {
    "1": "a black-and-white (1-bit) image",
    "L": "a grayscale image",
    "LA": "a grayscale image with alpha",
    "I": "a 32-bit integer (grey) image",
    "F": "a floating-point (grey) image",
    "RGBA": "an RGBA image (it has an alpha channel)",
    "RGBa": "an RGBA image (it has an alpha channel)",
    "PA": "a palette image with alpha",
    "La": "a grayscale image with alpha",
}


def _from_pil(im: Image.Image, name: str) -> np.ndarray:
    mode = im.mode
    if mode.startswith("I;16") or mode in ("RGB;16", "BGR;16"):
        what = "a 16-bit image"
    elif mode == "P" and "transparency" in im.info:
        what = "a palette image with transparency"
    else:
        what = _REFUSED_MODES.get(mode)
    if what is not None:
        raise InputError(
            f"{name} is {what} (mode {mode}): robloc needs 8-bit colour (RGB); convert it first, "
            "for example with PIL: Image.open(path).convert('RGB')"
        )
    im.load()  # decode it all: a truncated file fails here, not later
    return np.asarray(im.convert("RGB"))


class Localiser:
    """A loaded model and everything needed to run it on images from any calibrated camera."""

    def __init__(self, model: torch.nn.Module, backend: str = "torch", onnx_path: str | Path | None = None):
        self.model = model.eval()
        self.config = model.config
        self.canonical = Intrinsics.from_dict(self.config.intrinsics)
        self.keypoint_names = list(self.config.keypoint_names)
        self.robots = list(self.config.robots)
        if backend not in ("torch", "onnx"):
            raise InputError(f"backend must be torch or onnx, got {backend!r}")
        self.backend = backend
        self._session = None
        if backend == "onnx":
            self._session = _onnx_session(onnx_path)

    @classmethod
    def load(cls, path: str | Path, backend: str = "torch") -> Localiser:
        """A training run folder, a model folder or a shipped model's name; with ``backend="onnx"``, the
        folder's ``model.onnx`` (written by ``robloc export``) runs under onnxruntime. A shipped model has none:
        it is exported once into the cache (``~/.cache/robloc/onnx``)."""
        folder = model_folder(path)
        model = load_model(folder)
        onnx_path = None
        if backend == "onnx":
            onnx_path = folder / "model.onnx"
            if not onnx_path.is_file() and folder.resolve().parent == WEIGHTS_DIR:
                onnx_path = _cached_onnx(model, folder)
            if not onnx_path.is_file():
                raise InputError(f"{folder} has no model.onnx: write it with `robloc export --model {path}`")
        return cls(model, backend=backend, onnx_path=onnx_path)

    @classmethod
    def from_pretrained(cls, name: str = "default", backend: str = "torch") -> Localiser:
        """The model shipped inside the package (no download): ``default`` is described in its MODEL_CARD.md."""
        return cls.load(shipped_model_dir(name), backend=backend)

    # -- the network ----------------------------------------------------------------------------------------
    def preprocess(self, rgb: np.ndarray, intrinsics: Intrinsics | None) -> tuple[np.ndarray, Intrinsics, bool]:
        """(network input (3, h, w) float32, the user's intrinsics, whether they were assumed)."""
        h, w = rgb.shape[:2]
        assumed = intrinsics is None
        if intrinsics is None:
            intrinsics = self.canonical.scaled(w, h)
        elif intrinsics.size != (w, h):
            raise InputError(f"the image is {w}x{h} but the intrinsics are for {intrinsics.width}x{intrinsics.height}")
        warped = warp_image(rgb, intrinsics, self.canonical)
        return warped.transpose(2, 0, 1).astype(np.float32) / 255.0, intrinsics, assumed

    def forward(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """Network outputs for a batch (B, 3, h, w) float32."""
        if self._session is not None:
            names = [o.name for o in self._session.get_outputs()]
            values = self._session.run(None, {"image": batch})
            return dict(zip(names, values, strict=True))
        with torch.no_grad():
            x = torch.from_numpy(batch).contiguous(memory_format=torch.channels_last)
            return {k: v.float().numpy() for k, v in self.model(x).items()}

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
        x, user, assumed = self.preprocess(rgb, intrinsics)
        out = self.forward(x[None])
        probs = _softmax(out["type_logits"][0])
        robot_type = robot or self.robots[int(probs.argmax())]
        raw = np.concatenate([out["base"][0][None], out["joints"][0]]).astype(np.float64)
        confidence = out.get("keypoint_confidence", np.ones((1, len(raw))))[0].astype(np.float64)
        mask_canonical = (out["mask_logits"][0, 0] > 0).astype(np.uint8)
        mask = unwarp_mask(mask_canonical, user, self.canonical)
        raw_px = user.project(raw)
        kp_cam, kp_px, q, T, residual = raw, raw_px, None, None, None
        if fit:
            try:
                result = fit_robot(load_robot(robot_type), Observation.from_network(raw, user, confidence), user,
                                   q=joint_angles)  # fmt: skip
                kp_cam, kp_px, q, T, residual = (
                    result.keypoints_cam, result.keypoints_px, result.q, result.T_cam_base, result.residual_px,
                )  # fmt: skip
            except TooFewKeypoints:  # no robot seen, say: the raw output stands, marked unfitted
                pass
        return Prediction(
            robot_type=robot_type,
            type_probs={r: float(p) for r, p in zip(self.robots, probs, strict=True)},
            mask=mask,
            base_cam=kp_cam[0],
            keypoints_cam=kp_cam,
            keypoints_px=kp_px,
            keypoint_names=self.keypoint_names,
            time_ms=(time.perf_counter() - t0) * 1000,
            intrinsics=user,
            intrinsics_assumed=assumed,
            keypoint_confidence=confidence,
            raw_keypoints_cam=raw,
            raw_keypoints_px=raw_px,
            joint_angles=q,
            T_cam_base=T,
            fit_residual_px=residual,
            joint_angles_given=joint_angles is not None,
            robot_type_given=robot is not None,
            source=str(image) if isinstance(image, (str, Path)) else None,
        )


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max())
    return e / e.sum()


def export_onnx(model: torch.nn.Module, path: str | Path) -> Path:
    """Write the network as ONNX (batch size free), inputs ``image`` (B, 3, h, w) in [0, 1]."""
    w, h = model.config.input_size
    dummy = torch.rand(1, 3, h, w)
    net = copy.deepcopy(model).eval()  # tracing runs the network: the caller's batch-norm statistics stay
    with torch.no_grad():
        names = list(net(dummy))  # every output the architecture has

    class _Tuple(torch.nn.Module):
        def __init__(self, net: torch.nn.Module):
            super().__init__()
            self.net = net

        def forward(self, image: torch.Tensor):
            out = self.net(image)
            return tuple(out[n] for n in names)

    path = Path(path)
    with atomic_path(path) as tmp:
        torch.onnx.export(
            _Tuple(net), (dummy,), str(tmp), input_names=["image"], output_names=names,
            dynamic_axes={"image": {0: "batch"}, **{n: {0: "batch"} for n in names}}, opset_version=17,
            dynamo=False,
        )  # fmt: skip
    return path


def _onnx_session(path: str | Path | None):
    try:
        import onnxruntime as ort
    except ImportError:
        raise InputError("the onnx back end needs onnxruntime: pip install onnxruntime") from None
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for unreadable models
        raise InputError(f"{path} is not a readable ONNX model ({str(e).splitlines()[0]})") from None


def _cached_onnx(model: torch.nn.Module, folder: Path) -> Path:
    """The ONNX export of a shipped model, made once per weights file (keyed by its hash)."""
    digest = hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()[:16]
    path = cache_root() / "onnx" / f"{digest}.onnx"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        export_onnx(model, path)
    return path


# -- files in, files out (the `robloc predict` command) ------------------------------------------------------------
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")


def overlay_prediction(rgb: np.ndarray, p: Prediction) -> np.ndarray:
    """The image with the predicted mask tinted, joints as red circles and the base magenta."""
    from robloc.visualize import draw_overlay

    return draw_overlay(rgb, p.mask, predicted_px=p.keypoints_px[1:], base_px=p.keypoints_px[0], tint=0.35)


def summary_line(name: str, p: Prediction) -> str:
    b = p.base_cam
    assumed = " (intrinsics assumed)" if p.intrinsics_assumed else ""
    fit = "" if p.fit_residual_px is None else f", fit residual {p.fit_residual_px:.1f} px"
    sure = "given" if p.robot_type_given else f"{100 * p.type_probs[p.robot_type]:.0f} %"
    return (
        f"{name}: {p.robot_type} ({sure}), base at ({b[0]:+.2f}, {b[1]:+.2f}, "
        f"{b[2]:.2f}) m, robot covers {100 * p.mask.mean():.1f} % of the image{fit}, {p.time_ms:.1f} ms{assumed}"
    )


def predict_files(
    loc: Localiser,
    inputs: list[str | Path],
    out: str | Path,
    intrinsics: Intrinsics | None = None,
    joint_angles: np.ndarray | None = None,
    fit: bool = True,
    robot: str | None = None,
) -> list[str]:
    """Run on image and video files, writing an overlay and a JSON file per image (an annotated video and a
    JSON-lines file per video); returns the one-line errors of the inputs that failed (the rest are done)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    errors = []
    for item in inputs:
        path = Path(item)
        try:
            if path.suffix.lower() in VIDEO_SUFFIXES:
                _predict_video(loc, path, out, intrinsics, joint_angles, fit, robot)
                print(f"{path.name}: wrote {out / path.stem}.annotated.mp4 and {path.stem}.jsonl")
                continue
            rgb = read_image(path)
            p = loc.predict(rgb, intrinsics, joint_angles, fit, robot)
            p.source = str(path)
            write_image(out / f"{path.stem}.overlay.png", overlay_prediction(rgb, p))
            write_json(out / f"{path.stem}.json", p.to_json())
            print(summary_line(path.name, p))
        except InputError as e:
            errors.append(str(e))
            print(f"robloc: error: {e}", file=sys.stderr)
    return errors


def _predict_video(
    loc: Localiser,
    path: Path,
    out: Path,
    intrinsics: Intrinsics | None,
    joint_angles: np.ndarray | None,
    fit: bool,
    robot: str | None,
) -> None:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise InputError(f"{path} is not a readable video")
    fps = capture.get(cv2.CAP_PROP_FPS) or 25.0
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))  # an estimate: only for the progress bar
    video_path, lines_path = out / f"{path.stem}.annotated.mp4", out / f"{path.stem}.jsonl"
    writer = None
    try:
        with atomic_path(video_path) as video_tmp, atomic_path(lines_path) as lines_tmp, lines_tmp.open("w") as lines:
            bar = tqdm(total=count if count > 0 else None, unit="frame", desc=path.name)
            index = 0
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                p = loc.predict(rgb, intrinsics, joint_angles, fit, robot)
                lines.write(json.dumps({"frame": index, **p.to_json()}) + "\n")
                if writer is None:
                    h, w = rgb.shape[:2]
                    writer = cv2.VideoWriter(str(video_tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                writer.write(cv2.cvtColor(overlay_prediction(rgb, p), cv2.COLOR_RGB2BGR))
                index += 1
                bar.update()
            bar.close()
            if index == 0:
                raise InputError(f"{path} holds no frames that could be read")
            writer.release()
            writer = None
    finally:
        if writer is not None:
            writer.release()
        capture.release()


# -- speed (the `robloc bench` command) ---------------------------------------------------------------------------
def _bench_image(loc: Localiser, size: tuple[int, int]) -> tuple[np.ndarray, str]:
    """A render of one of the model's robots in a working pose (what the fit sees in use: noise would make it
    work hardest on garbage), or noise where no OpenGL back end is at hand."""
    from robloc.render.sample import render_view
    from robloc.robots import load_robot

    name = "ur5" if "ur5" in loc.config.robots else loc.config.robots[0]
    try:
        frame, _ = render_view(load_robot(name), intrinsics=loc.canonical.scaled(*size))
    except RenderBackendError:
        return np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8), "noise"
    return frame.rgb, f"a {name.upper()} render"


def benchmark(loc: Localiser, size: tuple[int, int] = (256, 212), repeats: int = 100, batch: int = 16) -> dict:
    """Latency per image at batch 1 (median, 95th percentile; reading an array, warping, the network, mapping
    back, with and without the kinematic fit) and throughput of the network at ``batch``."""
    image, content = _bench_image(loc, size)
    intrinsics = loc.canonical.scaled(*size)
    latency = {}
    for fit in (False, True):
        for _ in range(5):
            loc.predict(image, intrinsics, fit=fit)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            loc.predict(image, intrinsics, fit=fit)
            times.append((time.perf_counter() - t0) * 1000)
        latency[fit] = (float(np.median(times)), float(np.percentile(times, 95)))
    x = np.stack([loc.preprocess(image, intrinsics)[0]] * batch)
    loc.forward(x)
    t0 = time.perf_counter()
    rounds = max(2, repeats // batch)
    for _ in range(rounds):
        loc.forward(x)
    throughput = batch * rounds / (time.perf_counter() - t0)
    return {
        "backend": loc.backend,
        "arch": loc.config.arch,
        "image": f"{size[0]}x{size[1]}",
        "content": content,
        "median_ms": latency[False][0],
        "p95_ms": latency[False][1],
        "fit_median_ms": latency[True][0],
        "fit_p95_ms": latency[True][1],
        "throughput_per_s": throughput,
        "batch": batch,
        "cpu": cpu_name(),
        "threads": torch.get_num_threads(),
        "cores": os.cpu_count(),
    }
