"""``polyhop service viz``: subscribes to every key and logs it to rerun.

It writes ``<run_dir>/recording.rrd`` and, with ``live: connect``, also streams to a rerun viewer
already running on this machine (``rerun`` listens on ``rerun+http://127.0.0.1:9876/proxy``),
or with ``live: serve`` serves a gRPC endpoint a viewer can connect to at any time
(``rerun --connect rerun+http://127.0.0.1:9876/proxy``; it gets the buffered history).

Entities (world frame, metres): ``world/obstacles`` (closed polygons), ``world/robot`` (torso
position, 3D), ``world/trail`` (recent positions), ``world/goal``, ``world/graph_path`` and
``world/reference`` (sampled curves); ``rates/<service>`` and ``latency/…`` as scalars. Times
are logged on two timelines: ``robot_time`` (the robot clock of the latest state) and
``wall_time`` (seconds since the viz started).
"""

from __future__ import annotations

import collections
import logging
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from polyhop.deploy.messages import GraphPath, Obstacles, Reference, State, Status
from polyhop.deploy.service import Service, ServiceContext
from polyhop.planning.bezier import bernstein

__all__ = ["VizServiceConfig", "VizService"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class VizServiceConfig:
    rate_hz: float = 20.0  # logging rate (latest values; the state trail keeps every sample)
    live: Literal["none", "connect", "serve"] = "none"  # stream to a viewer as well as the file
    url: str = "rerun+http://127.0.0.1:9876/proxy"  # viewer address for live: connect
    trail_s: float = 10.0  # length of the drawn torso trail, robot-clock seconds
    curve_samples: int = 8  # samples per Bézier segment when drawing curves
    timeout_s: float = 2.0  # inputs older than this are not drawn as current

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")


def _sample_curve(cp: np.ndarray, n: int) -> np.ndarray:
    """``(S, p + 1, 2)`` control points → ``(S * n, 2)`` points along the chain."""
    if len(cp) == 0:
        return np.zeros((0, 2))
    b = bernstein(cp.shape[1] - 1, np.linspace(0.0, 1.0, n))  # (n, p + 1)
    return np.einsum("nj,sjd->snd", b, cp).reshape(-1, 2)


class VizService(Service):
    NAME = "viz"
    CONFIG = VizServiceConfig

    def __init__(self, config: VizServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.inbox = ctx.inbox()
        self.rr = None
        self._t0 = time.monotonic()
        self._trail: collections.deque = collections.deque()
        self._seen: dict[str, int] = {}
        self._next_trail = 0.0
        self.path = None

    def configure(self) -> None:
        import rerun as rr

        self.rr = rr
        rr.init("polyhop", recording_id=f"polyhop-{int(time.time())}", spawn=False)
        sinks = []
        if self.ctx.run_dir is not None:
            self.path = self.ctx.output_path("recording.rrd")
            sinks.append(rr.FileSink(str(self.path)))
        if self.config.live == "connect":
            sinks.append(rr.GrpcSink(self.config.url))
        elif self.config.live == "serve":
            sinks.append(rr.GrpcServerSink())
        if sinks:
            rr.set_sinks(*sinks)
        else:
            log.warning("viz: no run directory and live: none, logging goes nowhere")
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        c = self.config
        bus = self.ctx.bus
        bus.subscribe(self.inbox, "state", State, timeout_s=c.timeout_s, on_message=self._on_state)
        for name, kind in (
            ("obstacles", Obstacles),
            ("goal", "goal"),
            ("graph_path", GraphPath),
            ("reference", Reference),
        ):
            bus.subscribe(self.inbox, name, kind, timeout_s=c.timeout_s)
        bus.subscribe(self.inbox, "status", Status, sub="*", timeout_s=c.timeout_s)

    def _on_state(self, msg: State, _recv_ns: int) -> None:
        # zenoh thread: only keep the trail (every sample); drawing happens in step()
        self._trail.append((msg.t_s, float(msg.pos_m[0]), float(msg.pos_m[1]), float(msg.pos_m[2])))
        while self._trail and self._trail[0][0] < msg.t_s - self.config.trail_s:
            self._trail.popleft()

    def _new(self, name: str, msg) -> bool:
        key = msg.header.seq
        if self._seen.get(name) == key:
            return False
        self._seen[name] = key
        return True

    def step(self, now_s: float) -> None:
        rr = self.rr
        rr.set_time("wall_time", duration=now_s - self._t0)
        st = self.inbox.get("state")
        if st.msg is not None:
            rr.set_time("robot_time", duration=st.msg.t_s)
            p = st.msg.pos_m
            rr.log("world/robot", rr.Points3D([p], radii=0.05, colors=[(40, 120, 255)]))
            if now_s >= self._next_trail:  # the trail is the costly entity: 2 Hz is plenty
                self._next_trail = now_s + 0.5
                trail = np.array([t[1:] for t in list(self._trail)[::10]])
                if len(trail) >= 2:
                    rr.log("world/trail", rr.LineStrips3D([trail], colors=[(40, 120, 255)]))
            rr.log("robot/vx", rr.Scalars(float(st.msg.reduced[2])))
            rr.log("robot/vy", rr.Scalars(float(st.msg.reduced[3])))
        ob = self.inbox.get("obstacles")
        if ob.msg is not None and self._new("obstacles", ob.msg):
            strips = [np.vstack([pg, pg[:1]]) for pg in ob.msg.polygons]
            rr.log("world/obstacles", rr.LineStrips2D(strips, colors=[(220, 60, 60)]))
        g = self.inbox.get("goal")
        if g.msg is not None and self._new("goal", g.msg):
            rr.log("world/goal", rr.Points2D([g.msg.pos_m], radii=0.08, colors=[(0, 200, 0)]))
        gp = self.inbox.get("graph_path")
        if gp.msg is not None and self._new("graph_path", gp.msg) and gp.msg.ok:
            pts = _sample_curve(np.asarray(gp.msg.control_points_m), self.config.curve_samples)
            rr.log("world/graph_path", rr.LineStrips2D([pts], colors=[(0, 200, 200)]))
        ref = self.inbox.get("reference")
        if ref.msg is not None and self._new("reference", ref.msg):
            pts = _sample_curve(np.asarray(ref.msg.control_points_m), self.config.curve_samples)
            rr.log("world/reference", rr.LineStrips2D([pts], colors=[(30, 30, 200)]))
        for svc, latest in self.inbox.all("status").items():
            if latest.msg is not None and latest.new:
                rr.log(f"rates/{svc}", rr.Scalars(latest.msg.rate_hz))
                for k, v in latest.msg.metrics.items():
                    if k.startswith("latency_ms"):
                        rr.log(f"latency/{svc}/{k}", rr.Scalars(v))

    def shutdown(self) -> None:
        if self.rr is not None and not self._shut:
            try:
                self.rr.disconnect()  # flushes the .rrd
            except Exception:
                log.exception("viz: flushing the recording failed")
        super().shutdown()

    def report(self) -> dict:
        return {"recording": str(self.path) if self.path else None}
