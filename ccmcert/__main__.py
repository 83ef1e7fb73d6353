"""`python -m ccmcert` and the `ccmcert` script: SIGTERM behaves as Ctrl-C from the first line
on, so that a signal during the start-up (torch and CasADi take seconds to import) ends the
process cleanly, "interrupted" and exit 1, instead of killing it or printing a traceback. Once
a command runs, `train` turns both signals into a stop after the current step (ccmcert.cli)."""

import os
import signal
import sys


def _as_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt


def exit_interrupted(message: str) -> None:
    """Say `message` and exit 1 at once. Not sys.exit: CPython marks a KeyboardInterrupt that
    passed through C code running Python (an import's) as unhandled even once caught, and such
    an interpreter ends itself by SIGINT instead of with the exit code."""
    print(message, file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(1)


def main() -> None:
    signal.signal(signal.SIGTERM, _as_keyboard_interrupt)
    try:
        from .cli import main as cli_main
    except KeyboardInterrupt:
        exit_interrupted("interrupted during start-up: nothing was written")
    cli_main()


if __name__ == "__main__":
    main()
