"""A small reader of zarr format 2 arrays inside a zip file (what zarr 2's ``ZipStore`` writes).

The layout is the zarr v2 storage spec: a group is a key prefix holding ``.zgroup``; an array holds
``.zarray`` (JSON: shape, chunks, dtype, compressor, filters, fill_value, order) and one entry per
chunk, named by the chunk's grid indices joined with the array's ``dimension_separator`` ("." by
default), e.g. ``data/joint_pos/2.0``. Edge chunks are stored whole (padded). Only the codecs the
RoboPanoptes release uses are decoded (Blosc, zstd, JPEG XL, none); anything else is refused by name.

Reading goes along the first axis only (``read(start, stop)``), which is how episodes are cut.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from panoptes.errors import DataError, MissingFileError
from panoptes.interop.codecs import MissingExtraError, import_imagecodecs

_CODECS = ("blosc", "zstd", "imagecodecs_jpegxl")


class ZarrFormatError(DataError):
    """An array is missing, malformed or does not decode; the message names the file and the array."""


@dataclass(frozen=True, kw_only=True)
class ZarrArrayMeta:
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: np.dtype
    compressor: dict[str, Any] | None
    fill_value: Any
    order: str
    separator: str


class ZarrZip:
    """``ZarrZip(path)``; ``array("data/joint_pos")`` -> ``ZarrArray``. Use as a context manager."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise MissingFileError(f"{self.path} does not exist")
        try:
            self._zip = zipfile.ZipFile(self.path)
        except zipfile.BadZipFile as e:
            raise ZarrFormatError(f"{self.path} is not a zip file ({e}); is it a .zarr.zip?") from e
        self.names = set(self._zip.namelist())
        if ".zgroup" not in self.names:
            raise ZarrFormatError(f"{self.path} has no root .zgroup: it is not a zarr v2 zip store")

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> ZarrZip:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def arrays(self, group: str) -> list[str]:
        prefix = f"{group}/"
        return sorted(n[: -len("/.zarray")] for n in self.names if n.startswith(prefix) and n.endswith("/.zarray"))

    def read_entry(self, key: str) -> bytes:
        return self._zip.read(key)

    def array(self, name: str) -> ZarrArray:
        key = f"{name}/.zarray"
        if key not in self.names:
            raise ZarrFormatError(
                f"{self.path}: array {name!r} is missing (arrays present: {', '.join(self.arrays('data')) or 'none'})"
            )
        try:
            meta = json.loads(self._zip.read(key))
            if meta.get("zarr_format") != 2:
                raise ValueError(f"zarr_format {meta.get('zarr_format')!r}, this reader reads 2")
            if meta.get("filters"):
                raise ValueError(f"filters {meta['filters']!r} are not supported")
            compressor = meta.get("compressor")
            if compressor is not None and compressor.get("id") not in _CODECS:
                raise ValueError(f"compressor {compressor.get('id')!r} is not supported (known: {', '.join(_CODECS)})")
            parsed = ZarrArrayMeta(
                shape=tuple(int(x) for x in meta["shape"]),
                chunks=tuple(int(x) for x in meta["chunks"]),
                dtype=np.dtype(meta["dtype"]),
                compressor=compressor,
                fill_value=meta.get("fill_value"),
                order=meta.get("order", "C"),
                separator=meta.get("dimension_separator", "."),
            )
            if len(parsed.shape) != len(parsed.chunks) or min(parsed.chunks, default=1) < 1:
                raise ValueError(f"shape {parsed.shape} and chunks {parsed.chunks} do not match")
        except (ValueError, KeyError, TypeError) as e:
            raise ZarrFormatError(f"{self.path}: array {name!r} has a malformed .zarray: {e}") from e
        return ZarrArray(self, name, parsed)


class ZarrArray:
    def __init__(self, store: ZarrZip, name: str, meta: ZarrArrayMeta) -> None:
        self.store, self.name, self.meta = store, name, meta

    @property
    def shape(self) -> tuple[int, ...]:
        return self.meta.shape

    @property
    def dtype(self) -> np.dtype:
        return self.meta.dtype

    def read(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Rows ``start:stop`` of the first axis, all of the others."""
        m = self.meta
        stop = m.shape[0] if stop is None else stop
        if not 0 <= start <= stop <= m.shape[0]:
            raise IndexError(f"{self.store.path}: array {self.name!r}: rows {start}:{stop} outside 0:{m.shape[0]}")
        out = np.empty((stop - start, *m.shape[1:]), dtype=m.dtype)
        c0 = m.chunks[0]
        grid_rest = [range(-(-s // c)) for s, c in zip(m.shape[1:], m.chunks[1:])]
        for ci in range(start // c0, -(-stop // c0)):
            for rest in np.ndindex(*[len(g) for g in grid_rest]) if grid_rest else [()]:
                idx = (ci, *rest)
                chunk = self._chunk(idx)
                lo, hi = ci * c0, min((ci + 1) * c0, m.shape[0])
                a, b = max(lo, start), min(hi, stop)
                dst = [slice(a - start, b - start)]
                src = [slice(a - lo, b - lo)]
                for axis, j in enumerate(rest, start=1):
                    size, c = m.shape[axis], m.chunks[axis]
                    dst.append(slice(j * c, min((j + 1) * c, size)))
                    src.append(slice(0, min((j + 1) * c, size) - j * c))
                out[tuple(dst)] = chunk[tuple(src)]
        return out

    def _chunk(self, idx: tuple[int, ...]) -> np.ndarray:
        m = self.meta
        key = f"{self.name}/{m.separator.join(str(i) for i in idx)}"
        where = f"{self.store.path}: array {self.name!r}, chunk {key.rsplit('/', 1)[1]!r}"
        if key not in self.store.names:
            # zarr reads a missing chunk as fill_value; in a finished release file it means a lost entry.
            raise ZarrFormatError(f"{where} is missing from the zip (the file is incomplete or damaged)")
        raw = self.store.read_entry(key)
        try:
            data = _decode(raw, m.compressor)
            if isinstance(data, np.ndarray) and data.dtype == m.dtype and data.size == int(np.prod(m.chunks)):
                return data.reshape(m.chunks)
            arr = np.frombuffer(bytes(data), dtype=m.dtype)
            return arr.reshape(m.chunks, order=m.order)
        except MissingExtraError:
            raise
        except Exception as e:  # a codec's own error type varies; re-raised with the location
            raise ZarrFormatError(f"{where} does not decode ({type(e).__name__}: {e})") from e


def _decode(raw: bytes, compressor: dict[str, Any] | None) -> bytes | np.ndarray:
    if compressor is None:
        return raw
    ic = import_imagecodecs(f"decoding {compressor['id']!r} chunks")
    cid = compressor["id"]
    if cid == "blosc":
        return ic.blosc_decode(raw)
    if cid == "zstd":
        return ic.zstd_decode(raw)
    return ic.jpegxl_decode(raw)  # imagecodecs_jpegxl
