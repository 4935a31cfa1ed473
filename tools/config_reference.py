"""Every config key, read from the config dataclasses: ``docs/configuration.md`` and JSON Schema.

One walk (:func:`walk`) over a config dataclass gives each key its dotted path, type, default,
unit and meaning; :func:`render_markdown` writes the reference page from it
(``polyhop config docs``) and :func:`json_schema` a JSON Schema (draft 2020-12) of the same
file kind for editors (``polyhop config schema``). Nothing is written twice by hand:

* the meaning is the field's own ``# comment`` in the source (the comment lines right above
  the field, then the one on its line), else its entry in the dataclass docstring's
  ``Attributes:`` section, read with :mod:`ast` and :mod:`tokenize`;
* the unit is the field name's suffix, the naming rule of the code (``_m`` metres, ``_mps``
  m/s, ``_hz`` Hz, ...: :data:`UNITS`);
* the default is the value in context: ``ControlServiceConfig.link`` defaults to a
  ``UdpLinkConfig(watchdog_s=0.05)``, so its ``link.watchdog_s`` reads 0.05, not the class's
  0.02;
* a section typed by its ``type`` key (perception's ``camera:`` and ``segmenter:``) lists one
  table per registered type (:mod:`polyhop.perception.registry`).

Why not a library: pydantic (``TypeAdapter(cls).json_schema()``) and dataclasses-jsonschema
make JSON Schema from dataclasses, but they would be a new runtime dependency, know nothing of
the strict loader's rules (:mod:`polyhop.config`: an empty section means all defaults, an
integral float is an int, a ``type``-keyed section with a default type) nor of the source
comments, and the documentation needs the same walk anyway; a Markdown table is a join, not
worth tabulate. The schemas are validated with the ``jsonschema`` package in the tests
(tests/test_config_reference.py), against every shipped config file.

Regenerate the page with ``polyhop config docs --out docs/configuration.md`` (or
``python -m polyhop.tools.config_reference``); a test fails while it is not current.
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import functools
import importlib
import inspect
import io
import json
import re
import textwrap
import tokenize
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "UNITS",
    "Key",
    "Section",
    "Document",
    "FILE_KINDS",
    "documents",
    "document",
    "document_for_file",
    "walk",
    "render_markdown",
    "json_schema",
    "SCHEMA_DIALECT",
    "DOCS_PATH",
    "REGENERATE",
]

#: The JSON Schema dialect of :func:`json_schema`.
SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: Where the reference page lives, and the command that rewrites it.
DOCS_PATH = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
REGENERATE = "polyhop config docs --out docs/configuration.md"

#: Field-name suffix -> unit (the code's naming rule), longest suffix first.
UNITS: tuple[tuple[str, str], ...] = (
    ("_rad_per_mps2", "rad/(m/s²)"),
    ("_rad_per_mps", "rad/(m/s)"),
    ("_rad_per_m", "rad/m"),
    ("_nms_per_rad", "N·m·s/rad"),
    ("_nm_per_rad", "N·m/rad"),
    ("_ns_per_m", "N·s/m"),
    ("_n_per_m", "N/m"),
    ("_s_per_m", "s/m"),
    ("_per_m2", "1/m²"),
    ("_kgm2", "kg·m²"),
    ("_mps2", "m/s²"),
    ("_mps", "m/s"),
    ("_radps", "rad/s"),
    ("_m2", "m²"),
    ("_nm", "N·m"),
    ("_kg", "kg"),
    ("_hz", "Hz"),
    ("_deg", "deg"),
    ("_rad", "rad"),
    ("_px", "px"),
    ("_m", "m"),
    ("_s", "s"),
    ("_n", "N"),
)

_NONE = type(None)
_MISSING = dataclasses.MISSING


# --------------------------------------------------------------------------------- the walk


@dataclass(frozen=True)
class Key:
    """One key of a config file.

    Attributes:
        path: dotted key as ``--set`` takes it (``tube.position_m``); items of a list of
            sections appear as ``moves[].t_s``.
        hint: the field's resolved annotation.
        required: no default: the file must give it.
        default: the default in context, as plain data (``None`` also for "null"); unused
            when ``required``.
        unit: from the name's suffix (:data:`UNITS`), ``""`` when it names none.
        meaning: the field's comment (or docstring entry), one line.
        section: the nested section of a dataclass-typed field.
        items: the section of each item of a ``tuple[Dataclass, ...]`` field.
        variants: ``type`` -> section, for a section typed by its ``type`` key.
        default_type: the type a typed section without ``type`` gets.
    """

    path: str
    name: str
    hint: Any
    required: bool
    default: Any = None
    unit: str = ""
    meaning: str = ""
    section: Section | None = None
    items: Section | None = None
    variants: dict[str, Section] | None = None
    default_type: str | None = None


@dataclass(frozen=True)
class Section:
    """The keys of one dataclass (a file, or a section of one)."""

    cls: type
    doc: str
    keys: tuple[Key, ...]


def unit_of(name: str) -> str:
    """The unit a field name's suffix says (``"m/s"`` for ``vmax_mps``), or ``""``."""
    for suffix, unit in UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _strip_optional(hint: Any) -> tuple[Any, bool]:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if (origin is typing.Union or origin is types.UnionType) and _NONE in args:
        rest = [a for a in args if a is not _NONE]
        return (rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]), True
    return hint, False


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _type_literal(cls: type) -> str | None:
    """The value of a config class's ``type: Literal["x"]`` field, if it has one."""
    hint = typing.get_type_hints(cls).get("type")
    if typing.get_origin(hint) is Literal and len(typing.get_args(hint)) == 1:
        return str(typing.get_args(hint)[0])
    return None


@functools.lru_cache(maxsize=None)
def _typed_registries() -> tuple[tuple[str, tuple[tuple[str, type], ...]], ...]:
    """Perception's device kinds: ``(kind, ((type, config class), ...))``."""
    from polyhop.perception.registry import REGISTRY, config_class

    return tuple(
        (kind, tuple((name, config_class(kind, name)) for name in sorted(table)))
        for kind, table in REGISTRY.items()
    )


def _variants_of(tp: Any) -> dict[str, type] | None:
    """``type`` -> config class when a field of annotation ``tp`` is typed by its ``type`` key:
    the base class of a registry's configs, or a union of dataclasses with ``type`` literals."""
    union = typing.get_origin(tp) in (typing.Union, types.UnionType)
    options = typing.get_args(tp) if union else ()
    if options and all(_is_dataclass_type(a) and _type_literal(a) for a in options):
        return {str(_type_literal(a)): a for a in options}
    if not _is_dataclass_type(tp):
        return None
    for _kind, entries in _typed_registries():
        classes = [c for _, c in entries]
        if tp not in classes and all(issubclass(c, tp) for c in classes):
            return dict(entries)
    return None


def _default_instance(cls: type) -> Any:
    """``cls()`` when every field has a default, else ``None``."""
    try:
        return cls()
    except TypeError:
        return None


def _plain(value: Any) -> Any:
    """A default as the plain data a file would hold (enums by value, tuples as lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _markdown(text: str) -> str:
    """reStructuredText's inline code (````x````, ``:class:`~a.B```) as Markdown's (```x```)."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"`\1`", text)
    return re.sub(r"``([^`]+)``", r"`\1`", text)


def _doc(cls: type) -> str:
    """The first paragraph of a class's own docstring, one line (``""`` for the signature that
    :func:`dataclasses.dataclass` puts there when there is none)."""
    text = cls.__dict__.get("__doc__") or ""
    if not text or text.startswith(f"{cls.__name__}("):
        return ""
    first = inspect.cleandoc(text).split("\n\n")[0]
    return _markdown(" ".join(first.split()))


def _type_key_note(name: str, hint: Any) -> str:
    """What a bare ``type: Literal["x"]`` field means: it names the type its table is of."""
    if name == "type" and typing.get_origin(hint) is Literal and len(typing.get_args(hint)) == 1:
        return "names this type (the table's)"
    return ""


def walk(cls: type, instance: Any = None, prefix: str = "") -> Section:
    """The keys of config dataclass ``cls``, recursively.

    Args:
        cls: the dataclass.
        instance: the default in context (``None``: ``cls()`` where that works).
        prefix: dotted path of the section (``""`` for a file).
    """
    if instance is None:
        instance = _default_instance(cls)
    hints = typing.get_type_hints(cls)
    notes = _field_notes(cls)
    keys = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        path = f"{prefix}{f.name}"
        hint = hints[f.name]
        if instance is not None:
            value, required = getattr(instance, f.name), False
        elif f.default is not _MISSING:
            value, required = f.default, False
        elif f.default_factory is not _MISSING:
            value, required = f.default_factory(), False
        else:
            value, required = None, True
        inner, _ = _strip_optional(hint)
        kw: dict[str, Any] = {}
        variants = _variants_of(inner)
        if variants is not None:
            kw["variants"] = {
                name: walk(c, value if type(value) is c else None, f"{path}.")
                for name, c in variants.items()
            }
            if value is not None and not required:
                kw["default_type"] = next(
                    (n for n, c in variants.items() if type(value) is c), None
                )
        elif _is_dataclass_type(inner):
            kw["section"] = walk(inner, value if isinstance(value, inner) else None, f"{path}.")
        elif typing.get_origin(inner) is tuple and _is_dataclass_type(
            (typing.get_args(inner) or (None,))[0]
        ):
            kw["items"] = walk(typing.get_args(inner)[0], None, f"{path}[].")
        keys.append(
            Key(
                path=path,
                name=f.name,
                hint=hint,
                required=required,
                default=None if required or kw.get("section") else _plain(value),
                unit=unit_of(f.name),
                meaning=notes.get(f.name, "") or _type_key_note(f.name, inner),
                **kw,
            )
        )
    return Section(cls=cls, doc=_doc(cls), keys=tuple(keys))


# ------------------------------------------------------------------- comments and docstrings


@functools.lru_cache(maxsize=None)
def _own_notes(cls: type) -> dict[str, str]:
    """``field -> meaning`` from the comments of the fields ``cls`` itself declares."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source (a class made at run time)
        return {}
    lines = source.splitlines()
    comments: dict[int, str] = {}  # 1-based line -> comment text
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    node = ast.parse(source).body[0]
    notes: dict[str, str] = {}
    if not isinstance(node, ast.ClassDef):
        return notes
    group = ""  # a comment block above a field also covers the bare fields right below it
    previous_end = 0
    for stmt in node.body:
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            group, previous_end = "", 0
            continue
        above: list[str] = []
        n = stmt.lineno - 1
        while n >= 1 and lines[n - 1].strip().startswith("#"):
            above.insert(0, comments.get(n, ""))
            n -= 1
        end = stmt.end_lineno or stmt.lineno
        trailing = [comments[i] for i in range(stmt.lineno, end + 1) if i in comments]
        text = " ".join(t for t in (*above, *trailing) if t)
        name = stmt.target.id
        if above:
            group = f"see `{name}`"
        elif trailing or stmt.lineno != previous_end + 1:
            group = ""
        if text:
            notes[name] = text
        elif group:
            notes[name] = group
        previous_end = end
    return notes


def _attributes(cls: type) -> dict[str, str]:
    """``name -> text`` of the ``Attributes:`` section of the class docstring."""
    text = cls.__dict__.get("__doc__") or ""
    doc = inspect.cleandoc(text).splitlines()
    out: dict[str, str] = {}
    try:
        start = next(i for i, line in enumerate(doc) if line.strip() == "Attributes:")
    except StopIteration:
        return out
    indent = None
    name = None
    for line in doc[start + 1 :]:
        if not line.strip():
            continue
        lead = len(line) - len(line.lstrip())
        if lead == 0:  # the next section
            break
        indent = lead if indent is None else indent
        m = re.match(r"(\w+)(?: \([^)]*\))?:\s*(.*)", line.strip())
        if lead == indent and m:
            name = m[1]
            out[name] = m[2]
        elif name is not None:
            out[name] += " " + line.strip()
    return out


def _field_notes(cls: type) -> dict[str, str]:
    """``field -> meaning`` for every field of ``cls``: its comment, else its docstring entry;
    a field a subclass redeclares without either keeps the base class's."""
    notes: dict[str, str] = {}
    for c in reversed(cls.__mro__):  # a subclass's own words win, a base's stay otherwise
        if dataclasses.is_dataclass(c):
            notes.update(_attributes(c))
            notes.update(_own_notes(c))
    return {name: _markdown(text) for name, text in notes.items()}


# ------------------------------------------------------------------------------ documents


@dataclass(frozen=True)
class Document:
    """A kind of config file.

    Attributes:
        kind: ``robot``, ``planner``, ``perception``, ``service NAME``, ``link TYPE``.
        title: heading of its part of the reference.
        cls: its dataclass.
        files: glob patterns of its shipped files, relative to the repository (``()``: none).
        about: what it holds and who reads it, a sentence or two.
    """

    kind: str
    title: str
    cls: type
    files: tuple[str, ...] = ()
    about: str = ""


#: The config files that are not a service's or a link's: ``(kind, title, "module:Class",
#: shipped files, what it holds and who reads it)``. A new kind of config file is one more row.
FILE_KINDS: tuple[tuple[str, str, str, tuple[str, ...], str], ...] = (
    (
        "robot",
        "Robot",
        "polyhop.robot:RobotConfig",
        ("configs/robots/*.yaml",),
        "The robot's limits, tracking tube, tracker gains, body and hardware: `polyhop plan "
        "--robot FILE --set robot.KEY=V`, the `sim` commands, every service (`--robot-config`).",
    ),
    (
        "planner",
        "Planner",
        "polyhop.planning.planner:PlannerConfig",
        ("configs/planner/*.yaml",),
        "Graph, cut and re-timing: `polyhop plan --planner FILE --set planner.KEY=V`; the "
        "planner service's `planner_config` and `planner_overrides`.",
    ),
    (
        "perception",
        "Perception",
        "polyhop.perception.config:PerceptionConfig",
        ("configs/perception/*.yaml",),
        "Camera, segmenter, masks to polygons, calibration: `polyhop perception detect "
        "--config FILE --set KEY=V`, `polyhop replay --config FILE`; the perception "
        "service's `perception_config` and `perception_overrides`.",
    ),
    (
        "site",
        "Site",
        "polyhop.deploy.site:SiteConfig",
        ("configs/sites/*.yaml",),
        "Where the robot hops in hardware mode, which has no scenario file: `polyhop up --mode "
        "hardware --site FILE` (docs/hardware.md).",
    ),
)


def _load(target: str) -> type:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


@functools.lru_cache(maxsize=None)
def documents() -> tuple[Document, ...]:
    """Every kind of config file: :data:`FILE_KINDS`, each service of
    :data:`polyhop.deploy.registry.SERVICES` (its class's ``CONFIG``), each link type of
    :data:`polyhop.control.link.LINK_TYPES`."""
    from polyhop.control.link import LINK_TYPES
    from polyhop.deploy.registry import SERVICES, service_class
    from polyhop.deploy.service import Service

    docs = [
        Document(kind, title, _load(target), files, about)
        for kind, title, target, files, about in FILE_KINDS
    ]
    for name in SERVICES:
        cls = service_class(name)
        assert issubclass(cls, Service)  # what the registry holds (its CONFIG typed there)
        docs.append(
            Document(
                f"service {name}",
                f"Service `{name}`",
                cls.CONFIG,
                (f"configs/services/{name}.yaml", f"configs/services/{name}-*.yaml"),
                f"`polyhop service {name} --config FILE --set KEY=V`; `polyhop up --config "
                f"{name}=FILE --set {name}.KEY=V`.",
            )
        )
    for type_name, (cls, _target) in LINK_TYPES.items():
        docs.append(
            Document(
                f"link {type_name}",
                f"Robot link `{type_name}`",
                cls,
                (),
                "A robot link's `link:` section, chosen by its `type` (control/link.py "
                "`LINK_TYPES`); the control service's is a `udp` link.",
            )
        )
    return tuple(docs)


def document(kind: str) -> Document:
    """The document of ``kind`` (``"robot"``, ``"service planner"``, ...).

    Raises:
        KeyError: unknown kind; the message lists the known ones.
    """
    kind = " ".join(kind.split())
    for d in documents():
        if d.kind == kind:
            return d
    raise KeyError(f"unknown config kind {kind!r}; known: {', '.join(d.kind for d in documents())}")


def document_for_file(path: str | Path, root: str | Path) -> Document | None:
    """The document a config file under ``root`` (the repository) is an instance of, if any."""
    rel = Path(path).resolve().relative_to(Path(root).resolve())
    for d in documents():
        if any(
            rel.match(pattern) and len(rel.parts) == len(Path(pattern).parts) for pattern in d.files
        ):
            return d
    return None


# ------------------------------------------------------------------------------ the types


def type_text(hint: Any) -> str:
    """A short, YAML-minded name of an annotation (``float | null``, ``[float, float]``)."""
    inner, nullable = _strip_optional(hint)
    text = _type_text(inner)
    return f"{text} | null" if nullable else text


def _type_text(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return "any"
    if origin is typing.Union or origin is types.UnionType:
        return " | ".join(_type_text(a) if a is not _NONE else "null" for a in args)
    if origin is Literal:
        return " | ".join(json.dumps(a) for a in args)
    if _is_dataclass_type(tp):
        return "section"
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return " | ".join(json.dumps(m.value) for m in tp)
    if tp is Path:
        return "path"
    if tp in (bool, int, float, str):
        return tp.__name__
    if origin is tuple or tp is tuple:
        if not args or (len(args) == 2 and args[1] is Ellipsis):
            return f"[{_type_text(args[0]) if args else 'any'}, ...]"
        return "[" + ", ".join(_type_text(a) for a in args) + "]"
    if origin is list or tp is list:
        return f"[{_type_text(args[0]) if args else 'any'}, ...]"
    if origin is dict or tp is dict:
        k, v = args if args else (Any, Any)
        return f"{{{_type_text(k)}: {_type_text(v)}}}"
    return getattr(tp, "__name__", str(tp))


# ------------------------------------------------------------------------------ Markdown

HEADER = """\
# Configuration reference

<!-- GENERATED from the config dataclasses by polyhop/tools/config_reference.py: do not edit.
     Edit the field comments in the source and run `{regenerate}`
     (tests/test_config_reference.py fails while this file is not current). -->

Every config file of polyhop is loaded **strictly** into a frozen dataclass
(`polyhop/config.py`): a key the dataclass does not know is an error that names the file, the
dotted key and the closest valid key; a missing key keeps its default (listed below); a value
must have the listed type (an integer is also a `float`, an integral float such as `2.0` also
an `int`; `null` only where the type says `| null`; lists for `[...]`); an empty section
(`tube:`) means all its defaults. `--set KEY=VALUE` takes the dotted keys of these tables
(`polyhop plan --set robot.tube.position_m=0.06`, `polyhop up --set mpc.rate_hz=50`,
`polyhop service viz --set live=serve`); the value is read as YAML.

The tables are generated from the dataclasses: the meaning is each field's comment in the
source, the unit follows from the field name's suffix (the code's naming rule: `_m` metres,
`_mps` m/s, `_mps2` m/s², `_s` seconds, `_hz` Hz, `_rad` radians, `_px` pixels, ...), the
default is the one in context (a section's defaults as its parent sets them).

**Editors.** `polyhop config schema --kind KIND --out FILE` writes a JSON Schema (draft 2020-12)
of a kind of file, generated from the same dataclasses, for completion and validation, e.g. in
VS Code with the YAML extension (`.vscode/settings.json`; write the schemas there first). Kinds:
{kinds}. The extension reads schemas by draft-07's rules; these use no keyword whose meaning
differs between the two drafts, so it checks the same (it skips only `prefixItems`, the item
types of a fixed-length list of mixed types).

```json
"yaml.schemas": {{
  ".vscode/robot.schema.json": "configs/robots/*.yaml",
  ".vscode/planner.schema.json": "configs/planner/*.yaml",
  ".vscode/service-planner.schema.json": ["configs/services/planner.yaml", "configs/services/planner-*.yaml"]
}}
```

or a first line `# yaml-language-server: $schema=PATH` in the file.

**Files that are not dataclasses** (described here by hand):

* *Scenario* files (`configs/scenarios/*.yaml`, `polyhop scenario ...`; the contract and each
  field's error: `planning/scenario.py`, README "Scenario file"): `name`, `workspace: [xmin,
  ymin, xmax, ymax]` (m), `start` and `goal: [x, y, vx, vy]` (m, m/s), `obstacles` (convex
  polygons `[[x, y], ...]`, m, either orientation), optional `limits: {{vmax, amax, margin}}`
  that may only tighten the robot's.
* *Zenoh profiles* (`configs/zenoh/*.json5`, `--zenoh NAME|FILE`): a plain zenoh 1.x config
  plus `metadata.polyhop.listen` (process name -> the endpoints it listens on) and, for an
  authenticated bus, `metadata.polyhop.tls.dir` ([deploy.md](deploy.md#zenoh-profiles)).
* The *process graph* (`deploy/graph.yaml`, checked by `polyhop graph --check`): services, their
  inputs and outputs per mode ([deploy.md](deploy.md)).
* *Calibrations* (`calib.yaml` from `polyhop calibrate`) and *marker layouts* (`markers.yaml`):
  written and read by perception ([perception.md](perception.md)).

## Contents

{contents}
"""


def _anchor(title: str) -> str:
    """GitHub's heading anchor of ``title``."""
    text = re.sub(r"[^\w\- ]", "", title.lower())
    return text.replace(" ", "-")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _code(text: str) -> str:
    return f"`{_cell(text)}`" if text else ""


def _default_text(key: Key) -> str:
    if key.required:
        return "required"
    if key.section is not None:
        return ""
    if key.variants is not None:
        return _code(f"type: {key.default_type}") if key.default_type else ""
    return _code(json.dumps(key.default, ensure_ascii=False))


def _key_type(key: Key) -> str:
    if key.variants is not None:
        return "section by `type`: " + ", ".join(f"`{n}`" for n in key.variants)
    if key.items is not None:
        return "list of sections"
    return _code(type_text(key.hint))


def _meaning(key: Key) -> str:
    """A key's meaning; a section's is its field comment, else its dataclass's docstring."""
    sub = key.section or key.items
    return key.meaning or (sub.doc if sub is not None else "")


def _rows(section: Section, later: list[tuple[str, Key]]) -> list[str]:
    rows = []
    for key in section.keys:
        meaning = _meaning(key)
        sub = key.section or key.items
        if key.variants is not None:
            later.append((key.path, key))
            meaning = f"{meaning} (tables below)" if meaning else "tables below"
        rows.append(
            f"| {_code(key.path)} | {_key_type(key)} | {_default_text(key)} | "
            f"{_cell(key.unit)} | {_cell(meaning)} |"
        )
        if sub is not None:
            rows.extend(_rows(sub, later))
    return rows


def _table(section: Section, level: int, title: str) -> list[str]:
    later: list[tuple[str, Key]] = []
    out = ["| key | type | default | unit | meaning |", "|---|---|---|---|---|"]
    out += _rows(section, later)
    for path, key in later:
        assert key.variants is not None
        for name, sub in key.variants.items():
            heading = f"{title}: `{path}` with `type: {name}`"
            out += ["", f"{'#' * (level + 1)} {heading}", ""]
            text = f"{sub.doc} " if sub.doc else ""
            if name == key.default_type:
                text += f"The default when `{path}` has no `type`. "
            text += f"Dataclass `{sub.cls.__module__}.{sub.cls.__qualname__}`."
            out += [text, ""]
            out += _table(sub, level + 1, title)
    return out


def render_markdown() -> str:
    """The text of ``docs/configuration.md``."""
    docs = documents()
    contents = "\n".join(f"* [{d.title}](#{_anchor(d.title)}): `{d.kind}`" for d in docs)
    heads = (d.kind.split()[0] + (" NAME" if " " in d.kind else "") for d in docs)
    kinds = ", ".join(f"`{k}`" for k in dict.fromkeys(heads))
    out = [HEADER.format(regenerate=REGENERATE, contents=contents, kinds=kinds).rstrip("\n")]
    for d in docs:
        section = walk(d.cls)
        out += ["", f"## {d.title}", ""]
        files = ", ".join(f"`{f}`" for f in d.files) if d.files else "no file of its own"
        cls = f"`{d.cls.__module__}.{d.cls.__qualname__}`"
        lead = f"{section.doc} " if section.doc else ""
        out += [f"{lead}{d.about} Files: {files}; dataclass {cls}.", ""]
        out += _table(section, 2, d.title)
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------- JSON Schema


def _hint_schema(tp: Any) -> dict[str, Any]:
    inner, nullable = _strip_optional(tp)
    s = _plain_schema(inner)
    if not nullable:
        return s
    if set(s) == {"type"}:
        types_ = s["type"] if isinstance(s["type"], list) else [s["type"]]
        return {"type": [*types_, "null"]}
    if set(s) == {"enum"}:
        return {"enum": [*s["enum"], None]}
    return {"anyOf": [s, {"type": "null"}]}


def _plain_schema(tp: Any) -> dict[str, Any]:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return {}
    if origin is typing.Union or origin is types.UnionType:
        return {"anyOf": [_hint_schema(a) for a in args]}
    if origin is Literal:
        return {"enum": list(args)}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return {"enum": [m.value for m in tp] + [m for m in tp.__members__]}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if tp in (str, Path):
        return {"type": "string"}
    if origin is tuple or tp is tuple:
        if not args or (len(args) == 2 and args[1] is Ellipsis):
            return {"type": "array", "items": _hint_schema(args[0]) if args else {}}
        # maxItems, not `items: false`: draft-07 readers (VS Code's YAML extension) take a
        # boolean `items` as "no items" and skip prefixItems; the lengths mean the same to both
        prefix = [_hint_schema(a) for a in args]
        s: dict[str, Any] = {"type": "array", "prefixItems": prefix}
        if all(p == prefix[0] for p in prefix):  # [float, float, float]: draft-07 checks them
            s["items"] = prefix[0]
        return {**s, "minItems": len(args), "maxItems": len(args)}
    if origin is list or tp is list:
        return {"type": "array", "items": _hint_schema(args[0]) if args else {}}
    if origin is dict or tp is dict:
        return {"type": "object", "additionalProperties": _hint_schema(args[1]) if args else {}}
    raise TypeError(f"no JSON Schema for the config annotation {tp!r}")


def _description(key: Key) -> str:
    meaning = _meaning(key)
    return f"{meaning} [{key.unit}]" if key.unit else meaning


def _key_schema(key: Key) -> dict[str, Any]:
    if key.variants is not None:
        s = _typed_schema(key)
    elif key.section is not None:
        s = _section_schema(key.section)
        s.pop("description", None)
    elif key.items is not None:
        s = {"type": "array", "items": _section_schema(key.items)}
        _, nullable = _strip_optional(key.hint)
        if nullable:
            s["type"] = ["array", "null"]
    else:
        s = _hint_schema(key.hint)
    out: dict[str, Any] = {}
    if desc := _description(key):
        out["description"] = desc
    if not key.required and key.section is None and key.variants is None:
        out["default"] = key.default
    return {**out, **s}


def _typed_schema(key: Key) -> dict[str, Any]:
    """A section typed by its ``type``: the keys of the type it names (of the default type
    when it names none)."""
    assert key.variants is not None
    names = list(key.variants)
    type_prop: dict[str, Any] = {"enum": names}
    if key.default_type:
        type_prop["default"] = key.default_type
    rules: list[dict[str, Any]] = [
        {
            "if": {"properties": {"type": {"const": name}}, "required": ["type"]},
            "then": _section_schema(sub),
        }
        for name, sub in key.variants.items()
    ]
    if key.default_type:
        rules.append(
            {
                "if": {"type": "object", "not": {"required": ["type"]}},
                "then": _section_schema(key.variants[key.default_type]),
            }
        )
    s: dict[str, Any] = {
        "type": ["object", "null"],
        "properties": {"type": type_prop},
        "allOf": rules,
    }
    if not key.default_type:
        s["required"] = ["type"]
    return s


def _section_schema(section: Section) -> dict[str, Any]:
    s: dict[str, Any] = {}
    if section.doc:
        s["description"] = section.doc
    # null: an empty section (`tube:`) means all defaults, an empty file too
    s["type"] = ["object", "null"]
    s["properties"] = {key.name: _key_schema(key) for key in section.keys}
    s["additionalProperties"] = False
    required = [key.name for key in section.keys if key.required]
    if required:
        s["required"] = required
    return s


def json_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a config file kind (see :func:`document`).

    Raises:
        KeyError: unknown kind.
    """
    d = document(kind)
    body = _section_schema(walk(d.cls))
    title = f"polyhop {d.kind} config"
    files = f" Files: {', '.join(d.files)}." if d.files else ""
    about = body.pop("description", "")
    return {
        "$schema": SCHEMA_DIALECT,
        "title": title,
        "description": f"{about + ' ' if about else ''}{d.about}{files} "
        f"Generated from {d.cls.__module__}.{d.cls.__qualname__} "
        "(polyhop config schema); docs/configuration.md lists every key.",
        **body,
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m polyhop.tools.config_reference [FILE]``: write the reference page."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else DOCS_PATH
    path.write_text(render_markdown(), encoding="utf-8")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
