"""One small registry type for every catalogue of named choices.

Entries are registered under an explicit name; a duplicate raises, an unknown name raises with the
known names listed. Out-of-tree plugins arrive through Python entry points (group
``panoptes.<registry name>``) and are loaded lazily, on the first look-up, so importing panoptes stays
free of side effects.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from importlib import metadata
from typing import Generic, TypeVar

from panoptes.errors import UserError

T = TypeVar("T")

ENTRY_POINT_PREFIX = "panoptes."


class RegistryError(UserError, KeyError):
    """A name that is unknown, or registered twice."""

    def __init__(self, message: str) -> None:
        UserError.__init__(self, message)

    def __str__(self) -> str:  # KeyError quotes its message; we want it readable
        return str(self.args[0])


class Registry(Generic[T]):
    """A named catalogue: ``register(name)(obj)``, ``get(name)``, ``names()``."""

    def __init__(self, name: str, kind: str, builtins: tuple[str, ...] = ()) -> None:
        self.name = name
        self.kind = kind
        self._builtins = builtins  # modules that register the built-in entries, imported lazily
        self._entries: dict[str, T] = {}
        self._plugins_loaded = False
        self._loading = False

    @property
    def entry_point_group(self) -> str:
        return ENTRY_POINT_PREFIX + self.name

    def register(self, name: str) -> Callable[[T], T]:
        if not name or not isinstance(name, str):
            raise ValueError(f"{self.kind} registry names must be non-empty strings, got {name!r}")

        def decorator(obj: T) -> T:
            self.add(name, obj)
            return obj

        return decorator

    def add(self, name: str, obj: T) -> None:
        if name in self._entries:
            raise RegistryError(
                f"{self.kind} {name!r} is already registered in '{self.name}' "
                f"(by {self._entries[name]!r}); pick another name"
            )
        self._entries[name] = obj

    def get(self, name: str) -> T:
        self._load_plugins()
        try:
            return self._entries[name]
        except KeyError:
            known = ", ".join(sorted(self._entries)) or "(none)"
            raise RegistryError(
                f"unknown {self.kind} {name!r}; known {self.kind}s: {known}. "
                f"Plugins register more through the entry-point group '{self.entry_point_group}'."
            ) from None

    def names(self) -> list[str]:
        self._load_plugins()
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        self._load_plugins()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def _load_plugins(self) -> None:
        if self._plugins_loaded or self._loading:
            return
        self._loading = True  # a built-in module may look itself up while it is imported
        try:
            for module in self._builtins:
                importlib.import_module(module)
            for ep in metadata.entry_points(group=self.entry_point_group):
                if ep.name in self._entries:
                    continue  # already imported through another path
                obj = ep.load()
                # A plugin may register itself on import (decorator) or export the object directly.
                if ep.name not in self._entries:
                    self.add(ep.name, obj)
            self._plugins_loaded = True  # only once everything imported: a failure is retried, not hidden
        finally:
            self._loading = False

    def reload_plugins(self) -> None:
        """Look at the entry points again (after installing a plugin into a running interpreter)."""
        self._plugins_loaded = False
        self._load_plugins()
