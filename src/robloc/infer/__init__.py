"""Inference, the public API: ``Localiser`` (load a model, predict on images from any calibrated camera) and what
goes around it, one concern per module: ``api`` (the Localiser and its Prediction), ``stages`` (the two-stage
path: find the robot, then look closely), ``images`` (reading a user's image), ``files`` (images and videos in,
overlays and JSON out), ``onnx`` (export and the onnxruntime back end), ``bench`` (speed).
"""

from robloc import lazy_attributes

# what each name is imported from, on first use: reading an image (robloc.infer.images) must not wait for torch
_LAZY = {
    "Localiser": "api", "Prediction": "api", "benchmark": "bench", "VIDEO_SUFFIXES": "files",
    "overlay_prediction": "files", "predict_files": "files", "summary_line": "files", "MAX_IMAGE_PIXELS": "images",
    "MIN_IMAGE_SIDE": "images", "read_image": "images", "export_graphs": "onnx", "export_onnx": "onnx",
}  # fmt: skip
__all__ = sorted(_LAZY)
__getattr__ = lazy_attributes(__name__, {name: f"{__name__}.{module}" for name, module in _LAZY.items()})
