"""The labrig error hierarchy.

Every fault that a user can meet is one of these types, and every message says
what happened and what to do about it::

    LabrigError
    ├── ConfigError           malformed or invalid configuration (names the key path)
    ├── DataError             invalid input data (a data set to import): names file and line
    ├── SessionError          a session folder that cannot be read or written
    │   └── SessionValidationError   the reader's list of problems, all at once
    ├── CalibrationError      a calibration that cannot be computed or is too poor
    └── DeviceError           a device fault or misuse
        ├── DeviceTimeout     the device did not answer within a bounded time
        ├── ProtocolError     malformed, unexpected or corrupted bytes
        ├── DeviceNotFound    no such port, camera or server
        └── DeviceStateError  a command that the device's state does not allow

Algorithms that simply find no pose do not raise: they return a result with a
reason (see :mod:`rigcore.pnp`).
"""

from __future__ import annotations


class LabrigError(Exception):
    """Base class of every error raised on purpose by labrig."""


class ConfigError(LabrigError, ValueError):
    """Invalid configuration. ``key_path`` is the dotted path of the offending key."""

    def __init__(self, message: str, key_path: str = "", source: str | None = None) -> None:
        self.key_path = key_path
        self.source = source
        prefix = ""
        if source:
            prefix += f"{source}: "
        if key_path:
            prefix += f"{key_path}: "
        super().__init__(prefix + message)


class DataError(LabrigError, ValueError):
    """Invalid input data that is not configuration (a data set to import); names the file."""

    def __init__(self, message: str, source: str | None = None) -> None:
        self.source = source
        super().__init__(f"{source}: {message}" if source else message)


class SessionError(LabrigError):
    """A session folder that cannot be read or written as asked."""


class SessionValidationError(SessionError):
    """A session that fails validation; ``problems`` lists every problem found."""

    def __init__(self, problems: list) -> None:
        self.problems = list(problems)
        lines = [str(p) for p in self.problems]
        super().__init__(
            f"session is invalid ({len(lines)} problem(s)):\n  " + "\n  ".join(lines)
        )


class CalibrationError(LabrigError):
    """A calibration that cannot be computed, or whose result is too poor to use."""


class DeviceError(LabrigError):
    """A device fault or misuse."""


class DeviceTimeout(DeviceError, TimeoutError):
    """The device did not answer within a bounded time."""


class ProtocolError(DeviceError):
    """Malformed, truncated, corrupted or unexpected bytes from a device."""


class DeviceNotFound(DeviceError):
    """The device (port, camera, server) is not present."""


class DeviceStateError(DeviceError):
    """A command that the device's present state does not allow (e.g. move before enable)."""
