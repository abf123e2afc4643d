"""The ``sceneloc`` command: a thin layer over the Python API.

Each stage module contributes its subcommand through ``add_parser(subparsers)``, which sets ``func``.
Exit codes: 0 success, 2 bad input or usage, 1 internal error.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from sceneloc.errors import InputError

# Stage modules, in the order their subcommands are listed in --help.
STAGE_MODULES = ("cli.synth", "cli.info", "mapping.build", "training.trainer", "localization.localizer",
                 "network.export", "benchmark.run")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: one line, exit 2
        self.print_usage(sys.stderr)
        print(f"sceneloc: error: {message}", file=sys.stderr)
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sceneloc", description="Visual relocalization by scene coordinate regression.",
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--verbose", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in STAGE_MODULES:
        try:
            module = importlib.import_module(f"sceneloc.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"sceneloc.{name}":
                continue  # stage not built yet
            raise
        module.add_parser(sub)
    return parser


def add_device_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="where the network runs")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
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
