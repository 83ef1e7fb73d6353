"""`python -m ccmcert` and the `ccmcert` script: SIGTERM behaves as Ctrl-C from the first line
on, so that a signal during the start-up (torch and CasADi take seconds to import) ends the
process cleanly, "interrupted" and exit 1, instead of killing it or printing a traceback. Once
a command runs, `train` turns both signals into a stop after the current step (ccmcert.cli.cli)."""

import signal

from ccmcert._interrupt import exit_interrupted


def _as_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt


def main() -> None:
    signal.signal(signal.SIGTERM, _as_keyboard_interrupt)
    try:
        from ccmcert.cli.cli import main as cli_main
    except KeyboardInterrupt:
        exit_interrupted("interrupted during start-up: nothing was written")
    cli_main()


if __name__ == "__main__":
    main()
