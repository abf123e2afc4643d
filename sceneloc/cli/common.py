"""What the subcommands share: the parser class (one-line usage errors) and common flags."""
from __future__ import annotations

import argparse
import dataclasses
import sys

from sceneloc.options import option_field


class Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: one line, exit 2
        self.print_usage(sys.stderr)
        print(f"sceneloc: error: {message}", file=sys.stderr)
        sys.exit(2)


def add_device_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="where the network runs")


def flag_of(f: dataclasses.Field) -> str:
    """The flag of a config field: ``head_batch`` -> ``--head-batch``, unless the field names its own."""
    return f.metadata.get("flag") or f"--{f.name.replace('_', '-')}"


def add_config_argument(p, cls, name: str, **overrides) -> None:
    """The flag of field ``name`` of the config dataclass ``cls``, with its default, type, choices and help (a bool
    gets ``--x`` / ``--no-x``); ``overrides``: argparse keywords that replace the field's (another help, a type
    that parses the text its own way). ``p``: a parser or a group of one."""
    f = option_field(cls, name)
    kw = {"dest": f.name, "default": f.default, "help": f.metadata.get("help")}
    kind = f.metadata.get("type") or type(f.default)
    if kind is bool:
        kw["action"] = argparse.BooleanOptionalAction
    else:
        kw["type"] = kind
    if f.metadata.get("choices"):
        kw["choices"] = list(f.metadata["choices"])
    if f.metadata.get("metavar"):
        kw["metavar"] = f.metadata["metavar"]
    elif f.metadata.get("flag") and kind is not bool and "choices" not in kw:  # --threshold X, not THRESHOLD_PX
        kw["metavar"] = f.metadata["flag"].lstrip("-").replace("-", "_").upper()
    p.add_argument(flag_of(f), **{**kw, **overrides})


def add_config_arguments(p: argparse.ArgumentParser, cls, skip: tuple[str, ...] = (),
                         defaults: dict | None = None) -> None:
    """One flag per field of the config dataclass ``cls`` (``head_batch`` -> ``--head-batch``), with the field's
    default (or ``defaults``' value), type, choices and help: the config is the options' one home. ``skip``: the
    fields a caller adds its own way (:func:`add_config_argument` with overrides, or a flag of its own)."""
    for f in dataclasses.fields(cls):
        if f.name not in skip:
            add_config_argument(p, cls, f.name, default=(defaults or {}).get(f.name, f.default))


def config_values(args: argparse.Namespace, cls, skip: tuple[str, ...] = ()) -> dict:
    """The fields of ``cls`` as parsed by :func:`add_config_arguments` (those present in ``args``, less ``skip``:
    the ones a caller parses its own way)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name) and f.name not in skip}
