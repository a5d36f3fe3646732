"""One root exception for everything exoapp raises on purpose.

Every subclass says what went wrong *and* what to check, so the CLI can print one clear line and
exit non-zero instead of a traceback.
"""

from __future__ import annotations


class ExoappError(Exception):
    """Root of all deliberate exoapp errors. ``hint`` tells the user what to do."""

    def __init__(self, message: str, *, hint: str = "") -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return f"{self.message} ({self.hint})" if self.hint else self.message

    def __reduce__(self) -> tuple[object, ...]:
        # Rebuilt from its attributes, not by calling __init__ again (whose signature differs
        # between subclasses), so an error raised in a child process (multiprocessing) reaches
        # the parent as itself, with its message and hint.
        return (_rebuild, (type(self), self.args, self.__dict__.copy()))


def _rebuild(cls: type[ExoappError], args: tuple[object, ...], state: dict[str, object]) -> ExoappError:
    e = cls.__new__(cls)
    Exception.__init__(e, *args)
    e.__dict__.update(state)
    return e


class ConfigError(ExoappError):
    """A config or scenario value is unknown, of the wrong type or out of range."""

    def __init__(self, key: str, message: str, *, source: str = "", hint: str = "") -> None:
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key}: {message}", hint=hint)
        self.key = key
        self.source = source


class RobotModelError(ExoappError):
    """The URDF is malformed or does not describe this robot."""


class BackendError(ExoappError):
    """The backend (simulation or hardware) failed or reported a fault."""


class SensorFaultError(BackendError):
    """A sensor value is stale, frozen, jumping or not finite."""


class SessionError(ExoappError):
    """A session folder is missing, damaged or cannot be written."""


class ModeError(ExoappError):
    """A training-mode plugin failed to load, enter or step."""


class DataError(ExoappError):
    """An input data file (CSV, NPZ) is malformed."""
