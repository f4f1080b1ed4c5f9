"""The ``sysid`` console script.

It exists so that Ctrl-C or SIGTERM in the seconds Python spends importing JAX and sysid
also ends the command with one line (nothing has been planned or written by then);
``sysid.cli.main`` takes over the signals once it runs.
"""

import os
import signal
import sys


def _while_importing(signum, frame):
    sys.stderr.write("sysid: error: interrupted; nothing was written\n")
    sys.stderr.flush()
    os._exit(130 if signum == signal.SIGINT else 143)


def main() -> int:
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _while_importing)
    from sysid.cli import main as run

    return run()


if __name__ == "__main__":
    sys.exit(main())
