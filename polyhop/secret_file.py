"""Secret files (the robot link's key, the bus's passwords): read safely, written private.

One implementation for every secret polyhop reads, so the checks cannot drift apart:

* the file is opened once without following a symbolic link and every check is made on that
  open descriptor (no window between the check and the read);
* it must be a regular file (a FIFO or a device is refused before anything is read), owned by
  this user, with no permission bits for group or others (``chmod 600``), and small.

Written files are created with ``O_EXCL`` and mode 0600: an existing file is never replaced.

Python's standard library has no reader with these checks (``pathlib.read_bytes`` follows
links and reads a FIFO forever), and nothing on PyPI that the stack already depends on does;
the two functions below are the whole of it. Imports nothing from polyhop.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

__all__ = ["SecretFileError", "read_secret", "write_secret"]


class SecretFileError(ValueError):
    """A secret file that is missing, unsafe (link, not regular, others can read it), too large
    or malformed. The message names the file and what to do."""


def read_secret(
    path: str | os.PathLike, what: str, *, max_bytes: int = 4096, missing_hint: str = ""
) -> bytes:
    """The bytes of the secret file ``path``.

    Args:
        path: the file.
        what: how messages name it (``"link key file"``).
        max_bytes: larger files are refused (before reading).
        missing_hint: appended to the message when the file cannot be opened.

    Raises:
        SecretFileError: see the module docstring.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise SecretFileError(f"{what} {p}: a symbolic link; give the file itself") from None
        raise SecretFileError(
            f"{what} {p}: {e.strerror or e}" + (f"; {missing_hint}" if missing_hint else "")
        ) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise SecretFileError(f"{what} {p}: not a regular file")
    with os.fdopen(fd, "rb") as f:
        if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
            raise SecretFileError(
                f"{what} {p}: owned by uid {st.st_uid}, not by this user ({os.geteuid()})"
            )
        if st.st_mode & 0o077:
            raise SecretFileError(
                f"{what} {p}: readable or writable by others (mode "
                f"{stat.S_IMODE(st.st_mode):04o}); run `chmod 600 {p}`"
            )
        if st.st_size > max_bytes:
            raise SecretFileError(f"{what} {p}: {st.st_size} bytes, at most {max_bytes} expected")
        return f.read(max_bytes + 1)


def write_secret(path: str | os.PathLike, text: str) -> Path:
    """Create ``path`` with mode 0600 holding ``text`` (ASCII); never replaces a file.

    Raises:
        FileExistsError: ``path`` exists.
        FileNotFoundError: its folder does not exist.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(text)
    return Path(path)
