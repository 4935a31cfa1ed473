"""The authenticated bus: mutual TLS identities and per-key publishing rights, attacked live.

The certificates come from ``polyhop bus keygen`` (the openssl command) and are checked with
``openssl verify`` as an independent reference; the sessions are real zenoh sessions over
loopback TLS.
"""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from polyhop.cli import main
from polyhop.deploy.bus import Bus, BusError, Inbox, load_profile, load_profile_text
from polyhop.deploy.messages import Goal, GraphPath, Reference, State
from tests.deploy.conftest import free_ports

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")

PROCS = ("planner", "mpc", "control", "sim", "viz")


def _profile_text(tls_dir: Path, ports: dict[str, int]) -> str:
    base = load_profile("local")
    listen = {p: [f"tls/127.0.0.1:{port}"] for p, port in ports.items()}
    import zenoh

    cfg = zenoh.Config.from_json5(base.text)
    cfg.insert_json5(
        "metadata", json.dumps({"polyhop": {"tls": {"dir": str(tls_dir)}, "listen": listen}})
    )
    return str(cfg)


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """(profile path, tls folder): a loopback profile with TLS and the certificates for it."""
    root = tmp_path_factory.mktemp("bus")
    ports = dict(zip(PROCS, free_ports(len(PROCS))))
    path = root / "secure.json5"
    path.write_text(_profile_text(root / "tls", ports))
    assert main(["bus", "keygen", str(root / "tls"), "--zenoh", str(path)]) == 0
    return path, root / "tls"


def test_keygen_writes_a_ca_and_one_private_pair_per_process(secure, capsys) -> None:
    path, tls = secure
    names = sorted(p.stem for p in tls.glob("*.key"))
    assert names == sorted([*load_graph_services(), "operator"])
    assert not (tls / "ca.key").exists()  # nobody can mint another identity from the folder
    for n in names:
        assert stat.S_IMODE((tls / f"{n}.key").stat().st_mode) == 0o600
        r = subprocess.run(
            ["openssl", "verify", "-CAfile", str(tls / "ca.pem"), str(tls / f"{n}.pem")],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, r.stderr
        subj = subprocess.run(
            [
                "openssl",
                "x509",
                "-in",
                str(tls / f"{n}.pem"),
                "-noout",
                "-subject",
                "-ext",
                "subjectAltName",
            ],
            capture_output=True,
            text=True,
        ).stdout
        assert f"CN = {n}" in subj or f"CN={n}" in subj
        if n == "planner":
            assert "IP Address:127.0.0.1" in subj  # where it listens in the profile
    # a second keygen into the same folder is refused: every machine holds its copy
    capsys.readouterr()
    assert main(["bus", "keygen", str(tls), "--zenoh", str(path)]) == 1
    assert "not empty" in capsys.readouterr().out


def load_graph_services() -> list[str]:
    from polyhop.deploy.graph import load_graph

    return list(load_graph().services)


def test_profile_rules(tmp_path, secure) -> None:
    path, tls = secure
    text = path.read_text()
    with pytest.raises(BusError, match="every endpoint must be tls/"):
        load_profile_text(text.replace("tls/127.0.0.1", "tcp/127.0.0.1", 1), "x")
    with pytest.raises(BusError, match="tls must be .dir: ./absolute/folder"):
        load_profile_text(text.replace(str(tls), "relative/tls"), "x")
    prof = load_profile(path)
    assert prof.tls_dir == tls
    assert prof.with_listen({"planner": ["tls/127.0.0.1:1"]}).tls_dir == tls  # kept
    with pytest.raises(BusError, match="key owners"):
        prof.config_for("planner", "archer")
    # a missing private key names the file and the command
    lonely = tmp_path / "tls"
    shutil.copytree(tls, lonely)
    (lonely / "mpc.key").unlink()
    other = load_profile_text(text.replace(str(tls), str(lonely)), "x")
    with pytest.raises(BusError, match="mpc.key.*polyhop bus keygen"):
        Bus(other, "mpc").open()
    (lonely / "planner.key").chmod(0o644)
    with pytest.raises(BusError, match="chmod 600"):
        Bus(other, "planner").open()
    assert load_profile("multihost").tls_dir == Path("/etc/polyhop/bus")  # on by default there
    assert load_profile("local").tls_dir is None  # loopback only


def _wait(pred, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def _path_msg(pub) -> GraphPath:
    cp = np.zeros((1, 4, 2))
    return GraphPath(
        header=pub.header(),
        plan_id=1,
        status="ok",
        nodes=np.zeros((2, 4)),
        control_points_m=cp,
        durations_s=[1.0],
        t0_s=0.0,
    )


def _ref_msg(pub, plan_id: int = 1) -> Reference:
    return Reference(
        header=pub.header(),
        status="ok",
        t0_s=0.0,
        plan_id=plan_id,
        control_points_m=np.zeros((1, 4, 2)),
        durations_s=[1.0],
    )


FORGED = 666


def test_each_process_publishes_only_its_own_keys(secure) -> None:
    path, _ = secure
    prof = load_profile(path)
    with (
        Bus(prof, "planner", mode="sim") as planner,
        Bus(prof, "mpc", mode="sim") as mpc,
        Bus(prof, "control", mode="sim") as control,
    ):
        refs: list[int] = []
        inbox = Inbox("control")
        control.subscribe(
            inbox,
            "reference",
            Reference,
            timeout_s=5.0,
            on_message=lambda m, _n: refs.append(m.plan_id),
        )
        mpc_in = Inbox("mpc")
        mpc.subscribe(mpc_in, "graph_path", GraphPath, timeout_s=5.0)
        mpc.subscribe(mpc_in, "state", State, timeout_s=5.0)
        own, forged = mpc.publisher(Reference), planner.publisher(Reference)
        gp = planner.publisher(GraphPath)
        spoof_state = planner.publisher(State)
        # the planner's own key arrives: the link is up and authenticated
        assert _wait(
            lambda: (gp.put(_path_msg(gp)), mpc_in.get("graph_path", mark=False).count)[1] > 0
        )
        # the mpc's reference arrives at control ...
        assert _wait(lambda: (own.put(_ref_msg(own)), len(refs))[1] > 0)
        # ... the planner's forged ones on the mpc's key and on control's never do
        for _ in range(50):
            forged.put(_ref_msg(forged, FORGED))
            own.put(_ref_msg(own))
            spoof_state.put(State(header=spoof_state.header(), t_s=1.0, reduced=[9, 9, 9, 9]))
            time.sleep(0.005)
        time.sleep(0.5)
        assert len(refs) > 10 and FORGED not in refs
        assert mpc_in.get("state", mark=False).count == 0


def test_a_peer_without_a_certificate_gets_nothing_and_reaches_nobody(secure) -> None:
    import zenoh

    path, _ = secure
    prof = load_profile(path)
    with Bus(prof, "mpc", mode="sim") as mpc, Bus(prof, "planner", mode="sim") as planner:
        inbox = Inbox("planner")
        planner.subscribe(inbox, "reference", Reference, timeout_s=5.0)
        planner.subscribe(inbox, "goal", Goal, timeout_s=5.0)
        planner.subscribe(inbox, "state", State, timeout_s=5.0)
        own = mpc.publisher(Reference)
        assert _wait(
            lambda: (own.put(_ref_msg(own)), inbox.get("reference", mark=False).count)[1] > 0
        )
        n0 = inbox.get("reference", mark=False).count
        got: list = []
        for scheme in ("tls", "tcp"):  # no certificate over TLS, and plain TCP to the TLS port
            cfg = zenoh.Config.from_json5(prof.text)
            cfg.insert_json5("metadata", "{}")
            cfg.insert_json5("listen/endpoints", "[]")
            cfg.insert_json5(
                "connect/endpoints",
                json.dumps([e.replace("tls/", f"{scheme}/") for e in prof.endpoints()]),
            )
            intruder = zenoh.open(cfg)
            try:
                # what the mpc publishes (the intruder's own puts would be delivered to it locally)
                intruder.declare_subscriber(
                    "polyhop/archer/reference", lambda s: got.append(str(s.key_expr))
                )
                time.sleep(1.0)
                for _ in range(20):
                    own.put(_ref_msg(own))
                    intruder.put("polyhop/archer/state", b"\x00" * 16)
                    intruder.put("polyhop/archer/goal", b"\x00" * 16)
                    time.sleep(0.01)
                time.sleep(0.5)
                assert list(intruder.info.peers_zid()) == []
            finally:
                intruder.close()
        assert got == []
        after = inbox.get("reference", mark=False)
        assert after.count > n0  # the mpc's still arrive
        assert inbox.get("goal", mark=False).count == 0
        assert inbox.get("state", mark=False).count == 0 and inbox.drops.counts == {}


def test_the_operator_may_send_goals_and_nothing_else(secure) -> None:
    path, _ = secure
    prof = load_profile(path)
    with Bus(prof, None) as tool, Bus(prof, "planner", mode="sim") as planner:
        inbox = Inbox("planner")
        planner.subscribe(inbox, "goal", Goal, timeout_s=5.0)
        planner.subscribe(inbox, "reference", Reference, timeout_s=5.0)
        g, r = tool.publisher(Goal), tool.publisher(Reference)
        assert _wait(
            lambda: (
                (
                    g.put(Goal(header=g.header(), pos_m=[1.0, 2.0])),
                    inbox.get("goal", mark=False).count,
                )[1]
                > 0
            )
        )
        for _ in range(30):
            r.put(_ref_msg(r, FORGED))
            time.sleep(0.005)
        time.sleep(0.5)
        assert inbox.get("reference", mark=False).count == 0


def test_missing_certificates_are_a_configuration_error(tmp_path, capsys) -> None:
    """Every command that joins an authenticated bus says which file is missing, exit 2,
    before it opens anything; keygen leaves nothing but the CA certificate and the pairs."""
    from polyhop.cli import main as cli

    text = _profile_text(tmp_path / "nowhere", {"planner": free_ports(1)[0]})
    prof = tmp_path / "p.json5"
    prof.write_text(text)
    assert cli(["service", "planner", "--zenoh", str(prof), "--duration", "1"]) == 2
    assert cli(["status", "--zenoh", str(prof), "--wait", "0.1"]) == 2
    assert cli(["goal", "1", "1", "--zenoh", str(prof), "--timeout", "0.1"]) == 2
    assert cli(["up", "--check", "--isolated", "--zenoh", str(prof)]) == 2  # the preflight
    assert "no ca.pem" in capsys.readouterr().out
    assert cli(["bus", "keygen", str(tmp_path / "tls"), "--zenoh", str(prof)]) == 0
    left = {p.name for p in (tmp_path / "tls").iterdir()}
    assert left == {"ca.pem"} | {
        f"{n}.{e}" for n in [*load_graph_services(), "operator"] for e in ("pem", "key")
    }
