"""Average coach files fine-tuned from one parent: a uniform "model soup" (Wortsman et al. 2022).

Fine-tunes of one parent at a small learning rate stay in one basin, so the mean of their weights is a
policy too; it tends to keep what the fine-tunes agree on and drop what each picked up by chance (one fit
leaning to blocking, another to collisions). Every file must hold the same architecture (identical
``config.json``); averaging unrelated networks gives noise, so the parent each came from is the caller's
to check (the provenance lists it).

    python -m agents.coach.soup --out runs/soup.zip a.zip b.zip c.zip
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Union

import torch as th

from agents.coach.coach_file import load_coach_file, policy_config, save_coach_file
from agents.coach.policy import CoachPolicy
from carlalite_env.cli import REQUIRED, option, parse_config
from carlalite_env.digest import file_sha256


def average_coach_files(paths: Sequence[Union[str, Path]]) -> CoachPolicy:
    """One policy whose every weight is the mean of that weight over ``paths`` (>= 2 coach files)."""
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise ValueError(f"a soup needs at least 2 coach files, got {len(paths)}")
    policies = [load_coach_file(p) for p in paths]  # clear errors for missing/corrupt files
    configs = [policy_config(p) for p in policies]
    for path, config in zip(paths[1:], configs[1:]):
        if config != configs[0]:
            raise ValueError(f"{path} holds another architecture than {paths[0]} (config.json differs); "
                             "only coach files of one config can be averaged")
    states = [p.state_dict() for p in policies]
    mean = {}
    for key, value in states[0].items():
        if not value.is_floating_point():
            raise ValueError(f"{key} is {value.dtype}: only floating-point weights can be averaged")
        mean[key] = th.stack([s[key] for s in states]).mean(dim=0)
    policies[0].load_state_dict(mean)
    return policies[0]


@dataclass(frozen=True, kw_only=True)
class SoupOptions:
    coaches: tuple[str, ...] = option(REQUIRED, "coach files fine-tuned from one parent (>= 2)", positional=True)
    out: str = option(REQUIRED, "the averaged coach file to write")


def main(argv: Optional[Sequence[str]] = None):
    args = parse_config(SoupOptions, prog="python -m agents.coach.soup", description=__doc__.split("\n\n")[0],
                        argv=argv)
    out = save_coach_file(average_coach_files(args.coaches), args.out)
    for path in args.coaches:
        print(f"in  {path} sha256 {file_sha256(path)[:12]}")
    print(f"out {out} sha256 {file_sha256(out)[:12]} (mean of {len(args.coaches)})")


if __name__ == "__main__":
    main()
