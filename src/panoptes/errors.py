"""The errors a person can act on.

``UserError`` is raised for something the user gave or has (a config, a name, a file, a dataset, a
checkpoint, a weight file, a device): ``panoptes`` prints its message in one or two lines, without a
traceback, and exits 2. Anything else that escapes a command is a bug in panoptes and keeps its
traceback. Packages outside ``panoptes`` (the hardware drivers, plugins) subclass ``UserError`` for
their own faults. Subclasses also derive from the builtin that describes them (``ValueError``,
``FileNotFoundError``, ...), so code that caught those before still does.

Errors of the operating system on a path the user gave (a full or read-only disk, no permission, a
file where a folder belongs) are translated where they happen, with ``on_path(path, doing)``: the
message names the path and says what to do.
"""

from __future__ import annotations

import errno as _errno
from collections.abc import Iterator
from contextlib import contextmanager


class UserError(Exception):
    """Something the user can fix. The message says what was wrong (with the value or path) and what
    to do; ``hint`` is an optional second line."""

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""

    def __reduce__(self):  # subclasses with other constructors pickle too (a loader worker's error)
        return _restore, (type(self), self.args, dict(self.__dict__))


def _restore(cls: type[UserError], args: tuple, state: dict) -> UserError:
    error = cls.__new__(cls, *args)
    error.args = args
    error.__dict__.update(state)
    return error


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


class PathError(UserError, OSError):
    """The operating system refused something on a path the user gave (no space left, no permission,
    a read-only disk, a file where a folder belongs...). ``errno`` is the original error's."""

    def __init__(self, message: str, *, hint: str | None = None, errno: int | None = None) -> None:
        super().__init__(message, hint=hint)
        self.errno = errno


class PathExistsError(PathError, FileExistsError):
    """Something is already where a new file or folder was asked for."""


# errno -> (what it means, what to do); the errors that a path someone gave us can cause.
_OS_ADVICE: dict[int, tuple[str, str]] = {
    _errno.ENOSPC: ("no space left on the device", "free some space, or write to a folder on another disk"),
    _errno.EDQUOT: ("the disk quota is exceeded", "free some space, or write to a folder on another disk"),
    _errno.EFBIG: ("the file grew larger than this system allows", "raise the file-size limit (ulimit -f)"),
    _errno.EACCES: ("permission denied", "choose a folder you can write to, or change its permissions"),
    _errno.EPERM: ("operation not permitted", "choose a folder you can write to, or change its permissions"),
    _errno.EROFS: ("the file system is read-only", "choose a folder on a writable disk"),
    _errno.EEXIST: ("it exists and is not what was expected", "choose another path, or move that one away"),
    _errno.EISDIR: ("it is a folder, not a file", "give the path of a file"),
    _errno.ENOTDIR: ("it (or a folder above it) is a file, not a folder", "give the path of a folder"),
    _errno.ENAMETOOLONG: ("the name is too long", "choose a shorter path"),
}


def path_error(error: OSError, path: object, doing: str, hint: str | None = None) -> UserError:
    """The one-line ``UserError`` for an OS error on ``path`` while ``doing`` (e.g. "write the episode
    to"); a missing path becomes ``MissingFileError``. The file the OS named is added when it differs."""
    where = str(path)
    if error.filename is not None and str(error.filename) != where:
        where = f"{where} ({error.filename})"
    if error.errno == _errno.ENOENT:
        return MissingFileError(f"cannot {doing} {where}: it does not exist", hint=hint or "check the path")
    meaning, advice = _OS_ADVICE.get(error.errno or 0, (error.strerror or str(error), "check the path"))
    kind = PathExistsError if error.errno == _errno.EEXIST else PathError
    return kind(f"cannot {doing} {where}: {meaning}", hint=hint or advice, errno=error.errno)


def is_path_error(error: BaseException) -> bool:
    return (
        isinstance(error, OSError)
        and not isinstance(error, UserError)
        and (error.errno == _errno.ENOENT or error.errno in _OS_ADVICE)
    )


@contextmanager
def on_path(path: object, doing: str, hint: str | None = None) -> Iterator[None]:
    """Turn the OS errors a given path can cause (``_OS_ADVICE``, a missing path) into ``UserError``s
    naming it; other errors pass through unchanged."""
    try:
        yield
    except OSError as e:
        if not is_path_error(e):
            raise
        raise path_error(e, path, doing, hint) from e


def torch_file_problem(path: object, error: BaseException | None) -> str:
    """Why ``torch.load(path, weights_only=True)`` failed, in a few words, for a message that names the
    file. torch's own text (which suggests ``weights_only=False``, i.e. running the file's pickled code)
    never reaches the user."""
    from pathlib import Path

    try:
        size = Path(str(path)).stat().st_size
        with open(str(path), "rb") as f:
            head = f.read(4)
    except OSError as e:
        return e.strerror or type(e).__name__
    text = str(error)
    if size == 0:
        return "the file is empty"
    if head != b"PK\x03\x04":
        kind = "a text file" if all(32 <= b < 127 or b in (9, 10, 13) for b in head) else "not a torch zip archive"
        return f"{kind}, {size} bytes"
    if "Weights only load failed" in text or "WeightsUnpickler" in text:
        return "it holds pickled Python objects besides tensors, which are not loaded because loading them runs code"
    return f"truncated or damaged, {size} bytes"
