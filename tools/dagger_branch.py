"""Branch a DAgger run at round K: a new run folder that shares the first run's collected rounds 0..K (and their
cached features), keeps its agents 0..K-1, and trains agent K and every later round with other training options.
Round K's frames were driven by agent K-1, which both runs share, so the branch is the run those options would have
made, without paying the collection again.

    python tools/dagger_branch.py --source runs/cilrs_drive --round 1 --out runs/dagger_ft
    python examples/train_cilrs_dagger.py --out runs/dagger_ft --rounds 2 --retrain finetune \\
        --finetune-epochs 3 --finetune-lr 3e-5 --brake-share 0.32

The shared rounds are symbolic links (the source's shards are append-only and a finished round is never written
again); agents 0..K-1 and their dagger_log.csv rows are copied. options.json is not: the branch's first run writes
its own. The branch reads its shared rounds through the links, so it needs the source folder kept where it is.
"""
from __future__ import annotations

import argparse
import csv
import os
import shutil
from pathlib import Path

from agents.cilrs.data import round_dir, round_summary


def branch(source: Path, round_index: int, out: Path) -> Path:
    if round_index < 1:
        raise ValueError(f"--round must be >= 1 (round 0 is the demonstrations and its agent), got {round_index}")
    if out.exists():
        raise FileExistsError(f"{out} exists; a branch starts in a new folder")
    for r in range(round_index + 1):
        if round_summary(source / "data", r) is None:
            raise FileNotFoundError(f"round {r} of {source} is not complete (no {round_dir(source / 'data', r)}/"
                                    f"COMPLETE.json); branch at an earlier round")
    for r in range(round_index):
        if not (source / "agents" / f"round_{r:02d}" / "agent.pt").is_file():
            raise FileNotFoundError(f"{source} has no agent of round {r}")
    for r in range(round_index + 1):
        for part in ("data", "features"):
            src = source / part / f"round_{r:02d}"
            if src.is_dir():
                (out / part).mkdir(parents=True, exist_ok=True)
                os.symlink(os.path.relpath(src.resolve(), (out / part).resolve()), out / part / src.name)
    for r in range(round_index):
        shutil.copytree(source / "agents" / f"round_{r:02d}", out / "agents" / f"round_{r:02d}")
    log = source / "dagger_log.csv"
    if log.is_file():
        with open(log, newline="") as f:
            rows = [x for x in csv.DictReader(f) if int(x["round"]) < round_index]
        if rows:
            with open(out / "dagger_log.csv", "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", required=True, type=Path, help="a DAgger run folder (examples/train_cilrs_dagger.py)")
    p.add_argument("--round", required=True, type=int, help="K: the first round the branch trains again")
    p.add_argument("--out", required=True, type=Path, help="the branch's run folder (must not exist)")
    a = p.parse_args(argv)
    out = branch(a.source, a.round, a.out)
    print(f"{out}: rounds 0..{a.round} of {a.source} shared, agents 0..{a.round - 1} copied; train it with "
          f"python examples/train_cilrs_dagger.py --out {out} ... (other training options)")


if __name__ == "__main__":
    main()
