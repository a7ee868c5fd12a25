"""Typed, frozen config dataclasses as argparse options: the field docstrings are the --help.

A field `start_steps: int = 10_000` followed by a docstring becomes `--start-steps N`
with that help text. Parsing happens only here, at the entry point; the rest of the code
receives the frozen config.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing

from qmlp_common.field_docs import field_docs


def _base_type(tp):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else str
    return tp


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """One `--field-name` option per field; defaults stay None so only given flags override."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        tp = _base_type(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else None
        doc = docs.get(f.name, "")
        help_ = doc if default is None or "(default" in doc else f"{doc} (default: {default})"
        flag = "--" + f.name.replace("_", "-")
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_)
        else:
            parser.add_argument(flag, type=tp if tp in (int, float, str) else str, default=None,
                                metavar=f.name.upper(), help=help_, dest=f.name)


def dataclass_from_args(cls: type, args: argparse.Namespace, **overrides):
    """Build `cls` from the parsed flags that were given, on top of `overrides` and defaults."""
    values = dict(overrides)
    for f in dataclasses.fields(cls):
        v = getattr(args, f.name, None)
        if v is not None:
            values[f.name] = v
    return cls(**values)


class DefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The formatter of every `qmlp` subcommand (qmlp_ros.cli.main.QmlpParser).

    Appends "(default: X)" to an option's help unless the help already names its default or it
    has none (None, or an empty list); descriptions and epilogs keep the line breaks they are
    written with (the subcommands' docstrings hold tables and examples).
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        no_default = action.default in (None, argparse.SUPPRESS) or action.default in ([], ())
        if "(default" in text or no_default:
            return text
        return super()._get_help_string(action) or text
