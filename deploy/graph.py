"""The process graph (``deploy/graph.yaml``): load it strictly, check it, draw it.

:func:`load_graph` turns the file into :class:`Graph` (an unknown key is an error naming the
closest valid one); :func:`check_graph` lists every problem (an input without an active
producer in some mode, a type mismatch, an output name that is not a message kind, a timeout
that disagrees with the service's config); :func:`mermaid` renders one mode as a Mermaid
flowchart. The launcher (:mod:`polyhop.deploy.launcher`) reads nothing else.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from polyhop.config import DuplicateKeyError, parse_yaml
from polyhop.deploy.messages import MESSAGE_TYPES
from polyhop.priority import Priority
from polyhop.resources import package_file, resolve_path

__all__ = [
    "GraphError",
    "InputSpec",
    "OutputSpec",
    "RestartSpec",
    "ServiceSpec",
    "Graph",
    "RobotLinkSpec",
    "LivenessSpec",
    "load_graph",
    "check_graph",
    "graph_warnings",
    "mermaid",
    "GRAPH_PATH",
    "MODES",
    "EXTERNAL",
]

GRAPH_PATH = package_file("polyhop.deploy", "graph.yaml")  # package data
MODES = ("sim", "hardware", "replay")  # replay: recorded video -> perception, MuJoCo robot
EXTERNAL = {"user": {"goal": "Goal"}}
"""Producers outside the stack and what they publish (``polyhop goal``)."""

_TYPE_NAMES = {cls.__name__: kind for kind, cls in MESSAGE_TYPES.items()}


class GraphError(ValueError):
    """A graph file that cannot be loaded (the message names the file and the entry)."""


@dataclass(frozen=True)
class InputSpec:
    name: str
    sources: dict[str, str]  # mode -> "producer/output"
    type: str  # message class name, e.g. "State"
    delivery: str = "latest"
    timeout_s: float = math.inf

    def source(self, mode: str) -> Optional[str]:
        return self.sources.get(mode)


@dataclass(frozen=True)
class OutputSpec:
    name: str  # key suffix == message kind
    type: str
    rate_hz: float
    modes: tuple[str, ...] = MODES  # modes in which the service publishes it (default: all its own)


@dataclass(frozen=True)
class RestartSpec:
    policy: str = "on-failure"  # on-failure | never
    max_restarts: int = 3
    backoff_s: float = 1.0  # first delay; doubles after each restart


@dataclass(frozen=True)
class LivenessSpec:
    """When the launcher counts a running service as hung (and kills it, then restarts it by
    its restart policy): no heartbeat for ``heartbeat_timeout_s``, or, once running, a loop that
    made no step for as long; before the first heartbeat, ``startup_timeout_s`` after start."""

    heartbeat_timeout_s: float = 2.0  # heartbeats come at 4 Hz: eight missed
    startup_timeout_s: float = 60.0  # imports, the planner's graph build (cached after once)


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    command: tuple[str, ...]
    configs: dict[str, str]  # mode -> config path (configs/...: resources.resolve_path)
    modes: tuple[str, ...]
    scenario: tuple[str, ...]  # the modes in which it needs --scenario (the scenario file)
    inputs: dict[str, InputSpec]
    outputs: dict[str, OutputSpec]
    restart: RestartSpec
    priority: Priority = Priority()  # the process's scheduling (graph key ``sched``)
    # A critical service is never restarted with reset state: when it dies or hangs the run
    # stops and fails (the sim: the robot's physical state cannot be restored).
    critical: bool = False
    liveness: LivenessSpec = LivenessSpec()
    site: tuple[str, ...] = ()  # the modes in which it needs --site (the site config)
    # off unless the run asks for it (Graph.enabling: `polyhop up --record-bus` for record)
    optional: bool = False
    # > 0: the launcher starts the services after this one once it runs (its heartbeat says
    # so), or after this many seconds: its start-up gets the machine before the others' loops
    wait_running_s: float = 0.0

    def config(self, mode: str) -> Optional[str]:
        return self.configs.get(mode)


@dataclass(frozen=True)
class RobotLinkSpec:
    controller: str  # the service at the controller end
    robots: dict[str, str]  # mode -> the service at the robot end, or "robot" (hardware)
    rate_hz: float


@dataclass(frozen=True)
class Graph:
    path: Path
    robot: str
    zenoh: str
    services: dict[str, ServiceSpec] = field(default_factory=dict)
    link: Optional[RobotLinkSpec] = None

    def active(self, mode: str) -> list[ServiceSpec]:
        """Services of ``mode`` in file order (the launcher's start order); an ``optional``
        one only once :meth:`enabling` turned it on."""
        return [s for s in self.services.values() if mode in s.modes and not s.optional]

    def enabling(self, *names: str) -> "Graph":
        """The graph with the optional services ``names`` on (e.g. ``record``).

        Raises:
            GraphError: a name that is not an optional service of the graph.
        """
        services = dict(self.services)
        for n in names:
            s = services.get(n)
            if s is None or not s.optional:
                raise GraphError(f"{self.path}: no optional service {n!r} to turn on")
            services[n] = dataclasses.replace(s, optional=False)
        return dataclasses.replace(self, services=services)


# ------------------------------------------------------------------------------ loading
def _keys(where: str, data: Any, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
    if not isinstance(data, dict):
        raise GraphError(f"{where}: must be a mapping, got {type(data).__name__}")
    for k in data:
        if k not in allowed:
            near = difflib.get_close_matches(str(k), allowed, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise GraphError(f"{where}: unknown key {k!r}{hint}; valid: {', '.join(allowed)}")
    for k in required:
        if k not in data:
            raise GraphError(f"{where}: missing key {k!r}")
    return data


def _per_mode(where: str, value: Any, modes: tuple[str, ...]) -> dict[str, str]:
    if isinstance(value, str):
        return {m: value for m in modes}
    d = _keys(where, value, MODES)
    if not all(isinstance(v, str) for v in d.values()):
        raise GraphError(f"{where}: values must be strings")
    return dict(d)


def _modes_of(where: str, value: Any, modes: tuple[str, ...]) -> tuple[str, ...]:
    """``true`` (every mode of the service), ``false`` (none) or a list of its modes."""
    if isinstance(value, bool):
        return modes if value else ()
    if not (isinstance(value, list) and all(isinstance(m, str) for m in value)):
        raise GraphError(f"{where}: must be true, false or a list of modes, got {value!r}")
    for m in value:
        if m not in modes:
            raise GraphError(f"{where}: {m!r} is not a mode of the service ({', '.join(modes)})")
    return tuple(value)


def _number(where: str, v: Any, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise GraphError(f"{where}: must be a number, got {v!r}")
    if v < 0 or (positive and v == 0):
        raise GraphError(f"{where}: must be {'> 0' if positive else '>= 0'}, got {v!r}")
    return float(v)


def load_graph(path: Path | str = GRAPH_PATH) -> Graph:
    """Read a graph file strictly.

    Raises:
        GraphError: unreadable file, unknown or missing key, bad value (names file and entry).
    """
    path = Path(path)
    try:
        doc = parse_yaml(path.read_text())
    except (OSError, yaml.YAMLError, DuplicateKeyError) as e:
        raise GraphError(f"{path}: cannot read: {e}") from None
    top = _keys(
        str(path), doc, ("version", "robot", "zenoh", "robot_link", "services"), ("services",)
    )
    if top.get("version", 1) != 1:
        raise GraphError(f"{path}: version {top['version']!r} not supported (1)")
    services: dict[str, ServiceSpec] = {}
    for name, s in (top["services"] or {}).items():
        w = f"{path}: services.{name}"
        s = _keys(
            w,
            s,
            (
                "command",
                "config",
                "modes",
                "scenario",
                "site",
                "inputs",
                "outputs",
                "restart",
                "sched",
                "critical",
                "liveness",
                "optional",
                "wait_running_s",
            ),
            ("command", "modes"),
        )
        modes = tuple(s["modes"])
        for m in modes:
            if m not in MODES:
                raise GraphError(f"{w}.modes: unknown mode {m!r}; valid: {', '.join(MODES)}")
        cmd = s["command"]
        if not (isinstance(cmd, list) and cmd and all(isinstance(c, str) for c in cmd)):
            raise GraphError(f"{w}.command: must be a non-empty list of strings")
        inputs = {}
        for iname, spec in (s.get("inputs") or {}).items():
            wi = f"{w}.inputs.{iname}"
            spec = _keys(wi, spec, ("from", "type", "delivery", "timeout_s"), ("from", "type"))
            if spec.get("delivery", "latest") != "latest":
                raise GraphError(
                    f"{wi}.delivery: only 'latest' is supported, got {spec['delivery']!r}"
                )
            inputs[iname] = InputSpec(
                iname,
                _per_mode(f"{wi}.from", spec["from"], modes),
                str(spec["type"]),
                "latest",
                _number(f"{wi}.timeout_s", spec.get("timeout_s", math.inf), positive=True),
            )
        outputs = {}
        for oname, spec in (s.get("outputs") or {}).items():
            wo = f"{w}.outputs.{oname}"
            spec = _keys(wo, spec, ("type", "rate_hz", "modes"), ("type",))
            omodes = tuple(spec.get("modes", modes))
            for m in omodes:
                if m not in modes:
                    raise GraphError(
                        f"{wo}.modes: {m!r} is not a mode of {name} ({', '.join(modes)})"
                    )
            outputs[oname] = OutputSpec(
                oname, str(spec["type"]), _number(f"{wo}.rate_hz", spec.get("rate_hz", 0)), omodes
            )
        r = _keys(f"{w}.restart", s.get("restart") or {}, ("policy", "max_restarts", "backoff_s"))
        restart = RestartSpec(
            str(r.get("policy", "on-failure")),
            int(r.get("max_restarts", 3)),
            _number(f"{w}.restart.backoff_s", r.get("backoff_s", 1.0)),
        )
        if restart.policy not in ("on-failure", "never"):
            raise GraphError(
                f"{w}.restart.policy: must be on-failure or never, got {restart.policy!r}"
            )
        pr = _keys(f"{w}.sched", s.get("sched") or {}, ("nice", "rt_priority"))
        try:
            priority = Priority(pr.get("nice", 0), pr.get("rt_priority"))
        except ValueError as e:
            raise GraphError(f"{w}.sched: {e}") from None
        if priority.rt_priority is not None and priority.nice != 0:
            raise GraphError(
                f"{w}.sched: nice applies to the normal policy only; give either "
                f"nice or rt_priority"
            )
        lv = _keys(
            f"{w}.liveness", s.get("liveness") or {}, ("heartbeat_timeout_s", "startup_timeout_s")
        )
        liveness = LivenessSpec(
            _number(
                f"{w}.liveness.heartbeat_timeout_s",
                lv.get("heartbeat_timeout_s", 2.0),
                positive=True,
            ),
            _number(
                f"{w}.liveness.startup_timeout_s", lv.get("startup_timeout_s", 60.0), positive=True
            ),
        )
        wait_running_s = _number(f"{w}.wait_running_s", s.get("wait_running_s", 0.0))
        if not math.isfinite(wait_running_s):
            raise GraphError(f"{w}.wait_running_s: must be finite, got {wait_running_s!r}")
        optional = s.get("optional", False)
        if not isinstance(optional, bool):
            raise GraphError(f"{w}.optional: must be true or false, got {optional!r}")
        critical = s.get("critical", False)
        if not isinstance(critical, bool):
            raise GraphError(f"{w}.critical: must be true or false, got {critical!r}")
        if critical and restart.policy != "never":
            raise GraphError(
                f"{w}: a critical service is not restarted: give it restart: {{policy: never}}"
            )
        services[name] = ServiceSpec(
            name,
            tuple(cmd),
            _per_mode(f"{w}.config", s.get("config", ""), modes),
            modes,
            _modes_of(f"{w}.scenario", s.get("scenario", False), modes),
            inputs,
            outputs,
            restart,
            priority,
            critical,
            liveness,
            _modes_of(f"{w}.site", s.get("site", False), modes),
            optional,
            wait_running_s,
        )
    link = None
    if top.get("robot_link") is not None:
        w = f"{path}: robot_link"
        lk = _keys(
            w, top["robot_link"], ("controller", "robot", "rate_hz"), ("controller", "robot")
        )
        link = RobotLinkSpec(
            str(lk["controller"]),
            _per_mode(f"{w}.robot", lk["robot"], MODES),
            _number(f"{w}.rate_hz", lk.get("rate_hz", 1000), positive=True),
        )
    return Graph(
        path, str(top.get("robot", "archer")), str(top.get("zenoh", "local")), services, link
    )


# ------------------------------------------------------------------------------ checking
def check_graph(graph: Graph, *, check_configs: bool = True) -> list[str]:
    """Every problem of the graph, one line each (empty: the graph is valid)."""
    problems: list[str] = []
    for s in graph.services.values():
        for o in s.outputs.values():
            kind = _TYPE_NAMES.get(o.type)
            if kind is None:
                problems.append(
                    f"{s.name}/{o.name}: unknown message type {o.type!r}; known: "
                    f"{', '.join(sorted(_TYPE_NAMES))}"
                )
            elif kind != o.name:
                problems.append(
                    f"{s.name}/{o.name}: type {o.type} travels on key "
                    f"'{kind}', so the output must be named '{kind}'"
                )
        for m in s.modes:
            if s.command[:2] == ("polyhop", "service") and not s.config(m):
                problems.append(f"{s.name}: no config for mode {m}")
        if not s.priority.default and s.command[:1] != ("polyhop",):
            problems.append(
                f"{s.name}: sched applies to polyhop commands only (it is passed "
                f"as --nice / --rt-priority); {s.command[0]!r} would run without it"
            )
    for mode in MODES:
        active = {s.name: s for s in graph.active(mode)}
        producers: dict[str, list[str]] = {}
        for s in active.values():
            for o in s.outputs.values():
                if mode in o.modes:
                    producers.setdefault(o.name, []).append(s.name)
        for topic, who in producers.items():
            if len(who) > 1:
                problems.append(f"[{mode}] key '{topic}' has several producers: {', '.join(who)}")
        for s in active.values():
            for i in s.inputs.values():
                src = i.source(mode)
                where = f"[{mode}] {s.name}.inputs.{i.name}"
                if src is None or "/" not in src:
                    problems.append(f"{where}: 'from' must be producer/output, got {src!r}")
                    continue
                prod, out = src.split("/", 1)
                if prod in EXTERNAL:
                    have = EXTERNAL[prod].get(out)
                    if have is None:
                        problems.append(f"{where}: {prod} publishes no '{out}'")
                    elif have != i.type:
                        problems.append(f"{where}: type {i.type} but {src} is {have}")
                    continue
                if prod not in graph.services:
                    problems.append(f"{where}: no service '{prod}' (from {src})")
                    continue
                if prod not in active:
                    problems.append(f"{where}: producer '{prod}' does not run in mode {mode}")
                    continue
                o = active[prod].outputs.get(out)
                if o is None or mode not in o.modes:
                    problems.append(
                        f"{where}: {prod} has no output '{out}'"
                        + (f" in mode {mode}" if o is not None else "")
                    )
                elif o.type != i.type:
                    problems.append(
                        f"{where}: type mismatch, input is {i.type} but {src} is {o.type}"
                    )
    lk = graph.link
    if lk is not None:
        for mode in MODES:
            active = {s.name for s in graph.active(mode)}
            if active and lk.controller not in active:
                problems.append(f"[{mode}] robot_link.controller '{lk.controller}' does not run")
            end = lk.robots.get(mode)
            if end and end != "robot" and end not in active:
                problems.append(f"[{mode}] robot_link.robot '{end}' does not run in mode {mode}")
    if check_configs:
        problems += _check_configs(graph)
    return problems


def _check_configs(graph: Graph) -> list[str]:
    """Config files exist, load strictly, and their ``<input>_timeout_s`` (or ``timeout_s``)
    fields agree with the graph's input timeouts."""
    from polyhop.config import ConfigError, load_config
    from polyhop.deploy.registry import SERVICES, service_class

    problems = []
    for s in graph.services.values():
        if s.name not in SERVICES:
            continue  # a warning (graph_warnings), not an error: the graph may run ahead
        cls = service_class(s.name).CONFIG
        for mode, cfg_path in sorted(set((m, c) for m, c in s.configs.items() if c)):
            p = resolve_path(cfg_path)
            if not p.is_file():
                problems.append(f"{s.name} [{mode}]: config {cfg_path} does not exist")
                continue
            try:
                cfg = load_config(cls, p)
            except ConfigError as e:
                problems.append(f"{s.name} [{mode}]: {e}")
                continue
            for i in s.inputs.values():
                for fname in (f"{i.name}_timeout_s", "timeout_s"):
                    if hasattr(cfg, fname):
                        v = float(getattr(cfg, fname))
                        if v != i.timeout_s:
                            problems.append(
                                f"{s.name}.inputs.{i.name}: timeout_s {i.timeout_s:g}"
                                f" in the graph but {fname}: {v:g} in {cfg_path}"
                            )
                        break
    return problems


def graph_warnings(graph: Graph) -> list[str]:
    """Services the graph names that this build cannot start yet."""
    from polyhop.deploy.registry import SERVICES

    return [
        f"{s.name}: not implemented yet (no '{s.name}' in polyhop.deploy.registry); "
        f"`polyhop up --mode {'/'.join(s.modes)}` cannot start it"
        for s in graph.services.values()
        if s.name not in SERVICES
    ]


# ------------------------------------------------------------------------------ drawing
def mermaid(graph: Graph, mode: str = "sim") -> str:
    """A Mermaid flowchart of ``mode``: services as boxes, keys as labelled edges."""
    lines = ["flowchart LR"]
    active = graph.active(mode)
    ext = sorted(
        {
            i.source(mode).split("/")[0]
            for s in active
            for i in s.inputs.values()
            if i.source(mode) and i.source(mode).split("/")[0] in EXTERNAL
        }
    )
    for e in ext:
        lines.append(f"  {e}([{e}])")
    for s in active:
        rates = ", ".join(f"{o.name} {o.rate_hz:g} Hz" for o in s.outputs.values() if o.rate_hz > 0)
        label = s.name + (f"<br/><small>{rates}</small>" if rates else "")
        lines.append(f'  {s.name}["{label}"]')
    seen = set()
    sinks = {s.name for s in active if not s.outputs and len(s.inputs) >= 3}
    for name in sorted(sinks):  # viz: one edge instead of one per key
        lines.append(f"  {name}_keys((every key)) -.-> {name}")
    for s in active:
        if s.name in sinks:
            continue
        for i in s.inputs.values():
            src = i.source(mode)
            if not src:
                continue
            prod, out = src.split("/", 1)
            edge = (prod, s.name, out)
            if edge in seen:
                continue
            seen.add(edge)
            lines.append(f"  {prod} -- {out} --> {s.name}")
    lk = graph.link
    if lk is not None and lk.robots.get(mode):
        end = lk.robots[mode]
        if end not in {s.name for s in active}:
            lines.append(f"  {end}[/{end}/]")
        lines.append(f"  {lk.controller} <-. robot link UDP {lk.rate_hz:g} Hz .-> {end}")
    return "\n".join(lines) + "\n"
