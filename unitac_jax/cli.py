"""One-line errors for every command-line entry point.

    def main(argv=None) -> int:
        return run_cli(_main, argv)

`run_cli` runs ``_main(argv)`` and turns an expected failure (a bad option or value, a missing or unreadable
file, a corrupt checkpoint, an interrupted stage) into one line on stderr and an exit status, so a user sees
what is wrong and how to fix it rather than a traceback; ``--debug`` (stripped from argv before ``_main``
sees it) prints the traceback as well. Programming errors (TypeError, AttributeError, ...) are not caught:
they are bugs and keep their traceback.

Exit status: the error's ``exit_code`` attribute where it has one (config errors 2, like argparse's usage
errors; a stage stopped by a signal 128 + the signal number: 130 for SIGINT / Ctrl-C, 143 for SIGTERM),
else 1. A Ctrl-C outside a training stage exits 130. An error with an int ``signum`` attribute is a stop the
user asked for: its message is printed without the ``error:`` prefix.

Standard library only, so that every CLI of the package (the runtime's too) can use it.
"""

from __future__ import annotations

import argparse
import signal
import sys
import traceback
from typing import Callable, Sequence

DEBUG_FLAG = "--debug"
USAGE_ERROR = 2  # a bad option or value, the status argparse exits with for its own

# The failures a user can cause and fix: bad values (ConfigError and CheckpointError are ValueErrors, as are
# TensorStore's read errors), files (FileNotFoundError, PermissionError, IsADirectoryError are OSErrors) and
# failed stages (PipelineError, XLA runtime errors such as out-of-memory are RuntimeErrors).
EXPECTED_ERRORS: tuple[type[BaseException], ...] = (ValueError, RuntimeError, OSError, KeyError)

# A message longer than this is cut (a TensorStore error can quote a whole manifest); --debug shows it all.
MAX_MESSAGE_CHARS = 400


def one_line(error: BaseException) -> str:
    """The first non-empty line of the error's message (its type name when it has none), cut to
    MAX_MESSAGE_CHARS."""
    text = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    line = lines[0] if lines else type(error).__name__
    if len(lines) > 1 or len(line) > MAX_MESSAGE_CHARS:
        line = line[:MAX_MESSAGE_CHARS].rstrip() + " …"
    return line


def exit_code(error: BaseException) -> int:
    code = getattr(error, "exit_code", None)
    return code if isinstance(code, int) else 1


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """List --debug in the parser's --help (run_cli has removed it from argv before the parser runs)."""
    parser.add_argument(DEBUG_FLAG, action="store_true", help="on an error, print the traceback too")


def run_cli(
    main: Callable[[list[str]], int | None],
    argv: Sequence[str] | None = None,
    expected: tuple[type[BaseException], ...] = EXPECTED_ERRORS,
) -> int:
    """``main(argv)``'s exit status; an `expected` error is printed as one line ``error: ...`` on stderr."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in args
    args = [a for a in args if a != DEBUG_FLAG]
    try:
        return int(main(args) or 0)
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print("interrupted", file=sys.stderr)
        return 128 + signal.SIGINT
    except expected as e:
        if debug:
            traceback.print_exc()
        if isinstance(getattr(e, "signum", None), int):  # a stop the user asked for, not a failure
            print(one_line(e), file=sys.stderr)
            return exit_code(e)
        code = exit_code(e)
        # a usage error's message is the whole story; any other failure may need its traceback
        hint = "" if debug or code == USAGE_ERROR else f" (rerun with {DEBUG_FLAG} for the traceback)"
        print(f"error: {one_line(e)}{hint}", file=sys.stderr)
        return code
