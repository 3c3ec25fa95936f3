"""``python -m agents.coach.bc collect|fit``: each subcommand's flags are its options dataclass's fields, with
the field's comment as help."""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
from typing import Optional, Sequence

from agents.coach.bc.collection import CollectOptions, collect
from agents.coach.bc.fitting import FitOptions, fit


def _add_options(parser: argparse.ArgumentParser, cls) -> None:
    docs = {m.group(1): m.group(2) for line in inspect.getsource(cls).splitlines()
            if (m := re.match(r"\s+(\w+): \w+ = .*?  # (.*)$", line))}
    for field in dataclasses.fields(cls):
        kind = {"int": int, "float": float, "str": str}[field.type]
        parser.add_argument("--" + field.name.replace("_", "-"), type=kind, default=field.default,
                            help=docs.get(field.name, "").replace("%", "%%") + " (default: %(default)s)")  # argparse %-formats help


def main(argv: Optional[Sequence[str]] = None):
    from agents.coach import bc

    parser = argparse.ArgumentParser(prog="python -m agents.coach.bc", description=bc.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_options(sub.add_parser("collect", help="drive the train routes with the noisy autopilot (or a DAgger driver)"),
                 CollectOptions)
    _add_options(sub.add_parser("fit", help="clone the demonstrations into a coach file"), FitOptions)
    args = vars(parser.parse_args(argv))
    command = args.pop("command")
    return collect(CollectOptions(**args)) if command == "collect" else fit(FitOptions(**args))
