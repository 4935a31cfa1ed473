"""``python -m polyhop``: the ``polyhop`` command line (:func:`polyhop.cli.main`), for an
environment without the ``polyhop`` script on ``PATH``."""

import signal
import sys
from types import FrameType


def _quiet_interrupt(signum: int, frame: FrameType | None) -> None:
    """Ctrl-C during the imports: exit 130 with one line, not a traceback."""
    print("polyhop: interrupted", file=sys.stderr)
    sys.exit(130)


if __name__ == "__main__":
    signal.signal(signal.SIGINT, _quiet_interrupt)
    from polyhop.cli import main

    signal.signal(signal.SIGINT, signal.default_int_handler)  # main() handles KeyboardInterrupt
    sys.exit(main())
