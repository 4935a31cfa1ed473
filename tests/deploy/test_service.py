"""Service runner: rate, heartbeat, wake-on-input, error handling, final report."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import pytest

from polyhop.deploy.bus import Bus, Inbox
from polyhop.deploy.service import (
    Runner,
    RunnerConfig,
    Service,
    ServiceContext,
    percentiles,
    plain_json,
)


@dataclass(frozen=True, kw_only=True)
class _Cfg:
    rate_hz: float = 200.0
    fail_after: int = -1  # raise from step after this many steps (-1: never)


class _Counting(Service):
    NAME = "counting"
    CONFIG = _Cfg

    def configure(self) -> None:
        self.steps = 0
        self.configured = True

    def step(self, now_s: float) -> None:
        self.steps += 1
        self.counters["ticks"] += 1
        if 0 <= self.config.fail_after <= self.steps:
            raise RuntimeError("boom")

    def report(self) -> dict:
        return {"extra": 1}


class _Waker(_Counting):
    NAME = "waker"
    WAKE_ON_INPUT = True

    def step(self, now_s: float) -> None:
        self.steps += 1
        self.stamps = getattr(self, "stamps", []) + [now_s]


def _ctx(make_profile, tmp_path, name="counting"):
    profile = make_profile([name, "probe"])
    bus = Bus(profile, name).open()
    return profile, ServiceContext(name=name, bus=bus, run_dir=tmp_path)


def test_percentiles_and_plain_json() -> None:
    assert percentiles([3.0, 1.0, 2.0]) == {"p50": 2.0, "p99": 3.0}
    assert plain_json({"a": float("nan"), "b": [1.0, float("inf")]}) == {
        "a": None,
        "b": [1.0, None],
    }


def test_runs_at_rate_publishes_heartbeat_and_writes_report(make_profile, tmp_path) -> None:
    profile, ctx = _ctx(make_profile, tmp_path)
    with Bus(profile, "probe") as probe:
        inbox = Inbox("probe")
        probe.subscribe(inbox, "status", "status", sub="*", timeout_s=5)
        svc = _Counting(_Cfg(), ctx)
        code = Runner(svc, RunnerConfig(rate_hz=200, status_hz=10, duration_s=1.5)).run()
        ctx.bus.close()
        assert code == 0 and svc.configured
        assert 200 <= svc.steps <= 320  # 1.5 s at 200 Hz, loose on a busy machine
        st = inbox.get("status", "counting").msg
        assert st is not None and st.service == "counting" and st.target_hz == 200
        assert st.health in ("ok", "stopping") and st.counters["ticks"] > 0
    rep = json.loads((tmp_path / "metrics" / "counting.json").read_text())
    assert rep["exit_code"] == 0 and rep["extra"] == 1 and rep["steps"] == svc.steps
    assert 120 < rep["achieved_hz_median"] < 230


def test_repeated_step_errors_exit_1_with_last_error(make_profile, tmp_path) -> None:
    _, ctx = _ctx(make_profile, tmp_path)
    svc = _Counting(_Cfg(fail_after=3), ctx)
    r = Runner(svc, RunnerConfig(rate_hz=500, max_consecutive_errors=5, duration_s=5))
    assert r.run() == 1
    ctx.bus.close()
    rep = json.loads((tmp_path / "metrics" / "counting.json").read_text())
    assert rep["counters"]["errors"] == 5 and "boom" in rep["last_error"]


def test_configuration_error_exits_2_other_configure_errors_1(make_profile, tmp_path) -> None:
    """exit 2 tells the launcher not to restart: a bad configuration fails the same way again."""
    from polyhop.config import ConfigError

    class _Bad(_Counting):
        def configure(self) -> None:
            raise self.config_error

    for exc, code in (
        (ConfigError("no calibration", source="x.yaml", path="calibration"), 2),
        (RuntimeError("camera busy"), 1),
    ):
        _, ctx = _ctx(make_profile, tmp_path)
        svc = _Bad(_Cfg(), ctx)
        svc.config_error = exc
        assert Runner(svc, RunnerConfig(rate_hz=100, duration_s=5)).run() == code
        ctx.bus.close()
        rep = json.loads((tmp_path / "metrics" / "counting.json").read_text())
        assert rep["exit_code"] == code and str(exc).split(":")[-1].strip() in rep["last_error"]


def test_stop_from_another_thread(make_profile, tmp_path) -> None:
    _, ctx = _ctx(make_profile, tmp_path)
    svc = _Counting(_Cfg(), ctx)
    r = Runner(svc, RunnerConfig(rate_hz=100))
    threading.Timer(0.3, r.stop).start()
    t0 = time.monotonic()
    assert r.run() == 0
    ctx.bus.close()
    assert time.monotonic() - t0 < 3.0


def test_urgent_input_starts_a_step_at_once(make_profile, tmp_path) -> None:
    _, ctx = _ctx(make_profile, tmp_path, "waker")
    svc = _Waker(_Cfg(rate_hz=2.0), ctx)  # periodic ticks every 0.5 s
    r = Runner(svc, RunnerConfig(rate_hz=2.0, duration_s=1.2))
    pokes = []

    def poke() -> None:
        time.sleep(0.2)
        pokes.append(time.monotonic())
        svc.wake_on()

    threading.Thread(target=poke).start()
    r.run()
    ctx.bus.close()
    # a step within a few ms of the poke, long before the next periodic tick
    assert any(0 <= s - pokes[0] < 0.05 for s in svc.stamps), (svc.stamps, pokes)


def test_a_stalled_step_is_an_overrun_and_is_not_caught_up(make_profile, tmp_path) -> None:
    class _Stall(_Counting):
        def step(self, now_s: float) -> None:
            super().step(now_s)
            if self.steps == 3:
                time.sleep(0.3)  # 30 periods at 100 Hz

    _, ctx = _ctx(make_profile, tmp_path)
    svc = _Stall(_Cfg(rate_hz=100.0), ctx)
    assert Runner(svc, RunnerConfig(rate_hz=100.0, duration_s=0.5)).run() == 0
    ctx.bus.close()
    # one-sided bounds only (a busy machine makes steps later and fewer, never more): the
    # step after the stall starts 30 periods late, and the 30 due times it missed are dropped,
    # not run in a burst (50 periods in all: at most 20 + the stalled one + the boundaries)
    assert svc.counters["overruns"] >= 1
    assert svc.steps <= 24


def test_runner_config_validation() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        RunnerConfig(rate_hz=0)
