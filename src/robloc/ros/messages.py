"""ROS messages as ``rosbags`` builds them, for both ROS 1 and ROS 2: typestores, stamps, headers, and any message
with the fields one does not set filled with ROS's defaults (zeros, empty strings and arrays), so the same code
writes the same message on every distribution whatever fields it adds (``Marker`` gained four in Jazzy)."""

from __future__ import annotations

from typing import Any

import numpy as np

ROS1_STORE = "ros1_noetic"
ROS2_STORE = "latest"

_DTYPES = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8, "int16": np.int16,
    "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64,
    "float32": np.float32, "float64": np.float64,
}  # fmt: skip


def typestore(ros1: bool) -> Any:
    """The message definitions of ROS 1 Noetic or of the latest ROS 2 LTS (the common messages are the same)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores(ROS1_STORE if ros1 else ROS2_STORE))
    if "tf2_msgs/msg/TFMessage" not in ts.fielddefs:  # Noetic's store lacks it; /tf is made of it
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def make(ts: Any, typename: str, **values: Any) -> Any:
    """A ``typename`` message of typestore ``ts``: ``values`` where given, ROS's defaults elsewhere."""
    from rosbags.interfaces import Nodetype

    _, fields = ts.fielddefs[typename]
    kwargs = {}
    for name, (node, detail) in fields:
        if name in values:
            kwargs[name] = values[name]
        elif node == Nodetype.BASE:
            kwargs[name] = _base_default(detail[0])
        elif node == Nodetype.NAME:
            kwargs[name] = make(ts, detail)
        else:  # a sequence (any length) or an array (fixed length) of base types or messages
            (inner, inner_detail), length = detail
            n = length if node == Nodetype.ARRAY else 0
            if inner == Nodetype.BASE and inner_detail[0] != "string":
                kwargs[name] = np.zeros(n, dtype=_DTYPES[inner_detail[0]])
            elif inner == Nodetype.BASE:
                kwargs[name] = [""] * n
            else:
                kwargs[name] = [make(ts, inner_detail) for _ in range(n)]
    unknown = set(values) - {name for name, _ in fields}
    if unknown:
        raise TypeError(f"{typename} has no field {', '.join(sorted(unknown))}")
    return ts.types[typename](**kwargs)


def _base_default(kind: str) -> Any:
    if kind == "string":
        return ""
    if kind == "bool":
        return False
    return 0.0 if kind.startswith("float") else 0


def stamp(ts: Any, ns: int) -> Any:
    return make(ts, "builtin_interfaces/msg/Time", sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def header(ts: Any, ns: int, frame_id: str) -> Any:
    return make(ts, "std_msgs/msg/Header", stamp=stamp(ts, ns), frame_id=frame_id)


def stamp_ns(header_msg: Any) -> int:
    """A message header's stamp in nanoseconds (0 where the publisher left it unset)."""
    return int(header_msg.stamp.sec) * 1_000_000_000 + int(header_msg.stamp.nanosec)


def serialize(ts: Any, message: Any, typename: str, ros1: bool) -> bytes:
    return bytes(ts.serialize_ros1(message, typename) if ros1 else ts.serialize_cdr(message, typename))
