"""Inference, the public API: ``Localiser`` (load a model, predict on images from any calibrated camera) and what
goes around it, one concern per module: ``api`` (the Localiser and its Prediction), ``stages`` (the two-stage
path: find the robot, then look closely), ``images`` (reading a user's image), ``files`` (images and videos in,
overlays and JSON out), ``onnx`` (export and the onnxruntime back end), ``bench`` (speed).
"""

from robloc.infer.api import Localiser, Prediction
from robloc.infer.bench import benchmark
from robloc.infer.files import VIDEO_SUFFIXES, overlay_prediction, predict_files, summary_line
from robloc.infer.images import MAX_IMAGE_PIXELS, MIN_IMAGE_SIDE, read_image
from robloc.infer.onnx import export_graphs, export_onnx

__all__ = [
    "MAX_IMAGE_PIXELS", "MIN_IMAGE_SIDE", "VIDEO_SUFFIXES", "Localiser", "Prediction", "benchmark", "export_graphs",
    "export_onnx", "overlay_prediction", "predict_files", "read_image", "summary_line",
]  # fmt: skip
