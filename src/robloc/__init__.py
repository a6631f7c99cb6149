"""robloc: find a robot arm in one colour image and say where it and its joints are, relative to the camera.

>>> import robloc
>>> loc = robloc.Localiser.from_pretrained()
>>> p = loc.predict("photo.jpg", intrinsics=robloc.Intrinsics.from_yaml("camera_info.yaml"))
"""

from typing import Any

from robloc.errors import InputError, RenderBackendError, RoblocError

__version__ = "0.1.0"

__all__ = ["InputError", "Intrinsics", "Localiser", "Prediction", "RenderBackendError", "RoblocError", "__version__"]

_LAZY = {"Localiser": "robloc.infer", "Prediction": "robloc.infer", "Intrinsics": "robloc.camera"}


def __getattr__(name: str) -> Any:  # torch loads on first use, not on `import robloc`
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'robloc' has no attribute {name!r}")
