"""The project's generic registry helpers: :class:`Registry`, :func:`import_string`, :func:`require_extra`.

Every "name -> thing" table of the project (policy configs and classes, experiments, environments)
is a :class:`Registry`: ``register`` adds an entry (as a call or a decorator), ``get`` looks one up
and, for an unknown name, raises :class:`UnknownNameError` (a ``LookupError`` and a ``ValueError``)
listing the nearest registered names. A registry built with ``lazy=True`` may hold
``"package.module:Name"`` strings, imported on first ``get`` (so registering a heavy class does not
import torch).

:func:`load_plugins` imports the code of other packages that registers into these tables (a
policy, an experiment, an environment): the modules named in ``$POINTACT_PLUGINS`` and the
``pointact.plugins`` entry points of installed distributions. The command line calls it first.

:func:`require_extra` is the one way an optional dependency is imported: it returns the module or
raises an ``ImportError`` naming the extra to install (``pip install 'pointact[sim]'``).

Torch-free and import-free: this module imports only the standard library.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata
import os
import sys
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any, Generic, TypeVar, overload

__all__ = [
    "PLUGINS_ENV",
    "PLUGIN_ENTRY_POINTS",
    "Registry",
    "UnknownNameError",
    "import_string",
    "lazy_exports",
    "load_plugins",
    "missing_extra",
    "nearest_names",
    "require_extra",
]

#: comma-separated modules imported by :func:`load_plugins` (e.g. ``POINTACT_PLUGINS=my_policies``)
PLUGINS_ENV = "POINTACT_PLUGINS"
#: entry-point group of installed plugin distributions (``[project.entry-points."pointact.plugins"]``)
PLUGIN_ENTRY_POINTS = "pointact.plugins"

T = TypeVar("T")


class UnknownNameError(LookupError, ValueError):
    """A name that is not registered (a ``ValueError`` too, for callers that catch bad input)."""


def nearest_names(name: str, names: list[str] | tuple[str, ...] | set[str], n: int = 3, cutoff: float = 0.4) -> list[str]:
    """Up to ``n`` registered ``names`` closest to ``name`` (``difflib`` ratio >= ``cutoff``), best first."""
    return difflib.get_close_matches(name, sorted(names), n=n, cutoff=cutoff)


def did_you_mean(name: str, names, n: int = 3) -> str:
    """``"did you mean 'a', 'b'? "`` for the nearest ``names`` to ``name``; ``""`` when none is close."""
    close = nearest_names(name, names, n=n)
    return f"did you mean {', '.join(repr(c) for c in close)}? " if close else ""


def import_string(target: str) -> Any:
    """Import ``"package.module:Name"`` (or ``"package.module:Outer.Inner"``) and return the object.

    Raises ``ValueError`` for a target without ``":"`` and ``ImportError`` (naming the target) when
    the module or the attribute is missing.
    """
    module_name, sep, attr = target.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"import target must look like 'package.module:Name', got {target!r}")
    module = importlib.import_module(module_name)
    obj: Any = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as err:
            raise ImportError(f"{module_name} has no {attr!r} (import target {target!r})") from err
    return obj


def lazy_exports(package: str, where: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` of a package whose public names load on first access (PEP 562).

    ``where``: name -> the submodule defining it, relative to ``package`` (``"backbone"``) or absolute.
    Use as ``__getattr__, __dir__ = lazy_exports(__name__, {...})``, so importing the package (e.g.
    for its torch-free config) imports no heavy submodule.
    """
    namespace = sys.modules[package].__dict__

    def __getattr__(name: str) -> Any:
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        target = where[name]
        module = importlib.import_module(target if "." in target else f"{package}.{target}")
        value = getattr(module, name)
        namespace[name] = value  # later accesses skip __getattr__
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(where))

    return __getattr__, __dir__


class Registry(Generic[T]):
    """A named table of ``T`` with nearest-name suggestions.

    Args:
        kind: what the entries are, for messages (``"policy_type"``, ``"experiment"``, ``"env"``).
        lazy: entries may be ``"package.module:Name"`` strings, imported (and cached) on ``get``.
        hint: appended to the unknown-name message (e.g. ``"see `pointact train --list`"``).
        list_names: the unknown-name message lists every registered name (off for long registries).

    >>> envs = Registry[type]("env")
    >>> @envs.register("toy")
    ... class ToyEnv: ...
    >>> envs.get("toy") is ToyEnv
    True
    """

    def __init__(self, kind: str, *, lazy: bool = False, hint: str = "", list_names: bool = True) -> None:
        self.kind = kind
        self.lazy = lazy
        self.hint = hint
        self.list_names = list_names
        self._entries: dict[str, Any] = {}

    @overload
    def register(self, name: str, obj: None = None, *, replace: bool = ...) -> Callable[[T], T]: ...
    @overload
    def register(self, name: str, obj: T | str, *, replace: bool = ...) -> T | str: ...

    def register(self, name, obj=None, *, replace=False):
        """Add ``obj`` under ``name`` and return it; without ``obj``, a decorator doing the same.

        A second registration of one name raises ``ValueError`` unless ``replace=True`` (or it is
        the same object again, as when a module is re-imported).
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} name must be a non-empty string, got {name!r}")
        if obj is None:
            return lambda o: self.register(name, o, replace=replace)
        if isinstance(obj, str) and not self.lazy:
            raise ValueError(f"the {self.kind} registry is not lazy: register the object, not the string {obj!r}")
        old = self._entries.get(name)
        if old is not None and old is not obj and not replace and not _same_target(old, obj):
            raise ValueError(f"{self.kind} {name!r} is registered twice; pass replace=True to override it")
        self._entries[name] = obj
        return obj

    def get(self, name: str) -> T:
        """The entry ``name`` (a lazy string is imported once); ``UnknownNameError`` lists near names."""
        if name not in self._entries and not _PLUGIN_SCAN_DONE:
            load_plugins()  # a process that did not start from the CLI (a spawned worker, a script)
        if name not in self._entries:
            listed = f"registered: {sorted(self._entries)}" if self.list_names else ""
            tail = "; ".join(p for p in (listed, self.hint) if p)
            raise UnknownNameError(f"unknown {self.kind} {name!r}; {did_you_mean(str(name), self._entries)}{tail}")
        obj = self._entries[name]
        if self.lazy and isinstance(obj, str):
            obj = import_string(obj)
            self._entries[name] = obj
        return obj

    def target(self, name: str) -> Any:
        """The stored entry without importing it (a lazy registry's ``"module:Name"`` string)."""
        if name not in self._entries:
            self.get(name)  # raises UnknownNameError with the nearest names
        return self._entries[name]

    def unregister(self, name: str) -> None:
        """Remove ``name`` (tests registering toy entries clean up with this)."""
        self._entries.pop(name, None)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def values(self) -> list[T]:
        """Every entry, by name (lazy entries are imported)."""
        return [self.get(n) for n in self.names()]

    def items(self) -> list[tuple[str, T]]:
        return [(n, self.get(n)) for n in self.names()]

    def __getitem__(self, name: str) -> T:
        return self.get(name)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"


def _same_target(old: Any, new: Any) -> bool:
    """A lazy ``"module:Name"`` entry and the object it names count as one registration."""
    if isinstance(old, str) and not isinstance(new, str):
        return old == f"{getattr(new, '__module__', '')}:{getattr(new, '__qualname__', '')}"
    if isinstance(new, str) and not isinstance(old, str):
        return new == f"{getattr(old, '__module__', '')}:{getattr(old, '__qualname__', '')}"
    # a re-imported module (importlib.reload, tests) defines an equal class under the same name
    return (getattr(old, "__module__", None), getattr(old, "__qualname__", None)) == (
        getattr(new, "__module__", 0), getattr(new, "__qualname__", 0))


def missing_extra(extra: str, what: str, err: BaseException | None = None, note: str = "") -> ImportError:
    """The ``ImportError`` for a missing optional dependency: what needs it and the install command.

    ``missing_extra("sim", "Meta-World")`` -> ``Meta-World needs the 'sim' extra: pip install
    'pointact[sim]'`` (plus ``note`` and the failed import, when given). Raise it ``from err``.
    """
    msg = f"{what} needs the {extra!r} extra: pip install 'pointact[{extra}]'"
    if note:
        msg += f" ({note})"
    if err is not None:
        msg += f" [import failed: {err}]"
    return ImportError(msg)


def require_extra(module: str, extra: str, what: str, note: str = "") -> ModuleType:
    """Import ``module`` or raise :func:`missing_extra`'s ``ImportError`` naming ``extra``.

    >>> zarr = require_extra("zarr", "data", "the episode store")  # doctest: +SKIP
    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise missing_extra(extra, what, err, note) from err


_LOADED_PLUGINS: list[str] = []
_PLUGIN_SCAN_DONE = False  # load_plugins() ran with the environment's list (a registry miss triggers it once)


def load_plugins(modules: str | None = None) -> list[str]:
    """Import the plugin modules (``modules``, default ``$POINTACT_PLUGINS``, comma-separated) and the
    ``pointact.plugins`` entry points; returns the names imported (each one once per process).

    A plugin registers on import (``register_policy_config``, ``register_policy``,
    ``pointact.train.experiments.register``). A module that does not import raises ``ImportError``
    naming the variable it came from.
    """
    global _PLUGIN_SCAN_DONE
    if modules is None:
        _PLUGIN_SCAN_DONE = True  # before importing: a plugin's own registry misses must not recurse
    names = [m.strip() for m in (os.environ.get(PLUGINS_ENV, "") if modules is None else modules).split(",")]
    for name in filter(None, names):
        if name in _LOADED_PLUGINS:
            continue
        try:
            importlib.import_module(name)
        except ImportError as err:
            raise ImportError(f"plugin module {name!r} (from ${PLUGINS_ENV}) does not import: {err}; "
                              "put its directory on PYTHONPATH or install it") from err
        _LOADED_PLUGINS.append(name)
    for ep in importlib.metadata.entry_points(group=PLUGIN_ENTRY_POINTS):
        if ep.value not in _LOADED_PLUGINS:
            ep.load()
            _LOADED_PLUGINS.append(ep.value)
    return list(_LOADED_PLUGINS)
