"""Command line: ``bwim simulate``, ``identify``, ``weigh``, ``calibrate``, ``study``, ``explain`` (also
``python -m bwim``).

One module a command (:mod:`bwim.cli.simulate`, ...), each with ``add_parser(sub)``, which adds
the subcommand and its arguments, and ``run(args) -> int``, which calls the library, writes the
files, prints and returns the exit code.  The library never imports from here.

Exit codes: 0 success; 2 a refused input or a failed run, reported in one line
``bwim <command>: error: ...`` on stderr (:func:`error_line`); 130 interrupted (Ctrl-C).  Only a
genuine bug gives a traceback.
"""
from __future__ import annotations

import argparse
import sys

from bwim.cli import calibrate, explain, identify, simulate, study, weigh

COMMANDS = (simulate, identify, weigh, calibrate, study, explain)
"""The command modules, in the order ``bwim --help`` lists them."""

ERROR_LENGTH = 1000
"""At most this many characters of an error message are printed (the middle is cut)."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line, as bwim's other errors are: the
    message and where the usage is (argparse prints the whole usage first)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (usage: {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``bwim`` parser: one subcommand a module of :data:`COMMANDS`, and ``--version``."""
    from bwim import __version__

    parser = Parser(prog="bwim", description="Bridge weigh-in-motion on CasADi")
    parser.add_argument("--version", action="version", version=f"bwim {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def error_line(exc: BaseException) -> str:
    """The one-line message of an error bwim reports (no traceback).

    bwim's own errors carry their message (naming the file, line, key or option).  An operating
    system error is its reason and the path it concerns, shortened
    (:func:`bwim.validation.shorten`); running out of memory says so.  Line breaks become spaces
    and the message is cut to :data:`ERROR_LENGTH` characters.
    """
    from bwim.validation import shorten

    if isinstance(exc, MemoryError):
        detail = str(exc)
        text = ("out of memory" + (f" ({detail})" if detail else "")
                + ": the problem is too large for this machine's free memory (fewer "
                  "bridge.elements, a lower sampling rate or a shorter record)")
    elif isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        text = f"{exc.strerror}: {shorten(str(exc.filename))}"
        if exc.filename2 is not None:
            text += f" -> {shorten(str(exc.filename2))}"
    else:
        text = str(exc) or type(exc).__name__
    text = " ".join(text.splitlines())
    return shorten(text, ERROR_LENGTH)


def main(argv=None) -> int:
    """Run ``bwim`` with ``argv`` (default ``sys.argv[1:]``).

    A refused input or a failed run (ValueError, a missing file or any other operating system
    error, :class:`bwim.SolveError`, MemoryError) is printed as one line
    ``bwim <command>: error: ...`` (:func:`error_line`) and gives exit code 2; Ctrl-C gives 130.
    """
    from bwim.estimate import SolveError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError, SolveError, MemoryError) as exc:
        print(f"bwim {args.command}: error: {error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nbwim {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
