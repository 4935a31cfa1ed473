"""Service base and runner: a small ROS-2-lifecycle-like shape for every stack process.

A :class:`Service` implements three calls:

* ``configure()`` — load, allocate, open (bus publishers and inbox subscriptions); may take a
  while (the planner builds or loads its graph) while the heartbeat already says ``starting``;
* ``step(now_s)`` — one tick, bounded time, never waits on another process: inputs come from the
  :class:`~polyhop.deploy.bus.Inbox`, outputs go out with congestion control *drop*;
* ``shutdown()`` — idempotent; writes the service's final report if it has a run directory.

The :class:`Runner` owns everything around them: the fixed-rate loop (optionally woken early by
an urgent input such as a new obstacle set), achieved-rate and step-time measurement,
overrun counting, the heartbeat ``status/<name>`` published from its own thread at
``status_hz``, SIGINT/SIGTERM handling (finish the tick, shut down, exit 0), and the final
``<run_dir>/metrics/<name>.json``. An exception in ``step`` is counted and logged (once per
distinct message); ``max_consecutive_errors`` of them in a row exit with status 1 so that the
launcher restarts the process.
"""

from __future__ import annotations

import collections
import faulthandler
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Optional

from polyhop.config import ConfigError
from polyhop.deploy.bus import Bus, DropLog, Inbox, TypedPublisher
from polyhop.deploy.messages import Header, Status
from polyhop.priority import current_priority
from polyhop.rate import Schedule
from polyhop.signals import SignalStop

__all__ = [
    "ServiceContext",
    "World",
    "Service",
    "Runner",
    "RunnerConfig",
    "RateMeter",
    "percentiles",
    "plain_json",
]

log = logging.getLogger(__name__)


def percentiles(samples: list[float], qs: tuple[float, ...] = (50, 99)) -> dict[str, float]:
    """``{"p50": …, "p99": …}`` of ``samples`` (nearest-rank on the sorted list; NaN if empty)."""
    if not samples:
        return {f"p{q:g}": math.nan for q in qs}
    s = sorted(samples)
    return {f"p{q:g}": s[min(len(s) - 1, max(0, math.ceil(q / 100 * len(s)) - 1))] for q in qs}


@dataclass(frozen=True, kw_only=True)
class RunnerConfig:
    rate_hz: float  # loop rate (an upper bound when the service wakes on input)
    status_hz: float = 4.0  # heartbeat rate (the launcher's liveness check reads it)
    max_consecutive_errors: int = 50  # step exceptions in a row before exiting with status 1
    duration_s: Optional[float] = None  # stop by itself after this long (tests, benches)
    exit_with_parent: bool = False  # stop when the parent process (the launcher) is gone
    # Python's GIL switch interval (default 5 ms). zenoh delivers messages on its own threads,
    # which need the GIL: while the loop runs a long call that holds it (an OSQP solve, a cut),
    # a message waits up to this long before its callback (and the wake-up) can run.
    gil_switch_interval_s: float = 0.0005

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {self.rate_hz!r}")
        if not self.status_hz > 0:
            raise ValueError(f"status_hz must be > 0, got {self.status_hz!r}")
        if not (math.isfinite(self.gil_switch_interval_s) and self.gil_switch_interval_s > 0):
            raise ValueError(
                f"gil_switch_interval_s must be finite and > 0, got {self.gil_switch_interval_s!r}"
            )


@dataclass
class ServiceContext:
    """What every service gets from ``polyhop service``: bus, names, paths.

    Attributes:
        name: service name (key of ``status/<name>``, the profile's listen table entry).
        bus: the open bus of this process.
        robot_config: path of the robot config YAML (``None``: the default archer.yaml).
        scenario: path of the scenario file (``None`` where the service needs none).
        site: path of the site config (hardware mode: workspace, goal, camera calibration;
            :mod:`polyhop.deploy.site`), ``None`` where there is none.
        run_dir: run directory for final reports and logs (``None``: write nothing).
        mode: ``sim`` or ``hardware``.
        instance: how many times the launcher restarted this service before (0: the first
            run); a restarted copy writes numbered files (:meth:`output_path`), so nothing of
            the copies before it is overwritten.
    """

    name: str
    bus: Bus
    robot_config: Optional[Path] = None
    scenario: Optional[Path] = None
    run_dir: Optional[Path] = None
    mode: str = "sim"
    drops: DropLog = field(default=None)  # type: ignore[assignment]
    instance: int = 0
    site: Optional[Path] = None

    def __post_init__(self) -> None:
        if self.drops is None:
            self.drops = DropLog(self.name)

    def inbox(self) -> Inbox:
        """An inbox for this service's inputs: this run's messages only."""
        return self.bus.inbox(self.name, self.drops)

    def scenario_and_limits(self, robot):
        """The run's scenario and the limits it plans with (the robot's, only ever tightened by
        the scenario: :func:`polyhop.planning.limits.resolve_limits`).

        Raises:
            ConfigError: no usable scenario, or limits beyond the robot's: permanent, so the
                launcher does not restart the service for it.
        """
        from polyhop.planning.limits import resolve_limits
        from polyhop.planning.scenario import ScenarioError, load_scenario

        try:
            scenario = load_scenario(self.scenario)
            return scenario, resolve_limits(robot, scenario)
        except ScenarioError as e:
            raise ConfigError(e.problem, source=str(self.scenario), path=e.field) from None

    def world(self, robot) -> "World":
        """Where the robot plans: the workspace, the initial goal and the limits, from the
        scenario (sim, replay) or the site config (hardware: no start, no obstacles; the limits
        are the robot's own).

        Raises:
            ConfigError: neither given, both given, or one that cannot be used (permanent: the
                launcher does not restart the service for it).
        """
        if self.scenario is not None and self.site is not None:
            raise ConfigError(
                "give --scenario or --site, not both (the scenario's workspace and goal, or "
                "the site's)",
                source=f"polyhop service {self.name}",
            )
        if self.scenario is not None:
            scenario, limits = self.scenario_and_limits(robot)
            return World(
                scenario.workspace, tuple(scenario.goal), limits, f"scenario {scenario.name}"
            )
        if self.site is not None:
            from polyhop.deploy.site import check_site_for_robot, load_site

            site = load_site(self.site)
            check_site_for_robot(site, robot, source=str(self.site))
            return World(
                site.workspace, site.goal_state, robot.reference_limits(), f"site {site.name}"
            )
        raise ConfigError(
            f"the {self.name} needs --scenario or --site (the workspace, the initial goal)",
            source=f"polyhop service {self.name}",
        )

    def output_path(self, name: str) -> Path:
        """``run_dir / name`` for the first instance, ``run_dir / "stem.N.suffix"`` for the
        N-th restart (``control.npz``, ``control.1.npz``, ...; also under a sub-folder such as
        ``metrics/sim.json``).

        Raises:
            ValueError: the context has no run directory.
        """
        if self.run_dir is None:
            raise ValueError(f"{self.name}: no run directory to write {name} to")
        p = Path(self.run_dir) / name
        if self.instance:
            suffix = "".join(p.suffixes)
            p = p.with_name(f"{p.name[: len(p.name) - len(suffix)]}.{self.instance}{suffix}")
        return p


@dataclass(frozen=True)
class World:
    """:meth:`ServiceContext.world`: ``workspace`` (xmin, ymin, xmax, ymax) m; ``goal``
    (x, y, vx, vy) or ``None`` (none until a ``goal`` message); the reference ``limits``;
    ``source`` for messages (``"scenario forest-small"``, ``"site lab"``)."""

    workspace: tuple[float, float, float, float]
    goal: Optional[tuple[float, float, float, float]]
    limits: Any
    source: str


class Service:
    """Base class; see the module docstring. Subclasses set ``NAME`` and ``CONFIG``."""

    NAME: ClassVar[str] = ""
    CONFIG: ClassVar[type] = object
    #: ``True``: an urgent input (``self.wake.set()``, e.g. a new obstacle set) starts a step at
    #: once instead of at the next periodic tick (not sooner than ``MIN_INTERVAL_S`` after the
    #: previous one); periodic ticks go on at ``rate_hz`` in between.
    WAKE_ON_INPUT: ClassVar[bool] = False
    MIN_INTERVAL_S: ClassVar[float] = 0.001
    #: ``True``: ``step`` paces itself by blocking (bounded) on its input, e.g. the control loop
    #: on the robot link, which sends at 1 kHz; the runner calls it back to back.
    SELF_PACED: ClassVar[bool] = False

    def __init__(self, config: Any, ctx: ServiceContext) -> None:
        self.config = config
        self.ctx = ctx
        self.wake = threading.Event()
        self.counters: collections.Counter = collections.Counter()
        self.metrics: dict[str, float] = {}
        self.health = "ok"
        self.last_error = ""  # a problem the service reports without raising
        self._shut = False

    @property
    def rate_hz(self) -> float:
        return float(self.config.rate_hz)

    @classmethod
    def check(
        cls, config: Any, *, mode: str, scenario: Optional[Path], site: Optional[Path]
    ) -> None:
        """What ``configure()`` would refuse, found without a bus or a process: the launcher's
        preflight calls it for every service of the run before anything starts or is written
        (``polyhop up --check`` too). Default: nothing.

        Raises:
            ConfigError: the reason, naming the file and key.
        """

    def configure(self) -> None:
        """Load, allocate, open. Default: nothing."""

    def step(self, now_s: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def shutdown(self) -> None:
        """Release resources (idempotent). Subclasses call ``super().shutdown()`` last."""
        self._shut = True

    def report(self) -> dict[str, Any]:
        """Extra content of the final ``metrics/<name>.json`` (e.g. latency samples)."""
        return {}

    def wake_on(self, *_: Any) -> None:
        """Inbox hook for an urgent input (``Bus.subscribe(..., on_message=self.wake_on)``)."""
        self.wake.set()


class RateMeter:
    """Achieved rate and step-time statistics over a sliding window of ``window_s``."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._ticks: collections.deque = collections.deque()
        self._step_ms: collections.deque = collections.deque(maxlen=2000)
        self.total = 0

    def tick(self, t: float, step_ms: float) -> None:
        self._ticks.append(t)
        self._step_ms.append(step_ms)
        self.total += 1
        while self._ticks and self._ticks[0] < t - self.window_s:
            self._ticks.popleft()

    def rate_hz(self, now: float) -> float:
        ticks = [x for x in list(self._ticks) if x >= now - self.window_s]
        if len(ticks) < 2:
            return 0.0
        span = max(now - ticks[0], ticks[-1] - ticks[0])
        return (len(ticks) - 1) / span if span > 0 else 0.0

    def step_stats(self) -> dict[str, float]:
        p = percentiles(list(self._step_ms))
        return {"step_ms_p50": p["p50"], "step_ms_p99": p["p99"]}


class Runner:
    """Runs one service until a signal, ``duration_s`` or too many errors.

    Args:
        service: the configured-not-yet service.
        config: loop settings.
    """

    def __init__(self, service: Service, config: RunnerConfig) -> None:
        self.service = service
        self.config = config
        self.meter = RateMeter()
        self._stop = threading.Event()
        self._t_start = time.monotonic()
        self._cpu = (time.monotonic(), time.process_time())
        self._cpu_percent = 0.0
        self._phase = "starting"
        self._last_error = ""
        self._errors_seen: set[str] = set()
        self._status_pub: Optional[TypedPublisher] = None
        self._lock = threading.Lock()
        self._status_lock = threading.Lock()
        self._rates: list[float] = []
        self._cpu_samples: list[float] = []
        self._loop_tid = threading.get_native_id()  # the thread that runs the loop

    # -- signals -----------------------------------------------------------------------------
    def stop(self, *_: Any) -> None:
        self._stop.set()
        self.service.wake.set()

    def _on_signal(self, signum: int) -> None:
        """SIGINT / SIGTERM, on :class:`~polyhop.signals.SignalStop`'s thread (never in a
        handler: the main thread may hold the very event locks that ``stop`` takes)."""
        log.info("%s: %s: stopping", self.service.NAME, signal.Signals(signum).name)
        self.stop()

    def _install_signals(self) -> None:
        if threading.current_thread() is threading.main_thread():
            # SIGUSR1 dumps every thread's stack to the log (stderr): the launcher sends it to a
            # service that ignored SIGINT and SIGTERM, before killing it, so a hang is diagnosable
            faulthandler.register(signal.SIGUSR1, all_threads=True)

    # -- heartbeat ---------------------------------------------------------------------------
    def status(self) -> Status:
        svc = self.service
        now = time.monotonic()
        cpu_t = time.process_time()
        t0, c0 = self._cpu
        if now - t0 >= 0.2:
            self._cpu_percent = 100.0 * (cpu_t - c0) / (now - t0)
            self._cpu = (now, cpu_t)
        # list(d.items()) copies in one C call: safe against the loop adding keys meanwhile
        counters = {k: int(v) for k, v in list(svc.counters.items())}
        counters["steps"] = self.meter.total
        inbox = getattr(svc, "inbox", None)
        if isinstance(inbox, Inbox):
            counters.update(inbox.counters())
        counters.update(svc.ctx.drops.counters())
        metrics = {k: float(v) for k, v in list(svc.metrics.items()) if math.isfinite(float(v))}
        metrics.update({k: v for k, v in self.meter.step_stats().items() if math.isfinite(v)})
        metrics.update(current_priority(self._loop_tid))  # what took effect (polyhop status)
        metrics["running"] = 1.0 if self._phase == "running" else 0.0  # the loop runs
        health = self._phase if self._phase != "running" else svc.health
        pub = self._status_pub
        return Status(
            header=pub.header() if pub else Header(),
            service=svc.NAME,
            health=health,
            pid=os.getpid(),
            rate_hz=self.meter.rate_hz(now),
            target_hz=svc.rate_hz,
            uptime_s=now - self._t_start,
            cpu_percent=self._cpu_percent,
            counters=dict(list(counters.items())[:256]),
            metrics=dict(list(metrics.items())[:256]),
            last_error=(self._last_error or svc.last_error)[:1000],
        )

    def _heartbeat(self) -> None:
        period = 1.0 / self.config.status_hz
        parent = os.getppid()
        while not self._stop.wait(period):
            self._publish_status()
            if self.config.exit_with_parent and os.getppid() != parent:
                log.error("%s: the launcher (pid %d) is gone; stopping", self.service.NAME, parent)
                self.stop()

    def _publish_status(self) -> None:
        try:
            with self._status_lock:  # the heartbeat thread and the loop both publish it
                st = self.status()
                with self._lock:
                    if self._phase == "running" and st.rate_hz > 0:
                        self._rates.append(st.rate_hz)
                        self._cpu_samples.append(st.cpu_percent)
                if self._status_pub is not None:
                    self._status_pub.put(st)
        except Exception:  # the heartbeat must never take the service down
            log.exception("%s: heartbeat failed", self.service.NAME)

    # -- the loop ----------------------------------------------------------------------------
    def _error(self, exc: BaseException) -> None:
        text = f"{type(exc).__name__}: {exc}"
        self._last_error = text
        self.service.counters["errors"] += 1
        if text not in self._errors_seen:
            self._errors_seen.add(text)
            log.exception(
                "%s: step failed (further identical errors are only counted)", self.service.NAME
            )

    def run(self) -> int:
        """Configure, loop, shut down. Returns the process exit status (0 clean, 1 failure, 2 a
        :class:`~polyhop.config.ConfigError` from ``configure``: the launcher does not restart
        that)."""
        svc = self.service
        self._loop_tid = threading.get_native_id()
        self._install_signals()
        sys.setswitchinterval(self.config.gil_switch_interval_s)
        with SignalStop(self._on_signal):
            return self._run(svc)

    def _run(self, svc: Service) -> int:
        bus = svc.ctx.bus
        code = 0
        hb = None
        try:
            self._status_pub = bus.publisher(Status, svc.NAME)
            hb = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
            hb.start()
            self._publish_status()
            try:
                svc.configure()
            except ConfigError as exc:  # permanent: a restart would fail the same way
                self._error(exc)
                log.error("%s: configuration error, not worth a restart: %s", svc.NAME, exc)
                code = 2
                return code
            self._phase = "running"
            self._publish_status()  # at once: the launcher times restart-to-running on it
            log.info("%s: running at %.0f Hz", svc.NAME, svc.rate_hz)
            code = self._loop()
        except Exception as exc:
            self._error(exc)
            log.error("%s: giving up: %s", svc.NAME, exc)
            code = 1
        finally:
            self._phase = "stopping"
            self._publish_status()
            self._stop.set()
            try:
                svc.shutdown()
            except Exception as exc:
                self._error(exc)
            self._write_report(code)
            if hb is not None:
                hb.join(timeout=1.0)
        return code

    def _loop(self) -> int:
        svc = self.service
        end = None if self.config.duration_s is None else time.monotonic() + self.config.duration_s
        consecutive = 0
        # the periodic ticks' deadlines (a self-paced step is always due and has none)
        schedule = Schedule(1.0 / svc.rate_hz, time.monotonic())
        last_step = -math.inf
        while not self._stop.is_set():
            now = time.monotonic()
            if end is not None and now >= end:
                break
            due = svc.SELF_PACED or now >= schedule.due_s
            urgent = svc.wake.is_set()
            if urgent and now - last_step < svc.MIN_INTERVAL_S:
                self._stop.wait(svc.MIN_INTERVAL_S - (now - last_step))
                continue
            if not urgent and not due:
                self._sleep(schedule.due_s - now)
                continue
            svc.wake.clear()
            # a periodic tick starting more than a period late is an overrun: the due times
            # that passed are skipped, not caught up with a burst
            if due and not svc.SELF_PACED and schedule.advance(now):
                svc.counters["overruns"] += 1
            t = time.monotonic()
            try:
                svc.step(t)
                consecutive = 0
            except Exception as exc:
                consecutive += 1
                self._error(exc)
                if consecutive >= self.config.max_consecutive_errors:
                    log.error(
                        "%s: %d step errors in a row, exiting so that the launcher can "
                        "restart the service",
                        svc.NAME,
                        consecutive,
                    )
                    return 1
            t1 = time.monotonic()
            last_step = t
            self.meter.tick(t1, 1e3 * (t1 - t))
        return 0

    def _sleep(self, dt: float) -> None:
        svc = self.service
        if svc.WAKE_ON_INPUT:
            svc.wake.wait(dt)  # an urgent input ends the wait early
        elif dt > 0.002:
            self._stop.wait(dt - 0.001)  # coarse wait, then a short sleep for precision
        else:
            time.sleep(max(0.0, dt - 50e-6))

    # -- final report ------------------------------------------------------------------------
    def _write_report(self, code: int) -> None:
        svc = self.service
        run_dir = svc.ctx.run_dir
        if run_dir is None:
            return
        try:
            st = self.status()
            wall = time.monotonic() - self._t_start
            with self._lock:
                rates = list(self._rates)
                cpu = list(self._cpu_samples)
            doc = {
                "service": svc.NAME,
                "pid": os.getpid(),
                "exit_code": code,
                "target_hz": svc.rate_hz,
                "steps": self.meter.total,
                "wall_s": wall,
                "achieved_hz_median": percentiles(rates, (50,))["p50"] if rates else 0.0,
                "achieved_hz_p1": percentiles(rates, (1,))["p1"] if rates else 0.0,
                "cpu_percent_mean": sum(cpu) / len(cpu) if cpu else 0.0,
                "cpu_s": time.process_time(),
                "counters": st.counters,
                "metrics": st.metrics,
                "last_error": st.last_error,
            }
            doc.update(svc.report())
            doc["instance"] = svc.ctx.instance
            out = svc.ctx.output_path(f"metrics/{svc.NAME}.json")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(plain_json(doc), indent=1, default=_json_default) + "\n")
        except Exception:
            log.exception("%s: could not write the final report", svc.NAME)


def plain_json(o: Any) -> Any:
    """``o`` with numpy values made plain and NaN/inf replaced by ``None`` (strict JSON)."""
    import numpy as np

    if isinstance(o, dict):
        return {str(k): plain_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [plain_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return plain_json(o.tolist())
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
