"""ROS recordings without a ROS installation: bags in (``robloc.ros.bags``), answers out as a bag that plays back
beside the input (``robloc.ros.answers``). Both ROS 1 ``.bag`` files and ROS 2 bags (a folder, or one ``.mcap``
file) are read and written with ``rosbags``, an optional dependency: ``pip install 'robloc[ros]'``.
"""

from __future__ import annotations

from pathlib import Path

from robloc.errors import InputError

JOINT_TOLERANCE_S = 0.05  # the default for how far in time the nearest joint state may be from an image


def require_rosbags() -> None:
    """Raise a one-line ``InputError`` when the optional ``rosbags`` package is missing."""
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise InputError("reading and writing ROS bags needs rosbags: pip install 'robloc[ros]'") from None


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` is a ROS bag: a ROS 1 ``.bag``, a ROS 2 ``.mcap`` or ``.db3`` file, or a ROS 2 bag
    folder (one with a ``metadata.yaml``)."""
    path = Path(path)
    if path.suffix.lower() in (".bag", ".mcap", ".db3"):
        return True
    return path.is_dir() and (path / "metadata.yaml").is_file()
