"""Every ``polyhop`` command documents its exit status in ``--help``, and returns what it says.

The first tests walk the parser (a new command or sub-command without an "Exit status"
paragraph fails here). The table below then triggers, in-process and in well under a second or
two each, every documented code that needs neither the running stack, nor a long MuJoCo run,
nor a training run, nor a benchmark: success where it is cheap, refusals, bad input files and
bad option values. Codes that need the stack or a long run (``up`` 0/1, ``sim track`` 0/1,
``sim characterize`` 0/1, ``bench`` 0, ``goal`` 0/3, ...) are the integration tests' business.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from polyhop import cli
from polyhop.cli import build_parser, main
from tests.test_bounds import HEAD  # workspace [0, 0, 4, 4], start (0.5, 0.5), goal (3.5, 3.5)

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ every --help says it


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """``(("plan",), parser), (("scenario",), ...), (("scenario", "forest"), ...), ...``"""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from _commands(sub, (*path, name))


COMMANDS = list(_commands(build_parser()))
LEAVES = [
    (path, p)
    for path, p in COMMANDS
    if not any(isinstance(a, argparse._SubParsersAction) for a in p._actions)
]


def test_the_walk_sees_every_registered_command():
    top = {path[0] for path, _ in COMMANDS}
    assert len(top) == len(cli.COMMANDS) and {"plan", "scenario", "bench", "sim"} <= top
    assert ("bench", "quality") in {path for path, _ in LEAVES}


@pytest.mark.parametrize("path, parser", COMMANDS, ids=[" ".join(p) for p, _ in COMMANDS])
def test_every_command_documents_its_exit_status(path, parser):
    text = parser.format_help()
    assert "Exit status" in text, f"`polyhop {' '.join(path)} --help` has no 'Exit status'"
    assert "0 " in text.split("Exit status", 1)[1], "the paragraph names no code"


@pytest.mark.parametrize("path", [p for p, _ in LEAVES], ids=[" ".join(p) for p, _ in LEAVES])
def test_every_command_exits_2_on_a_bad_argument(path, capsys):
    with pytest.raises(SystemExit) as info:
        main([*path, "--no-such-option"])  # argparse: before the command runs
    assert info.value.code == 2
    assert "error:" in capsys.readouterr().err


# ------------------------------------------------------------------ inputs for the table


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@pytest.fixture
def inputs(tmp_path, monkeypatch):
    """Files the table's ``{name}`` placeholders refer to (``{tmp}``: the test's folder)."""
    import cv2
    import numpy as np

    from polyhop.control.protocol import write_key
    from polyhop.deploy.bus import load_profile
    from polyhop.deploy.graph import GRAPH_PATH
    from polyhop.planning.planfile import invalid_document

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # plan's graph cache
    f: dict[str, str] = {"tmp": str(tmp_path)}

    def write(name: str, text: str) -> None:
        (tmp_path / name).write_text(text)
        f[name.split(".")[0]] = str(tmp_path / name)

    write("ok.yaml", HEAD + "obstacles: []\n")
    write("bad.yaml", "workspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\nobstacles: []\n")  # no goal
    write("wall.yaml", HEAD + "obstacles: [[[1.9, -1], [2.1, -1], [2.1, 5], [1.9, 5]]]\n")
    write("goal_hit.yaml", HEAD + "obstacles: [[[3.3, 3.3], [3.7, 3.3], [3.7, 3.7], [3.3, 3.7]]]\n")
    write("robot_bad.yaml", "nosuchkey: 1\n")
    seg = {"duration": 1.0, "control_points": [[0.5, 0.5]] * 4}
    write("plan_no_path.json", json.dumps({"status": "no_path", "trajectory": {"segments": [seg]}}))
    write("plan_invalid.json", json.dumps(invalid_document("bad scenario")))
    # calibration: a plain grey frame, four manual points (good and collinear), markers
    cv2.imwrite(str(tmp_path / "grey.png"), np.full((480, 640, 3), 128, np.uint8))
    f["grey"] = str(tmp_path / "grey.png")
    corners = [(100, 100), (500, 100), (500, 400), (100, 400)]
    write(
        "points.yaml",
        "points:\n"
        + "".join(
            f"  - {{pixel: [{u}, {v}], world: [{u / 100}, {v / 100}]}}\n" for u, v in corners
        ),
    )
    off = [*corners, (300, 250)]  # the fifth point's floor position 0.5 m off
    write(
        "points_off.yaml",
        "points:\n"
        + "".join(
            f"  - {{pixel: [{u}, {v}], world: [{u / 100}, {v / 100 + 0.5 * (u == 300)}]}}\n"
            for u, v in off
        ),
    )
    write(
        "points_line.yaml",
        "points:\n"
        + "".join(
            f"  - {{pixel: [{u}, {u}], world: [{u / 100}, {u / 100}]}}\n" for u in (1, 2, 3, 4)
        ),
    )
    write("markers.yaml", "markers:\n  - {id: 0, center_m: [0, 0], size_m: 0.2}\n")
    write("markers_bad.yaml", "bogus: 1\n")
    # link keys
    write_key(tmp_path / "good.key")
    f["good"] = str(tmp_path / "good.key")
    write("short.key", "abcd\n")
    os.chmod(tmp_path / "short.key", 0o600)
    shutil.copy(tmp_path / "good.key", tmp_path / "open.key")
    os.chmod(tmp_path / "open.key", 0o644)
    f["open"] = str(tmp_path / "open.key")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    # a process graph with a problem
    doc = yaml.safe_load(GRAPH_PATH.read_text())
    doc["services"]["planner"]["inputs"]["state"]["from"] = "ghost/state"
    write("graph_ghost.yaml", yaml.safe_dump(doc))
    # run directories: finished (launcher.json) and cut short (none)
    for name, launcher in (("run_ok", True), ("run_cut", False)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "launch.json").write_text(json.dumps({"mode": "sim"}))
        if launcher:
            (tmp_path / name / "launcher.json").write_text(json.dumps({"stopped_by": "duration"}))
        f[name] = str(tmp_path / name)
    # ... and folders that are not: launch.json a list, a bare {}, launcher.json a list
    for name, launch, launcher in (
        ("run_list", "[]", None),
        ("run_empty", "{}", None),
        ("run_bad_launcher", '{"mode": "sim"}', "[1]"),
    ):
        (tmp_path / name).mkdir()
        (tmp_path / name / "launch.json").write_text(launch)
        if launcher is not None:
            (tmp_path / name / "launcher.json").write_text(launcher)
        f[name] = str(tmp_path / name)
    # a bare {} beside what a run's services left: summarised
    (tmp_path / "run_bare").mkdir()
    (tmp_path / "run_bare" / "launch.json").write_text("{}")
    (tmp_path / "run_bare" / "launcher.json").write_text(json.dumps({"stopped_by": "duration"}))
    f["run_bare"] = str(tmp_path / "run_bare")
    # an output path under a file: cannot be written, whoever runs the test (root too)
    f["unwritable"] = str(tmp_path / "full" / "x" / "sub")
    # zenoh: a profile on free ports nobody listens on, and one whose port is taken
    ports = _free_ports(2)
    f["profile"] = str(
        load_profile("local")
        .with_listen(
            {"planner": [f"tcp/127.0.0.1:{ports[0]}"], "sim": [f"tcp/127.0.0.1:{ports[1]}"]}
        )
        .save(tmp_path / "nobody.json5")
    )
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    f["busy"] = str(
        load_profile("local")
        .with_listen({"mpc": [f"tcp/127.0.0.1:{taken.getsockname()[1]}"]})
        .save(tmp_path / "busy.json5")
    )
    # a bus recording (polyhop replay --bus): a few states
    from polyhop.deploy.bus_mcap import BusMcapWriter
    from polyhop.deploy.messages import Header, State, encode

    rec = BusMcapWriter(tmp_path / "bus.mcap", robot="archer", key_expr="polyhop/archer/**")
    for i in range(3):
        state = State(header=Header(seq=i), t_s=0.01 * i, reduced=np.zeros(4))
        rec.write("polyhop/archer/state", 1_000_000_000 + 10_000_000 * i, encode(state))
    rec.close()
    f["bus_rec"] = str(tmp_path / "bus.mcap")
    # a UDP port in use (sim hil --port)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    f["udp_busy"] = str(udp.getsockname()[1])
    yield f
    taken.close()
    udp.close()


def _exit_status(argv: list[str], capsys, caplog) -> tuple[int, str]:
    """What ``polyhop ARGV`` exits with, and all it printed or logged."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse (2), or a command's SystemExit("message")
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:  # what the interpreter does with it: the message on stderr, status 1
            print(e.code, file=sys.stderr)
            code = 1
    cap = capsys.readouterr()
    return code, cap.out + cap.err + caplog.text


needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl")

# (argv, exit status, a word of the message); {name}: a file of the `inputs` fixture
CASES = [
    # plan: 0 ok, 2 invalid_input, 3 no plan (1: --check fails, below)
    (["plan", "{ok}", "--out", "{tmp}/p.json"], 0, "ok:"),
    (["plan", "{tmp}/none.yaml", "--out", "{tmp}/p.json"], 2, "file not found"),
    (["plan", "{bad}", "--out", "{tmp}/p.json"], 2, "goal"),
    (["plan", "{ok}", "--out", "{tmp}/p.json", "--robot", "{robot_bad}"], 2, "nosuchkey"),
    (["plan", "{ok}", "--out", "{tmp}/p.json", "--set", "graph.n=1"], 2, "planner."),
    (["plan", "{wall}", "--out", "{tmp}/p.json"], 3, "no_path"),
    (["plan", "{goal_hit}", "--out", "{tmp}/p.json"], 3, "goal_in_collision"),
    (["plan", "{ok}", "--out", "{unwritable}/p.json"], 2, "--out"),
    (["plan", "{ok}", "--out", "{tmp}/p.json", "--plot", "{unwritable}/p.png"], 2, "--plot"),
    (
        ["plan", "{ok}", "--out", "{tmp}/p.json", "--plot", "{tmp}/p.nosuchformat"],
        2,
        "matplotlib cannot write",
    ),
    (["plan", "{ok}", "--out", "{tmp}/full"], 2, "is a folder"),
    # scenario: check 0 / 1; generators 0 / 2
    (["scenario", "check", "{ok}"], 0, "ok:"),
    (["scenario", "check", "{ok}", "{bad}"], 1, "missing required key 'goal'"),
    (["scenario", "check", "{tmp}/none.yaml"], 1, "file not found"),
    (["scenario", "forest", "--obstacles", "5", "--out", "{tmp}/f.yaml"], 0, "wrote"),
    (["scenario", "forest", "--size", "1", "--out", "{tmp}/f.yaml"], 2, "--size must be"),
    (["scenario", "boxes", "--out", "{tmp}/no/b.yaml"], 2, "does not exist"),
    (
        [
            "scenario",
            "movingai",
            "{tmp}/x.map",
            "{tmp}/x.scen",
            "--row",
            "0",
            "--cell",
            "0.2",
            "--out",
            "{tmp}/m.yaml",
        ],
        2,
        "not found",
    ),
    (["scenario", "forest", "--size", "-1", "--out", "{tmp}/f.yaml"], 2, "positive"),
    # bench: only the refusals (a bench itself takes minutes), each before the bench starts
    (["bench", "planning", "--ticks", "5", "--out", "{tmp}/b.json"], 2, "--ticks must be"),
    (
        ["bench", "planning", "--paper-ticks", "0", "--out", "{tmp}/b.json"],
        2,
        "--paper-ticks must be >= 1",
    ),
    (["bench", "planning", "--cases", "bogus", "--out", "{tmp}/b.json"], 2, "'bogus'"),
    (["bench", "planning", "--cases", "forest-500,bogus", "--out", "{tmp}/b.json"], 2, "--cases"),
    (["bench", "planning", "--out", "{unwritable}/b.json"], 2, "--out"),
    (["bench", "control", "--duration", "0.5", "--out", "{tmp}/b.json"], 2, "--duration"),
    (["bench", "control", "--cpus", "x", "--out", "{tmp}/b.json"], 2, "--cpus"),
    (["bench", "control", "--robot", "{robot_bad}", "--out", "{tmp}/b.json"], 2, "nosuchkey"),
    (["bench", "control", "--out", "{unwritable}/b.json"], 2, "--out"),
    (["bench", "mpc", "--ticks", "5", "--out", "{tmp}/b.json"], 2, "--ticks"),
    (["bench", "mpc", "--robot", "{robot_bad}", "--out", "{tmp}/b.json"], 2, "nosuchkey"),
    (["bench", "mpc", "--quality-seeds", "x", "--out", "{tmp}/b.json"], 2, "--quality-seeds"),
    (["bench", "mpc", "--quality-seeds", "0,-1", "--out", "{tmp}/b.json"], 2, "--quality-seeds"),
    (["bench", "perception", "--frames", "5", "--out", "{tmp}/b.json"], 2, "--frames"),
    (["bench", "perception", "--segmenters", "bogus", "--out", "{tmp}/b.json"], 2, "'bogus'"),
    (["bench", "perception", "--out", "{unwritable}/b.json"], 2, "--out"),
    (["bench", "perception", "--real", "--out", "{unwritable}/b.json"], 2, "--out"),
    (["bench", "perception", "--real", "--images", "{tmp}", "--out", "{tmp}/b.json"], 2, "labels"),
    (["bench", "perception", "--images", "{tmp}", "--out", "{tmp}/b.json"], 2, "needs --real"),
    (
        ["bench", "perception", "--weights", "{tmp}/w.pt", "--out", "{tmp}/b.json"],
        2,
        "needs --real",
    ),
    (
        ["bench", "perception", "--real", "--weights", "{tmp}/w.pt", "--out", "{tmp}/b.json"],
        2,
        "no such file",
    ),
    (
        ["bench", "perception", "--real", "--weights", "{ok}", "--segmenters", "opencv"],
        2,
        "--weights is for the promptable segmenter",
    ),
    (["bench", "perception", "--real", "--segmenters", "bogus"], 2, "'bogus'"),
    (["bench", "quality", "--repeats", "0", "--out", "{tmp}/b.json"], 2, "--repeats"),
    (["bench", "quality", "--scenarios", "nowhere", "--out", "{tmp}/b.json"], 2, "unknown"),
    (["bench", "quality", "--peers", "nobody", "--out", "{tmp}/b.json"], 2, "unknown peers"),
    (["bench", "quality", "--peer-time-limit", "x", "--out", "{tmp}/b.json"], 2, "time limit"),
    (["bench", "quality", "--bitstar-budget", "0", "--out", "{tmp}/b.json"], 2, "budget"),
    (["bench", "quality", "--out", "{unwritable}/b.json"], 2, "--out"),
    (["bench", "safety", "--runs", "0", "--out", "{tmp}/s.json"], 2, "--runs"),
    (["bench", "safety", "--duration", "0", "--out", "{tmp}/s.json"], 2, "--duration"),
    (["bench", "safety", "--out", "{unwritable}/s.json"], 2, "--out"),
    (["bench", "stack", "--duration", "x"], 2, "invalid float"),
    (["bench", "stack", "--duration", "0", "--out", "{tmp}/s.json"], 2, "--duration"),
    (["bench", "stack", "--duration", "-5", "--out", "{tmp}/s.json"], 2, "--duration"),
    (["bench", "stack", "--runs", "bogus", "--out", "{tmp}/s.json"], 2, "'bogus'"),
    (["bench", "stack", "--runs", "forest-small,bogus", "--out", "{tmp}/s.json"], 2, "--runs"),
    (["bench", "stack", "--run-dir", "{unwritable}", "--out", "{tmp}/s.json"], 2, "--run-dir"),
    # sim: 0 for a 0.3 s hop; every 2 (track / characterize 0 and 1 need long runs)
    (["sim", "hop", "--duration", "0.3"], 0, "hops"),
    (["sim", "hop", "--duration", "0"], 2, "--duration"),
    (["sim", "hop", "--set", "tube.position_m=1"], 2, "robot."),
    (["sim", "track", "{tmp}/none.json", "--scenario", "{ok}"], 2, "plan"),
    (["sim", "track", "{plan_invalid}", "--scenario", "{ok}"], 2, "no segments"),
    (["sim", "track", "{plan_no_path}", "--scenario", "{ok}"], 2, "nothing to track"),
    (["sim", "track", "{plan_no_path}", "--scenario", "{bad}"], 2, "goal"),
    (["sim", "hil", "--key-file", "{tmp}/none.key"], 2, "link keygen"),
    (["sim", "hil", "--key-file", "{good}", "--scenario", "{bad}"], 2, "goal"),
    (["sim", "hil", "--key-file", "{good}", "--port", "{udp_busy}"], 2, "already in use"),
    (["sim", "hil", "--key-file", "{good}", "--port", "70000"], 2, "--port"),
    (
        ["sim", "hil", "--key-file", "{good}", "--controller-host", "no.such.host.invalid"],
        2,
        "--controller-host",
    ),
    (["sim", "characterize", "--cases", "nosuch", "--out", "{tmp}/t.yaml"], 2, "nosuch"),
    (["sim", "characterize", "--robot", "{robot_bad}"], 2, "nosuchkey"),
    (["sim", "render", "--scenario", "{tmp}/none.yaml"], 2, "file not found"),
    # calibrate: 0 written, 1 refused, 2 unreadable input
    (["calibrate", "{grey}", "--points", "{points}", "--out", "{tmp}/c.yaml"], 0, "calibration ok"),
    (["calibrate", "{grey}", "--points", "{points_line}", "--out", "{tmp}/c.yaml"], 1, "collinear"),
    (
        ["calibrate", "{grey}", "--points", "{points_off}", "--out", "{tmp}/c.yaml"],
        1,
        "above the threshold",
    ),
    (["calibrate", "{grey}", "--markers", "{markers}", "--out", "{tmp}/c.yaml"], 1, "no markers"),
    (
        ["calibrate", "{tmp}/none.png", "--markers", "{markers}", "--out", "{tmp}/c.yaml"],
        2,
        "does not exist",
    ),
    (["calibrate", "{grey}", "--markers", "{markers_bad}", "--out", "{tmp}/c.yaml"], 2, "bogus"),
    (
        [
            "calibrate",
            "{grey}",
            "--points",
            "{points}",
            "--out",
            "{tmp}/c.yaml",
            "--max-error-px",
            "0",
        ],
        2,
        "--max-error-px",
    ),
    (["calibrate", "{grey}", "--points", "{points}", "--out", "{unwritable}/c.yaml"], 2, "--out"),
    # perception detect: 0 / 2; train: only the refusals (0 is a training run)
    (["perception", "detect", "{grey}", "--out", "{unwritable}/o.json"], 2, "--out"),
    (
        [
            "perception",
            "detect",
            "{grey}",
            "--out",
            "{tmp}/o.json",
            "--overlay",
            "{unwritable}/o.png",
        ],
        2,
        "--overlay",
    ),
    (
        ["perception", "detect", "{grey}", "--out", "{tmp}/o.json", "--overlay", "{tmp}/o.nope"],
        2,
        "cv2 cannot write",
    ),
    (["perception", "train", "--device", "bogus"], 2, "cpu, cuda, cuda:N or mps"),
    (["perception", "train", "--device", "cuda:x"], 2, "--device"),
    (["perception", "train", "--steps", "0"], 2, "--steps"),
    (["perception", "train", "--scenes", "-1"], 2, "--scenes"),
    (["perception", "train", "--batch", "x"], 2, "--batch"),
    (["perception", "train", "--threads", "0"], 2, "--threads"),
    (["perception", "train", "--seed", "-1"], 2, "--seed"),
    (["perception", "train", "--composites", "-1"], 2, "--composites"),
    (["perception", "train", "--device", "cpu", "--out", "{unwritable}/w.pt"], 2, "--out"),
    (["perception", "train", "--device", "cpu", "--cache", "{unwritable}"], 2, "--cache"),
    (["perception", "train", "--device", "cpu", "--out", "{ok}"], 2, "--overwrite"),
    (["perception", "detect", "{grey}", "--out", "{tmp}/o.json"], 0, "0 obstacles"),
    (["perception", "detect", "{tmp}/none.png", "--out", "{tmp}/o.json"], 2, "does not exist"),
    (["perception", "detect", "{grey}", "--frame", "3", "--out", "{tmp}/o.json"], 2, "no frame"),
    (
        ["perception", "detect", "{grey}", "--segmenter", "nosuch", "--out", "{tmp}/o.json"],
        2,
        "nosuch",
    ),
    (["perception", "detect", "{grey}", "--prompt", "x", "--out", "{tmp}/o.json"], 2, "prompt"),
    (
        ["perception", "detect", "{grey}", "--calib", "{tmp}/none.yaml", "--out", "{tmp}/o.json"],
        2,
        "calibration",
    ),
    # record, replay: 2 (a recording renders MuJoCo frames; a replay needs a video)
    (
        ["record", "--scenario", "{tmp}/none.yaml", "--duration", "1", "--out", "{tmp}/r"],
        2,
        "file not found",
    ),
    (["record", "--scenario", "{ok}", "--duration", "0", "--out", "{tmp}/r"], 2, "duration"),
    (
        ["record", "--scenario", "{ok}", "--duration", "1", "--fps", "500", "--out", "{tmp}/r"],
        2,
        "fps",
    ),
    (["record", "--scenario", "{ok}", "--duration", "1", "--out", "{unwritable}"], 2, "--out"),
    (
        ["replay", "{grey}", "--calib", "{tmp}/none.yaml", "--no-bus", "--out", "{tmp}/r.jsonl"],
        2,
        "calibration",
    ),
    (["replay", "{grey}", "--calib", "{tmp}/none.yaml", "--no-bus"], 2, "--no-bus needs --out"),
    (["replay", "{grey}", "--no-bus", "--out", "{tmp}/r.jsonl"], 2, "needs --calib"),
    (["replay"], 2, "give a VIDEO"),
    # replay --bus: 0 played (onto a bus nobody is on), 2 what it cannot play
    (
        ["replay", "--bus", "{bus_rec}", "--speed", "max", "--zenoh", "{profile}"]
        + ["--wait-subscriber", "0"],
        0,
        "replayed 3 messages (state 3)",
    ),
    (["replay", "--bus", "{tmp}/none.mcap"], 2, "no such file"),
    (["replay", "--bus", "{ok}"], 2, "not an MCAP file"),
    (["replay", "--bus", "{bus_rec}", "--kinds", "state,pose"], 2, "unknown message kind 'pose'"),
    (["replay", "--bus", "{bus_rec}", "--speed", "0"], 2, "--speed '0'"),
    (["replay", "--bus", "{bus_rec}", "--run-id", "xyz"], 2, "--run-id 'xyz'"),
    (["replay", "--bus", "{bus_rec}", "--calib", "{tmp}/c.yaml"], 2, "is for a video replay"),
    (["replay", "--bus", "{bus_rec}", "--zenoh", "nowhere"], 2, "nowhere"),
    (["replay", "--bus", "{bus_rec}", "--zenoh", "multihost"], 2, "authenticates the bus"),
    (["replay", "{grey}", "--bus", "{bus_rec}"], 2, "not allowed with argument"),
    (["replay", "{grey}", "--calib", "{tmp}/c.yaml", "--kinds", "state"], 2, "is for --bus"),
    # link: 0 / 1
    (["link", "keygen", "{tmp}/new.key"], 0, "fingerprint"),
    (["link", "keygen", "{good}"], 1, "exists"),
    (["link", "keygen", "{tmp}/no/new.key"], 1, "cannot create"),
    (["link", "check", "{good}"], 0, "usable"),
    (["link", "check", "{short}"], 1, "hex digits"),
    (["link", "check", "{open}"], 1, "chmod 600"),
    (["link", "check", "{tmp}/none.key"], 1, "link keygen"),
    # bus keygen: 0 / 1 / 2
    pytest.param(["bus", "keygen", "{tmp}/certs"], 0, "operator", marks=needs_openssl),
    (["bus", "keygen", "{tmp}/full"], 1, "not empty"),
    (["bus", "keygen", "{tmp}/certs", "--days", "0"], 2, "--days"),
    (["bus", "keygen", "{tmp}/certs", "--zenoh", "nowhere"], 2, "nowhere"),
    (["bus", "keygen", "{tmp}/certs", "--graph", "{tmp}/none.yaml"], 2, "cannot read"),
    # graph: 0 / 1 / 2
    (["graph", "--mermaid", "--mode", "replay"], 0, "flowchart"),
    (["graph", "--check", "--graph", "{graph_ghost}"], 1, "ghost"),
    (["graph", "--mermaid", "--graph", "{tmp}/none.yaml"], 2, "cannot read"),
    (["graph", "--check", "--graph", "{tmp}/none.yaml"], 2, "cannot read"),
    (["graph", "--check", "--graph", "{points}"], 2, "points"),
    # summary: 0 / 1 / 2
    (["summary", "{run_ok}"], 0, "OK"),
    (["summary", "{run_cut}"], 1, "did not finish"),
    (["summary", "{tmp}"], 2, "not a run directory"),
    (["summary", "{run_list}"], 2, "not an object"),
    (["summary", "{run_empty}"], 2, "not a run directory"),
    (["summary", "{run_bad_launcher}"], 2, "launcher.json holds a JSON list"),
    (["summary", "{run_bare}"], 0, "OK"),
    (["summary", "{tmp}/none"], 2, "not a run directory"),
    # status, goal: nobody answers on free ports (a fraction of a second), bad arguments
    (["status", "--zenoh", "{profile}", "--wait", "0.2"], 1, "no service answered"),
    (["status", "--zenoh", "nowhere"], 2, "nowhere"),
    (["status", "--run-id", "xyz"], 2, "hexadecimal"),
    (["goal", "1", "2", "--zenoh", "{profile}", "--timeout", "0.2"], 1, "no service answered"),
    (["goal", "1", "2", "--vx", "inf"], 2, "not_finite"),
    (["goal", "1", "2", "--run", "{tmp}"], 2, "launch.json"),
    (["goal", "1", "2", "--run", "{run_list}"], 2, "not a polyhop up launch file"),
    (["status", "--run", "{run_list}"], 2, "not a polyhop up launch file"),
    (["goal", "1", "2", "--zenoh", "nowhere"], 2, "nowhere"),
    # service: 2 before the bus opens, 1 when it cannot (its port is taken)
    (["service", "planner", "--run-id", "xyz"], 2, "--run-id 'xyz'"),
    (["service", "planner", "--run-id", "1" + "0" * 16], 2, "64-bit"),
    (["service", "planner", "--instance", "-1"], 2, "--instance"),
    (["service", "mpc", "--set", "nosuch_key=1"], 2, "nosuch_key"),
    (["service", "viz", "--zenoh", "nowhere"], 2, "nowhere"),
    (["service", "mpc", "--zenoh", "{busy}", "--duration", "1"], 1, "cannot open zenoh session"),
    # config schema / docs: 0 written, 1 docs --check stale, 2 bad kind / --out / arguments
    (["config", "schema", "--kind", "robot", "--out", "{tmp}/robot.json"], 0, "wrote"),
    (["config", "schema", "--kind", "service", "planner"], 0, '"$schema"'),
    (["config", "schema"], 2, "--kind"),
    (["config", "schema", "--kind", "nosuch"], 2, "unknown config kind 'nosuch'"),
    (["config", "schema", "--kind", "service", "nosuch"], 2, "known: robot"),
    (["config", "schema", "--kind", "robot", "extra"], 2, "'robot extra'"),
    (["config", "schema", "--kind", "robot", "--out", "{unwritable}/r.json"], 2, "--out"),
    (["config", "schema", "--kind", "robot", "--out", "{tmp}/full"], 2, "is a folder"),
    (["config", "docs", "--out", "{tmp}/configuration.md"], 0, "wrote"),
    (["config", "docs", "--check", "{ok}"], 1, "config docs --out"),
    (["config", "docs", "--check", "{tmp}/none.md"], 1, "cannot be read"),
    (["config", "docs", "--out", "{unwritable}/c.md"], 2, "--out"),
    (["config", "docs", "--out", "{tmp}/c.md", "--check"], 2, "not allowed with"),
    # up: 2 before anything starts
    (["up", "--mode", "replay", "--video", "{tmp}/none.mkv"], 2, "no such file"),
    (["up", "--scenario", "{bad}", "--run-dir", "{tmp}/run"], 2, "goal"),
    (["up", "--check", "--isolated", "--record-bus"], 0, "services record, viz, sim, control"),
]


def _case_id(case) -> str:
    argv = case.values[0] if hasattr(case, "values") else case[0]
    return " ".join(argv)


@pytest.mark.parametrize("argv, code, word", CASES, ids=[_case_id(c) for c in CASES])
def test_exit_status(argv, code, word, inputs, capsys, caplog):
    from pathlib import Path

    tmp = Path(inputs["tmp"])
    before = {p: p.stat().st_mtime_ns for p in tmp.rglob("*") if p.is_file()}
    got, text = _exit_status([a.format(**inputs) for a in argv], capsys, caplog)
    assert "Traceback" not in text
    assert got == code, text
    assert word in text, text
    # every output a successful command writes is announced (its path, or the folder it wrote)
    if code == 0:
        written = [
            p
            for p in tmp.rglob("*")
            if p.is_file() and before.get(p) != p.stat().st_mtime_ns and "cache" not in p.parts
        ]
        silent = [  # the file, or a folder of it below tmp (a command that writes a folder)
            p
            for p in written
            if not any(str(q) in text for q in (p, *p.parents) if tmp in q.parents)
        ]
        assert not silent, f"written without a word: {silent}\n{text}"


# up --mode hardware: every refusal is one message, exit 2, before anything is written; {site*}:
# the site files of tests/deploy/test_site.py (a 640 x 480 calibration, a grey video), {tmp}/run
# the run directory that must not appear
_HW = ["up", "--mode", "hardware", "--run-dir", "{tmp}/run"]
_LOCAL_LINK = [
    "--set",
    "control.link.robot_host=127.0.0.1",
    "--set",
    "control.link.bind_host=127.0.0.1",
]
HARDWARE_CASES = [
    (_HW, 2, "--mode hardware needs --site FILE"),
    ([*_HW, "--check"], 2, "--mode hardware needs --site FILE"),
    ([*_HW, "--site", "{tmp}/none.yaml"], 2, "no such site file"),
    ([*_HW, "--site", "{site_typo}"], 2, "did you mean 'goal'"),
    ([*_HW, "--site", "{site_tiny}"], 2, "twice its tracking tube"),
    ([*_HW, "--site", "{site_edge_goal}"], 2, "outside the plannable box"),
    ([*_HW, "--site", "{site_no_calib}"], 2, "none.yaml' does not exist"),
    ([*_HW, "--site", "{site_no_video}"], 2, "none.mkv' does not exist"),
    ([*_HW, "--site", "{site_small_frames}"], 2, "the calibration is for 640x480 px"),
    ([*_HW, "--site", "{site_no_device}"], 2, "no camera device /dev/video97"),
    ([*_HW, "--site", "{site_fake_camera}"], 2, "not the overhead camera"),
    ([*_HW, "--site", "{site_out_of_view}"], 2, "outside the camera's view"),
    ([*_HW, "--site", "{site}"], 2, "link.key_file is not set"),
    ([*_HW, "--site", "{site}", "--set", "control.link.key_file={open}"], 2, "chmod 600"),
    (  # the shipped control-hardware.yaml binds the robot network's address, not this machine's
        [*_HW, "--site", "{site}", "--set", "control.link.key_file={good}"],
        2,
        "not an address of this machine",
    ),
    ([*_HW, "--site", "{site}", "--scenario", "{ok}"], 2, "--scenario is not used in hardware"),
    ([*_HW, "--site", "{site}", "--stop-at-goal"], 2, "--stop-at-goal needs the simulator"),
    ([*_HW, "--site", "{site}", "--video", "{tmp}/v.mkv"], 2, "--video is for --mode replay"),
    (["up", "--site", "{site}", "--run-dir", "{tmp}/run"], 2, "--site is for --mode hardware"),
    (
        [
            *_HW,
            "--site",
            "{site_goal}",
            "--check",
            "--isolated",
            "--set",
            "control.link.key_file={good}",
            *_LOCAL_LINK,
        ],
        0,
        "ready: mode hardware, site site_goal",
    ),
]


@pytest.mark.parametrize(
    "argv, code, word", HARDWARE_CASES, ids=[_case_id(c) for c in HARDWARE_CASES]
)
def test_up_hardware_refuses_what_it_cannot_run(argv, code, word, inputs, capsys, caplog):
    from tests.deploy.test_site import write_site_files

    files = {**inputs, **write_site_files(Path(inputs["tmp"]) / "sites")}
    got, text = _exit_status([a.format(**files) for a in argv], capsys, caplog)
    assert "Traceback" not in text
    assert got == code, text
    assert word in text, text
    if code:
        errors = [r for r in caplog.records if r.levelname == "ERROR"]
        assert len(errors) == 1, text  # one message
    assert not (Path(inputs["tmp"]) / "run").exists()  # nothing written, not even the run dir


def test_plan_check_failure_exits_1(inputs, capsys, monkeypatch):
    class Broken:  # check_plan's report of a trajectory that breaks the contract
        def problems(self, limits):
            return ["|v| 9 m/s above vmax"]

    monkeypatch.setattr("polyhop.planning.planfile.check_plan", lambda *a, **k: Broken())
    assert main(["plan", inputs["ok"], "--out", f"{inputs['tmp']}/p.json", "--check"]) == 1
    assert "check FAILED: graph_trajectory |v| 9 m/s above vmax" in capsys.readouterr().out


def test_ctrl_c_in_a_command_is_130_without_a_traceback(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr("polyhop.commands.graph.run", interrupted)
    assert main(["graph", "--check"]) == 130
    err = capsys.readouterr().err
    assert "polyhop graph: interrupted" in err and "Traceback" not in err


def test_a_bench_refusal_is_status_2_from_the_shell(tmp_path):
    """A refused option value of a bench is a bad argument: ``error: ...`` and status 2 from the
    shell too (no ``SystemExit("message")``, which the interpreter turns into 1)."""
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "polyhop.cli",
            "bench",
            "mpc",
            "--ticks",
            "5",
            "--out",
            str(tmp_path / "b.json"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 2 and "error: --ticks must be >= 20" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "b.json").exists()


def test_top_level_help_states_the_convention(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out.split("Exit status", 1)[1]
    for code, words in (
        ("0", "success"),
        ("1", "failed or was refused"),
        ("2", "bad arguments, config or input file"),
        ("3", "no_path"),
        ("130", "Ctrl-C"),
    ):
        assert f"  {code} " in text and words in text, (code, text)


def _must_not_run(*args, **kwargs):
    raise AssertionError("the expensive work started before the arguments were checked")


# (argv, the expensive function that must not be reached): each refused before it starts
BEFORE_THE_WORK = [
    (["bench", "planning", "--cases", "bogus"], "polyhop.tools.bench_planning.bench_planning"),
    (
        ["bench", "planning", "--out", "{unwritable}/b.json"],
        "polyhop.tools.bench_planning.bench_planning",
    ),
    (
        ["bench", "perception", "--segmenters", "opencv,bogus"],
        "polyhop.tools.bench_perception.bench_perception",
    ),
    (
        ["bench", "perception", "--segmenters", "opencv,bogus"],
        "polyhop.tools.bench_perception._frames",
    ),
    (
        ["bench", "perception", "--real", "--images", "{tmp}"],
        "polyhop.tools.bench_perception_real.bench_perception_real",
    ),
    (["bench", "stack", "--runs", "bogus"], "polyhop.tools.bench_stack.bench_stack"),
    (["bench", "stack", "--duration", "0"], "polyhop.tools.bench_stack.bench_stack"),
    (["bench", "control", "--robot", "{robot_bad}"], "polyhop.tools.bench_control.bench_control"),
    (["bench", "mpc", "--quality-seeds", "x"], "polyhop.tools.bench_mpc.bench_mpc"),
    (
        ["bench", "quality", "--out", "{unwritable}/q.json"],
        "polyhop.tools.bench_quality.bench_quality",
    ),
    (
        ["perception", "train", "--device", "cpu", "--out", "{unwritable}/w.pt"],
        "polyhop.tools.train.train",
    ),
    (
        ["plan", "{ok}", "--out", "{tmp}/p.json", "--plot", "{unwritable}/p.png"],
        "polyhop.planning.planfile.plan_scenario",
    ),
    (
        ["calibrate", "{grey}", "--points", "{points}", "--out", "{unwritable}/c.yaml"],
        "polyhop.perception.cameras.camera_for_source",
    ),
    (
        [
            "perception",
            "detect",
            "{grey}",
            "--out",
            "{tmp}/o.json",
            "--overlay",
            "{unwritable}/o.png",
        ],
        "polyhop.perception.cameras.camera_for_source",
    ),
]


@pytest.mark.parametrize(
    "argv, target", BEFORE_THE_WORK, ids=[" ".join(a) for a, _ in BEFORE_THE_WORK]
)
def test_bad_arguments_are_refused_before_the_work(
    argv, target, inputs, capsys, caplog, monkeypatch
):
    monkeypatch.setattr(target, _must_not_run)
    got, text = _exit_status([a.format(**inputs) for a in argv], capsys, caplog)
    assert got == 2 and "error:" in text and "Traceback" not in text, text


@pytest.fixture
def fake_torch(monkeypatch):
    """A torch without CUDA or MPS (one CUDA device with ``cuda_devices=1``), so that the
    ``--device`` checks neither import the real torch (seconds) nor train on a GPU machine."""
    import types

    def make(cuda_devices: int = 0) -> types.ModuleType:
        torch = types.ModuleType("torch")
        torch.__version__ = "0.0+fake"
        torch.version = types.SimpleNamespace(cuda="12.1" if cuda_devices else None)
        torch.cuda = types.SimpleNamespace(
            is_available=lambda: cuda_devices > 0, device_count=lambda: cuda_devices
        )
        mps = types.SimpleNamespace(is_available=lambda: False)
        torch.backends = types.SimpleNamespace(mps=mps)
        monkeypatch.setitem(sys.modules, "torch", torch)
        monkeypatch.setattr("polyhop.tools.train.train", _must_not_run)
        return torch

    return make


@pytest.mark.parametrize(
    "device, devices, words",
    [
        ("cuda", 0, "CUDA is not available here"),
        ("cuda:0", 0, "CUDA is not available here"),
        ("cuda:3", 1, "there are 1 CUDA device(s) here"),
        ("mps", 0, "MPS (Apple GPU) is not available here"),
    ],
)
def test_perception_train_refuses_a_device_that_is_not_here(
    device, devices, words, fake_torch, capsys
):
    fake_torch(devices)
    assert main(["perception", "train", "--device", device]) == 2
    err = capsys.readouterr().err
    assert f"error: --device {device}: {words}" in err, err
