"""``python -m agents.coach.bc collect|fit``: each subcommand's flags are its options dataclass's fields
(``carlalite_env.cli``)."""
from __future__ import annotations

from typing import Optional, Sequence

from agents.coach.bc.collection import CollectOptions, collect
from agents.coach.bc.fitting import FitOptions, fit
from carlalite_env.cli import parse_command

COMMANDS = {"collect": (CollectOptions, "drive the train routes with the noisy autopilot (or a DAgger driver)"),
            "fit": (FitOptions, "clone the demonstrations into a coach file")}


def main(argv: Optional[Sequence[str]] = None):
    from agents.coach import bc

    command, options = parse_command(COMMANDS, prog="python -m agents.coach.bc", description=bc.__doc__, argv=argv)
    return collect(options) if command == "collect" else fit(options)
