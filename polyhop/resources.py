"""The files polyhop ships (package data) and the config paths users write.

Shipped files are found with :mod:`importlib.resources`, so an installed wheel, ``pip install .``
and an editable install of the checkout all find them, from any current directory:

* the repository's ``configs/`` folder (robots, planner, services, perception, zenoh profiles and
  the built-in scenarios), installed as the data package ``polyhop.configs``
  (:func:`config_dir`, :func:`shipped_config`);
* package data of other packages, e.g. ``deploy/graph.yaml`` and the perception weights
  (:func:`package_file`).

A path a user gives is a path (:func:`resolve_path`): absolute as given, relative to the current
directory otherwise. The one exception keeps the spelling that the shipped configs, the process
graph and the docs use for shipped files: a relative ``configs/...`` path that names nothing in
the current directory means the shipped file of that name.

A core module: it imports nothing of polyhop.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path, PurePath

__all__ = ["CONFIGS_PACKAGE", "config_dir", "package_file", "resolve_path", "shipped_config"]

#: The data package that holds the repository's ``configs/`` folder (pyproject.toml package-dir).
CONFIGS_PACKAGE = "polyhop.configs"

#: How config files, the graph and the docs spell a shipped config: ``configs/<kind>/<file>``.
_CONFIGS_PREFIX = "configs"


def package_file(package: str, *parts: str) -> Path:
    """The shipped file or folder ``parts`` inside ``package`` (a dotted name), on disk.

    It need not exist (the caller reports a missing file with its own message).

    Raises:
        ModuleNotFoundError: no such package (an editable install made before the package was
            added: reinstall it, ``pip install -e .``).
        RuntimeError: the package is not installed as files on disk (e.g. run from a zip).
    """
    root = resources.files(package)
    if not isinstance(root, Path):
        raise RuntimeError(
            f"{package} is not installed as files on disk ({root!r}); "
            "install polyhop with pip (a wheel or the checkout)"
        )
    return root.joinpath(*parts)


def config_dir() -> Path:
    """The shipped ``configs/`` folder (``configs/`` of the checkout in an editable install)."""
    return package_file(CONFIGS_PACKAGE)


def shipped_config(*parts: str) -> Path:
    """A shipped config file, e.g. ``shipped_config("robots", "archer.yaml")``."""
    return package_file(CONFIGS_PACKAGE, *parts)


def resolve_path(p: str | Path) -> Path:
    """A config-file path as the user wrote it, made absolute.

    Absolute: as given. Relative: relative to the current directory; when nothing is there and
    the path reads ``configs/<...>``, the shipped file of that name (so the shipped spelling
    ``configs/planner/default.yaml`` works from any directory and in an installed wheel, and a
    file of the user's own at that relative path still wins). Whether the file exists is the
    caller's to check: a path that names nothing comes back relative to the current directory.
    """
    p = Path(p)
    if p.is_absolute():
        return p
    here = Path.cwd() / p
    if here.exists():
        return here
    parts = PurePath(p).parts
    if len(parts) > 1 and parts[0] == _CONFIGS_PREFIX:
        shipped = shipped_config(*parts[1:])
        if shipped.exists():
            return shipped
    return here
