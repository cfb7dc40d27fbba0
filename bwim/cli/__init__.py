"""Command line: ``bwim simulate``, ``identify``, ``calibrate``, ``study``, ``explain`` (also
``python -m bwim``).

One module a command (:mod:`bwim.cli.simulate`, ...), each with ``add_parser(sub)``, which adds
the subcommand and its arguments, and ``run(args) -> int``, which calls the library, writes the
files, prints and returns the exit code.  The library never imports from here.
"""
from __future__ import annotations

import argparse
import sys

from bwim.cli import calibrate, explain, identify, simulate, study

COMMANDS = (simulate, identify, calibrate, study, explain)
"""The command modules, in the order ``bwim --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    """The ``bwim`` parser: one subcommand a module of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="bwim", description="Bridge weigh-in-motion on CasADi")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv=None) -> int:
    """Run ``bwim`` with ``argv`` (default ``sys.argv[1:]``); a ValueError or a missing file is
    printed as ``bwim <command>: error: ...`` and gives exit code 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"bwim {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
