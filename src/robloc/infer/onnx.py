"""ONNX: a network exported with its outputs named, and run under onnxruntime (a graph per stage, and for a close
look with a type branch two more graphs beside its whole one: onnxruntime runs every node of a graph whatever
outputs are asked for, so the looks that read less get graphs that compute less)."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import torch

from robloc.errors import InputError
from robloc.fileio import atomic_path, cache_root
from robloc.weights import weights_id

# A close look's graphs beside its whole one (``part_path``): "untyped", its looks whose type nobody reads (a first
# pass, the search's looks: ``CropNet.forward(type_needed=False)``, the type branch skipped), and "type", the type
# vote's views, whose type alone is read (``CropNet.type_logits``: the trunk to its 1/16 stage and the branch; input
# ``image`` alone, output ``type_logits``). Under torch the same looks skip the same layers.
CLOSE_PARTS = ("untyped", "type")
# How graphs are exported (``export_onnx``), part of a cached export's name: a new way of exporting the same weights
# is exported anew (2: the pads folded into the convolutions)
EXPORT_VERSION = 2


def graph_parts(model: torch.nn.Module) -> tuple[str, ...]:
    """The parts of ``CLOSE_PARTS`` a network has graphs for: a close look with a type branch (both, or "untyped"
    alone where a keypoint type head adds to the branch's logits); () for any other."""
    if getattr(model, "type_blocks", None) is None:
        return ()
    return CLOSE_PARTS if getattr(model, "type_at_keypoints", None) is None else ("untyped",)


def part_path(path: str | Path, part: str) -> Path:
    """Where a graph's ``part`` lies beside its whole graph ``path``: model.onnx -> model-untyped.onnx."""
    path = Path(path)
    return path if part == "whole" else path.with_name(f"{path.stem}-{part}{path.suffix}")


def export_onnx(model: torch.nn.Module, path: str | Path, part: str = "whole") -> Path:
    """Write the network as ONNX (batch size free): input ``image`` (B, 3, h, w) in [0, 1], and for a close-look
    network also ``camera`` (B, 4), its crops' fx, fy, cx, cy. ``part``: "whole" (every output), or one of a close
    look's ``CLOSE_PARTS`` (``graph_parts``), written to ``path`` as given."""
    if part != "whole" and part not in graph_parts(model):
        raise InputError(f"this network has no {part!r} graph (only a close look with a type branch has)")
    w, h = model.config.input_size
    takes_camera = getattr(model, "takes_camera", False) and part != "type"
    dummy = (torch.rand(1, 3, h, w),) + ((torch.tensor([[2.0 * w, 2.0 * w, w / 2, h / 2]]),) if takes_camera else ())
    inputs = ["image", "camera"] if takes_camera else ["image"]
    net = copy.deepcopy(model).eval()  # tracing runs the network: the caller's batch-norm statistics stay

    def call(*args: torch.Tensor) -> dict[str, torch.Tensor]:
        if part == "type":
            return {"type_logits": net.type_logits(*args)}
        return net(*args, type_needed=False) if part == "untyped" else net(*args)

    with torch.no_grad():
        names = list(call(*dummy))  # every output the architecture (or the part) has

    class _Tuple(torch.nn.Module):
        def __init__(self, net: torch.nn.Module):
            super().__init__()
            self.net = net

        def forward(self, *args: torch.Tensor):
            out = call(*args)
            return tuple(out[n] for n in names)

    path = Path(path)
    with atomic_path(path) as tmp:
        with warnings.catch_warnings():  # the tracer says the pads became constants: the input size is fixed
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            torch.onnx.export(
                _Tuple(net), dummy, str(tmp), input_names=inputs, output_names=names,
                dynamic_axes={**{i: {0: "batch"} for i in inputs}, **{n: {0: "batch"} for n in names}},
                opset_version=17, dynamo=False,
            )  # fmt: skip
        _fold_pads(tmp)
    return path


def _fold_pads(path: Path) -> None:
    """The exported graph at ``path`` with every zero ``Pad`` that feeds one convolution folded into that
    convolution's own (asymmetric) pads, rewritten in place. TensorFlow's "same" padding of the strided depthwise
    convolutions (``SameConv2d``) exports as a separate Pad before each, which onnxruntime runs as its own operator
    (a close-look pass 16-18 % slower; docs/inference.md). The graph is first constant-folded by onnxruntime's
    basic level (standard operators only), so that the pads are known numbers. Without onnxruntime, left as is."""
    try:
        import onnx
        import onnxruntime as ort
        from onnx import helper, numpy_helper
    except ImportError:
        return
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.log_severity_level = 3  # its notes on initializers it dropped
    folded = path.with_name(path.stem + "-folded.onnx")
    options.optimized_model_filepath = str(folded)
    try:
        ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        model = onnx.load(str(folded))
    finally:
        folded.unlink(missing_ok=True)
    graph = model.graph
    constants = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    readers: dict[str, list] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    for pad in [n for n in graph.node if n.op_type == "Pad"]:
        attrs = {a.name: helper.get_attribute_value(a) for a in pad.attribute}
        if attrs.get("mode", b"constant") not in (b"constant", "constant") or len(pad.input) < 2:
            continue
        if pad.input[1] not in constants or len(readers.get(pad.output[0], [])) != 1:
            continue
        value = pad.input[2] if len(pad.input) > 2 else ""
        if value and (value not in constants or constants[value].any()):
            continue
        conv, pads = readers[pad.output[0]][0], constants[pad.input[1]].astype(int)
        rank = len(pads) // 2
        if conv.op_type != "Conv" or pads[:2].any() or pads[rank : rank + 2].any():
            continue  # only the spatial sides of a convolution's input
        own = next((a for a in conv.attribute if a.name == "pads"), None)
        before = list(helper.get_attribute_value(own)) if own is not None else [0] * (2 * (rank - 2))
        if own is not None:
            conv.attribute.remove(own)
        extra = [*pads[2:rank], *pads[rank + 2 :]]
        conv.attribute.append(helper.make_attribute("pads", [int(a + b) for a, b in zip(before, extra, strict=True)]))
        conv.input[0] = pad.input[0]
        graph.node.remove(pad)
    used = {name for node in graph.node for name in node.input}
    for unused in [i for i in graph.initializer if i.name not in used]:  # the folded pads' numbers
        graph.initializer.remove(unused)
    onnx.save(model, str(path))


def export_graphs(model: torch.nn.Module, path: str | Path) -> list[Path]:
    """The network's whole graph at ``path`` and its parts' beside it (``graph_parts``, ``part_path``)."""
    return [export_onnx(model, part_path(path, part), part) for part in ("whole", *graph_parts(model))]


def _onnx_session(path: str | Path | None):
    try:
        import onnxruntime as ort
    except ImportError:
        raise InputError("the onnx back end needs onnxruntime: pip install onnxruntime") from None
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Each session keeps its own thread pool, whose threads spin after a run waiting for more work: with a
    # localiser's several sessions run one after another, the last one's spinning threads take the cores from
    # the next (the shipped model's whole path ran 315 ms per image spinning, 253 without: 30 seed-7 frames, this
    # 2-core CPU), though one graph alone runs 10-30 % slower without the spinning. So they spin within a run,
    # between its operators, and stop as it returns: the bench image read 31.4-37.4 ms with the fit against
    # 33.7-58.1 blocking (five interleaved pairs of runs, each setting in its own process; spinning without the
    # stop 51-62 ms), docs/inference.md.
    options.add_session_config_entry("session.intra_op.allow_spinning", "1")
    options.add_session_config_entry("session.force_spinning_stop", "1")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for unreadable models
        raise InputError(f"{path} is not a readable ONNX model ({str(e).splitlines()[0]})") from None


def _part_sessions(model: torch.nn.Module, path: str | Path | None) -> dict:
    """The sessions of the parts' graphs found beside ``path`` (a folder exported before they existed has none:
    its looks then run the whole graph)."""
    if path is None:
        return {}
    found = {part: part_path(path, part) for part in graph_parts(model)}
    return {part: _onnx_session(p) for part, p in found.items() if p.is_file()}


def _cached_onnx(model: torch.nn.Module, folder: Path) -> Path:
    """The ONNX export of a shipped model, with its parts' (``export_graphs``), made once per weights file (keyed
    by its hash)."""
    digest = weights_id(folder)[:16]
    path = cache_root() / "onnx" / f"{digest}-{EXPORT_VERSION}.onnx"
    if not all(part_path(path, part).is_file() for part in ("whole", *graph_parts(model))):
        path.parent.mkdir(parents=True, exist_ok=True)
        export_graphs(model, path)
    return path
