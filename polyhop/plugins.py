"""The one registry lookup: a name in a table → a ``"module:Attribute"`` target → the object.

The project's registries (services, perception devices, robot links) are plain dicts whose
entries name their implementation as a ``"module:Class"`` string, imported on demand, so that
choosing one implementation never imports another's dependencies (MuJoCo, torch, rerun). This
module is the one place that turns such a name into an object and the one place their errors
are worded:

* an unknown name is an :class:`UnknownNameError` (a :class:`KeyError`) whose message lists the
  known names and the closest one (``difflib``);
* a target that cannot be imported (its module, or one that module imports, is missing, or the
  module has no such attribute) is a :class:`PluginImportError` (an :class:`ImportError`) that
  names what was looked up, the target and the cause (chained as ``__cause__``).

Typical use::

    SERVICES = {"planner": "polyhop.deploy.planner_service:PlannerService", ...}
    cls = resolve(SERVICES, "planner", what="service")

Where an entry carries more than the target (a config class beside it), :func:`lookup` and
:func:`load` are the two halves of :func:`resolve`.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Mapping
from typing import Any, TypeVar

__all__ = ["UnknownNameError", "PluginImportError", "lookup", "load", "resolve"]

T = TypeVar("T")


class UnknownNameError(KeyError):
    """A name that is not in the table.

    Attributes:
        name: The name looked up.
        known: The table's names, sorted.
        suggestion: The closest known name, or ``None``.
    """

    def __init__(self, message: str, name: object, known: list[str], suggestion: str | None):
        super().__init__(message)
        self.name = name
        self.known = known
        self.suggestion = suggestion

    def __str__(self) -> str:  # the message as written (KeyError's str() would quote it)
        return str(self.args[0])


class PluginImportError(ImportError):
    """A registered target that cannot be imported.

    Attributes:
        target: The ``"module:Attribute"`` string.
        name: The module that failed to import (:class:`ImportError`'s own attribute).
    """

    def __init__(self, message: str, *, target: str, name: str | None = None) -> None:
        super().__init__(message, name=name)
        self.target = target


def lookup(table: Mapping[str, T], name: object, *, what: str) -> T:
    """The entry of ``name`` in ``table``.

    Args:
        table: Name → entry.
        name: The name to look up (any value: a bad one is an unknown name, not a TypeError).
        what: What the names are, for the message (``"service"``, ``"camera type"``).

    Raises:
        UnknownNameError: ``name`` is not in ``table``; the message is
            ``unknown <what> <name>; did you mean <closest>? (known: a, b, c)``.
    """
    try:
        return table[name]  # type: ignore[index]
    except (KeyError, TypeError):
        pass
    known = sorted(str(k) for k in table)
    close = difflib.get_close_matches(str(name), known, n=1)
    suggestion = close[0] if close else None
    hint = f"; did you mean {suggestion!r}?" if suggestion else ""
    raise UnknownNameError(
        f"unknown {what} {name!r}{hint} (known: {', '.join(known)})", name, known, suggestion
    )


def load(target: str, *, what: str = "") -> Any:
    """Imports ``"module:Attribute"`` (``Attribute`` may be dotted) and returns the attribute.

    Args:
        target: ``"package.module:Name"``.
        what: What is being loaded, for the message (``"service 'sim'"``).

    Raises:
        ValueError: ``target`` is not of the form ``module:Attribute``.
        PluginImportError: the module (or one it imports) cannot be imported, or it has no such
            attribute; the message names ``what``, the target and the cause.
    """
    module_name, sep, attr = target.partition(":")
    if not (sep and module_name and attr):
        raise ValueError(f"{what or 'target'} {target!r} is not of the form 'module:Attribute'")
    label = f"{what} ({target})" if what else target
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as e:
        raise PluginImportError(
            f"cannot load {label}: {type(e).__name__}: {e}", target=target, name=e.name
        ) from e
    try:
        for part in attr.split("."):
            obj = getattr(obj, part)
    except AttributeError as e:
        raise PluginImportError(
            f"cannot load {label}: module {module_name!r} has no attribute {attr!r}",
            target=target,
            name=module_name,
        ) from e
    return obj


def resolve(table: Mapping[str, str], name: object, *, what: str) -> Any:
    """The object registered as ``name``: :func:`lookup` then :func:`load` (imports on demand).

    Raises:
        UnknownNameError: unknown name (a :class:`KeyError`; known names and the closest one).
        PluginImportError: the target cannot be imported (an :class:`ImportError`).
    """
    return load(lookup(table, name, what=what), what=f"{what} {name!r}")
