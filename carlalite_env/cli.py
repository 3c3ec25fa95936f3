"""Thin CLIs: a dataclass of options (each field's help in its metadata) + named presets -> argparse.

Every CLI of the repo builds its parser here (the lowest package: the env's, the agents', the benchmarks' and
the pre-trainers' CLIs use it without importing each other). Each field of the options dataclass becomes a flag
``--kebab-name``, with its help and its default shown:

- ``bool``: ``--x`` / ``--no-x``;
- ``tuple[X, ...]``: one or more values (none allowed when the default is ``()``); ``tuple[X, X]``: exactly two;
- ``X | None``: an X;
- ``option(..., choices=...)``: only those values; ``positional=True``: a positional argument instead of a flag;
  ``repeat=True`` (on a ``tuple[X, ...]``): the flag is given once per value (``--run a --run b``);
- ``option(REQUIRED, ...)``: the flag must be given (``kw_only=True`` lets such a field sit anywhere).

Precedence: dataclass defaults < preset < flags given on the command line. Every flag defaults to None in
argparse, so a preset's value stays unless its flag is given.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from typing import Any, Callable, Mapping, Sequence, TypeVar

C = TypeVar("C")
REQUIRED: Any = dataclasses.MISSING  # option(REQUIRED, help): no default, the flag must be given


def option(default: Any, help: str, *, choices: Sequence[Any] | None = None, positional: bool = False,
           repeat: bool = False) -> Any:
    """A config dataclass field with its one-line help (and how its flag reads; see the module doc)."""
    meta = {"help": help, "choices": tuple(choices) if choices is not None else None, "positional": positional,
            "repeat": repeat}
    return dataclasses.field(default=default, metadata=meta)


def add_options(parser: argparse.ArgumentParser, cls: type) -> argparse.ArgumentParser:
    """One argument per field of the dataclass ``cls`` (dest: the field name; default None: not given)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = REQUIRED
        help_ = f.metadata.get("help", "").replace("%", "%%")  # argparse %-formats help strings
        positional = f.metadata.get("positional", False)
        shown = "" if positional else " (required)" if default is REQUIRED else f" (default {default or repr(default)})"
        kw: dict[str, Any] = {"help": help_ + shown}
        if f.metadata.get("choices") is not None:
            kw["choices"] = f.metadata["choices"]
        origin, args = typing.get_origin(kind), typing.get_args(kind)
        if origin in (typing.Union, types.UnionType):  # `X | None`: an X
            kind = next(a for a in args if a is not type(None))
            origin, args = typing.get_origin(kind), typing.get_args(kind)
        if kind is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is tuple:
            kw["type"] = args[0]
            if f.metadata.get("repeat"):
                kw["action"] = "append"
            elif len(args) == 2 and args[1] is Ellipsis:
                kw["nargs"] = "*" if default == () else "+"
            else:
                kw["nargs"] = len(args)
        else:
            kw["type"] = kind
        if positional:
            parser.add_argument(f.name, **kw)
        else:
            parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=None,
                                required=default is REQUIRED, **kw)
    return parser


def _parser(prog: str | None, description: str) -> argparse.ArgumentParser:
    # a module docstring keeps its lines (command examples); a one-line description is wrapped to the terminal
    raw = "\n" in description.strip()
    return argparse.ArgumentParser(prog=prog, description=description, formatter_class=(
        argparse.RawDescriptionHelpFormatter if raw else argparse.HelpFormatter))


def build_parser(cls: type, *, prog: str | None, description: str,
                 presets: Mapping[str, Mapping[str, Any]] | None = None) -> argparse.ArgumentParser:
    """argparse for the options dataclass ``cls``, with ``--preset NAME`` when ``presets`` are given (each a dict of
    field values; its ``_doc`` is the preset's help)."""
    parser = _parser(prog, description)
    if presets:
        parser.add_argument("--preset", choices=sorted(presets), default=None,
                            help=("named settings (" + "; ".join(f"{k}: {v.get('_doc', '')}" for k, v in presets.items())
                                  + "); flags given explicitly override the preset").replace("%", "%%"))
    return add_options(parser, cls)


def given_values(args: argparse.Namespace | Mapping[str, Any],
                 presets: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The field values parsed arguments set: the chosen preset's, then every flag given (lists as tuples)."""
    args = dict(vars(args) if isinstance(args, argparse.Namespace) else args)
    values: dict[str, Any] = {}
    preset = args.pop("preset", None) if presets else None
    if preset:
        values.update({k: v for k, v in presets[preset].items() if not k.startswith("_")})
    values.update({k: (tuple(v) if isinstance(v, list) else v) for k, v in args.items() if v is not None})
    return values


def parse_config(cls: type[C], *, prog: str | None, description: str,
                 presets: Mapping[str, Mapping[str, Any]] | None = None, argv: Sequence[str] | None = None) -> C:
    """The options ``argv`` (default: the command line) asks for, as a ``cls``."""
    args = build_parser(cls, prog=prog, description=description, presets=presets).parse_args(argv)
    return cls(**given_values(args, presets))


def parse_command(commands: Mapping[str, tuple[type, str]], *, prog: str | None, description: str,
                  argv: Sequence[str] | None = None) -> tuple[str, Any]:
    """A CLI of subcommands, ``commands[name] = (options dataclass, one-line help)``: returns (name, options)."""
    parser = _parser(prog, description)
    sub = parser.add_subparsers(dest="_command", required=True, metavar="{" + ",".join(commands) + "}")
    for name, (cls, help_) in commands.items():
        add_options(sub.add_parser(name, help=help_, description=help_), cls)
    args = vars(parser.parse_args(argv))
    name = args.pop("_command")
    return name, commands[name][0](**given_values(args))


def run_cli(cls: type, train: Callable[[Any], dict], *, prog: str | None, description: str,
            presets: Mapping[str, Mapping[str, Any]] | None, argv: Sequence[str] | None = None) -> dict:
    """The whole of a method's CLI: options (with presets) -> train(config) -> its summary printed as JSON."""
    summary = train(parse_config(cls, prog=prog, description=description, presets=presets, argv=argv))
    print(json.dumps(summary, indent=1))
    return summary


def replace_checked(obj: C, **kw: Any) -> C:
    """``dataclasses.replace`` that names the valid fields when a key is unknown (a typo is an error, not a no-op)."""
    valid = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(kw) - valid)
    if unknown:
        raise ValueError(f"unknown {type(obj).__name__} settings {unknown}; valid: {sorted(valid)}")
    return dataclasses.replace(obj, **kw)


def parse_settings(obj: Any, settings: Sequence[str], *, flag: str = "--set") -> dict:
    """KEY=VALUE strings -> {key: value}, each parsed by the type of ``obj``'s current value of that field: none ->
    None; true/false for a bool; an int, then a float, for a number or a None; comma-separated items for a tuple."""
    valid = {f.name for f in dataclasses.fields(obj)}
    kw: dict = {}
    for item in settings:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE")
        if key not in valid:
            raise ValueError(f"unknown {type(obj).__name__} setting {key!r}; valid: {sorted(valid)}")
        cur = getattr(obj, key)

        def one(t: str, like: Any) -> Any:
            if t.lower() == "none":
                return None
            if isinstance(like, bool):
                if t.lower() not in ("true", "false"):
                    raise ValueError(f"{flag} {key}: {t!r} is not true/false")
                return t.lower() == "true"
            for kind in (int, float):
                if isinstance(like, kind) or like is None:
                    try:
                        return kind(t)
                    except ValueError:
                        if like is not None:
                            raise ValueError(f"{flag} {key}: {t!r} is not {kind.__name__}") from None
            return t

        if isinstance(cur, tuple):
            kw[key] = tuple(one(t, cur[0] if cur else "") for t in text.split(",") if t)
        else:
            kw[key] = one(text, cur)
    return kw
