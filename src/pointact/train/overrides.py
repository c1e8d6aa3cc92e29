"""Command-line overrides of nested dataclass configs: ``--optim.lr=1e-4 --data.chunk_size 8``.

Values are parsed by the field's annotation (``int``, ``float``, ``bool``, ``str``, ``Path``,
``Literal[...]``, ``X | None``, ``tuple[...]`` / ``list[...]`` as ``a,b,c`` or JSON, nested
dataclasses are addressed with dots). Every touched dataclass is rebuilt with
``dataclasses.replace``, so its ``__post_init__`` validation runs again. An unknown field
raises ``ValueError`` naming the nearest existing fields.

Why the standard library and not a CLI library: the ``--a.b=value`` syntax on optional nested
sections, a ``ValueError`` that names the nearest field for a typo (``--stpes=3`` -> ``--steps``),
which ``get_config``, ``pointact train`` and the tests rely on, and today's value syntax
(``--steps 2e3``, ``--optim.betas=0.8,0.9``, ``--num_threads=none``). ``tyro`` (1.0.17) turns every
optional nested section (``data.point_cloud``, ``policy.point_cloud.sensor_noise``) into a
subcommand, reports errors by printing and raising ``SystemExit(2)``, rejects those values, and
parses a call in ~0.46 s against ~0.2 ms here.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def field_paths(obj: Any, prefix: str = "") -> list[str]:
    """All dotted field paths of a nested dataclass instance (leaves and inner nodes)."""
    paths: list[str] = []
    for f in dataclasses.fields(obj):
        path = f"{prefix}{f.name}"
        paths.append(path)
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            paths.extend(field_paths(value, path + "."))
    return paths


def parse_override_args(args: list[str]) -> dict[str, str]:
    """``["--a.b=1", "--c", "2", "--flag"]`` -> ``{"a.b": "1", "c": "2", "flag": "true"}``."""
    out: dict[str, str] = {}
    i = 0
    while i < len(args):
        arg = args[i]
        if not arg.startswith("--") or len(arg) == 2:
            raise ValueError(f"override {arg!r} must look like --field.sub=value or --field.sub value")
        key = arg[2:]
        if "=" in key:
            key, value = key.split("=", 1)
        elif i + 1 < len(args) and not args[i + 1].startswith("--"):
            value = args[i + 1]
            i += 1
        else:
            value = "true"  # a bare --flag sets a boolean
        out[key.replace("-", "_")] = value
        i += 1
    return out


def apply_overrides(cfg: Any, overrides: dict[str, Any] | list[str]) -> Any:
    """A copy of ``cfg`` with ``overrides`` (``{"optim.lr": "1e-4"}`` or CLI tokens) applied.

    All overrides of one dataclass are applied in a single ``dataclasses.replace``, so fields
    that are validated together (``policy.chunk_size`` with ``data.chunk_size``) can change together.
    """
    if isinstance(overrides, list):
        overrides = parse_override_args(overrides)
    tree: dict[str, Any] = {}
    for path, raw in overrides.items():
        node = tree
        parts = path.split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ValueError(f"override --{path} conflicts with another override of {part!r}")
            node = child
        node[parts[-1]] = _Leaf(raw, path)
    return _apply_tree(cfg, tree, root=cfg, prefix="")


class _Leaf:
    def __init__(self, raw: Any, path: str):
        self.raw, self.path = raw, path


def _unknown_field(root: Any, full_path: str) -> ValueError:
    candidates = field_paths(root)
    leaf = full_path.rsplit(".", 1)[-1]
    exact_leaf = [c for c in candidates if c.rsplit(".", 1)[-1] == leaf]  # "lr" -> "optim.lr"
    fuzzy = difflib.get_close_matches(full_path, candidates, n=3, cutoff=0.5)
    by_leaf = {c.rsplit(".", 1)[-1]: c for c in candidates}
    fuzzy_leaf = [by_leaf[m] for m in difflib.get_close_matches(leaf, list(by_leaf), n=3, cutoff=0.6)]
    close = list(dict.fromkeys(exact_leaf + fuzzy + fuzzy_leaf))[:3]
    hint = f"; did you mean {', '.join('--' + c for c in close)}?" if close else ""
    return ValueError(f"unknown config field {'--' + full_path!r}{hint}")


def _apply_tree(obj: Any, tree: dict[str, Any], *, root: Any, prefix: str) -> Any:
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        raise ValueError(
            f"cannot set fields under {prefix.rstrip('.')!r}: it is a {type(obj).__name__}, not a config section"
        )
    names = {f.name for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    for key, sub in tree.items():
        path = f"{prefix}{key}"
        if key not in names:
            while isinstance(sub, dict):  # report the first full path given under the unknown key
                sub = next(iter(sub.values()))
            raise _unknown_field(root, sub.path)
        current = getattr(obj, key)
        if isinstance(sub, dict):
            changes[key] = _apply_tree(current, sub, root=root, prefix=path + ".")
        else:
            changes[key] = coerce(sub.raw, _field_type(type(obj), key, current), current, name=path)
    try:
        return dataclasses.replace(obj, **changes)
    except TypeError as exc:  # a field with init=False
        raise ValueError(f"config fields {sorted(changes)} under {prefix or '<root>'!r} cannot be overridden: {exc}") from exc


def _field_type(cls: type, name: str, current: Any) -> Any:
    try:
        hints = typing.get_type_hints(cls)
    except (NameError, TypeError):  # annotations that only resolve under TYPE_CHECKING
        hints = {}
    return hints.get(name, Any if current is None else type(current))


def coerce(raw: Any, annotation: Any, current: Any = None, *, name: str = "value") -> Any:
    """Convert ``raw`` (usually a string from the command line) to ``annotation``."""
    if not isinstance(raw, str):
        return raw
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    text = raw.strip()
    if annotation is Any:
        return _guess(text)
    if origin in (Union, types.UnionType):
        if text.lower() in ("none", "null") and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return coerce(text, option, current, name=name)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(f"{name}: cannot parse {raw!r} as {annotation}: {'; '.join(errors)}")
    if origin is Literal:
        for choice in args:
            if str(choice) == text or (isinstance(choice, str) and choice.lower() == text.lower()):
                return choice
        raise ValueError(f"{name} must be one of {list(args)}, got {raw!r}")
    if origin in (tuple, list):
        items = _split_list(text)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(items) != len(args):
                raise ValueError(f"{name} needs {len(args)} comma-separated values, got {raw!r}")
            return tuple(coerce(str(v), a, name=name) for v, a in zip(items, args))
        item_type = args[0] if args else Any
        values = [coerce(str(v), item_type, name=name) for v in items]
        return tuple(values) if origin is tuple else values
    if origin is dict or annotation is dict:
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{name} must be a JSON object, got {raw!r}") from exc
        if not isinstance(value, dict):
            raise ValueError(f"{name} must be a JSON object, got {raw!r}")
        return value
    if annotation is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ValueError(f"{name} must be true or false, got {raw!r}")
    if annotation is int:
        try:
            return int(text)
        except ValueError:
            try:
                as_float = float(text)  # accept 2e4
            except ValueError:
                as_float = float("nan")
            if as_float.is_integer():
                return int(as_float)
            raise ValueError(f"{name} must be an integer, got {raw!r}") from None
    if annotation is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"{name} must be a number, got {raw!r}") from None
    if annotation is str:
        return raw
    if annotation is Path:
        return Path(text)
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        raise ValueError(f"{name} is a config section; set its fields instead, e.g. --{name}.<field>=...")
    if current is not None and not isinstance(current, str):
        return coerce(raw, type(current), name=name)
    return _guess(text)


def _split_list(text: str) -> list[Any]:
    if text.startswith("["):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"cannot parse list {text!r}: {exc}") from exc
        return list(value)
    text = text.strip("()")
    return [t.strip() for t in text.split(",") if t.strip()]


def _guess(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text
