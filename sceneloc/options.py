"""Config fields that carry their command-line flag: each stage's options have one home, a dataclass whose fields are
its command's flags (``sceneloc.cli.common.add_config_arguments`` builds the flags from the fields).

A foundation module: every stage's config imports it, so it imports no stage.
"""
from __future__ import annotations

import dataclasses


def option(default, help: str, type=None, choices=None, flag: str | None = None, metavar: str | None = None):
    """A config field with its command-line help. ``type``: the flag's type where the default is None (or where the
    flag parses text its own way); ``flag``: the flag's name where it is not the field's (``--threshold`` for
    ``threshold_px``); ``metavar``: the flag's value in the help."""
    return dataclasses.field(default=default, metadata={"help": help, "type": type, "choices": choices, "flag": flag,
                                                        "metavar": metavar})


def option_field(cls, name: str) -> dataclasses.Field:
    """The field ``name`` of the config dataclass ``cls``."""
    return {f.name: f for f in dataclasses.fields(cls)}[name]


def same_option(cls, name: str, help: str):
    """A field that is option ``name`` of the config ``cls`` again, in another stage's config (the service's
    ``precision`` is the localizer's): its default, type and choices come from there; ``help`` is its own."""
    f = option_field(cls, name)
    return option(f.default, help, type=f.metadata.get("type"), choices=f.metadata.get("choices"),
                  metavar=f.metadata.get("metavar"))
