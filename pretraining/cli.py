"""Thin CLIs: a dataclass of options (each field's ``metadata["help"]``) + named presets -> argparse.

Precedence: dataclass defaults < preset < flags given on the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, Mapping, Sequence, TypeVar

C = TypeVar("C")


def option(default: Any, help: str) -> Any:
    """A config dataclass field with its one-line help (read by build_parser)."""
    return dataclasses.field(default=default, metadata={"help": help})


def build_parser(cls: type, *, prog: str, description: str, presets: Mapping[str, Mapping[str, Any]] | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    if presets:
        parser.add_argument("--preset", choices=sorted(presets), default=None,
                            help="named settings (" + "; ".join(f"{k}: {v.get('_doc', '')}" for k, v in presets.items())
                            + "); flags given explicitly override the preset")
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        help_ = f.metadata.get("help", "").replace("%", "%%")
        origin, args = typing.get_origin(kind), typing.get_args(kind)
        if origin in (typing.Union, types.UnionType) and any(typing.get_origin(a) is tuple for a in args):
            kind = next(a for a in args if typing.get_origin(a) is tuple)  # `tuple[...] | None`: a tuple flag
            origin, args = tuple, typing.get_args(kind)
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=f"{help_} (default {default})")
        elif origin is tuple:
            parser.add_argument(flag, nargs=len(args), type=args[0], default=None, help=f"{help_} (default {default})")
        else:
            base = next((a for a in args if a is not type(None)), str) if origin in (typing.Union, types.UnionType) else kind
            parser.add_argument(flag, type=base, default=None, help=f"{help_} (default {default})")
    return parser


def parse_config(cls: type[C], *, prog: str, description: str, presets: Mapping[str, Mapping[str, Any]] | None = None,
                 argv: Sequence[str] | None = None) -> C:
    args = vars(build_parser(cls, prog=prog, description=description, presets=presets).parse_args(argv))
    values: dict[str, Any] = {}
    preset = args.pop("preset", None)
    if preset:
        values.update({k: v for k, v in presets[preset].items() if not k.startswith("_")})  # type: ignore[index]
    values.update({k: (tuple(v) if isinstance(v, list) else v) for k, v in args.items() if v is not None})
    return cls(**values)


def run_cli(cls: type, train, *, prog: str, description: str, presets: Mapping[str, Mapping[str, Any]] | None,
            argv: Sequence[str] | None = None) -> dict:
    """The whole of a method's CLI: options (with presets) -> train(config) -> its summary printed as JSON."""
    import json

    summary = train(parse_config(cls, prog=prog, description=description, presets=presets, argv=argv))
    print(json.dumps(summary, indent=1))
    return summary
