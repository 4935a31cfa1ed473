"""Who may talk on the bus: mutual TLS identities and per-key publishing rights.

A profile that names a TLS folder (``metadata.polyhop.tls.dir``; the ``multihost`` profile
does) authenticates every zenoh link both ways with certificates from one private CA, and
each process refuses a publication from a peer on a key that peer does not own:

* **Identities.** ``polyhop bus keygen DIR`` makes a CA and one certificate per process of the
  process graph (common name = the process name, subject alternative names = the addresses it
  listens on in the profile) plus ``operator`` for the command-line tools (``polyhop goal``,
  ``status``, the launcher). The CA's private key is deleted once they are signed, so nobody
  can mint another identity from the folder. A peer without a certificate of that CA cannot
  open a link at all: it receives nothing and its publications reach nobody.
* **Ownership.** A key is owned by the process the graph says produces it in the run's mode
  (``outputs``; ``goal`` by ``operator``), and ``status/<name>`` by ``<name>``. Each process's
  zenoh access control denies, on ingress, ``put`` and ``delete`` from identity X on every
  key owned by somebody else (zenoh matches the peer's certificate common name). Mutual TLS
  matters here: with zenoh's user/password authentication only the accepting end learns who
  the other is, so in polyhop's peer mesh half of the links would carry no identity.

Why not a router with the rules in one place: the stack is a router-less mesh (no single
process whose loss stops the robot), and zenoh applies access control per session, so every
session carries the rules for its own ingress.

Certificates are made with the ``openssl`` command (present on every Linux that runs the
stack): Python's ``ssl`` module verifies certificates but cannot make them, and the
``cryptography`` package would be a dependency for one command.
"""

from __future__ import annotations

import ipaddress
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Iterable, Mapping, Optional

from polyhop.secret_file import SecretFileError, read_secret

__all__ = [
    "OPERATOR",
    "BusAccessError",
    "key_owners",
    "access_control",
    "tls_settings",
    "identity_of",
    "keygen",
    "check_dir",
    "profile_hosts",
]

OPERATOR = "operator"
"""The identity of the command-line tools (``polyhop goal`` / ``status``, the launcher)."""

CA_FILE = "ca.pem"
_DAYS = 3650


class BusAccessError(ValueError):
    """A TLS folder or identity that cannot be used (the message says what to do)."""


def identity_of(process: Optional[str]) -> str:
    """The certificate a process presents (tools: :data:`OPERATOR`)."""
    return process or OPERATOR


def key_owners(graph, mode: Optional[str] = None) -> dict[str, set[str]]:
    """identity -> the key suffixes (``reference``, ``status/mpc``) it alone may publish.

    Args:
        graph: a :class:`polyhop.deploy.graph.Graph`.
        mode: the run's mode (``None``: any mode: what a service publishes in one of them).
    """
    from polyhop.deploy.graph import EXTERNAL

    owners: dict[str, set[str]] = {OPERATOR: set()}
    for s in graph.services.values():
        if mode is not None and mode not in s.modes:
            continue
        keys = owners.setdefault(s.name, set())
        keys.add(f"status/{s.name}")
        for o in s.outputs.values():
            if mode is None or mode in o.modes:
                keys.add(o.name)
    for outputs in EXTERNAL.values():  # the producer "user" is the operator's tools
        owners[OPERATOR].update(outputs)
    return owners


def access_control(owners: Mapping[str, Iterable[str]], robot: str) -> dict:
    """The zenoh ``access_control`` table: for each identity, deny on ingress ``put`` and
    ``delete`` on the keys of ``polyhop/<robot>/`` that the others own."""
    owned = {who: sorted(set(keys)) for who, keys in owners.items()}
    everyone = sorted({k for keys in owned.values() for k in keys})
    rules, subjects, policies = [], [], []
    for who, keys in sorted(owned.items()):
        foreign = [f"polyhop/{robot}/{k}" for k in everyone if k not in keys]
        if not foreign:
            continue
        rules.append(
            {
                "id": f"not-{who}",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": foreign,
            }
        )
        subjects.append({"id": who, "cert_common_names": [who]})
        policies.append({"rules": [f"not-{who}"], "subjects": [who]})
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def tls_settings(folder: Path, identity: str) -> dict:
    """zenoh's ``transport.link.tls`` for ``identity``: its key and certificate for both ends
    of a link, the CA for the peer's, mutual TLS, the listener's name checked on connect.

    Raises:
        BusAccessError: a file is missing, or the private key is readable by others.
    """
    check_dir(folder, identity)
    key, cert = str(folder / f"{identity}.key"), str(folder / f"{identity}.pem")
    return {
        "root_ca_certificate": str(folder / CA_FILE),
        "listen_private_key": key,
        "listen_certificate": cert,
        "connect_private_key": key,
        "connect_certificate": cert,
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def check_dir(folder: Path, identity: str) -> None:
    """Raise :class:`BusAccessError` unless ``folder`` holds the CA and ``identity``'s pair
    (the key private to this user: :func:`polyhop.secret_file.read_secret`)."""
    hint = f"make the folder with `polyhop bus keygen {folder}` and copy it to this machine"
    for name in (CA_FILE, f"{identity}.pem"):
        if not (folder / name).is_file():
            raise BusAccessError(f"bus TLS folder {folder}: no {name}; {hint}")
    try:
        read_secret(
            folder / f"{identity}.key", "bus private key", max_bytes=16384, missing_hint=hint
        )
    except SecretFileError as e:
        raise BusAccessError(str(e)) from None


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise BusAccessError("`polyhop bus keygen` needs the openssl command (apt install openssl)")
    r = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise BusAccessError(f"openssl {args[0]} failed: {r.stderr.strip()[-400:]}")


def _san(hosts: Iterable[str]) -> str:
    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ",".join(out)


def keygen(folder: Path, hosts: Mapping[str, Iterable[str]], *, days: int = _DAYS) -> list[Path]:
    """Make ``folder`` (new or empty) with a CA certificate and, for each identity in
    ``hosts``, ``<identity>.pem`` and ``<identity>.key`` (mode 0600) signed by it; the CA's own
    key is destroyed. Returns the files written.

    Args:
        folder: where to write (created; must not hold files already).
        hosts: identity -> the host names or addresses its certificate is valid for (those it
            listens on; the operator listens nowhere: no names).
        days: validity.

    Raises:
        BusAccessError: the folder is not empty, or openssl is missing or fails.
    """
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise BusAccessError(
            f"{folder}: not empty; keygen writes a new folder (every machine then needs its copy)"
        )
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    at = folder.absolute()  # openssl runs in the temporary folder: a relative DIR means ours
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    written = []
    with tempfile.TemporaryDirectory(prefix="polyhop-ca-") as tmp:
        t = Path(tmp)
        _openssl(
            "req",
            "-x509",
            *ec,
            "-keyout",
            "ca.key",
            "-out",
            str(at / CA_FILE),
            "-days",
            str(days),
            "-subj",
            "/CN=polyhop bus CA",
            cwd=t,
        )
        written.append(folder / CA_FILE)
        for who, names in sorted(hosts.items()):
            ext = t / f"{who}.ext"
            lines = ["basicConstraints=CA:FALSE", "extendedKeyUsage=serverAuth,clientAuth"]
            san = _san(names)
            if san:
                lines.append(f"subjectAltName={san}")
            ext.write_text("\n".join(lines) + "\n")
            key = folder / f"{who}.key"
            _openssl(
                "req",
                *ec,
                "-keyout",
                str(at / key.name),
                "-out",
                f"{who}.csr",
                "-subj",
                f"/CN={who}",
                cwd=t,
            )
            key.chmod(0o600)
            _openssl(
                "x509",
                "-req",
                "-in",
                f"{who}.csr",
                "-CA",
                str(at / CA_FILE),
                "-CAkey",
                "ca.key",
                "-CAserial",
                "ca.srl",
                "-CAcreateserial",
                "-out",
                str(at / f"{who}.pem"),
                "-days",
                str(days),
                "-extfile",
                str(ext),
                cwd=t,
            )
            written += [folder / f"{who}.pem", key]
    return written


def profile_hosts(listen: Mapping[str, Iterable[str]]) -> dict[str, list[str]]:
    """process -> the hosts of its listen endpoints (``tls/192.168.10.12:7451`` ->
    ``192.168.10.12``)."""
    out: dict[str, list[str]] = {}
    for proc, eps in listen.items():
        hosts = []
        for e in eps:
            addr = e.split("/", 1)[1].split("#")[0]
            host = addr.rsplit(":", 1)[0].strip("[]")
            if host not in hosts:
                hosts.append(host)
        out[proc] = hosts
    return out
