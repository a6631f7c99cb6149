"""robloc: find a robot arm in one colour image and say where it and its joints are, relative to the camera.

>>> import robloc
>>> loc = robloc.Localiser.from_pretrained()
>>> p = loc.predict("photo.jpg", intrinsics=robloc.Intrinsics.from_yaml("camera_info.yaml"))
"""

import importlib
from collections.abc import Callable
from typing import Any

from robloc.errors import InputError, RenderBackendError, RoblocError

__version__ = "0.9.3"

__all__ = ["InputError", "Intrinsics", "Localiser", "Prediction", "RenderBackendError", "RoblocError", "__version__"]


def lazy_attributes(package: str, where: dict[str, str]) -> Callable[[str], Any]:
    """A package's module ``__getattr__`` that imports each name of ``where`` from its module (``where[name]``)
    on first use: importing the package costs nothing of what its modules need (torch, matplotlib)."""

    def __getattr__(name: str) -> Any:
        if name in where:
            return getattr(importlib.import_module(where[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__


# torch loads on first use, not on `import robloc`
__getattr__ = lazy_attributes(
    __name__, {"Localiser": "robloc.infer.api", "Prediction": "robloc.infer.api", "Intrinsics": "robloc.camera"}
)
