"""Planning scenarios: the input file contract (README, "Scenario file"), loaded strictly.

A scenario file (YAML; JSON accepted) looks like::

    name: forest-500-s0                       # optional; defaults to the file's stem
    workspace: [xmin, ymin, xmax, ymax]       # metres, world frame
    start: [x, y, vx, vy]                     # metres, m/s
    goal:  [x, y, vx, vy]
    obstacles:                                # convex polygons, either orientation
      - [[x, y], [x, y], [x, y]]
    limits: {vmax: 1.0, amax: 2.0, margin: 0.1}   # optional; each key optional

Loading is strict: a missing required key, an unknown key (with the closest valid key
suggested), a value of the wrong type or length, a NaN or infinity anywhere, an empty
workspace, a start or goal position outside the workspace, a polygon that is not convex (see
:mod:`polyhop.planning.polygon`), a limit that is not positive and an empty or unparseable file
all raise :class:`ScenarioError`, naming the file, the dotted field and the bad value. Nothing
is clamped or repaired. A start or goal *inside an obstacle* is deliberately not an error here:
the planner reports it as ``start_in_collision`` / ``goal_in_collision``.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeGuard

import numpy as np
import yaml

from polyhop.config import DuplicateKeyError, parse_json, parse_yaml
from polyhop.planning.polygon import MAX_OBSTACLES, PolygonError, validate_convex_polygon

__all__ = [
    "Limits",
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "save_scenario",
    "scenario_from_dict",
    "scenario_to_dict",
]

_MISSING = object()
_REQUIRED_KEYS = ("workspace", "start", "goal", "obstacles")
_TOP_KEYS = ("name", "workspace", "start", "goal", "obstacles", "limits")
_ENTRY_NAMES = {
    "workspace": "[xmin, ymin, xmax, ymax]",
    "start": "[x, y, vx, vy]",
    "goal": "[x, y, vx, vy]",
}


def _short_repr(value: object, limit: int = 100) -> str:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


#: Largest scenario file read (checked before reading).
MAX_FILE_BYTES = 8 << 20


class ScenarioError(ValueError):
    """A scenario file or value that does not meet the contract.

    Attributes:
        field: Dotted path of the offending entry: ``"obstacles[3]"``, ``"start[2]"``,
            ``"limits.vmax"``; ``""`` for the file as a whole (missing, empty, unparseable).
        problem: What is wrong, without the source and field.
        value: The offending value, or ``None`` when there is none to show.
        source: The file path (or ``"<dict>"``), or ``None`` when not known yet.
        problems: Every problem found in the same value, this one first (``scenario check``
            reports them all; the message is the first one's). Independent entries are all
            checked: a bad start does not hide a bad obstacle.
    """

    def __init__(
        self,
        problem: str,
        *,
        field: str = "",
        value: object = _MISSING,
        source: str | None = None,
    ) -> None:
        self.problem = problem
        self.field = field
        self._value = value
        self.value = None if value is _MISSING else value
        self.source = source
        self.problems: list[ScenarioError] = [self]
        parts = [p for p in (source, field) if p]
        text = ": ".join([*parts, problem])
        if value is not _MISSING:
            text += f" (got {_short_repr(value)})"
        super().__init__(text)

    def _copy(self, source: str | None) -> ScenarioError:
        return ScenarioError(self.problem, field=self.field, value=self._value, source=source)

    def with_source(self, source: str) -> ScenarioError:
        """The same error (and every other problem it carries), prefixed with ``source``."""
        return ScenarioError.of([p._copy(source) for p in self.problems])

    @staticmethod
    def of(problems: Sequence[ScenarioError]) -> ScenarioError:
        """One error for several problems (the first raised, all in ``problems``)."""
        flat = [q for p in problems for q in p.problems]
        first = flat[0]._copy(flat[0].source)
        first.problems = [first, *flat[1:]]
        return first


def _is_real(x: object) -> TypeGuard[numbers.Real]:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _is_list(x: object) -> TypeGuard[Sequence[object] | np.ndarray]:
    return isinstance(x, (Sequence, np.ndarray)) and not isinstance(x, (str, bytes))


def _unknown_key_error(key: object, valid: Sequence[str], prefix: str) -> ScenarioError:
    close = difflib.get_close_matches(str(key), valid, n=1)
    hint = f"did you mean {close[0]!r}?" if close else f"valid keys: {', '.join(valid)}"
    return ScenarioError(f"unknown key {key!r}; {hint}", field=f"{prefix}{key}")


def _positive(value: object, field: str, *, allow_zero: bool = False) -> float | None:
    if value is None:
        return None
    if not _is_real(value):
        raise ScenarioError("must be a number", field=field, value=value)
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError("must be finite", field=field, value=value)
    if v < 0.0 or (v == 0.0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ScenarioError(f"must be {bound}", field=field, value=value)
    return v


@dataclasses.dataclass(frozen=True, kw_only=True)
class Limits:
    """Per-scenario overrides of the robot's planning limits; ``None`` keeps the robot's value.

    In files the keys are ``vmax``, ``amax`` and ``margin`` (README, "Scenario file").
    """

    vmax_mps: float | None = None  # bound on each velocity component |v_x|, |v_y|, m/s; > 0
    amax_mps2: float | None = None  # bound on each acceleration component, m/s²; > 0
    margin_m: float | None = None  # total inflation of every obstacle, m; >= 0 (0: no inflation)

    FILE_KEYS: ClassVar[dict[str, str]] = {
        "vmax": "vmax_mps",
        "amax": "amax_mps2",
        "margin": "margin_m",
    }

    def __post_init__(self) -> None:
        # A zero margin is meaningful (exact obstacles, e.g. geometry tests), so it is allowed;
        # zero speed or acceleration would make every plan impossible, so those are rejected.
        for key, attr in self.FILE_KEYS.items():
            value = _positive(getattr(self, attr), f"limits.{key}", allow_zero=key == "margin")
            object.__setattr__(self, attr, value)

    @classmethod
    def from_dict(cls, data: object, *, source: str | None = None) -> Limits:
        """Builds limits from the file form ``{vmax: ..., amax: ..., margin: ...}``.

        Args:
            data: Mapping with any subset of the file keys; a ``null`` value means "not set".
            source: File path for messages.

        Raises:
            ScenarioError: Not a mapping, an unknown key, or a value that is not a positive
                finite number (``margin`` may be 0).
        """
        try:
            if not isinstance(data, Mapping):
                raise ScenarioError(
                    "must be a mapping such as {vmax: 1.0, amax: 2.0, margin: 0.1}",
                    field="limits",
                    value=data,
                )
            problems = [
                _unknown_key_error(key, list(cls.FILE_KEYS), "limits.")
                for key in data
                if key not in cls.FILE_KEYS
            ]
            for key, value in data.items():  # each value on its own: every bad one reported
                if key in cls.FILE_KEYS:
                    try:
                        _positive(value, f"limits.{key}", allow_zero=key == "margin")
                    except ScenarioError as e:
                        problems.append(e)
            if problems:
                raise ScenarioError.of(problems)
            return cls(**{cls.FILE_KEYS[k]: v for k, v in data.items()})
        except ScenarioError as e:
            raise (e.with_source(source) if source else e) from None

    def to_dict(self) -> dict[str, float]:
        """The file form, with only the keys that are set."""
        out = {}
        for key, attr in self.FILE_KEYS.items():
            value = getattr(self, attr)
            if value is not None:
                out[key] = value
        return out

    def with_overrides(self, overrides: Limits) -> Limits:
        """These limits with every field that ``overrides`` sets replaced by its value."""
        changes = {
            attr: getattr(overrides, attr)
            for attr in self.FILE_KEYS.values()
            if getattr(overrides, attr) is not None
        }
        return dataclasses.replace(self, **changes)


def _vector(value: object, field: str) -> tuple[float, ...]:
    names = _ENTRY_NAMES[field]
    if not _is_list(value):
        raise ScenarioError(f"must be a list {names}", field=field, value=value)
    if len(value) != 4:
        raise ScenarioError(
            f"must have 4 entries {names}, got {len(value)}", field=field, value=value
        )
    out = []
    for i, x in enumerate(value):
        if not _is_real(x):
            raise ScenarioError("must be a number", field=f"{field}[{i}]", value=x)
        if not math.isfinite(float(x)):
            raise ScenarioError("must be finite", field=f"{field}[{i}]", value=x)
        out.append(float(x))
    return tuple(out)


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class Scenario:
    """One planning problem: workspace, start and goal states, convex obstacles, limit overrides.

    The constructor validates and normalises every field (lists become tuples of ``float``,
    obstacles become read-only CCW arrays) and raises :class:`ScenarioError` naming the field.
    Equality compares every field exactly, obstacle arrays element by element.
    """

    name: str  # identifier used in reports, e.g. "forest-500-s0"
    workspace: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax), m, world frame
    start: tuple[float, float, float, float]  # (x, y, vx, vy): m, m/s, world frame
    goal: tuple[float, float, float, float]  # (x, y, vx, vy): m, m/s, world frame
    # Each (k_i, 2) float64, CCW, metres, world frame, read-only.
    obstacles: tuple[np.ndarray, ...] = ()
    limits: Limits = dataclasses.field(default_factory=Limits)  # overrides of the robot limits

    def __post_init__(self) -> None:
        # Every independent entry is checked and every problem kept (ScenarioError.problems):
        # `polyhop scenario check` reports them all at once.
        problems: list[ScenarioError] = []
        if not isinstance(self.name, str) or not self.name.strip():
            problems.append(
                ScenarioError("must be a non-empty string", field="name", value=self.name)
            )
        workspace: tuple[float, ...] | None = None
        try:
            workspace = _vector(self.workspace, "workspace")
            xmin, ymin, xmax, ymax = workspace
            if not (xmin < xmax and ymin < ymax):
                workspace = None
                raise ScenarioError(
                    "must satisfy xmin < xmax and ymin < ymax",
                    field="workspace",
                    value=self.workspace,
                )
            object.__setattr__(self, "workspace", workspace)
        except ScenarioError as e:
            problems.append(e)
        for which in ("start", "goal"):
            try:
                state = _vector(getattr(self, which), which)
            except ScenarioError as e:
                problems.append(e)
                continue
            if workspace is not None:
                xmin, ymin, xmax, ymax = workspace
                for axis, (lo, hi) in enumerate(((xmin, xmax), (ymin, ymax))):
                    if not lo <= state[axis] <= hi:
                        problems.append(
                            ScenarioError(
                                f"{which} {'xy'[axis]} = {state[axis]:g} is outside the "
                                f"workspace [{lo:g}, {hi:g}]",
                                field=f"{which}[{axis}]",
                                value=state[axis],
                            )
                        )
            object.__setattr__(self, which, state)
        if not _is_list(self.obstacles):
            problems.append(
                ScenarioError(
                    "must be a list of polygons (use [] for none)",
                    field="obstacles",
                    value=self.obstacles,
                )
            )
        elif len(self.obstacles) > MAX_OBSTACLES:
            problems.append(
                ScenarioError(
                    f"{len(self.obstacles)} obstacles, at most {MAX_OBSTACLES}", field="obstacles"
                )
            )
        else:
            polygons = []
            for i, points in enumerate(self.obstacles):
                try:
                    poly = validate_convex_polygon(points, where=f"obstacles[{i}]")
                except PolygonError as e:
                    problems.append(ScenarioError(e.problem, field=e.where, value=points))
                    continue
                poly.setflags(write=False)
                polygons.append(poly)
            object.__setattr__(self, "obstacles", tuple(polygons))
        if not isinstance(self.limits, Limits):
            problems.append(ScenarioError("must be a Limits", field="limits", value=self.limits))
        if problems:
            raise ScenarioError.of(problems)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scenario):
            return NotImplemented
        return (
            self.name == other.name
            and self.workspace == other.workspace
            and self.start == other.start
            and self.goal == other.goal
            and self.limits == other.limits
            and len(self.obstacles) == len(other.obstacles)
            and all(np.array_equal(a, b) for a, b in zip(self.obstacles, other.obstacles))
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays; equality is by value

    def summary(self) -> str:
        """One line for a person: name, obstacle count, workspace, start, goal, limits."""
        xmin, ymin, xmax, ymax = self.workspace
        limits = ", ".join(f"{k}={v:g}" for k, v in self.limits.to_dict().items()) or "robot"
        return (
            f"{self.name}: {len(self.obstacles)} obstacles, workspace "
            f"[{xmin:g}, {ymin:g}] to [{xmax:g}, {ymax:g}] m, start ({self.start[0]:g}, "
            f"{self.start[1]:g}), goal ({self.goal[0]:g}, {self.goal[1]:g}), limits: {limits}"
        )


def scenario_from_dict(data: object, *, source: str = "<dict>") -> Scenario:
    """Builds a scenario from the parsed file form (README, "Scenario file").

    Args:
        data: Mapping with keys ``workspace``, ``start``, ``goal``, ``obstacles`` (required)
            and ``name``, ``limits`` (optional; ``name`` defaults to the stem of ``source``).
        source: Where the data came from, for messages (a file path or ``"<dict>"``).

    Raises:
        ScenarioError: Any violation of the contract; ``field`` names the entry.
    """
    try:
        if not isinstance(data, Mapping):
            raise ScenarioError(
                f"top level must be a mapping with keys {', '.join(_REQUIRED_KEYS)}, "
                f"got {type(data).__name__}"
            )
        problems = [_unknown_key_error(key, _TOP_KEYS, "") for key in data if key not in _TOP_KEYS]
        problems += [
            ScenarioError(f"missing required key {key!r}", field=key)
            for key in _REQUIRED_KEYS
            if key not in data
        ]
        default_name = "unnamed" if source.startswith("<") else Path(source).stem
        limits = Limits()
        if "limits" in data:
            try:
                limits = Limits.from_dict(data["limits"])
            except ScenarioError as e:
                problems.append(e)
        if any(key not in data for key in _REQUIRED_KEYS):
            raise ScenarioError.of(problems)
        try:
            scenario = Scenario(
                name=data.get("name", default_name),
                workspace=data["workspace"],
                start=data["start"],
                goal=data["goal"],
                obstacles=data["obstacles"],
                limits=limits,
            )
        except ScenarioError as e:
            problems.append(e)
        if problems:
            raise ScenarioError.of(problems)
        return scenario
    except ScenarioError as e:
        raise e.with_source(source) from None


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The file form of a scenario: plain lists and floats, ``limits`` only when any is set."""
    out: dict[str, Any] = {
        "name": scenario.name,
        "workspace": list(scenario.workspace),
        "start": list(scenario.start),
        "goal": list(scenario.goal),
        "obstacles": [poly.tolist() for poly in scenario.obstacles],
    }
    limits = scenario.limits.to_dict()
    if limits:
        out["limits"] = limits
    return out


# ----------------------------------------------------------------------------- YAML / JSON


class _Flow(list[Any]):
    """A list that YAML writes on one line (``[a, b, c]``)."""


class _Dumper(yaml.SafeDumper):  # type: ignore[misc]  # no PyYAML stubs: its base is Any
    pass


_Dumper.add_representer(
    _Flow, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True)
)


def _parse_json(text: str) -> Any:
    try:
        return parse_json(text)
    except DuplicateKeyError as e:
        raise ScenarioError(str(e), field=str(e.key)) from None
    except json.JSONDecodeError as e:
        raise ScenarioError(
            f"could not parse JSON at line {e.lineno}, column {e.colno}: {e.msg}"
        ) from None


def _parse_yaml(text: str) -> Any:
    try:
        return parse_yaml(text)
    except DuplicateKeyError as e:
        raise ScenarioError(str(e), field=str(e.key)) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e)
        raise ScenarioError(f"could not parse YAML{where}: {problem}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Reads and validates a scenario file.

    The format follows the suffix: ``.json`` is JSON, ``.yaml``/``.yml`` YAML; any other suffix
    is read as JSON when the text starts with ``{`` and parses as JSON, else as YAML.

    Args:
        path: The scenario file.

    Raises:
        ScenarioError: The file is missing, unreadable, empty, not parseable, or violates the
            contract; ``field`` is ``""`` for problems with the file as a whole.
    """
    source = str(path)
    p = Path(path)
    try:
        try:
            st = os.stat(p)
        except FileNotFoundError:
            raise ScenarioError("file not found") from None
        except OSError as e:
            raise ScenarioError(f"cannot read file: {e.strerror or e}") from None
        if not stat.S_ISREG(st.st_mode):  # a FIFO would hang the reader, /dev/zero never end
            raise ScenarioError("not a regular file")
        if st.st_size > MAX_FILE_BYTES:
            raise ScenarioError(
                f"{st.st_size} bytes, at most {MAX_FILE_BYTES} (a scenario of "
                f"{MAX_OBSTACLES} polygons of 64 vertices fits in a tenth of it)"
            )
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ScenarioError("file not found") from None
        except UnicodeDecodeError as e:
            raise ScenarioError(f"not a UTF-8 text file ({e.reason} at byte {e.start})") from None
        except OSError as e:
            raise ScenarioError(f"cannot read file: {e.strerror or e}") from None
        if not text.strip():
            raise ScenarioError(
                "file is empty; expected a mapping with keys " + ", ".join(_REQUIRED_KEYS)
            )
        suffix = p.suffix.lower()
        if suffix == ".json":
            data = _parse_json(text)
        elif suffix in (".yaml", ".yml") or not text.lstrip().startswith("{"):
            data = _parse_yaml(text)
        else:
            try:
                data = _parse_json(text)
            except ScenarioError:
                data = _parse_yaml(text)
        if data is None:
            raise ScenarioError("file has no content (only comments?)")
    except ScenarioError as e:
        raise e.with_source(source) from None
    return scenario_from_dict(data, source=source)


def _to_yaml(data: dict[str, Any]) -> str:
    data = dict(data)
    for key in ("workspace", "start", "goal"):
        data[key] = _Flow(data[key])
    data["obstacles"] = [_Flow(poly) for poly in data["obstacles"]]
    text: str = yaml.dump(
        data, Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=1 << 30
    )
    return text


def _to_json(data: dict[str, Any]) -> str:
    lines = []
    for key, value in data.items():
        if key == "obstacles" and value:
            body = ",\n".join(f"    {json.dumps(poly)}" for poly in value)
            lines.append(f'  "obstacles": [\n{body}\n  ]')
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def save_scenario(scenario: Scenario, path: str | Path) -> Path:
    """Writes a scenario: YAML for ``.yaml``/``.yml``, JSON for ``.json``.

    Floats are written in their shortest exact form, so :func:`load_scenario` gives back an
    equal scenario.

    Args:
        scenario: What to write.
        path: Destination; missing parent folders are created.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: ``path`` has another suffix.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    data = scenario_to_dict(scenario)
    if suffix in (".yaml", ".yml"):
        text = _to_yaml(data)
    elif suffix == ".json":
        text = _to_json(data)
    else:
        raise ValueError(
            f"save_scenario: path {str(path)!r} must end in .yaml, .yml or .json, got {suffix!r}"
        )
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text, encoding="utf-8")
    return p
