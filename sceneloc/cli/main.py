"""The ``sceneloc`` command: a thin layer over the Python API, one module per subcommand.

Exit codes: 0 success, 2 bad input or usage (one line naming the file and the problem), 1 internal error,
130 interrupted; ``--verbose`` shows tracebacks.
"""
from __future__ import annotations

import argparse
import sys
import traceback

from sceneloc.cli import benchmark, export, info, localize, map, serve, synth, train, train_all
from sceneloc.cli.common import Parser
from sceneloc.errors import InputError
from sceneloc.runtime import numpy_without_hugepages

COMMANDS = (synth, info, map, train, train_all, localize, serve, export, benchmark)  # in the order --help lists them


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="sceneloc", description="Visual relocalization by scene coordinate regression.",
                    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--verbose", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    numpy_without_hugepages()  # every stage's large arrays (see its docstring)
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        if args.verbose:
            traceback.print_exc()
        print(f"sceneloc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sceneloc: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the CLI's last line of defence
        if args.verbose:
            traceback.print_exc()
        print(f"sceneloc: internal error: {type(e).__name__}: {e} (run with --verbose for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
