"""Command-line parsing from a dataclass: one flag per field, help from the field's metadata."""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Sequence
from pathlib import Path

__all__ = [
    "parse_dataclass",
    "arg",
    "recipe_args",
    "device_type",
]


def arg(default, help: str, **kwargs):  # noqa: A002 - mirrors argparse
    """A dataclass field with a help string (``default`` may be a factory for lists)."""
    if callable(default):
        return dataclasses.field(default_factory=default, metadata={"help": help, **kwargs})
    return dataclasses.field(default=default, metadata={"help": help, **kwargs})


def parse_dataclass(cls, argv: Sequence[str] | None = None, description: str | None = None):
    """Parse ``--field-name value`` flags into an instance of the dataclass ``cls``."""
    parser = argparse.ArgumentParser(description=description or cls.__doc__)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        help_text = _help_with_default(f.metadata.get("help", ""), default)
        origin, targs = typing.get_origin(kind), typing.get_args(kind)
        if kind is bool:
            parser.add_argument(
                flag, action=argparse.BooleanOptionalAction, default=default, help=help_text
            )
            continue
        if origin in (list, tuple):
            parser.add_argument(flag, nargs="*", type=targs[0], default=default, help=help_text)
            continue
        if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
            inner = [t for t in targs if t is not type(None)][0]
            if typing.get_origin(inner) in (list, tuple):  # list[X] | None: a list or unset
                item = typing.get_args(inner)[0]
                parser.add_argument(flag, nargs="*", type=item, default=default, help=help_text)
                continue
            # not given (None) means the field's default (e.g. "the preset's"): the page
            # shows the choices without a None, and the type checks them
            choices = f.metadata.get("choices")
            parser.add_argument(
                flag,
                type=_none_or(inner, choices),
                default=default,
                metavar=None if choices is None else "{" + ",".join(map(str, choices)) + "}",
                help=help_text,
            )
            continue
        choices = f.metadata.get("choices")
        parser.add_argument(flag, type=kind, default=default, choices=choices, help=help_text)
    return cls(**{k.replace("-", "_"): v for k, v in vars(parser.parse_args(argv)).items()})


def _help_with_default(text: str, default) -> str:
    """``text (default: ...)`` once: a help that already names its default is kept as is,
    and a long list default is summarised instead of printed in full."""
    text = text.replace("%", "%%")  # argparse %-formats help strings
    if "default" in text.lower():
        return text
    if isinstance(default, list | tuple) and len(default) > 6:
        shown = f"{len(default)} values: {', '.join(map(str, default[:3]))}, ..."
    elif isinstance(default, bool):
        shown = "on" if default else "off"
    elif default is None or default == []:
        shown = "none"
    else:
        shown = " ".join(map(str, default)) if isinstance(default, list | tuple) else str(default)
    return f"{text} (default: {shown})"


def _none_or(kind, choices=None):
    def convert(text: str):
        if text.lower() == "none":
            return None
        value = kind(text)
        if choices is not None and value not in choices:
            shown = ", ".join(map(repr, choices))
            raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {shown})")
        return value

    convert.__name__ = kind.__name__
    return convert


def recipe_args(recipe_path, argv: Sequence[str]) -> dict:
    """A recipe script's effective settings for ``argv`` (its ``Args`` with defaults filled in).

    Used by :class:`~disc_modules.experiments.study.RunSpec` to decide whether an earlier
    run's results record was made with the same settings.
    """
    import importlib.util
    import sys

    name = "_recipe_" + Path(recipe_path).stem
    module = sys.modules.get(name)
    if module is None:
        spec = importlib.util.spec_from_file_location(name, recipe_path)
        module = sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return dataclasses.asdict(parse_dataclass(module.Args, list(argv)))


def device_type(device: str) -> str:
    """The device type a recipe's ``--device`` means on this machine: ``auto`` as the
    trainer resolves it, any other name as written (``cuda:1`` -> ``cuda``), so a record
    made on CUDA compares as different on a CPU machine instead of raising."""
    if device != "auto":
        return str(device).split(":")[0]
    from disc_modules.experiments.train.trainer import resolve_device  # torch: only when asked

    return resolve_device("auto").type
