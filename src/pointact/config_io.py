"""The one (de)serialisation of configs: dataclass <-> JSON-ready dict, with type tags where a field is polymorphic.

Every config of the project (``PolicyConfig`` and its subclasses, ``PTv3Config``, ``VLMConfig``,
``PointCloudConfig``, ``DataConfig``, ``TrainConfig``, ``ProcessorConfig``, ...) is written with
:func:`to_dict` and read with :func:`from_dict`; the ``to_dict`` / ``from_dict`` methods of
:class:`JsonConfig` (their common base) call these two.

Writing (:func:`to_dict`): every ``init`` field by name; tuples become lists, ``Path`` a string,
enums their value, numpy values lists / numbers. A config of a *family* (a base class registered
with :func:`register_family`, e.g. ``PolicyConfig`` with the tag ``policy_type``) carries its tag
(``"policy_type": "pointact"``), so a field declared as the base (``TrainConfig.policy``) reads
back as the right subclass. Nothing else is tagged.

Reading (:func:`from_dict`), forward- and backward-compatible by these rules:

- a missing key takes the field's default (a config written before the field existed);
- an unknown key is dropped with one ``WARNING`` log line naming it and the class (a config
  written by a newer version loads, without the option it does not know); keys a class lists in
  ``__config_ignored_keys__`` are dropped silently (reference-code arguments without effect here);
- values are rebuilt from the field annotations: nested dataclasses, ``tuple[...]`` (from JSON
  lists), ``dict[str, X]``, ``X | None``, ``Path``; an ``int`` in a ``float`` field becomes a float;
- a family member is chosen by its tag; the ``"_type": "<ClassName>"`` tags of ``train_config.json``
  files written before this module (on every nested config) are read and dropped;
- a missing required field or a failed ``__post_init__`` check raises ``ValueError`` naming the
  class (the check's own message says how to fix the value).

Standard library only (no numpy, no torch), so every configuration module can use it.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import json
import logging
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, Union

__all__ = [
    "LEGACY_TYPE_KEY",
    "JsonConfig",
    "as_config",
    "dumps",
    "from_dict",
    "load_json",
    "register_family",
    "save_json",
    "strip_legacy_tags",
    "to_dict",
]

logger = logging.getLogger(__name__)

C = TypeVar("C")

#: The tag the pre-``config_io`` ``train_config.json`` put on every nested config (class name).
LEGACY_TYPE_KEY = "_type"

# family base class -> (tag key, registry of subclasses by tag; anything with .get(name) and .values())
_FAMILIES: dict[type, tuple[str, Any]] = {}


def register_family(base: type, tag_key: str, registry: Any) -> None:
    """Declare ``base`` polymorphic: its subclasses are written with ``{tag_key: cls.<tag_key>}``
    and read back through ``registry.get(tag)`` (a :class:`pointact.registry.Registry`)."""
    _FAMILIES[base] = (tag_key, registry)


def _family(cls: type) -> tuple[type, str, Any] | None:
    for base, (key, registry) in _FAMILIES.items():
        if isinstance(cls, type) and issubclass(cls, base):
            return base, key, registry
    return None


# ----------------------------------------------------------------------------- writing


def to_dict(config: Any) -> dict[str, Any]:
    """JSON-ready dict of the dataclass ``config`` (see the module doc for the rules)."""
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        raise TypeError(f"to_dict needs a dataclass config, got {type(config).__name__}")
    return _encode(config, "")


def _encode(value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: dict[str, Any] = {}
        fam = _family(type(value))
        if fam is not None:
            out[fam[1]] = getattr(value, fam[1])
        omit_none = getattr(value, "__config_omit_none__", ())
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if f.init and not (v is None and f.name in omit_none):
                out[f.name] = _encode(v, f"{where}.{f.name}" if where else f.name)
        return out
    if isinstance(value, dict):
        return {str(k): _encode(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_encode(v, where) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, enum.Enum):
        return value.value
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if hasattr(value, "tolist"):  # numpy arrays / scalars
        return value.tolist()
    raise TypeError(f"cannot serialise config value {where or '<root>'} of type {type(value).__name__}: {value!r}")


def dumps(config: Any) -> str:
    """``to_dict(config)`` as indented JSON with sorted keys (the form of every config file)."""
    return json.dumps(to_dict(config), indent=2, sort_keys=True)


def save_json(config: Any, path: str | Path) -> Path:
    """Write :func:`dumps` of ``config`` to ``path``; returns the path."""
    path = Path(path)
    path.write_text(dumps(config))
    return path


# ----------------------------------------------------------------------------- reading


def from_dict(cls: type[C], data: Any, *, where: str = "") -> C:
    """Rebuild a ``cls`` from parsed JSON ``data`` (see the module doc for the rules).

    ``cls`` may be a family base (``PolicyConfig``): the tag in ``data`` picks the subclass.
    ``where`` names the position in messages (``"policy.ptv3"``).
    """
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ValueError(f"{where or cls.__name__} must be a JSON object for {cls.__name__}, got {type(data).__name__}")
    data = dict(data)
    legacy_name = data.pop(LEGACY_TYPE_KEY, None)
    cls = _pick_class(cls, data, legacy_name, where)
    hints = _type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    ignored = set(getattr(cls, "__config_ignored_keys__", ()))
    unknown = sorted(k for k in data if k not in fields and k not in ignored)
    if unknown:
        logger.warning("%s: %s has no fields %s (written by another pointact version?); they are ignored",
                       where or "config", cls.__name__, unknown)
    kwargs = {}
    for name, value in data.items():
        if name in fields:
            kwargs[name] = _decode(hints.get(name, Any), value, f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except TypeError as err:  # a required field is missing
        missing = [n for n, f in fields.items() if n not in kwargs and f.default is dataclasses.MISSING
                   and f.default_factory is dataclasses.MISSING]
        if missing:
            raise ValueError(f"{where or 'config'}: {cls.__name__} needs the fields {missing}") from err
        raise


def as_config(cls: type[C], value: Any, where: str = "") -> C | None:
    """``value`` as a ``cls``: ``None`` and instances pass, a dict goes through :func:`from_dict`
    (for ``__post_init__`` of configs that accept a nested section as a plain dict)."""
    if value is None or isinstance(value, cls):
        return value
    return from_dict(cls, value, where=where)


def strip_legacy_tags(data: Any) -> Any:
    """``data`` (parsed JSON) without the ``"_type"`` tags of pre-``config_io`` files, at any depth."""
    if isinstance(data, dict):
        return {k: strip_legacy_tags(v) for k, v in data.items() if k != LEGACY_TYPE_KEY}
    if isinstance(data, list):
        return [strip_legacy_tags(v) for v in data]
    return data


def load_json(cls: type[C], path: str | Path) -> C:
    """``from_dict(cls, json.load(path))``; a file that is not JSON raises ``ValueError`` naming it."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} cannot be read as a JSON config ({type(err).__name__}: {err})") from err
    return from_dict(cls, data, where=path.name)


def _pick_class(cls: type, data: dict, legacy_name: str | None, where: str) -> type:
    fam = _family(cls)
    if fam is None:
        return cls
    base, key, registry = fam
    tag = data.pop(key, None)
    if tag is None and legacy_name is not None:  # old train_config.json: the class name only
        named = [c for c in registry.values() if c.__name__ == legacy_name]
        if named:
            tag = getattr(named[0], key)
    if tag is None:
        if getattr(cls, key, ""):  # a concrete subclass: its own tag
            return cls
        raise ValueError(f"{where or 'config'}: a {base.__name__} needs its {key!r} (one of {list(registry)})")
    picked = registry.get(tag)
    if not issubclass(picked, cls):
        raise ValueError(f"{where or 'config'} has {key} {tag!r} ({picked.__name__}), not a {cls.__name__}")
    return picked


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)  # each base's annotations resolve in its own module


def _decode(tp: Any, value: Any, where: str) -> Any:
    if value is None or tp is Any:
        return value
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is ClassVar:
        return value
    if origin in (Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        for opt in options:  # the option whose JSON shape matches
            if _shape_fits(opt, value):
                return _decode(opt, value, where)
        return value
    if origin is Literal:
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where=where) if isinstance(value, dict) else value
    if origin is tuple and isinstance(value, list | tuple):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, where) for v in value)
        if args and len(args) == len(value):
            return tuple(_decode(a, v, where) for a, v in zip(args, value))
        return tuple(value)
    if origin is list and isinstance(value, list | tuple):
        return [_decode(args[0] if args else Any, v, where) for v in value]
    if origin is dict and isinstance(value, dict):
        vt = args[1] if len(args) == 2 else Any
        return {k: _decode(vt, v, f"{where}[{k!r}]") for k, v in value.items()}
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp is Path and isinstance(value, str):
        return Path(value)
    return value


def _shape_fits(tp: Any, value: Any) -> bool:
    origin = typing.get_origin(tp)
    if tp is Any:
        return True
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return isinstance(value, dict)
    if origin in (tuple, list):
        return isinstance(value, list | tuple)
    if origin is dict:
        return isinstance(value, dict)
    if origin is Literal:
        return value in typing.get_args(tp)
    if tp is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


# ----------------------------------------------------------------------------- the common base


class JsonConfig:
    """Base of the project's config dataclasses: ``to_dict`` / ``from_dict`` / ``to_json`` through this module.

    ``__config_ignored_keys__``: keys :meth:`from_dict` drops without a warning.
    ``__config_omit_none__``: fields :meth:`to_dict` leaves out while they are ``None`` (optional
    sections added later, so the files of configs without them stay as they were).
    """

    __config_ignored_keys__: ClassVar[tuple[str, ...]] = ()
    __config_omit_none__: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (:func:`pointact.config_io.to_dict`)."""
        return to_dict(self)

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        """Inverse of :meth:`to_dict`; missing keys take defaults, unknown keys are dropped with a warning."""
        return from_dict(cls, data)

    def to_json(self, path: str | Path | None = None) -> str:
        """The config as indented, key-sorted JSON; also written to ``path`` when given."""
        text = dumps(self)
        if path is not None:
            Path(path).write_text(text)
        return text
