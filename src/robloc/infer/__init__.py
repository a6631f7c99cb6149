"""Inference, the public API: ``Localiser`` (load a model, predict on images from any calibrated camera) and what
goes around it, one concern per module: ``api`` (the Localiser and its Prediction), ``stages`` (the two-stage
path: find the robot, then look closely), ``settings`` (its knobs, saved with each model), ``files`` (images and
videos in, overlays and JSON out), ``onnx`` (export and the onnxruntime back end), ``bench`` (speed); reading a
user's image is ``robloc.images``, a layer down (the data set importer reads photos too).
"""

from robloc import lazy_attributes

# what each name is imported from, on first use: reading an image must not wait for torch
_LAZY = {
    "Localiser": "robloc.infer.api", "Prediction": "robloc.infer.api", "benchmark": "robloc.infer.bench",
    "VIDEO_SUFFIXES": "robloc.infer.files", "overlay_prediction": "robloc.infer.files",
    "predict_files": "robloc.infer.files", "summary_line": "robloc.infer.files", "MAX_IMAGE_PIXELS": "robloc.images",
    "MIN_IMAGE_SIDE": "robloc.images", "read_image": "robloc.images", "export_graphs": "robloc.infer.onnx",
    "export_onnx": "robloc.infer.onnx",
}  # fmt: skip
__all__ = sorted(_LAZY)
__getattr__ = lazy_attributes(__name__, _LAZY)
