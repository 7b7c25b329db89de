"""The errors a person can act on.

``UserError`` is raised for something the user gave or has (a config, a name, a file, a dataset, a
checkpoint, a weight file, a device): ``panoptes`` prints its message in one or two lines, without a
traceback, and exits 2. Anything else that escapes a command is a bug in panoptes and keeps its
traceback. Packages outside ``panoptes`` (the hardware drivers, plugins) subclass ``UserError`` for
their own faults. Subclasses also derive from the builtin that describes them (``ValueError``,
``FileNotFoundError``, ...), so code that caught those before still does.
"""

from __future__ import annotations


class UserError(Exception):
    """Something the user can fix. The message says what was wrong (with the value or path) and what
    to do; ``hint`` is an optional second line."""

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class ConfigError(UserError, ValueError):
    """An experiment file, override or option that cannot be used."""


class MissingFileError(UserError, FileNotFoundError):
    """A file or folder the user named (or a weight file a config needs) does not exist."""


class DataError(UserError, ValueError):
    """A dataset folder that cannot be read or written as asked; the message names the file."""


class BusyError(UserError, RuntimeError):
    """Another process holds a resource this one needs (a dataset folder being written)."""


class PolicyUnavailable(UserError, ConnectionError):
    """The policy gave no usable chunk in time (a policy server slow, gone, or answering nonsense).
    The runner holds the follower where it is and stops; the message names the policy's source."""
