"""The optional codec package for outside formats (the ``interop`` extra).

JPEG XL (the release's images) and Blosc (its arrays) both come from imagecodecs; one helper says
which extra to install when it is missing, so the rest of panoptes never needs it.
"""

from __future__ import annotations

from types import ModuleType

from panoptes.errors import UserError


class MissingExtraError(UserError, ImportError):
    """An optional package a command needs is not installed; the message says which extra to install."""


def import_imagecodecs(needed_for: str) -> ModuleType:
    try:
        import imagecodecs
    except ModuleNotFoundError as e:
        raise MissingExtraError(
            f"{needed_for} needs the imagecodecs package (JPEG XL and Blosc codecs), which is not installed: "
            "pip install -e '.[interop]'  (or: pip install imagecodecs)"
        ) from e
    return imagecodecs


def import_av(needed_for: str) -> ModuleType:
    try:
        import av
    except ModuleNotFoundError as e:
        raise MissingExtraError(
            f"{needed_for} needs PyAV (video encoding and decoding), which is not installed: "
            "pip install -e '.[interop]'  (or: pip install av)"
        ) from e
    return av
