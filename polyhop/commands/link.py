"""``polyhop link keygen FILE`` / ``polyhop link check FILE``: the robot link's key.

The UDP robot link authenticates every packet with a 32-byte key both ends hold
(``docs/robot-link.md``). ``keygen`` writes a new random key as 64 hex digits to a file created
with mode 0600 (an existing file is never overwritten); ``check`` says whether a file is a usable
key (and prints its fingerprint, the first 8 bytes of its SHA-256, to compare the two ends
without showing the key).

Exit status: 0 done; 1 the file exists or cannot be created (keygen) or is not a usable key
(check); 2 bad arguments.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

KEYGEN_DOC = """Write a new random link key (64 hex digits) to FILE, created with mode 0600; an
existing file is never overwritten.

Exit status: 0 written; 1 FILE exists or cannot be created; 2 bad arguments.
"""

CHECK_DOC = """Check that FILE is a usable link key and print its fingerprint.

Exit status: 0 a usable key; 1 FILE is missing, a symbolic link, not a regular file, not
yours, readable or writable by others, too large, or not 64 hex digits; 2 bad arguments.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "link",
        help="make or check the robot link's key",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_subparsers(dest="link_command", metavar="ACTION")
    which.required = True
    k = which.add_parser(
        "keygen",
        help="write a new random link key (mode 0600)",
        description=KEYGEN_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    k.add_argument("file", type=Path, help="where to write it (must not exist)")
    k.set_defaults(func=run_keygen)
    c = which.add_parser(
        "check",
        help="check a link key file and print its fingerprint",
        description=CHECK_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("file", type=Path)
    c.set_defaults(func=run_check)


def fingerprint(key: bytes) -> str:
    return hashlib.sha256(key).hexdigest()[:16]


def run_keygen(args: argparse.Namespace) -> int:
    from polyhop.control.protocol import write_key

    try:
        key = write_key(args.file)
    except FileExistsError:
        print(
            f"error: {args.file} exists; a link key is never overwritten (remove it first, "
            f"and give both ends the new one)"
        )
        return 1
    except OSError as e:
        print(f"error: cannot create {args.file}: {e.strerror or e}")
        return 1
    print(f"wrote {args.file} (mode 0600), fingerprint {fingerprint(key)}")
    return 0


def run_check(args: argparse.Namespace) -> int:
    from polyhop.control.protocol import KeyFileError, load_key

    try:
        key = load_key(args.file)
    except KeyFileError as e:
        print(f"error: {e}")
        return 1
    print(f"{args.file}: a usable link key, fingerprint {fingerprint(key)}")
    return 0
