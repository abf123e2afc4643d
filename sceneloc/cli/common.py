"""What the subcommands share: the parser class (one-line usage errors) and common flags."""
from __future__ import annotations

import argparse
import dataclasses
import sys


class Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: one line, exit 2
        self.print_usage(sys.stderr)
        print(f"sceneloc: error: {message}", file=sys.stderr)
        sys.exit(2)


def add_device_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="where the network runs")


def add_config_arguments(p: argparse.ArgumentParser, cls, skip: tuple[str, ...] = (),
                         defaults: dict | None = None) -> None:
    """One flag per field of the config dataclass ``cls`` (``head_batch`` -> ``--head-batch``), with the field's
    default (or ``defaults``' value), type, choices and help: the config is the options' one home."""
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        kind = f.metadata.get("type") or type(f.default)
        kw = {"choices": list(f.metadata["choices"])} if f.metadata.get("choices") else {}
        default = (defaults or {}).get(f.name, f.default)
        flag = f"--{f.name.replace('_', '-')}"
        if kind is bool:  # --check-views / --no-check-views
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=f.metadata.get("help"))
            continue
        p.add_argument(flag, type=kind, default=default, help=f.metadata.get("help"), **kw)


def config_values(args: argparse.Namespace, cls, skip: tuple[str, ...] = ()) -> dict:
    """The fields of ``cls`` as parsed by :func:`add_config_arguments` (those present in ``args``, less ``skip``:
    the ones a caller parses its own way)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name) and f.name not in skip}
