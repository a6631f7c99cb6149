"""Exception types a user can catch; the CLI turns them into one line and exit status 2."""


class RoblocError(Exception):
    """Base class of every error robloc raises on purpose."""


class InputError(RoblocError, ValueError):
    """Bad input from the user: a value, a file or an option that cannot be used as given."""


class RenderBackendError(RoblocError, RuntimeError):
    """No OpenGL back end for offscreen rendering could be set up."""


class RoblocWarning(UserWarning):
    """Input robloc takes but questions (joint angles that look like degrees, a camera with lens distortion): the
    CLI prints it on one line, ``robloc: warning: ...``."""
