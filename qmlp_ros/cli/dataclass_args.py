"""Typed, frozen config dataclasses as argparse options: the field docstrings are the --help.

A field `start_steps: int = 10_000` followed by a docstring becomes `--start-steps N`
with that help text. A `Literal[...]` field takes one of its values (choices), a
`tuple[float, float]` field two numbers, a `tuple[float, ...]` field one or more. Parsing
happens only here, at the entry point; the rest of the code receives the frozen config.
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


def _shown(value) -> str:
    """A default as it would be typed on the command line."""
    if isinstance(value, tuple | list):
        return " ".join(_shown(v) for v in value)
    return str(value)


def add_dataclass_args(parser, cls: type, skip: tuple[str, ...] = (), *, only: tuple[str, ...] | None = None,
                       defaults=None, notes: dict[str, str] | None = None,
                       metavars: dict[str, str | tuple[str, ...]] | None = None) -> None:
    """One `--field-name` option per field; defaults stay None so only given flags override.

    `parser` may be an argument group. `only`: just these fields (in the class's order);
    `defaults`: an instance whose values --help shows as the defaults (the class's own
    otherwise); `notes`: text appended to a field's docstring; `metavars`: per-field metavars.
    """
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init or (only is not None and f.name not in only):
            continue
        tp = _base_type(hints[f.name])
        default = getattr(defaults, f.name) if defaults is not None else (
            f.default if f.default is not dataclasses.MISSING else None)
        doc = " ".join(x for x in (docs.get(f.name, ""), (notes or {}).get(f.name, "")) if x)
        shown = default is not None and default != () and "(default" not in doc
        help_ = f"{doc} (default: {_shown(default)})" if shown else doc
        flag = "--" + f.name.replace("_", "-")
        metavar = (metavars or {}).get(f.name, f.name.upper())
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_)
        elif origin is typing.Literal:
            parser.add_argument(flag, choices=args, default=None, help=help_, dest=f.name)
        elif origin is tuple:
            variadic = args[-1] is Ellipsis
            parser.add_argument(flag, type=args[0], nargs="+" if variadic else len(args), default=None,
                                metavar=metavar, help=help_, dest=f.name)
        else:
            parser.add_argument(flag, type=tp if tp in (int, float, str) else str, default=None,
                                metavar=metavar, help=help_, dest=f.name)


def given_args(cls: type, args: argparse.Namespace) -> dict:
    """The fields of `cls` whose flags were given (not None), by field name."""
    return {f.name: v for f in dataclasses.fields(cls) if (v := getattr(args, f.name, None)) is not None}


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
