"""How the command line ends on Ctrl-C or SIGTERM outside `train`'s stop flag: one line and exit 1.

Not sys.exit: CPython marks a KeyboardInterrupt that passed through C code running Python (an
import's) as unhandled even once caught, and such an interpreter ends itself by SIGINT (-2)
instead of with the exit code. Kept apart from ccmcert.cli.cli so that ccmcert.__main__ can use it
before the heavy imports."""

import os
import sys


def exit_interrupted(message: str) -> None:
    """Say `message` on stderr and exit 1 at once."""
    print(message, file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(1)
