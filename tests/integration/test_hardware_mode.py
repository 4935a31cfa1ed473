"""``polyhop up --mode hardware`` end to end, against ``polyhop sim hil`` as the robot.

Nothing of the simulator is in the stack: the robot is ``polyhop sim hil`` (MuJoCo in real time
behind the authenticated UDP robot link, a process of its own, exactly what the firmware does),
the camera is a recorded video of the same scene (``polyhop record``: the overhead view with its
floor markers and their calibration), and the world is a site config (workspace, calibration,
camera; no goal). The test gives the goal with ``polyhop goal`` and reads what each side saw:
perception's obstacles against the scene's, the planner's answers, the HIL's own contact list
(MuJoCo's) and the torso's final position, control's per-tick record against the obstacles
(the project's clearance figure).

The HIL runs at SCHED_FIFO above the stack and at the ``commands`` pace (``polyhop sim hil
--pace commands``: one control period of physics per command received, the state repeated
unchanged while none comes), and starts once the stack's services run (the robot hangs on its
stand until the first command anyway). On the real robot the firmware has processors of its own;
here the robot shares 2 cores with the stack it is testing, and at the wall pace a control tick
that came late let the physics run on without its command (it passed alone, then failed 3 times
in a row on CPU starvation alone: the robot fell). At the commands pace a late tick pauses the
world instead, so what is tested is the stack's behaviour, not the machine's size; the wall pace
and its watchdog are tested by tests/sim/test_hil_process.py. Two more concessions, each said
where it is made: both ends' link watchdogs at the sim's 50 ms instead of 20 ms, and the MPC
at 25 Hz; the services lower in the priorities may still be starved into a restart (killed as
hung), which the test reports and allows (never control, never a crash). Everything
else is the shipped hardware configuration (control-hardware.yaml: the loop at FIFO 50, memory
locked). Runtime: about 70-90 s on 2 cores.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from polyhop.deploy.registry import REPO_ROOT

from .conftest import Stack

pytestmark = pytest.mark.slow

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"
GOAL = (3.0, 1.25)  # the scenario's goal; the robot starts at (0.5, 1.25), the HIL's start


def _free_udp_ports(n: int) -> list[int]:
    import socket

    from polyhop.deploy.launcher import free_ports

    return free_ports(n, socket.SOCK_DGRAM)


class _States:
    """Control's published states of one run (the robot as the stack measures it)."""

    def __init__(self, profile: str, run_id: int) -> None:
        from polyhop.deploy.bus import Bus, load_profile

        self.bus = Bus(load_profile(profile), None, run_id=run_id).open()
        self.latest = None
        self.n = 0
        self._lock = threading.Lock()
        inbox = self.bus.inbox("test-state")
        self.bus.subscribe(inbox, "state", "state", timeout_s=5.0, on_message=self._note)

    def _note(self, msg, _ns) -> None:
        with self._lock:
            self.latest, self.n = msg, self.n + 1

    def get(self):
        with self._lock:
            return self.latest, self.n

    def close(self) -> None:
        self.bus.close()


@pytest.fixture
def one_stack(tmp_path_factory):
    """One stack at a time per machine (the lock of conftest's ``stack`` fixture)."""
    lock = open(tmp_path_factory.getbasetemp().parent / "polyhop-stack.lock", "w")
    fcntl.flock(lock, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


def test_hardware_mode_takes_the_hil_robot_to_a_goal_from_the_camera(one_stack, tmp_path) -> None:
    from polyhop.control.protocol import write_key
    from polyhop.deploy.summary import min_clearance_m
    from polyhop.planning.scenario import load_scenario
    from polyhop.robot import load_robot
    from polyhop.tools.record import RecordOptions, record_sim

    t_start = time.monotonic()

    def phase(what: str) -> None:  # the timeline, in the test's output (pytest -s)
        print(f"[{time.monotonic() - t_start:5.1f} s] {what}", flush=True)

    scenario = load_scenario(SCENARIO)
    # the camera: 2 frames of the static scene, looped at 2 fps (perception needs 10-15 % of a
    # core for it; at 4 fps, 25-35 %, which the FIFO services above it did not leave it)
    rec = tmp_path / "rec"
    record_sim(RecordOptions(scenario=SCENARIO, out=rec, duration_s=1.0, fps=2.0))
    key = tmp_path / "link.key"
    write_key(key)
    robot_port, controller_port = _free_udp_ports(2)
    site = tmp_path / "site.yaml"
    site.write_text(
        "name: hil-forest\n"
        f"workspace: {list(scenario.workspace)}\n"
        "goal: null                       # given below with `polyhop goal`\n"
        "calibration: rec/calib.yaml\n"
        "camera: {type: video, path: rec/video.mkv, realtime: true, loop: true}\n"
    )
    run = tmp_path / "run"
    link = {
        "robot_host": "127.0.0.1",
        "bind_host": "127.0.0.1",
        "robot_port": robot_port,
        "bind_port": controller_port,
        "key_file": key,
        # the sim's watchdog, not the real link's 20 ms: on 2 cores shared by the robot and the
        # whole stack, control's 1 kHz loop waits now and then for the GIL held by one of its
        # own zenoh threads, which the planner and the MPC (FIFO 30, 20) preempt; with the
        # robot on a machine of its own (its firmware) that cannot happen
        "watchdog_s": 0.05,
    }
    argv = [
        sys.executable,
        "-m",
        "polyhop.cli",
        "up",
        "--mode",
        "hardware",
        "--site",
        str(site),
        "--isolated",
        "--run-dir",
        str(run),
        "--duration",
        "90",
        "--quiet",
        "--config",
        "planner=configs/services/planner-small.yaml",
        "--set",
        f"perception.perception_config={rec / 'perception.yaml'}",  # the prisms' height
        # the MPC at 25 Hz, not 100 (its references still overlap: each is followed for at
        # most 0.5 s): the robot's simulation shares the 2 cores here, and at 100 Hz the FIFO
        # services (control 60-80 %, mpc 65 %, the HIL 35 % of a core) left perception, below
        # them, too little to keep the obstacles fresh
        "--set",
        "mpc.rate_hz=25",
        *[a for k, v in link.items() for a in ("--set", f"control.link.{k}={v}")],
    ]
    phase("recorded the camera")
    st = Stack(run, run / "zenoh.json5", argv).start()
    hil = goal = states = None
    try:
        doc = st.wait_for_launch()
        beats = st.heartbeats()
        for svc in ("perception", "planner", "mpc", "control", "viz"):
            beats.wait(svc, timeout_s=60, proc=st.proc)
        phase("the stack runs")
        # the goal, as an operator gives it while the robot is still on its stand: `polyhop goal`
        # waits for the planner's verdict, which comes with the first state (the plan starts
        # there); started now, while the machine is quiet (at normal priority beside the FIFO
        # stack and robot it would take most of a minute to start on 2 cores)
        goal = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "polyhop.cli",
                "goal",
                f"{GOAL[0]}",
                f"{GOAL[1]}",
                "--timeout",
                "60",
                "--run",
                str(run),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=REPO_ROOT,
        )
        states = _States(doc["zenoh"], int(doc["run_id"], 16))
        deadline = time.monotonic() + 60
        planner_log = run / "logs" / "planner.log"
        while "planner: new goal (3.00, 1.25)" not in planner_log.read_text():
            # the planner holds it (it plans to it with the first state)
            assert goal.poll() is None, goal.communicate()[0]
            assert time.monotonic() < deadline, "the planner never took the goal"
            time.sleep(0.2)
        phase("the planner has the goal")
        # the robot: powered up once the stack runs, on its stand until the first command
        hil_log = open(tmp_path / "hil.log", "w")
        hil = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "polyhop.cli",
                "sim",
                "hil",
                "--scenario",
                str(SCENARIO),
                "--port",
                str(robot_port),
                "--controller-port",
                str(controller_port),
                "--key-file",
                str(key),
                "--stats",
                str(tmp_path / "hil.json"),
                "--watchdog",
                "0.05",
                "--rt-priority",
                "60",
                # the world advances one control period per command: on 2 cores a control
                # tick that comes late pauses the robot's physics instead of dropping it
                "--pace",
                "commands",
            ],
            stdout=hil_log,
            stderr=subprocess.STDOUT,
            cwd=REPO_ROOT,
            start_new_session=True,
        )
        deadline = time.monotonic() + 30
        while True:  # control hears the robot
            s, n = states.get()
            if s is not None and s.link_ok:
                break
            assert time.monotonic() < deadline, f"control never heard the HIL robot ({n} states)"
            assert hil.poll() is None, (tmp_path / "hil.log").read_text()
            time.sleep(0.05)
        phase("control hears the robot")
        start_xy = np.array(s.pos_m[:2])
        assert np.hypot(*(start_xy - scenario.start[:2])) < 0.1  # the robot is where it stands
        out, _ = goal.communicate(timeout=70)
        assert goal.returncode == 0 and "taken" in out, out
        phase(f"polyhop goal: {out.strip()}")
        # until control's state says the robot stands at the goal, at most 30 s (the plan is
        # 7 s long): this process runs at normal priority beside a FIFO stack on 2 cores and may
        # see the states late, so the verdict below is the HIL's own account, not this view
        deadline = time.monotonic() + 30
        near_since = None
        while time.monotonic() < deadline:
            s, _ = states.get()
            if np.hypot(s.pos_m[0] - GOAL[0], s.pos_m[1] - GOAL[1]) < 0.1 and s.link_ok:
                near_since = near_since or time.monotonic()
                if time.monotonic() - near_since > 1.0:
                    break
            else:
                near_since = None
            assert st.proc.poll() is None, "polyhop up exited early"
            assert hil.poll() is None, (tmp_path / "hil.log").read_text()
            time.sleep(0.1)
        phase(f"control's state: ({s.pos_m[0]:.3f}, {s.pos_m[1]:.3f}) at {s.t_s:.1f} s robot clock")
    finally:
        # the robot first (powered off where it stands: its stats end there), then the stack;
        # the other way round the robot, left without commands, would fall over
        if hil is not None and hil.poll() is None:
            hil.send_signal(signal.SIGINT)
            try:
                hil.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(hil.pid, signal.SIGKILL)
                hil.wait(timeout=5)
        if goal is not None and goal.poll() is None:
            goal.kill()
            goal.wait(timeout=5)
        if states is not None:
            states.close()
        if st.proc.poll() is None:  # the launcher's summary runs at normal priority: give it time
            st.proc.send_signal(signal.SIGINT)
            try:
                st.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pass
        st.stop()
        st.log.close()
    wall_s = time.monotonic() - t_start
    up_log = (run.parent / f"{run.name}-up.log").read_text()
    assert st.proc.returncode == 0, up_log[-3000:]
    summary = st.summary()
    assert summary["mode"] == "hardware" and summary["fallen"] is None, summary["verdict"]
    assert summary["verdict"]["ok"] and summary["gave_up"] is None, summary["verdict"]
    # On 2 cores the FIFO services and the robot's simulation take 1.8-2 cores (control 60-80 %,
    # the mpc 40-50 %, the HIL 35 %, perception 20-30 %, the planner 15 % of a core): the services
    # lower down are starved now and then until the launcher kills them as hung and restarts
    # them (viz in most runs, perception or the planner in some). That is the supervision at
    # work, and said in the output; what must not happen is a crash (every restart here is a
    # hung kill), a restart of control (the robot would be left to its watchdog) or a give-up
    restarted = {k: v for k, v in summary["restarts"].items() if v}
    assert "control" not in restarted, restarted
    assert all(summary["hung"].get(k, 0) == v for k, v in restarted.items()), summary["hung"]
    if restarted:
        print(f"restarted after being starved (killed as hung): {restarted}")
    codes = summary["exit_codes"]  # of every instance's final report (a killed one has none)
    for svc in ("control", "planner", "mpc", "perception", "viz"):
        assert codes.get(svc) == [0] or svc in restarted, (svc, codes)
    assert all(c == 0 for v in codes.values() for c in v), codes  # stopped cleanly
    # perception saw the scene's five obstacles, in the world frame, from the video
    frames = []
    for f in sorted(run.glob("obstacles_perception*.jsonl")):  # every instance's
        for line in f.read_text().splitlines():
            try:
                frames.append(json.loads(line))
            except ValueError:  # the last line of a copy killed as hung may be cut short
                pass
    assert len(frames) >= 10
    from shapely.geometry import Polygon

    seen = [Polygon(p) for p in frames[-1]["polygons"]]
    assert len(seen) == len(scenario.obstacles) == 5
    for p in scenario.obstacles:  # each within 3 cm (Hausdorff) of one that perception saw
        assert min(Polygon(p).hausdorff_distance(q) for q in seen) < 0.03, p
    # the planner planned to the operator's goal from where the robot stood (`polyhop goal`
    # said so above; its own report too, unless that copy was killed as hung)
    if "planner" not in restarted:
        planner = json.loads((run / "metrics" / "planner.json").read_text())
        assert planner["counters"].get("goals.accepted", 0) == 1, planner["counters"]
        assert planner["counters"].get("plans.ok", 0) >= 1, planner["counters"]
    # the robot, as the HIL (MuJoCo) saw it: no contact with an obstacle, at the goal
    stats = json.loads((tmp_path / "hil.json").read_text())
    assert stats["contacts"] == 0, stats["contacts_first"]
    final = np.array(stats["final_torso_pos_m"])
    assert np.hypot(*(final[:2] - GOAL)) < 0.1 and final[2] > 0.3, final  # there, upright
    # what the camera saw is in the recording, the obstacles drawn over it (perception's frames;
    # viz, at normal priority below this FIFO stack and robot, made 32 of its 177 steps in one
    # run here, so one frame is what it may manage)
    if "viz" not in restarted:
        from rerun.chunk import RrdReader

        rows: dict = {}
        for c in RrdReader(run / "recording.rrd").stream().to_chunks():
            rows[str(c.entity_path)] = rows.get(str(c.entity_path), 0) + c.num_rows
        assert rows.get("/camera/image", 0) >= 1 and rows.get("/camera/obstacles", 0) >= 1, rows
    # ... and as control measured it, every tick, against the obstacles (the summary's figure)
    with np.load(run / "control.npz") as z:
        t, pos = z["t"], z["torso_pos"]
    assert len(t) > 5000
    robot = load_robot()
    clearance = min_clearance_m(
        {"t": t, "torso_pos": pos},
        [(0.0, list(scenario.obstacles))],
        robot.body.radius_m,
        robot.leg.foot_radius_m,
    )
    assert clearance is not None and clearance > 0.0, clearance
    print(f"hardware mode end to end: {wall_s:.0f} s wall, clearance {clearance:.3f} m")
