"""A recorded sim run (``polyhop up --record-bus``) played back into a lone planner.

The run records every message of the bus to ``bus.mcap``; the test then checks the file (the
``mcap`` reader opens it, every channel has a schema, no sender's message went missing on the
low-rate keys) and re-runs the planner against it twice:

* **in lockstep** (in-process, over the memory bus): for every plan the recorded planner made,
  exactly the inputs it names are put back (the obstacle message ``obstacles_seq``, the state
  whose ``t_s`` is the plan's ``t0_s``; the goal is the scenario's) and the planner steps once:
  the same plan ids, statuses, nodes, control points and durations, to the last bit. For that
  the run's planner plans from the measured state with no lead (``start_from: state``,
  ``lead_s: 0``) and only on changes (``replan_on_state: never``): a plan is then a function
  of (state, obstacles, goal) alone. The stack default stitches onto the MPC's newest reference
  at the moment it plans, which no replay can reproduce exactly.
* **at the recorded pace** (``polyhop replay --bus --kinds obstacles,state,goal`` into
  ``polyhop service planner``, both real processes over zenoh): which state is the newest when
  the planner wakes is timing, so only what does not depend on it is asserted: the replayed
  planner answers every obstacle set of the recording with the recorded plan id and status;
  a plan made from the same state as a recorded one equals it.

Runtime: about 60-80 s on 2 cores (the stack run, the planner's start, the replay).
"""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from polyhop.deploy.registry import REPO_ROOT

pytestmark = pytest.mark.slow

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"
PLANNER_CONFIG = REPO_ROOT / "configs" / "services" / "planner-small.yaml"
PLAN_FROM_STATE = ["start_from=state", "lead_s=0", "replan_on_state=never"]


def _digest(obs) -> bytes:
    return hashlib.blake2b(obs.counts.tobytes() + obs.vertices_m.tobytes()).digest()


def _plans(paths: list) -> list:
    """The answers of ``_plan`` (each plan id once, in order), not republished copies."""
    seen, out = set(), []
    for p in paths:
        if p.status in ("stale_input", "no_goal") or p.plan_id in seen or p.plan_id == 0:
            continue
        seen.add(p.plan_id)
        out.append(p)
    return out


def _same_path(a, b) -> None:
    assert (a.plan_id, a.status, a.t0_s, a.goal_id) == (b.plan_id, b.status, b.t0_s, b.goal_id)
    for f in ("nodes", "control_points_m", "durations_s", "goal_m"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and np.allclose(x, y, rtol=0, atol=1e-9), (a.plan_id, f)


def _lockstep(recorded_plans, states, obstacles_for) -> list:
    """Re-plan each recorded plan from exactly its inputs (in-process, memory bus)."""
    from polyhop.config import load_config
    from polyhop.deploy.memory_bus import MemoryNetwork
    from polyhop.deploy.planner_service import PlannerService, PlannerServiceConfig
    from polyhop.deploy.service import ServiceContext

    cfg = load_config(PlannerServiceConfig, PLANNER_CONFIG, overrides=PLAN_FROM_STATE)
    net = MemoryNetwork()
    bus = net.bus("planner")
    svc = PlannerService(cfg, ServiceContext(name="planner", bus=bus, scenario=SCENARIO))
    svc.configure()
    out = bus.record("graph_path")
    src = net.session("replay")
    try:
        for p in recorded_plans:
            src.put("polyhop/archer/obstacles", obstacles_for(p.obstacles_seq))
            assert p.t0_s in states, f"plan {p.plan_id}: its state is not in the recording"
            src.put("polyhop/archer/state", states[p.t0_s])
            svc.step(time.monotonic())
    finally:
        svc.shutdown()
    return _plans(out.messages("graph_path"))


def test_a_recorded_run_replays_into_a_lone_planner(stack, tmp_path) -> None:
    from mcap.reader import make_reader

    from polyhop.deploy.bus import Bus, Inbox, load_profile
    from polyhop.deploy.bus_mcap import SCHEMA_ENCODING, decode_record, iter_records
    from polyhop.deploy.messages import decode

    t_start = time.monotonic()
    sets = [f"planner.{o}" for o in PLAN_FROM_STATE]
    st = stack(
        "forest-small.yaml",
        "--record-bus",
        "--config",
        f"planner={PLANNER_CONFIG}",
        *[a for o in sets for a in ("--set", o)],
        "--set",
        "sim.moves=[{t_s: 3.0, onto_path_ahead_m: 1.0}]",
        duration_s=18.0,
    )
    assert st.wait(120) == 0, st.summary().get("verdict")
    s = st.summary()
    assert s["restarts"] == {k: 0 for k in s["restarts"]}, s["restarts"]
    path = st.run_dir / "bus.mcap"
    t_run = time.monotonic() - t_start

    # ---- the file: indexed, a schema on every channel, nothing of the low-rate keys missing
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 1000
        for ch in summary.channels.values():
            assert ch.schema_id in summary.schemas, ch.topic
            assert summary.schemas[ch.schema_id].encoding == SCHEMA_ENCODING
        topics = {c.topic for c in summary.channels.values()}
        stats = {m.name: m.metadata for m in reader.iter_metadata()}["polyhop.stats"]
    for k in ("state", "obstacles", "graph_path", "reference", "status/planner", "status/sim"):
        assert f"polyhop/archer/{k}" in topics, k
    assert stats["dropped_queue_full"] == "0", stats
    last: dict[str, int] = {}
    for rec in iter_records(path, ["obstacles", "graph_path", "reference", "goal"]):
        seq = decode_record(rec).header.seq
        if rec.key in last:
            assert seq == last[rec.key] + 1, (rec.key, last[rec.key], seq)  # no gap
        last[rec.key] = seq
    record_metrics = json.loads((st.run_dir / "metrics" / "record.json").read_text())
    assert record_metrics["exit_code"] == 0
    print(
        f"recorder: {stats['recorded']} messages, {stats['gaps']} gaps, CPU "
        f"{record_metrics['cpu_percent_mean']:.1f} % of a core ({record_metrics['cpu_s']:.2f} s)"
    )

    states, obstacles, digest_of, recorded = {}, {}, {}, []
    for rec in iter_records(path, ["state", "obstacles", "graph_path", "goal"]):
        if rec.kind == "goal":
            pytest.fail("the run had goal messages: the lockstep replay puts none")
        if rec.payload[:2] != b"PH":
            continue
        msg = decode(rec.kind, rec.payload)
        if rec.kind == "state":
            states[msg.t_s] = rec.payload
        elif rec.kind == "obstacles":
            obstacles[msg.header.seq] = rec.payload
            digest_of[msg.header.seq] = _digest(msg)
        else:
            recorded.append(msg)
    plans = _plans(recorded)

    # A plan names the first obstacle message with its content that the planner received; the
    # recorder may have joined the sim a message later (seq 0 at the start): the content is
    # that of the next message recorded (the sim republishes the same set until it changes)
    seqs = sorted(obstacles)

    def recorded_seq(seq: int) -> int:
        later = [s for s in seqs if s >= seq]
        assert later, f"no obstacle message at or after seq {seq} recorded"
        return later[0]

    def content(seq: int) -> bytes:
        return digest_of[recorded_seq(seq)]

    ok = [p for p in plans if p.status == "ok"]
    assert len(ok) >= 2, [(p.plan_id, p.status) for p in plans]  # the start and the move
    assert len({content(p.obstacles_seq) for p in ok}) >= 2  # planned for the moved set

    # ---- lockstep: the same inputs give the same plans, bit for bit
    t0 = time.monotonic()
    again = _lockstep(plans, states, lambda seq: obstacles[recorded_seq(seq)])
    assert [p.plan_id for p in again] == [p.plan_id for p in plans]
    for a, b in zip(again, plans):
        assert content(a.obstacles_seq) == content(b.obstacles_seq)
        _same_path(a, b)
    t_lockstep = time.monotonic() - t0

    # ---- at the recorded pace, through polyhop replay --bus, into polyhop service planner
    t0 = time.monotonic()
    from tests.deploy.conftest import local_profile

    profile = local_profile(["planner"])
    zpath = profile.save(tmp_path / "replay.json5")
    planner = subprocess.Popen(
        [sys.executable, "-m", "polyhop.cli", "service", "planner", "--config", str(PLANNER_CONFIG)]
        + [a for o in PLAN_FROM_STATE for a in ("--set", o)]
        + ["--scenario", str(SCENARIO), "--zenoh", str(zpath), "--run-dir", str(tmp_path / "p")],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    replayed: list = []
    try:
        with Bus(load_profile(zpath), None) as bus:
            bus.session.declare_subscriber(
                "polyhop/archer/graph_path",
                lambda smp: replayed.append(decode("graph_path", smp.payload.to_bytes())),
            )
            inbox = Inbox("test")
            bus.subscribe(inbox, "status", "status", sub="planner", timeout_s=5.0)
            deadline = time.monotonic() + 90
            while not (inbox.get("status").msg and inbox.get("status").msg.metrics["running"]):
                assert planner.poll() is None and time.monotonic() < deadline, "planner not up"
                time.sleep(0.1)
            r = subprocess.run(
                [sys.executable, "-m", "polyhop.cli", "replay", "--bus", str(path)]
                + ["--kinds", "obstacles,state,goal", "--zenoh", str(zpath)]
                + ["--wait-subscriber", "30"],
                cwd=REPO_ROOT,
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert r.returncode == 0, r.stdout + r.stderr
            assert "replayed" in r.stdout and "state" in r.stdout, r.stdout
            time.sleep(1.0)  # the last answers
    finally:
        planner.send_signal(signal.SIGINT)
        out, _ = planner.communicate(timeout=30)
    assert planner.returncode == 0, out[-2000:]
    live = _plans(replayed)
    t_replay = time.monotonic() - t0

    # each recorded obstacle set: the replayed planner's first plan for it has the recorded
    # plan id and status (plans are made on obstacle changes only; the start states differ)
    def first_per_set(ps):
        out = {}
        for p in ps:
            out.setdefault(content(p.obstacles_seq), p)
        return out

    rec_sets, live_sets = first_per_set(plans), first_per_set(live)
    assert set(rec_sets) <= set(live_sets), "an obstacle set the replayed planner never planned"
    for d, p in rec_sets.items():
        q = live_sets[d]
        assert (q.plan_id, q.status, q.goal_id) == (p.plan_id, p.status, p.goal_id)
    # where the replayed planner planned from the very state a recorded plan did: the same path
    by_input = {(content(p.obstacles_seq), p.t0_s): p for p in plans}
    same = [(q, by_input[k]) for q in live if (k := (content(q.obstacles_seq), q.t0_s)) in by_input]
    for q, p in same:
        _same_path(q, p)
    print(
        f"run {t_run:.0f} s, lockstep {t_lockstep:.1f} s ({len(again)} plans equal), replay "
        f"{t_replay:.0f} s: {len(live)} plans, {len(rec_sets)} obstacle sets answered alike, "
        f"{len(same)} plans from the same state equal"
    )
