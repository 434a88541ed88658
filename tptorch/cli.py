"""One error path for every command line of the project.

``train.py``, ``plan.py``, ``python -m tptorch.sim.demonstrate`` and ``python -m
tptorch.experiments.validate`` / ``reproduce`` decorate their ``main`` with :func:`command`:

- a user error (:class:`ValueError` — which the file-format errors are — or an :class:`OSError`
  such as a missing file or a directory given for a file) → one line ``PROG: error: ...`` on
  stderr, exit status 2;
- Ctrl-C (SIGINT) → one line ``PROG: interrupted`` and exit status 130; outputs are written
  atomically (a temporary file or directory renamed into place) so none is left half-written;
- argparse's own errors → one line ``PROG: error: ... (see PROG --help)``, exit status 2;
- anything else is a bug and keeps its traceback.

``main(argv)`` then always returns the exit status (it does not raise :class:`SystemExit`), so
tests call it in-process.
"""

from __future__ import annotations

import argparse
import functools
import signal
import sys
import threading
from typing import Callable, NoReturn, Optional, Sequence

__all__ = ["ArgumentParser", "EXIT_INTERRUPTED", "EXIT_USAGE", "command", "num_threads", "one_line"]

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
#: Exceptions that report a user's mistake (bad argument, bad or missing file), not a bug.
USER_ERRORS = (ValueError, OSError)


def one_line(exc: BaseException) -> str:
    """An exception as one line: OSErrors as ``FILE: reason``, others their message with
    newlines folded."""
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}" if exc.filename is not None else exc.strerror
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``PROG: error: MESSAGE (see PROG --help)``."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def num_threads(variable: str = "TPTORCH_NUM_THREADS", default: int = 1) -> int:
    """The thread count from environment variable ``variable`` (a positive integer) → int;
    :class:`ValueError` naming the variable otherwise (:func:`tptorch.settings.thread_count`)."""
    from .settings import thread_count  # imported here: inside a command's error path

    return thread_count(variable, default)


def command(prog: str) -> Callable:
    """Decorator for a command line's ``main(argv=None) -> int`` (see the module docstring)."""

    def wrap(main: Callable[[Optional[Sequence[str]]], int]) -> Callable[[Optional[Sequence[str]]], int]:
        @functools.wraps(main)
        def run(argv: Optional[Sequence[str]] = None) -> int:
            interrupted = []
            in_main_thread = threading.current_thread() is threading.main_thread()
            if in_main_thread:
                def on_sigint(signum, frame):
                    interrupted.append(signum)
                    raise KeyboardInterrupt

                previous = signal.signal(signal.SIGINT, on_sigint)
            try:
                return int(main(argv) or 0)
            except KeyboardInterrupt:
                return _interrupted(prog)
            except SystemExit as exc:
                # Lightning turns Ctrl-C into SystemExit(1) after its own clean-up.
                if interrupted:
                    return _interrupted(prog)
                code = exc.code
                if code is None:
                    return 0
                if isinstance(code, int):
                    return code
                print(f"{prog}: error: {code}", file=sys.stderr)
                return EXIT_USAGE
            except Exception as exc:
                # Ctrl-C that lands inside an import (numpy's C extension half loaded) surfaces
                # as an ImportError, not as KeyboardInterrupt: after a SIGINT it is an interruption.
                if interrupted:
                    return _interrupted(prog)
                if isinstance(exc, USER_ERRORS):
                    print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
                    return EXIT_USAGE
                raise
            finally:
                if in_main_thread:
                    signal.signal(signal.SIGINT, previous)

        return run

    return wrap


def _interrupted(prog: str) -> int:
    sys.stdout.flush()
    print(f"{prog}: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED
