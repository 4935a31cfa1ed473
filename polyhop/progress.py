"""Progress of long commands: a bar on a terminal, nothing in a log.

The bars are `tqdm`'s (the well-kept library for this; nothing here re-implements it). This
module only fixes polyhop's policy in one place: bars go to stderr and only when stderr is a
terminal (``disable=None``), so a command piped to a file, run by ``polyhop up`` or by CI writes
no carriage-return noise; ``POLYHOP_PROGRESS=1`` forces them on, ``=0`` off. A finished bar is
left on screen only for the outermost loop (``leave``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

__all__ = ["progress", "counter", "enabled"]

T = TypeVar("T")


def enabled() -> bool:
    """Whether bars are drawn: ``POLYHOP_PROGRESS`` if set, else stderr is a terminal."""
    flag = os.environ.get("POLYHOP_PROGRESS", "").strip()
    if flag:
        return flag not in ("0", "false", "no", "off")
    return sys.stderr.isatty()


def progress(
    items: Iterable[T],
    desc: str,
    *,
    total: int | None = None,
    unit: str = "it",
    leave: bool = True,
) -> Iterator[T]:
    """``items``, with a bar named ``desc`` while they are consumed (see the module docstring).

    Args:
        items: what is iterated; ``total`` is taken from ``len(items)`` when it has one.
        desc: a few words for the bar (``"rendering scenes"``).
        total: the count when ``items`` has no length.
        unit: what one item is (``"scene"``, ``"step"``).
        leave: keep the finished bar on screen (False for an inner loop).
    """
    return iter(_bar(items, desc=desc, total=total, unit=unit, leave=leave))


def counter(desc: str, total: int, *, unit: str = "it", leave: bool = True) -> tqdm:
    """A bar to advance by hand (``bar.update(n)``, then ``bar.close()`` or use it as a context
    manager) for work done in chunks rather than items (the graph build's edge tests)."""
    return _bar(None, desc=desc, total=total, unit=unit, leave=leave, unit_scale=True)


def _bar(items: Iterable[T] | None, **kw: object) -> tqdm:
    """A tqdm bar with polyhop's policy (stderr, only when :func:`enabled`)."""
    return tqdm(items, file=sys.stderr, disable=not enabled(), dynamic_ncols=True, **kw)
