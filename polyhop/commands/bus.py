"""``polyhop bus keygen DIR``: the certificates of an authenticated bus.

A zenoh profile with ``metadata.polyhop.tls.dir`` (the ``multihost`` profile) runs every link
as mutual TLS and lets each process publish only the keys the process graph says it produces
(docs/deploy.md, "An authenticated bus"). ``keygen`` writes that folder: ``ca.pem`` (a new
private CA), and for every service of the graph and for ``operator`` (the command-line tools)
``NAME.pem`` and ``NAME.key`` (mode 0600), each certificate valid for the addresses that
process listens on in the profile. The CA's private key is destroyed after signing. Copy the
folder to the path the profile names on every machine (a machine needs ``ca.pem`` and the pairs
of the processes it runs).

Exit status: 0 written; 1 the folder is not empty or openssl failed; 2 bad arguments (an
unknown profile or graph).
"""

from __future__ import annotations

import argparse
from pathlib import Path

KEYGEN_DOC = """Write a new private CA and, for every process of the graph and for the operator, a
certificate and key (mode 0600) into DIR (new or empty).

Exit status: 0 written; 1 DIR is not empty or openssl failed; 2 --days below 1, an unknown
profile or graph, or bad arguments.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bus",
        help="make the certificates of an authenticated bus",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_subparsers(dest="bus_command", metavar="ACTION")
    which.required = True
    k = which.add_parser(
        "keygen",
        help="write a CA and one certificate per process",
        description=KEYGEN_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    k.add_argument("dir", type=Path, help="folder to write (new or empty)")
    k.add_argument(
        "--zenoh",
        default="multihost",
        metavar="PROFILE",
        help="profile whose listen addresses go into the certificates (default multihost)",
    )
    k.add_argument(
        "--graph",
        type=Path,
        default=None,
        help="process graph naming the processes (default deploy/graph.yaml)",
    )
    k.add_argument("--days", type=int, default=3650, help="validity (default 3650)")
    k.set_defaults(func=run_keygen)


def run_keygen(args: argparse.Namespace) -> int:
    from polyhop.deploy.bus import BusError, load_profile
    from polyhop.deploy.bus_access import OPERATOR, BusAccessError, keygen, profile_hosts
    from polyhop.deploy.graph import GRAPH_PATH, GraphError, load_graph

    if args.days < 1:
        print(f"error: --days must be at least 1, got {args.days}")
        return 2
    try:
        profile = load_profile(args.zenoh)
        graph = load_graph(args.graph or GRAPH_PATH)
    except (BusError, GraphError) as e:
        print(f"error: {e}")
        return 2
    listen = profile_hosts(profile.listen)
    hosts = {name: listen.get(name, []) for name in graph.services}
    hosts[OPERATOR] = []
    try:
        files = keygen(args.dir, hosts, days=args.days)
    except BusAccessError as e:
        print(f"error: {e}")
        return 1
    print(f"wrote {args.dir}: {len(files)} files, identities {', '.join(sorted(hosts))}")
    if profile.tls_dir is not None and profile.tls_dir.resolve() != args.dir.resolve():
        print(
            f"copy it to {profile.tls_dir} on every machine (profile {args.zenoh!r} reads it there)"
        )
    return 0
