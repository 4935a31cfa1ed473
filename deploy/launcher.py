"""``polyhop up``: start every service of a mode as its own process, supervise, summarise.

The launcher reads only ``deploy/graph.yaml``. For each service active in the mode it runs the
service's command (``polyhop …`` becomes ``<this python> -m polyhop.cli …``) with the config of
that mode and the run's ``--scenario``, ``--run-dir``, ``--zenoh``, ``--ns``, ``--mode`` and
``--set`` overrides, in a session of its own (so Ctrl-C reaches only the launcher, which then
stops the children in order). It

* prefixes each child's output lines with ``[name]`` and writes them to ``logs/<name>.log``;
* gives the run an identity: a random 64-bit ``run_id`` passed to every service
  (``--run-id``), stamped on every message, written to ``launch.json``; services drop messages
  of other runs, and the launcher reads only its own run's heartbeats;
* refuses to start (:class:`LaunchError`, ``polyhop up`` exits 2) when a port it would use is
  taken (another stack on the same profile): one message naming the ports;
* supervises by liveness as well as by exit: a child whose heartbeat is later than its graph
  ``liveness.heartbeat_timeout_s``, or whose loop stopped stepping, is killed (hung, frozen);
* restarts a child that exits with a failure (or was killed as hung) after its graph
  ``backoff_s`` (doubling), up to ``max_restarts``, as ``--instance N`` (it writes numbered files:
  nothing of the copy before is lost); one more failure gives up: a clear message, the whole
  stack is stopped and ``polyhop up`` exits 1. A ``critical`` service (the sim) is never
  restarted: when it dies or hangs the run stops and fails. A ``polyhop`` service that exits 2
  (bad arguments or configuration) is not restarted: the launcher gives up at once with the
  service's reason;
* stops everything on Ctrl-C / SIGTERM, at ``--duration``, or (``--stop-at-goal``) when the
  sim's heartbeat says the goal was reached: SIGINT, then SIGTERM, then SIGKILL. Every child
  also gets SIGTERM from the kernel if the launcher itself dies (``--exit-with-parent``);
* writes ``summary.json`` (:mod:`polyhop.deploy.summary`) and prints it.
"""

from __future__ import annotations

import collections
import errno
import json
import logging
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Optional

from polyhop.deploy.graph import Graph, ServiceSpec, check_graph
from polyhop.deploy.registry import SERVICES
from polyhop.priority import apply_to_pid
from polyhop.resources import resolve_path
from polyhop.signals import SignalStop

__all__ = ["LaunchOptions", "Launcher", "LaunchError", "free_ports"]

log = logging.getLogger(__name__)


class LaunchError(RuntimeError):
    """The stack cannot be started (bad graph, unknown service, bad override)."""


@dataclass
class LaunchOptions:
    """What ``polyhop up`` was asked for.

    Attributes:
        mode: ``sim``, ``hardware`` or ``replay``.
        scenario: scenario file (needed by the services whose graph ``scenario`` names the
            mode: sim and replay).
        site: site config (needed by the services whose graph ``site`` names the mode:
            hardware; :mod:`polyhop.deploy.site`).
        run_dir: run directory (created).
        duration_s: stop after this long (``None``: until Ctrl-C).
        stop_at_goal: stop once the sim reports the goal reached (held ``goal_hold_s``).
        zenoh: profile name or path (default: the graph's).
        overrides: ``SERVICE.key=value`` strings, routed to that service's ``--set``.
        quiet: do not echo children's output (still in ``logs/``).
        verbose: pass ``-v`` to the children (INFO logs).
    """

    mode: str = "sim"
    scenario: Optional[Path] = None
    site: Optional[Path] = None
    run_dir: Path = Path("runs/latest")
    duration_s: Optional[float] = None
    stop_at_goal: bool = False
    goal_hold_s: float = 1.0
    zenoh: Optional[str] = None
    overrides: list[str] = field(default_factory=list)
    quiet: bool = False
    verbose: bool = True
    stop_timeout_s: float = 15.0
    isolated: bool = False  # free loopback ports for zenoh and the robot link (see isolate())
    run_id: int = 0  # 0: a new random one per run


RUN_FILES = (
    "summary.json",
    "robot.npz",
    "obstacles.jsonl",
    "paths.jsonl",
    "run.png",
    "recording.rrd",
    "bus.mcap",
    "launch.json",
    "zenoh.json5",
    "MUJOCO_LOG.TXT",
    "link.key",
)


def _clear_run_dir(run_dir: Path) -> None:
    """Remove the artefacts of an earlier run in the same directory (nothing else)."""
    for name in RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    for sub in ("logs", "metrics"):
        d = run_dir / sub
        if d.is_dir():
            for f in d.glob("*.log" if sub == "logs" else "*.json"):
                f.unlink()


def free_ports(n: int, kind: int = socket.SOCK_STREAM) -> list[int]:
    """``n`` distinct loopback ports that were free a moment ago (TCP or UDP)."""
    socks = []
    try:
        for _ in range(n):
            sk = socket.socket(socket.AF_INET, kind)
            sk.bind(("127.0.0.1", 0))
            socks.append(sk)
        return [sk.getsockname()[1] for sk in socks]
    finally:
        for sk in socks:
            sk.close()


#: CPU samples kept per child (twice a second): the longest liveness window and some
STARVE_SAMPLES = 128


def _proc_sample(pid: int) -> Optional[tuple[bool, float]]:
    """``(runnable, cpu_s)`` of a process from ``/proc/<pid>/stat``: whether its main thread
    is on the run queue (state R: it wants a CPU) and the CPU time of all its threads.
    ``None`` where there is no such file (not Linux, or the process is gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            text = f.read().decode(errors="replace")
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) ": state, ppid, ...
    ticks = os.sysconf("SC_CLK_TCK")
    return fields[0] == "R", (int(fields[11]) + int(fields[12])) / ticks


def starved(samples, now: float, window_s: float) -> Optional[tuple[float, float]]:
    """Whether a service that made no progress for ``window_s`` was starved of CPU rather than
    hung: over the window its main thread was runnable (waiting for a CPU) in at least half
    the samples, yet the process got less than 10 % of one core. A deadlock sleeps (not
    runnable); a busy loop gets the CPU it asks for. Returns ``(runnable fraction, share of a
    core)`` when starved, else ``None`` (also with too few samples to tell).

    Args:
        samples: ``(t_s, runnable, cpu_s)`` tuples, oldest first (:func:`_proc_sample`).
    """
    recent = [x for x in samples if x[0] >= now - window_s]
    if len(recent) < 4 or recent[-1][0] - recent[0][0] < 0.5 * window_s:
        return None
    runnable = sum(1 for x in recent if x[1]) / len(recent)
    share = (recent[-1][2] - recent[0][2]) / (recent[-1][0] - recent[0][0])
    if runnable >= 0.5 and share < 0.1:
        return runnable, share
    return None


class _Child:
    """One supervised service process."""

    def __init__(
        self,
        spec: ServiceSpec,
        argv: list[str],
        log_path: Path,
        echo: Optional[IO[str]],
        lock: threading.Lock,
    ) -> None:
        self.spec = spec
        self.argv = argv
        self.log_path = log_path
        self.echo = echo
        self.lock = lock
        self.proc: Optional[subprocess.Popen] = None
        self.restarts = 0
        self.next_start = 0.0
        self.failed = False
        self.started_at = 0.0  # monotonic time of the last start
        self.died_at: Optional[float] = None  # when the previous instance was found dead
        self.hung = ""  # why the launcher killed it ("" if it did not)
        self.starving = False  # overdue but starved of CPU (not killed): one warning per episode
        # (monotonic s, main thread runnable, process CPU s), twice a second (cpu_samples)
        self.samples: collections.deque = collections.deque(maxlen=STARVE_SAMPLES)
        self._reader: Optional[threading.Thread] = None
        self._log: Optional[IO[str]] = None

    @property
    def name(self) -> str:
        return self.spec.name

    def start(self) -> None:
        self._log = open(self.log_path, "a", buffering=1)
        if self.restarts:
            self._log.write(f"--- restart {self.restarts} ---\n")
        env = os.environ.copy()
        # numpy's OpenBLAS keeps a pool of worker threads that spin (sched_yield) after each
        # parallel call: in services that are one loop of small matrices they only take CPU
        # from the other services (measured: without the pool the mpc uses 41-45 % of a core
        # instead of 48-50 %, and the obstacle -> reference p99 fell from 22-26 to 17-20 ms).
        # At SCHED_FIFO a spinning worker would also never let a lower priority run, so FIFO
        # services get one OpenMP / MKL thread too (torch, the planner's optional backend).
        keys = ["OPENBLAS_NUM_THREADS"]
        if self.spec.priority.rt_priority is not None:
            keys += ["OMP_NUM_THREADS", "MKL_NUM_THREADS"]
        for k in keys:
            env.setdefault(k, "1")  # unless the user set it
        argv = list(self.argv)
        if self.restarts and _is_polyhop(argv):
            argv += ["--instance", str(self.restarts)]
        self.hung = ""
        self.starving = False
        self.samples.clear()
        self.started_at = time.monotonic()
        self.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            start_new_session=True,
            cwd=self.log_path.parent.parent,
            env=env,
        )
        if not self.spec.priority.default:
            # its start-up (interpreter, imports: most of a restart) at its own priority, not
            # behind every FIFO service: a restarted planner took 3.6 s to run, not 0.8 s
            apply_to_pid(self.proc.pid, self.spec.priority)
        self._reader = threading.Thread(
            target=self._pump, args=(self.proc, self._log), name=f"log-{self.name}", daemon=True
        )
        self._reader.start()

    def _pump(self, proc: subprocess.Popen, sink: IO[str]) -> None:
        prefix = f"[{self.name}] "
        for line in proc.stdout:
            sink.write(line)
            if self.echo is not None:
                with self.lock:
                    self.echo.write(prefix + line)
                    self.echo.flush()
        proc.stdout.close()

    def poll(self) -> Optional[int]:
        return None if self.proc is None else self.proc.poll()

    def last_error_line(self) -> str:
        """The last ERROR line of this run's log (the reason a service gave), or ``""``."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        errors = [ln for ln in lines if " ERROR " in ln]
        return errors[-1].split(": ", 1)[-1].strip()[:300] if errors else ""

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def kill_group(self) -> None:
        """SIGKILL the child's whole process group (a frozen process too: SIGKILL needs no
        cooperation, and it is delivered to a stopped process)."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def finish(self) -> None:
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        if self._log is not None:
            self._log.close()
            self._log = None


def _is_polyhop(argv: list[str]) -> bool:
    return argv[:3] == [sys.executable, "-m", "polyhop.cli"]


def _endpoint_port(endpoint: str) -> Optional[tuple[str, int]]:
    """``("127.0.0.1", 7451)`` of ``tcp/127.0.0.1:7451`` (None for other link kinds)."""
    kind, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if kind not in ("tcp", "tls") or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def ports_in_use(tcp: list[tuple[str, str, int]], udp: list[tuple[str, str, int]]) -> list[str]:
    """Which of these ``(owner, host, port)`` cannot be bound now, as ``"owner: tcp h:p"``
    (``"owner: tcp h:p (not an address of this machine)"`` when the host is not local)."""
    busy = []
    for kind, items in ((socket.SOCK_STREAM, tcp), (socket.SOCK_DGRAM, udp)):
        for owner, host, port in items:
            sk = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind)
            if kind == socket.SOCK_STREAM:  # a port in TIME_WAIT after a stack ended is free
                sk.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sk.bind((host, port))
            except OSError as e:
                why = " (not an address of this machine)" if e.errno == errno.EADDRNOTAVAIL else ""
                busy.append(
                    f"{owner}: {'tcp' if kind == socket.SOCK_STREAM else 'udp'} {host}:{port}{why}"
                )
            finally:
                sk.close()
    return busy


class Launcher:
    """Runs one stack (see module docstring)."""

    def __init__(self, graph: Graph, options: LaunchOptions) -> None:
        self.graph = graph
        self.opt = options
        if not self.opt.run_id:
            self.opt.run_id = secrets.randbits(64) or 1
        self.children: list[_Child] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.stopped_by = ""
        self.gave_up: Optional[str] = None
        self.critical_failure: Optional[str] = None
        self.hung: dict[str, int] = {}  # service -> times killed as hung
        self.starved: dict[str, int] = {}  # service -> overdue episodes found starved of CPU
        self.restart_to_running_s: dict[str, list[float]] = {}
        self.wall_s = 0.0

    @property
    def run_id_hex(self) -> str:
        return f"{self.opt.run_id:016x}"

    # -- argv ----------------------------------------------------------------------------
    def _routed_overrides(self) -> dict[str, list[str]]:
        active = {s.name for s in self.graph.active(self.opt.mode)}
        out: dict[str, list[str]] = {n: [] for n in active}
        for text in self.opt.overrides:
            head, _, rest = text.partition(".")
            if head not in self.graph.services or not rest or "=" not in rest:
                raise LaunchError(
                    f"--set {text!r}: must be SERVICE.key=value with SERVICE one of "
                    f"{', '.join(sorted(active))}"
                )
            if head in out:
                out[head].append(rest)
        return out

    def argv(self, spec: ServiceSpec, overrides: list[str]) -> list[str]:
        cmd = list(spec.command)
        if cmd[0] == "polyhop":  # the same interpreter and checkout as the launcher
            cmd = (
                [sys.executable, "-m", "polyhop.cli"]
                + (["-v"] if self.opt.verbose else [])
                + cmd[1:]
            )
        cfg = spec.config(self.opt.mode)
        if cfg:
            cmd += ["--config", str(resolve_path(cfg))]
        if self.opt.mode in spec.scenario:
            if self.opt.scenario is None:  # preflight says so first (_check_world)
                raise LaunchError(f"service {spec.name} needs a scenario: pass --scenario")
            cmd += ["--scenario", str(Path(self.opt.scenario).resolve())]
        if self.opt.mode in spec.site:
            if self.opt.site is None:
                raise LaunchError(f"service {spec.name} needs a site config: pass --site")
            cmd += ["--site", str(Path(self.opt.site).resolve())]
        if _is_polyhop(cmd):
            cmd += ["--exit-with-parent", "--run-id", self.run_id_hex]
        cmd += [
            "--run-dir",
            str(self.opt.run_dir.resolve()),
            "--mode",
            self.opt.mode,
            "--zenoh",
            str(self.opt.zenoh or self.graph.zenoh),
            "--ns",
            self.graph.robot,
        ]
        if _is_polyhop(cmd):
            cmd += spec.priority.argv() + ["--graph", str(self.graph.path)]
        for o in overrides:
            cmd += ["--set", o]
        return cmd

    def isolate(self) -> None:
        """Give this run ports of its own: several stacks (tests, benches) can share a machine.

        Writes ``<run_dir>/zenoh.json5`` (the profile with a free 127.0.0.1 port per service)
        and points the robot link's two UDP ports, on both ends, at free ones via overrides:
        the controller's ``link.robot_port`` / ``link.bind_port`` and the robot end's
        ``link.robot_port`` / ``link.controller_port`` (the fields of control.yaml / sim.yaml).
        """
        from polyhop.deploy.bus import load_profile

        active = [s.name for s in self.graph.active(self.opt.mode)]
        tcp = free_ports(len(active), socket.SOCK_STREAM)
        base = load_profile(self.opt.zenoh or self.graph.zenoh)
        profile = base.with_listen(
            {
                name: [f"{'tls' if base.tls_dir else 'tcp'}/127.0.0.1:{port}"]
                for name, port in zip(active, tcp)
            }
        )
        path = profile.save(self.opt.run_dir / "zenoh.json5")
        self.opt.zenoh = str(path.resolve())
        lk = self.graph.link
        end = lk.robots.get(self.opt.mode) if lk is not None else None
        if lk is not None and end in active and lk.controller in active:
            robot_port, controller_port = free_ports(2, socket.SOCK_DGRAM)
            self.opt.overrides = [
                f"{lk.controller}.link.robot_port={robot_port}",
                f"{lk.controller}.link.bind_port={controller_port}",
                f"{end}.link.robot_port={robot_port}",
                f"{end}.link.controller_port={controller_port}",
            ] + list(self.opt.overrides)

    def check_configs(self, routed: dict[str, list[str]]) -> dict[str, object]:
        """Load every active service's config with the run's overrides, as the service will,
        and run the service's own preflight on it (``Service.check``: what its ``configure``
        would refuse, e.g. perception's calibration and camera source, the site for the robot):
        an unknown key, a bad value or an unusable input is a :class:`LaunchError` (``up``
        exits 2) before any process starts, not a service that fails seconds later.

        Returns:
            service name → its loaded config.

        Raises:
            LaunchError: naming the service and the problem.
        """
        from polyhop.config import ConfigError, load_config
        from polyhop.deploy.registry import service_class

        configs: dict[str, object] = {}
        mode = self.opt.mode
        for spec in self.graph.active(mode):
            if spec.command[:2] != ("polyhop", "service") or spec.command[2] not in SERVICES:
                continue
            path = spec.config(mode)
            cls = service_class(spec.command[2])
            try:
                cfg = load_config(
                    cls.CONFIG,
                    resolve_path(path) if path else None,
                    overrides=routed.get(spec.name, []),
                )
                cls.check(
                    cfg,
                    mode=mode,
                    scenario=self.opt.scenario if mode in spec.scenario else None,
                    site=self.opt.site if mode in spec.site else None,
                )
            except (ConfigError, ValueError) as e:
                raise LaunchError(f"service {spec.name}: {e}") from None
            configs[spec.name] = cfg
        return configs

    def _check_world(self, active: list[ServiceSpec]) -> None:
        """The scenario or site config the mode's services need (graph ``scenario``, ``site``)
        is given, and nothing is given that no service of the mode reads.

        Raises:
            LaunchError: one message naming the option.
        """
        mode = self.opt.mode
        for what, option, given, needs in (
            (
                "scenario",
                "--scenario",
                self.opt.scenario,
                [s.name for s in active if mode in s.scenario],
            ),
            ("site config", "--site", self.opt.site, [s.name for s in active if mode in s.site]),
        ):
            if needs and given is None:
                hint = (
                    " (the workspace, the optional goal and the overhead camera's calibration; "
                    "e.g. configs/sites/example.yaml, docs/hardware.md)"
                    if option == "--site"
                    else ""
                )
                raise LaunchError(
                    f"mode {mode} needs a {what} for {', '.join(needs)}: pass {option} FILE{hint}"
                )
            if given is not None and not needs:
                raise LaunchError(
                    f"{option} {given}: no service of mode {mode} reads a {what}"
                    + (
                        " (hardware mode takes the workspace and goal from --site)"
                        if option == "--scenario"
                        else " (it is for hardware mode)"
                    )
                )

    def _check_link_key(self, configs: dict[str, object]) -> None:
        """Where this run does not start the robot end (hardware: the robot's firmware), the
        controller's configured link key must exist and be usable (:meth:`link_key` makes one
        for the ends this run starts).

        Raises:
            LaunchError: naming ``link.key_file`` and what to do.
        """
        from polyhop.control.protocol import KeyFileError, load_key

        lk = self.graph.link
        active = {s.name for s in self.graph.active(self.opt.mode)}
        if lk is None or lk.controller not in active or lk.robots.get(self.opt.mode) in active:
            return
        link = getattr(configs.get(lk.controller), "link", None)
        if link is None or not hasattr(link, "key_file"):
            return
        cfg = self.graph.services[lk.controller].config(self.opt.mode)
        where = f"{cfg} or --set {lk.controller}.link.key_file=FILE"
        if link.key_file is None:
            raise LaunchError(
                f"service {lk.controller}: link.key_file is not set: the robot link "
                f"authenticates every packet with the key the robot's firmware holds "
                f"(`polyhop link keygen FILE`, docs/robot-link.md); set it in {where}"
            )
        try:
            load_key(link.key_file)
        except KeyFileError as e:
            raise LaunchError(f"service {lk.controller}: link.key_file: {e}") from None

    def link_key(self) -> None:
        """Where this run starts the robot end itself (sim, replay), a fresh link key for the
        run: ``<run_dir>/link.key`` (mode 0600), handed to both ends as ``link.key_file``
        unless an override names one. Against a real robot (hardware) the configured key is
        used: the robot's firmware holds it."""
        from polyhop.control.protocol import write_key

        lk = self.graph.link
        active = {s.name for s in self.graph.active(self.opt.mode)}
        end = lk.robots.get(self.opt.mode) if lk is not None else None
        if lk is None or end not in active or lk.controller not in active:
            return
        if any(".link.key_file=" in o for o in self.opt.overrides):
            return
        path = (self.opt.run_dir / "link.key").resolve()
        write_key(path)
        self.opt.overrides = [
            f"{lk.controller}.link.key_file={path}",
            f"{end}.link.key_file={path}",
        ] + list(self.opt.overrides)

    def _busy_ports(self, configs: dict[str, object]) -> list[str]:
        """The ports this run would listen on that something else holds (a stack already up).

        TCP: each active service's listen endpoints in the zenoh profile. UDP: the robot link's
        two ends on this machine (``link.bind_port`` of the controller, ``link.robot_port`` of
        the sim), read from their configs as loaded with the run's overrides
        (:meth:`check_configs`).
        """
        from polyhop.deploy.bus import BusError, load_profile

        active = {s.name: s for s in self.graph.active(self.opt.mode)}
        try:
            profile = load_profile(self.opt.zenoh or self.graph.zenoh)
        except BusError as e:
            raise LaunchError(str(e)) from None
        tcp = []
        for name in active:
            for ep in profile.listen.get(name, ()):
                hp = _endpoint_port(ep)
                if hp is not None:
                    tcp.append((name, *hp))
        udp = []
        lk = self.graph.link
        if lk is not None:
            ends = {
                lk.controller: ("bind_host", "bind_port"),
                lk.robots.get(self.opt.mode, ""): ("bind_host", "robot_port"),
            }
            for name, (hf, pf) in ends.items():
                link = getattr(configs.get(name), "link", None)
                if link is not None and hasattr(link, pf):
                    udp.append((f"{name} link", getattr(link, hf, "0.0.0.0"), getattr(link, pf)))
        return ports_in_use(tcp, udp)

    # -- run -----------------------------------------------------------------------------
    def stop(self, why: str = "signal") -> None:
        if not self.stopped_by:
            self.stopped_by = why
        self._stop.set()

    def preflight(self) -> list[str]:
        """Everything a run is checked for before anything starts or is written: the graph, the
        services this build has, every service config with its overrides, the bus's TLS files
        (a profile with a TLS folder) and, unless isolated, that the ports are free. Returns
        the active services' names.

        Raises:
            LaunchError: the first problem, with what to do.
        """
        problems = check_graph(self.graph, check_configs=False)
        if problems:
            raise LaunchError(f"{self.graph.path} is not valid:\n  " + "\n  ".join(problems))
        active = self.graph.active(self.opt.mode)
        missing = [
            s.name
            for s in active
            if s.command[:2] == ("polyhop", "service") and s.command[2] not in SERVICES
        ]
        if missing:
            raise LaunchError(
                f"mode {self.opt.mode} needs {', '.join(missing)}, which this "
                f"build does not implement yet"
            )
        self._check_world(active)
        configs = self.check_configs(self._routed_overrides())  # exit 2 at once, nothing started
        self._check_link_key(configs)
        if not self.opt.isolated:  # before touching the run directory (it may be the other's)
            busy = self._busy_ports(configs)
            if busy:
                foreign = [b for b in busy if b.endswith("(not an address of this machine)")]
                if foreign:
                    raise LaunchError(
                        "the zenoh profile or the link config has services listen on addresses "
                        "of other machines (run each service on its own machine with `polyhop "
                        "service NAME`, docs/deploy.md, or use a profile for this one): "
                        + "; ".join(foreign)
                    )
                raise LaunchError(
                    "another process holds ports this stack needs (is a stack already running? "
                    "`polyhop status` shows it; pass --isolated for free ports): " + "; ".join(busy)
                )
        self._check_bus_access(active)
        return [s.name for s in active]

    def _check_bus_access(self, active) -> None:
        """Every active service's bus certificate, and the launcher's own (the operator's)."""
        from polyhop.deploy.bus import BusError, load_profile

        try:
            profile = load_profile(self.opt.zenoh or self.graph.zenoh)
            for name in [s.name for s in active] + [None]:  # None: a tool, the operator
                profile.check_identity(name)
        except BusError as e:
            raise LaunchError(str(e)) from None

    def run(self) -> int:
        """Start, supervise, stop, summarise. Returns the exit status of ``polyhop up``."""
        active = self.graph.active(self.opt.mode)
        self.preflight()
        run_dir = self.opt.run_dir
        _clear_run_dir(run_dir)
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        if self.opt.isolated:
            self.isolate()
        self.link_key()
        routed = self._routed_overrides()
        argvs = {s.name: self.argv(s, routed[s.name]) for s in active}
        echo = None if self.opt.quiet else sys.stdout
        self.children = [
            _Child(s, argvs[s.name], run_dir / "logs" / f"{s.name}.log", echo, self._lock)
            for s in active
        ]
        (run_dir / "launch.json").write_text(
            json.dumps(
                {
                    "mode": self.opt.mode,
                    "scenario": str(self.opt.scenario),
                    "site": str(self.opt.site) if self.opt.site is not None else None,
                    "run_id": self.run_id_hex,
                    "zenoh": str(self.opt.zenoh or self.graph.zenoh),
                    "robot": self.graph.robot,
                    "stop_at_goal": self.opt.stop_at_goal,
                    "duration_s": self.opt.duration_s,
                    "launcher_pid": os.getpid(),
                    "argv": {c.name: c.argv for c in self.children},
                },
                indent=1,
            )
            + "\n"
        )
        watch = _Watch(self.graph, self.opt)
        t0 = time.monotonic()
        code = 0
        # a signal handler must not take locks (SignalStop: the stop runs on its own thread)
        with SignalStop(lambda s: self.stop("interrupted" if s == signal.SIGINT else "terminated")):
            try:
                for c in self.children:
                    if self._stop.is_set():  # interrupted during the start: start no more
                        break
                    c.start()
                    log.info("started %s (pid %d)", c.name, c.proc.pid)
                    if c.spec.wait_running_s > 0:
                        self._wait_running(c, watch)
                code = self._supervise(t0, watch)
            finally:
                self._stop_all()
                watch.close()
        self.wall_s = time.monotonic() - t0
        return code

    def _wait_running(self, c: _Child, watch: "_Watch") -> None:
        """Hold the next start until ``c`` runs (graph ``wait_running_s``), it exits, the run
        is stopped, or the time is up (then the others start all the same, and supervision
        judges ``c`` as usual)."""
        deadline = time.monotonic() + c.spec.wait_running_s
        while not watch.running(c.name, c.proc.pid):
            if c.proc.poll() is not None or self._stop.is_set():
                return
            if time.monotonic() > deadline:
                log.warning(
                    "%s is not running %.0f s after its start: starting the others",
                    c.name,
                    c.spec.wait_running_s,
                )
                return
            time.sleep(0.05)
        log.info("%s runs: starting the next services", c.name)

    def _give_up(self, c: _Child, why: str, code: int = 1) -> int:
        self.gave_up = f"{why}. See {c.log_path}"
        log.error("%s", self.gave_up)
        c.failed = True
        if c.spec.critical:
            self.critical_failure = c.name
        self.stop("gave up")
        return code

    def _check_liveness(self, c: _Child, watch: "_Watch", now: float) -> None:
        """Kill ``c`` if it is hung: no heartbeat in time, or a loop that stopped stepping."""
        if c.hung:
            return  # killed already, its exit is on the way
        lv = c.spec.liveness
        hb = watch.last(c.name, c.proc.pid)
        why = ""
        if c.starving and hb is not None and now - hb.received_s <= lv.heartbeat_timeout_s:
            if not (hb.running and now - hb.steps_changed_s > lv.heartbeat_timeout_s):
                c.starving = False  # progress again: a later stall is a new episode
                log.info("%s runs again after being starved", c.name)
        if hb is None:
            if now - c.started_at > lv.startup_timeout_s:
                why = f"no heartbeat {now - c.started_at:.1f} s after its start"
        elif now - hb.received_s > lv.heartbeat_timeout_s:
            why = f"last heartbeat {now - hb.received_s:.1f} s ago"
        elif hb.running and now - hb.steps_changed_s > lv.heartbeat_timeout_s:
            why = f"its loop made no step for {now - hb.steps_changed_s:.1f} s"
        if why:
            cpu = starved(c.samples, now, lv.heartbeat_timeout_s)
            if cpu is not None:  # killing it would not give it a CPU: say so, and wait
                if not c.starving:
                    c.starving = True
                    self.starved[c.name] = self.starved.get(c.name, 0) + 1
                    log.warning(
                        "%s is starved, not hung (%s; it waited for a CPU %.0f %% of the time "
                        "and got %.0f %% of a core): not killed; the machine is overloaded",
                        c.name,
                        why,
                        100 * cpu[0],
                        100 * cpu[1],
                    )
                return
            c.hung = why
            self.hung[c.name] = self.hung.get(c.name, 0) + 1
            log.error(
                "%s is hung (%s, limit %.1f s): killing it", c.name, why, lv.heartbeat_timeout_s
            )
            c.kill_group()

    def _supervise(self, t0: float, watch: "_Watch") -> int:
        goal_since = None
        next_sample = 0.0
        while not self._stop.wait(0.05):
            now = time.monotonic()
            if now >= next_sample:  # who waits for a CPU (starved, not hung: _check_liveness)
                next_sample = now + 0.5
                for c in self.children:
                    if c.proc is not None and c.proc.poll() is None:
                        x = _proc_sample(c.proc.pid)
                        if x is not None:
                            c.samples.append((now, *x))
            if self.opt.duration_s is not None and now - t0 >= self.opt.duration_s:
                self.stop(f"duration {self.opt.duration_s:g} s")
                break
            if self.opt.stop_at_goal:
                if watch.goal_reached():
                    goal_since = goal_since or now
                    if now - goal_since >= self.opt.goal_hold_s:
                        self.stop("goal reached")
                        break
                else:
                    goal_since = None
            for c in self.children:
                if c.proc is None:
                    if now >= c.next_start:
                        c.start()
                        log.warning(
                            "restarted %s (pid %d), attempt %d of %d",
                            c.name,
                            c.proc.pid,
                            c.restarts,
                            c.spec.restart.max_restarts,
                        )
                    continue
                rc = c.poll()
                if rc is None:
                    if c.died_at is not None and watch.running(c.name, c.proc.pid):
                        self.restart_to_running_s.setdefault(c.name, []).append(now - c.died_at)
                        c.died_at = None
                    self._check_liveness(c, watch, now)
                    continue
                c.finish()
                if rc == 0 and not c.hung:
                    log.info("%s exited cleanly", c.name)
                    c.proc = None
                    c.next_start = float("inf")  # finished its --duration: not restarted
                    if c.spec.critical and not self._stop.is_set():
                        return self._give_up(
                            c, f"critical service {c.name} exited; the run cannot go on without it"
                        )
                    continue
                r = c.spec.restart
                what = f"was hung ({c.hung}) and killed" if c.hung else f"failed (exit {rc})"
                why, code = None, 1
                if rc == 2 and c.spec.command[:1] == ("polyhop",) and not c.hung:
                    # polyhop service: bad arguments or configuration, the same on every try;
                    # `up` ends with that code too
                    why, code = (
                        (
                            f"service {c.name} has a configuration error (exit 2): "
                            f"{c.last_error_line() or 'see its log'}; not restarted"
                        ),
                        2,
                    )
                elif c.spec.critical:
                    why = (
                        f"critical service {c.name} {what}; it is not restarted with reset "
                        f"state, so the run stops"
                    )
                elif r.policy == "never" or c.restarts >= r.max_restarts:
                    why = (
                        f"service {c.name} {what} and was restarted {c.restarts} times "
                        f"(max {r.max_restarts}); giving up"
                    )
                if why is not None:
                    return self._give_up(c, why, code)
                delay = r.backoff_s * (2**c.restarts)
                c.restarts += 1
                c.proc = None
                c.next_start = now + delay
                c.died_at = now
                log.warning("%s %s; restarting in %.1f s", c.name, what, delay)
        return 0 if self.gave_up is None else 1

    def _stop_all(self) -> None:
        live = [c for c in self.children if c.poll() is None and c.proc is not None]
        for c in reversed(live):  # viz and the planner first, the robot end last
            c.signal(signal.SIGINT)
        deadline = time.monotonic() + self.opt.stop_timeout_s
        for sig, wait in ((None, deadline), (signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0)):
            if sig is not None:
                left = [c for c in live if c.poll() is None]
                if not left:
                    break
                log.warning(
                    "%s did not stop; sending %s",
                    ", ".join(c.name for c in left),
                    signal.Signals(sig).name,
                )
                if sig == signal.SIGKILL:  # first a stack dump into its log (faulthandler)
                    for c in left:
                        c.signal(signal.SIGUSR1)
                    time.sleep(0.3)
                for c in left:
                    c.signal(sig)
                deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(c.poll() is None for c in live):
                time.sleep(0.05)
        for c in self.children:
            c.finish()

    @property
    def restarts(self) -> dict[str, int]:
        return {c.name: c.restarts for c in self.children}

    def report(self) -> dict:
        """What the launcher knows that the run directory does not (for ``summary.json``)."""
        return {
            "run_id": self.run_id_hex,
            "restarts": self.restarts,
            "hung": dict(self.hung),
            "starved": dict(self.starved),
            "gave_up": self.gave_up,
            "critical_failure": self.critical_failure,
            "restart_to_running_s": {
                k: [round(x, 3) for x in v] for k, v in self.restart_to_running_s.items()
            },
            "stopped_by": self.stopped_by,
            "wall_s": self.wall_s,
        }


@dataclass
class _Beat:
    """The newest heartbeat of one service process, as the launcher saw it."""

    pid: int
    received_s: float
    steps: int
    steps_changed_s: float
    running: bool  # past configure (health not "starting")


class _Watch:
    """The launcher's view of its own run's heartbeats (a tool session on the bus, filtered by
    run id): liveness per service process and the sim's ``goal_reached``."""

    def __init__(self, graph: Graph, opt: LaunchOptions) -> None:
        from polyhop.deploy.bus import Bus, load_profile

        self.bus = Bus(
            load_profile(opt.zenoh or graph.zenoh),
            None,
            graph.robot,
            run_id=opt.run_id,
            mode=opt.mode,
            graph=graph.path,
        ).open()
        self.inbox = self.bus.inbox("launcher")
        self._beats: dict[str, _Beat] = {}
        self._lock = threading.Lock()
        self._goal = False
        self.bus.subscribe(
            self.inbox, "status", "status", sub="*", timeout_s=math.inf, on_message=self._on_status
        )

    def _on_status(self, st, _received_ns: int) -> None:
        now = time.monotonic()
        steps = int(st.counters.get("steps", 0))
        running = bool(st.metrics.get("running"))  # configured, in its loop (not stopping)
        with self._lock:
            old = self._beats.get(st.service)
            fresh = (
                old is None or old.pid != st.pid or old.steps != steps or running != old.running
            )  # the loop's clock starts when it runs
            changed = now if fresh else old.steps_changed_s
            self._beats[st.service] = _Beat(st.pid, now, steps, changed, running)
            if st.service == "sim":
                self._goal = bool(st.metrics.get("goal_reached"))

    def last(self, service: str, pid: int) -> Optional[_Beat]:
        """The newest heartbeat of ``service`` from process ``pid`` (None: none yet)."""
        with self._lock:
            b = self._beats.get(service)
        return b if b is not None and b.pid == pid else None

    def running(self, service: str, pid: int) -> bool:
        b = self.last(service, pid)
        return b is not None and b.running

    def goal_reached(self) -> bool:
        return self._goal

    def close(self) -> None:
        self.bus.close()
