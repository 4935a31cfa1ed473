"""Strict loading of frozen dataclass configs from YAML/JSON files and ``--set`` overrides.

A config schema is a frozen, keyword-only dataclass (possibly nested). Loading is strict in the
spirit of Drake's ``yaml_load_typed``:

* a key the schema does not know is an error naming the source, the dotted path and the closest
  valid key;
* a missing key keeps the dataclass default (and is an error only when there is none);
* every value is checked against its field annotation, with no silent coercion beyond the
  lossless ones (``int`` -> ``float``, integral ``float`` -> ``int``, enum by value or name);
* a ``ValueError`` from a dataclass's own ``__post_init__`` comes back as a :class:`ConfigError`
  carrying the source and the dotted path of that dataclass.

Typical use::

    cfg = load_config(RobotConfig, "configs/robots/archer.yaml",
                      overrides=["control.rate_hz=500"], base=packaged_defaults)
    key = config_hash(cfg)
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import enum
import functools
import hashlib
import json
import math
import numbers
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml

__all__ = [
    "ConfigError",
    "DuplicateKeyError",
    "StrictLoader",
    "parse_json",
    "parse_yaml",
    "apply_overrides",
    "config_hash",
    "config_to_dict",
    "load_config",
    "load_dataclass",
    "load_yaml",
    "parse_override",
]

T = TypeVar("T")
_NONE_TYPE = type(None)


class ConfigError(ValueError):
    """A config value, key or file that cannot be loaded.

    Attributes:
        source: Where the data came from: a file path, ``"<dict>"`` or ``"--set key=value"``.
        path: Dotted path of the offending entry, e.g. ``"reduced_order.tube.position_m"``;
            list items appear as ``"waypoints[3]"``; ``""`` for the whole document.
        detail: The message without the source prefix.
    """

    def __init__(self, detail: str, *, source: str = "<dict>", path: str = "") -> None:
        self.source = source
        self.path = path
        self.detail = detail
        super().__init__(f"{source}: {detail}")


class DuplicateKeyError(ValueError):
    """A mapping that names one key twice (YAML or JSON): an error everywhere polyhop reads
    YAML or JSON, never "the last one wins".

    Attributes:
        key: the key.
        line: 1-based line of the second occurrence (``None`` for JSON).
    """

    def __init__(self, key: Any, line: int | None = None) -> None:
        self.key = key
        self.line = line
        super().__init__(f"duplicate key {key!r}" + (f" at line {line}" if line else ""))


class StrictLoader(yaml.SafeLoader):
    """``SafeLoader`` that rejects duplicate keys and also reads ``1e-3`` and ``5e2`` as floats.

    PyYAML follows YAML 1.1, where a float needs a dot, so ``dt_s: 1e-3`` would load as the
    *string* ``"1e-3"`` and then fail type checking. Exponent notation is everywhere in robotics
    configs, so a YAML 1.2-style float resolver is added. The one YAML loader of polyhop: configs,
    scenarios, calibrations and the process graph all parse with :func:`parse_yaml`.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        self.flatten_mapping(node)
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:  # unhashable: the base class reports it
                continue
            if duplicate:
                raise DuplicateKeyError(key, key_node.start_mark.line + 1)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def parse_yaml(text: str) -> Any:
    """Parse YAML text with :class:`StrictLoader`.

    Raises:
        DuplicateKeyError: a key twice in one mapping. yaml.YAMLError: not YAML.
    """
    return yaml.load(text, Loader=StrictLoader)  # noqa: S506 - StrictLoader is a SafeLoader


def _json_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKeyError(key)
        out[key] = value
    return out


def parse_json(text: str) -> Any:
    """Parse JSON text, duplicate keys refused.

    Raises:
        DuplicateKeyError: a key twice in one object. json.JSONDecodeError: not JSON.
    """
    return json.loads(text, object_pairs_hook=_json_pairs)


# ----------------------------------------------------------------------------- file loading


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Reads a YAML (or, for a ``.json`` suffix, JSON) file whose top level is a mapping.

    Args:
        path: File to read.

    Returns:
        The parsed mapping; ``{}`` for an empty file.

    Raises:
        ConfigError: The file cannot be read, is not valid YAML/JSON (the message gives the line
            and column when the parser reports them), or its top level is not a mapping.
    """
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read config file: {e.strerror or e}", source=source) from e
    if Path(path).suffix.lower() == ".json":
        try:
            data = parse_json(text) if text.strip() else None
        except json.JSONDecodeError as e:
            raise ConfigError(
                f"line {e.lineno}, column {e.colno}: invalid JSON: {e.msg}", source=source
            ) from e
        except DuplicateKeyError as e:
            raise ConfigError(str(e), source=source, path=str(e.key)) from e
    else:
        try:
            data = parse_yaml(text)
        except DuplicateKeyError as e:
            raise ConfigError(str(e), source=source, path=str(e.key)) from e
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
            problem = getattr(e, "problem", None) or str(e)
            raise ConfigError(f"{where}invalid YAML: {problem}", source=source) from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"top level must be a mapping, got {type(data).__name__}", source=source)
    return data


# ----------------------------------------------------------------------------- overrides


def parse_override(text: str, *, source: str = "<override>") -> tuple[str, Any]:
    """Splits ``"control.rate_hz=500"`` into ``("control.rate_hz", 500)``.

    The value is parsed as a YAML scalar or flow collection, so ``500``, ``0.5``, ``1e-3``,
    ``true``, ``null``, ``[1, 2]``, ``{a: 1}`` and ``foo`` all do what they look like; an empty
    value is ``None``.

    Args:
        text: One override, ``"dotted.key=value"``.
        source: Names the origin of the override in error messages.

    Returns:
        ``(dotted_key, value)``.

    Raises:
        ConfigError: No ``=``, an empty key or key segment, or a value that is not valid YAML.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep:
        raise ConfigError(f"override {text!r} is not of the form key=value", source=source)
    if not key or any(not part.strip() for part in key.split(".")):
        raise ConfigError(f"override {text!r} has an empty key or key segment", source=source)
    try:
        value = parse_yaml(raw)
    except (yaml.YAMLError, DuplicateKeyError) as e:
        raise ConfigError(
            f"override {text!r}: value {raw!r} is not valid YAML", source=source, path=key
        ) from e
    return ".".join(part.strip() for part in key.split(".")), value


def apply_overrides(
    data: Mapping[str, Any], overrides: Sequence[str], *, source: str = "<override>"
) -> dict[str, Any]:
    """Returns a copy of ``data`` with each ``key=value`` override set, in order.

    Missing intermediate mappings (or ``None`` placeholders) are created. A value replaces what
    was there, mappings included: ``tube={position_m: 1}`` drops the other ``tube`` keys of the
    file. Whether a key exists in the schema is checked later by :func:`load_dataclass`.

    Args:
        data: Nested mapping; not modified.
        overrides: Strings such as ``"control.rate_hz=500"``.
        source: Names the origin of the overrides in error messages.

    Returns:
        A new nested dict.

    Raises:
        ConfigError: A malformed override, or a key under a value that is not a mapping.
    """
    if isinstance(overrides, str):
        raise TypeError(f"overrides must be a sequence of strings, got the string {overrides!r}")
    result = _plain_copy(data)
    for text in overrides:
        key, value = parse_override(text, source=source)
        parts = key.split(".")
        node = result
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                prefix = ".".join(parts[: depth + 1])
                raise ConfigError(
                    f"cannot set {key!r} from override {text!r}: {prefix!r} holds "
                    f"{child!r} ({type(child).__name__}), not a mapping",
                    source=source,
                    path=prefix,
                )
            node = child
        node[parts[-1]] = value
    return result


def _plain_copy(value: Any) -> Any:
    """Deep copy turning every Mapping into a dict and tuples into lists."""
    if isinstance(value, Mapping):
        return {k: _plain_copy(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain_copy(v) for v in value]
    return value


def _deep_merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``top``; mappings merge recursively, anything else is replaced."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = _plain_copy(value)
    return out


# ----------------------------------------------------------------------------- typed loading


def load_config(
    cls: type[T],
    path: str | Path | None = None,
    *,
    overrides: Sequence[str] = (),
    base: Mapping[str, Any] | None = None,
) -> T:
    """Loads ``cls`` from ``base``, deep-merged with the file at ``path``, then ``overrides``.

    Args:
        cls: Frozen dataclass schema.
        path: YAML/JSON file, or ``None`` for ``base`` alone.
        overrides: ``"dotted.key=value"`` strings, applied last.
        base: Defaults (e.g. packaged ones) that the file refines.

    Returns:
        The validated config.

    Raises:
        ConfigError: Any problem; an error at, under or above an overridden key names that
            override (``--set control.rate_hz=fast``) as its source rather than the file.
    """
    data = _plain_copy(base) if base is not None else {}
    source = "<dict>"
    if path is not None:
        data = _deep_merge(data, load_yaml(path))
        source = str(path)
    data = apply_overrides(data, overrides, source="--set")
    try:
        return load_dataclass(cls, data, source=source)
    except ConfigError as e:
        # Blame the last override at, above or below the bad entry (``--set control.rate_hz=5``
        # for "unknown key 'control'"); an error about the whole document stays the file's.
        for text in reversed(overrides):
            key = parse_override(text)[0]
            if e.path and (
                e.path == key
                or e.path.startswith((key + ".", key + "["))
                or key.startswith(e.path + ".")
            ):
                raise ConfigError(e.detail, source=f"--set {text}", path=e.path) from e
        raise


def load_dataclass(cls: type[T], data: Mapping[str, Any] | None, *, source: str = "<dict>") -> T:
    """Builds the (possibly nested) dataclass ``cls`` from a plain mapping, strictly.

    Args:
        cls: Dataclass type; annotations may be strings (``from __future__ import annotations``).
        data: Mapping of field name to value; ``None`` means ``{}`` (all defaults).
        source: Names the origin of ``data`` in error messages.

    Returns:
        An instance of ``cls``.

    Raises:
        ConfigError: Unknown key, missing required key, bad value, or a ``ValueError`` raised by
            a ``__post_init__``.
        TypeError: ``cls`` is not a dataclass or uses an annotation this loader cannot read.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"load_dataclass needs a dataclass type, got {cls!r}")
    return _build(cls, data, "", source)


@functools.lru_cache(maxsize=None)
def _schema(cls: type) -> tuple[tuple[dataclasses.Field, ...], dict[str, Any]]:
    fields = tuple(f for f in dataclasses.fields(cls) if f.init)
    return fields, typing.get_type_hints(cls)


def _join(path: str, key: object) -> str:
    return f"{path}.{key}" if path else str(key)


def _build(cls: type, data: Any, path: str, source: str) -> Any:
    if data is None:
        data = {}  # an empty YAML section (``tube:``) means "all defaults"
    if not isinstance(data, Mapping):
        raise ConfigError(
            f"{path or '<root>'}: expected a mapping for {cls.__name__}, got "
            f"{data!r} ({type(data).__name__})",
            source=source,
            path=path,
        )
    fields, hints = _schema(cls)
    names = [f.name for f in fields]
    for key in data:
        if key not in names:
            bad = _join(path, key)
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = (
                f"did you mean {_join(path, close[0])!r}?"
                if close
                else (f"valid keys: {', '.join(names)}" if names else f"{cls.__name__} has no keys")
            )
            raise ConfigError(f"unknown key {bad!r} ({hint})", source=source, path=bad)
    kwargs = {}
    for f in fields:
        sub = _join(path, f.name)
        if f.name in data:
            kwargs[f.name] = _convert(hints[f.name], data[f.name], sub, source)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing required key {sub!r}", source=source, path=sub)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{path or cls.__name__}: {e}", source=source, path=path) from e


def _type_name(tp: Any) -> str:
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, path: str, source: str) -> Any:
    """Checks ``value`` against annotation ``tp``; returns it in the annotated type."""

    def fail(expected: str) -> typing.NoReturn:
        raise ConfigError(
            f"{path or '<root>'}: expected {expected}, got {value!r} ({type(value).__name__})",
            source=source,
            path=path,
        )

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return _plain_copy(value)
    if origin is typing.Union or origin is types.UnionType:
        if value is None:
            if _NONE_TYPE in args:
                return None
            fail(_type_name(tp))
        options = [a for a in args if a is not _NONE_TYPE]
        if len(options) == 1:
            return _convert(options[0], value, path, source)
        options.sort(key=lambda a: type(value) is not a)  # exact match first: int | float keeps 1.0
        deeper = []
        for option in options:
            try:
                return _convert(option, value, path, source)
            except ConfigError as e:
                if e.path != path:
                    deeper.append(e)
        if len(deeper) == 1:  # only one option got inside the value: its error is the useful one
            raise deeper[0]
        fail(" | ".join(_type_name(a) for a in args))
    if origin is typing.Literal:
        for allowed in args:
            if type(value) is type(allowed) and value == allowed:
                return allowed
        fail("one of " + ", ".join(repr(a) for a in args))
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(tp, value, path, source)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return _convert_enum(tp, value, fail)
    if tp is bool:
        if not isinstance(value, bool):
            fail("bool (true/false)")
        return value
    if tp is int:
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            return int(value)
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            return int(value)
        fail("int")
    if tp is float:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            with contextlib.suppress(OverflowError):  # float(10**400)
                if math.isfinite(out := float(value)):
                    return out
        fail("a finite float")
    if tp is str:
        if not isinstance(value, str):
            fail("str")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            fail("path string")
        return Path(value)
    if origin is tuple or tp is tuple:
        if not isinstance(value, (list, tuple)):
            fail(_type_name(tp))
        if not args or (len(args) == 2 and args[1] is Ellipsis):
            item_tp = args[0] if args else Any
            return tuple(_convert(item_tp, v, f"{path}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(
                f"{path or '<root>'}: expected {len(args)} items ({_type_name(tp)}), got "
                f"{len(value)}: {value!r}",
                source=source,
                path=path,
            )
        return tuple(
            _convert(a, v, f"{path}[{i}]", source) for i, (a, v) in enumerate(zip(args, value))
        )
    if origin is list or tp is list:
        if not isinstance(value, (list, tuple)):
            fail(_type_name(tp))
        item_tp = args[0] if args else Any
        return [_convert(item_tp, v, f"{path}[{i}]", source) for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            fail(_type_name(tp))
        key_tp, val_tp = args if args else (Any, Any)
        return {
            _convert(key_tp, k, _join(path, k), source): _convert(val_tp, v, _join(path, k), source)
            for k, v in value.items()
        }
    raise TypeError(f"{path or '<root>'}: unsupported config annotation {tp!r}")


def _convert_enum(
    tp: type[enum.Enum], value: Any, fail: Callable[[str], typing.NoReturn]
) -> enum.Enum:
    if isinstance(value, tp):
        return value
    for member in tp:
        if type(member.value) is type(value) and member.value == value:
            return member
    if isinstance(value, str) and value in tp.__members__:
        return tp[value]
    fail(f"one of {', '.join(repr(m.value) for m in tp)} (or names {', '.join(tp.__members__)})")


# ----------------------------------------------------------------------------- dumping


def config_to_dict(obj: Any) -> dict[str, Any]:
    """Turns a config dataclass into plain Python data that :func:`load_dataclass` reads back.

    Enums become their values, tuples become lists, paths become strings; fields with
    ``init=False`` (derived values) are left out.

    Args:
        obj: Dataclass instance.

    Returns:
        Nested dict of ``bool``/``int``/``float``/``str``/``None``, lists and dicts.

    Raises:
        TypeError: ``obj`` is not a dataclass instance, or holds a value with no plain form.
    """
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        raise TypeError(f"config_to_dict needs a dataclass instance, got {obj!r}")
    return _to_plain(obj)


def _to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = (f for f in dataclasses.fields(value) if f.init)
        return {f.name: _to_plain(getattr(value, f.name)) for f in fields}
    if isinstance(value, enum.Enum):
        return _to_plain(value.value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {_to_plain(k): _to_plain(v) for k, v in value.items()}
    raise TypeError(f"config value {value!r} ({type(value).__name__}) has no plain form")


def config_hash(obj: Any) -> str:
    """Stable SHA-256 hex digest of a config, for cache keys.

    The digest is over canonical JSON of :func:`config_to_dict`: sorted keys, no whitespace,
    floats written by ``repr`` (shortest round-trip form, which is what ``json`` uses), so it
    does not depend on key order in the source file or on the Python session.

    Args:
        obj: Dataclass instance.

    Returns:
        64 lowercase hex characters.
    """
    text = json.dumps(config_to_dict(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()
