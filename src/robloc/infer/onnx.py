"""ONNX: a network exported with its outputs named, and run under onnxruntime (a graph per stage)."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import torch

from robloc.errors import InputError
from robloc.fileio import atomic_path, cache_root


def export_onnx(model: torch.nn.Module, path: str | Path) -> Path:
    """Write the network as ONNX (batch size free): input ``image`` (B, 3, h, w) in [0, 1], and for a close-look
    network also ``camera`` (B, 4), its crops' fx, fy, cx, cy."""
    w, h = model.config.input_size
    takes_camera = getattr(model, "takes_camera", False)
    dummy = (torch.rand(1, 3, h, w),) + ((torch.tensor([[2.0 * w, 2.0 * w, w / 2, h / 2]]),) if takes_camera else ())
    inputs = ["image", "camera"] if takes_camera else ["image"]
    net = copy.deepcopy(model).eval()  # tracing runs the network: the caller's batch-norm statistics stay
    with torch.no_grad():
        names = list(net(*dummy))  # every output the architecture has

    class _Tuple(torch.nn.Module):
        def __init__(self, net: torch.nn.Module):
            super().__init__()
            self.net = net

        def forward(self, *args: torch.Tensor):
            out = self.net(*args)
            return tuple(out[n] for n in names)

    path = Path(path)
    with atomic_path(path) as tmp:
        torch.onnx.export(
            _Tuple(net), dummy, str(tmp), input_names=inputs, output_names=names,
            dynamic_axes={**{i: {0: "batch"} for i in inputs}, **{n: {0: "batch"} for n in names}}, opset_version=17,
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
