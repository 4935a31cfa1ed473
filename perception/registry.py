"""The one registry of perception devices: a config's ``type`` → its implementation class.

Entries are ``"module:Class"`` strings imported on first use (by :mod:`polyhop.plugins`, as
every registry's), so choosing the ``opencv`` segmenter never imports torch and a
machine without the optional ``sam2`` package can still list and load every config. Each
implementation class carries its typed config as ``CONFIG``; that config's ``type`` field is
the registry key.

Typical use::

    cfg = config_from_dict("segmenter", {"type": "opencv", "min_area_px": 40})
    seg = create("segmenter", cfg)      # constructs, does not open
    with seg:
        instances = seg.segment(frame)
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import Any, ClassVar, Protocol

from polyhop.config import ConfigError, load_dataclass
from polyhop.plugins import lookup, resolve

__all__ = ["REGISTRY", "implementation", "config_class", "config_from_dict", "create", "kinds"]


class Implementation(Protocol):
    """What a registered camera or segmenter class offers the registry."""

    CONFIG: ClassVar[type]  # its typed config dataclass

    def __init__(self, config: Any, **kwargs: Any) -> None: ...


REGISTRY: dict[str, dict[str, str]] = {
    "camera": {
        "device": "polyhop.perception.cameras:DeviceCamera",
        "video": "polyhop.perception.cameras:VideoCamera",
        "folder": "polyhop.perception.cameras:FolderCamera",
        "topic": "polyhop.deploy.topic_camera:TopicCamera",
        "fake": "polyhop.perception.camera:FakeCamera",
    },
    "segmenter": {
        "opencv": "polyhop.perception.opencv_segmenter:OpenCVSegmenter",
        "promptable": "polyhop.perception.promptable:PromptableSegmenter",
        "sam2": "polyhop.perception.sam2_adapter:Sam2Segmenter",
        "fake": "polyhop.perception.segmenter:FakeSegmenter",
    },
}
"""Device kind → (config ``type`` → ``"module:Class"``)."""


def kinds(kind: str) -> list[str]:
    """The registered ``type`` names of a device kind (``"camera"`` or ``"segmenter"``)."""
    return sorted(lookup(REGISTRY, kind, what="device kind"))


def implementation(kind: str, type_name: str) -> type[Implementation]:
    """The class registered for ``type_name`` (imports its module on first use).

    Raises:
        KeyError: Unknown kind or type; the message suggests the closest registered one.
        ImportError: The implementation cannot be imported (the message names the target and
            the cause).
    """
    table = lookup(REGISTRY, kind, what="device kind")
    cls: type[Implementation] = resolve(table, type_name, what=f"{kind} type")
    return cls


def config_class(kind: str, type_name: str) -> type:
    """The typed config dataclass of a registered implementation."""
    return implementation(kind, type_name).CONFIG


def config_from_dict(
    kind: str,
    data: Mapping[str, Any] | None,
    *,
    source: str = "<dict>",
    path: str = "",
    default_type: str | None = None,
) -> Any:
    """Builds the typed config of the implementation named by ``data["type"]``, strictly.

    Args:
        kind: ``"camera"`` or ``"segmenter"``.
        data: The section, e.g. ``{"type": "video", "path": "run/video.mkv"}``.
        source: File the section came from (for messages).
        path: Dotted path of the section in that file (``"camera"``), prefixed to error paths.
        default_type: ``type`` to use when the section has none.

    Raises:
        ConfigError: No or unknown ``type``, an unknown key (with the closest valid one), or a
            bad value; the path starts with ``path``.
    """
    data = dict(data or {})
    type_name = data.get("type", default_type)
    where = f"{path}.type" if path else "type"
    if type_name is None:
        raise ConfigError(
            f"missing required key {where!r} (one of {', '.join(kinds(kind))})",
            source=source,
            path=where,
        )
    try:
        cls = config_class(kind, str(type_name))
    except KeyError as e:
        raise ConfigError(f"{where}: {e.args[0]}", source=source, path=where) from None
    data["type"] = type_name
    try:
        return load_dataclass(cls, data, source=source)
    except ConfigError as e:
        full = f"{path}.{e.path}" if path and e.path else (path or e.path)
        detail = e.detail.replace(f"'{e.path}'", f"'{full}'") if e.path else e.detail
        if path:
            detail = re.sub(
                r"did you mean '([^']+)'", lambda m: f"did you mean '{path}.{m[1]}'", detail
            )
        raise ConfigError(detail, source=source, path=full) from None


def create(kind: str, config: Any, **kwargs: Any) -> Any:
    """Constructs (never opens) the implementation of a typed config.

    Args:
        kind: ``"camera"`` or ``"segmenter"``.
        config: A config built by :func:`config_from_dict` (or directly).
        **kwargs: Passed to the constructor (e.g. ``bus=`` for the topic camera).
    """
    if not dataclasses.is_dataclass(type(config)):  # an instance (a class is no config)
        raise TypeError(f"create({kind!r}, ...) needs a config dataclass, got {config!r}")
    cls = implementation(kind, config.type)
    if not isinstance(config, cls.CONFIG):
        raise TypeError(
            f"{cls.__name__} needs a {cls.CONFIG.__name__}, got {type(config).__name__}"
        )
    return cls(config, **kwargs)
