"""Command-line overrides of nested dataclass configs: ``--optim.lr=1e-4 --data.chunk_size 8``.

Values are parsed by the field's annotation (``int``, ``float``, ``bool``, ``str``, ``Path``,
``Literal[...]``, ``X | None``, ``tuple[...]`` / ``list[...]`` as ``a,b,c`` or JSON, nested
dataclasses are addressed with dots). Every touched dataclass is rebuilt with
``dataclasses.replace``, so its ``__post_init__`` validation runs again. An unknown field
raises ``ValueError`` naming the nearest existing fields.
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
    """A copy of ``cfg`` with ``overrides`` (``{"optim.lr": "1e-4"}`` or CLI tokens) applied."""
    if isinstance(overrides, list):
        overrides = parse_override_args(overrides)
    for path, raw in overrides.items():
        cfg = _set_path(cfg, path.split("."), raw, root=cfg, full_path=path)
    return cfg


def _set_path(obj: Any, parts: list[str], raw: Any, *, root: Any, full_path: str) -> Any:
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        parent = full_path.rsplit(".", len(parts))[0]
        raise ValueError(f"cannot set {full_path!r}: {parent!r} is a {type(obj).__name__}, not a config section")
    names = {f.name for f in dataclasses.fields(obj)}
    head = parts[0]
    if head not in names:
        candidates = field_paths(root)
        close = difflib.get_close_matches(full_path, candidates, n=3, cutoff=0.5)
        if not close:  # match the last component alone, e.g. "lr" -> "optim.lr"
            leaf = {p.rsplit(".", 1)[-1]: p for p in candidates}
            close = [leaf[m] for m in difflib.get_close_matches(parts[-1], list(leaf), n=3, cutoff=0.6)]
        hint = f"; did you mean {', '.join('--' + c for c in close)}?" if close else ""
        raise ValueError(f"unknown config field {'--' + full_path!r}{hint}")
    current = getattr(obj, head)
    if len(parts) > 1:
        new_value = _set_path(current, parts[1:], raw, root=root, full_path=full_path)
    else:
        new_value = coerce(raw, _field_type(type(obj), head, current), current, name=full_path)
    try:
        return dataclasses.replace(obj, **{head: new_value})
    except TypeError as exc:  # a field with init=False
        raise ValueError(f"config field {full_path!r} cannot be overridden: {exc}") from exc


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
