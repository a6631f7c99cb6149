"""robloc: find a robot arm in one colour image and say where it and its joints are, relative to the camera."""

from robloc.errors import InputError, RenderBackendError, RoblocError

__version__ = "0.1.0"

__all__ = ["InputError", "RenderBackendError", "RoblocError", "__version__"]
