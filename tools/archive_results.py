"""Move the per-experiment result files out of ``results/`` into one archive, with a summary table.

``results/`` keeps the canonical tables a reader needs (``KEEP``); the coach's experiment runs
(summarised in ``docs/findings.md``) and other one-off measurements (``ARCHIVE``) go into
``results/archive/coach_runs.tar.gz``, and ``results/archive/coach_runs.md`` gets one row
per archived run, read from its files: splits, seeds, success / RC / DS per split, and the command in its ``.md``.

    python tools/archive_results.py            # archive what is there, remove the moved files
    python tools/archive_results.py --remove 0 # rebuild both files, leave results/ alone

The archive is rebuilt from its own members plus the files still in ``results/`` (those win), so a
second run writes the same bytes: members sorted, times and owners zeroed, gzip without a timestamp.
``python -m agents.coach.report table`` reads a results JSON inside it as
``results/archive/coach_runs.tar.gz/NAME.json``.
"""
from __future__ import annotations

import fnmatch
import gzip
import io
import json
import os
import re
import sys
import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere
from carlalite_env.atomic import atomic_path, write_text  # noqa: E402
from carlalite_env.cli import option, parse_config  # noqa: E402

KEEP = ("env_speed.*", "leaderboard_autopilot.*", "coach_vs_autopilot.*", "coach_d4b_seed012.*",
        "coach_d4b_test_seed345.*", "coach_d4b_train_seed345.*", "coach_ppo_test_seed345.*", "coach_ppo_train_seed345.*",
        "coach_ppo2_test_seed345.*", "coach_ppo2_train_seed345.*", "coach_ppo*_curve.csv", "coach_ppo2_probe.*",
        "pretraining_runs.*", "pretraining_throughput.*")  # the files docs/coach.md and the checkpoint card cite
ARCHIVE = ("coach_*", "env_speed_baseline_*")  # only these move: results others add stay where they are
SPLITS = ("train", "eval", "test")


@dataclass(frozen=True)
class Options:
    results: str = option("results", "folder of the benchmark results")
    archive: str = option("results/archive/coach_runs.tar.gz", "the archive to (re)write")
    summary: str = option("results/archive/coach_runs.md", "its Markdown summary table")
    table: str = option("results/coach_vs_autopilot.md",
                        "the comparison table whose Sources name the row of each run (column 'table row')")
    remove: int = option(1, "1: delete the archived files from --results once the archive is written; 0: keep them")

    def __post_init__(self):
        if self.remove not in (0, 1):
            raise ValueError(f"remove must be 0 or 1, got {self.remove}")
        if not self.archive.endswith(".tar.gz"):
            raise ValueError(f"archive must be a .tar.gz path, got {self.archive}")


@dataclass(frozen=True)
class Run:
    """One archived benchmark run: the files sharing a name, and what its JSON and Markdown say."""

    name: str
    files: tuple
    traffic: str
    summary: dict  # split -> metrics, as benchmarks.leaderboard wrote it
    command: str
    note: str  # the first HTML comment of its .md (how a file that is not a Leaderboard run was made)


def to_archive(name: str) -> bool:
    return any(fnmatch.fnmatch(name, p) for p in ARCHIVE) and not any(fnmatch.fnmatch(name, p) for p in KEEP)


def read_members(archive: Path) -> Dict[str, bytes]:
    if not archive.is_file():
        return {}
    with tarfile.open(archive, "r:gz") as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}


def write_archive(members: Dict[str, bytes], archive: Path) -> None:
    """A reproducible .tar.gz: sorted members, zero times and owners, no gzip timestamp; written atomically."""
    with atomic_path(archive) as tmp, open(tmp, "wb") as raw, \
            gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz, \
            tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for name in sorted(members):
            info = tarfile.TarInfo(name)
            info.size, info.mode, info.mtime = len(members[name]), 0o644, 0
            tar.addfile(info, io.BytesIO(members[name]))


def command_of(md: Optional[bytes], payload: dict) -> str:
    """The command a results Markdown names (``Command: `...` ``, or its ``made by`` comment), else the JSON's."""
    text = md.decode() if md else ""
    m = re.search(r"^Command: `([^`]+)`", text, re.M) or re.search(r"<!-- (?:made by: )?(.*?) -->", text)
    return m.group(1).strip() if m else payload.get("command", "")


def first_comment(md: Optional[bytes]) -> str:
    m = re.search(r"<!-- (.*?) -->", md.decode() if md else "", re.S)
    return m.group(1).strip() if m else ""


def runs_of(members: Dict[str, bytes]) -> List[Run]:
    stems: Dict[str, List[str]] = {}
    for name in members:
        stems.setdefault(name.split(".")[0], []).append(name)
    runs = []
    for stem, files in sorted(stems.items()):
        payload = json.loads(members[f"{stem}.json"]) if f"{stem}.json" in files else {}
        summary = payload.get("summary") if isinstance(payload.get("summary"), dict) else {}
        runs.append(Run(name=stem, files=tuple(sorted(files)), traffic=payload.get("traffic", ""),
                        summary={s: summary[s] for s in SPLITS if isinstance(summary.get(s), dict)},
                        command=command_of(members.get(f"{stem}.md"), payload),
                        note=first_comment(members.get(f"{stem}.md"))))
    return runs


def table_rows(table: Path) -> Dict[str, str]:
    """{run name: its row label} from the comparison table's Sources line (agents/coach/report.py)."""
    if not table.is_file():
        return {}
    from agents.coach.report import read_sources

    return {Path(p).name.split(".")[0]: label for label, p in read_sources(table.read_text()).items()}


def summary_markdown(runs: Sequence[Run], labels: Dict[str, str], options: Options) -> str:
    link = os.path.relpath(ROOT / options.archive, (ROOT / options.summary).parent)
    splits = [s for s in SPLITS if any(s in r.summary for r in runs)]

    def cell(run: Run, split: str) -> str:
        d = run.summary.get(split)
        if d is None:
            return ""
        return " / ".join(f"{d[k]['mean']:.1f}" for k in ("success_rate", "route_completion", "driving_score"))

    def seeds(run: Run) -> str:
        per = {tuple(d.get("seeds", [])) for d in run.summary.values()}
        return "; ".join(",".join(map(str, s)) for s in sorted(per))

    lines = ["<!-- made by: python tools/archive_results.py -->", "",
             "# Archived coach runs", "",
             f"The per-experiment result files of the coach runs are in "
             f"[`{Path(options.archive).name}`]({link}) (the `.json`, `.csv` and `.md` that "
             f"`benchmarks.leaderboard` wrote). What the runs found is in `docs/findings.md`. Read one with "
             f"`tar -xzOf {options.archive} NAME.md`; `python -m agents.coach.report table` reads a JSON in it as "
             f"`{options.archive}/NAME.json`. Most commands name coach files that are not in the tree (under the "
             f"ignored `runs/`, or the unshipped `agents/coach/checkpoints/variants/`, whose sha256s are in "
             f"`agents/coach/checkpoints/README.md`), so they record the run rather than rerun it.", "",
             "Means over the seeds; success % / RC % / DS per split (success = the paper's route completion, RC = "
             "its distance completion). 'table row': the run's row in `results/coach_vs_autopilot.md`.", "",
             "| run | table row | traffic | seeds | " + " | ".join(f"{s} success / RC / DS" for s in splits)
             + " | command (from its .md) |",
             "|---|---|---|---|" + "---|" * len(splits) + "---|"]
    other = []
    for run in runs:
        if not run.summary:
            other.append(run)
            continue
        lines.append(f"| {run.name} | {labels.get(run.name, '')} | {run.traffic} | {seeds(run)} | "
                     + " | ".join(cell(run, s) for s in splits) + f" | `{run.command}` |")
    if other:
        lines += ["", "Other archived files (not Leaderboard runs):", ""]
        lines += [f"- `{', '.join(r.files)}`: {r.note}" for r in other]
    return "\n".join(lines) + "\n"


def archive_results(options: Options) -> List[Run]:
    results, archive, summary = (ROOT / p for p in (options.results, options.archive, options.summary))  # relative: to the repo
    moving = sorted(p for p in results.iterdir() if p.is_file() and to_archive(p.name))
    members = {**read_members(archive), **{p.name: p.read_bytes() for p in moving}}
    if not members:
        raise ValueError(f"nothing to archive: no file of {results} matches {ARCHIVE} (minus {KEEP}), "
                         f"and {archive} does not exist")
    write_archive(members, archive)
    runs = runs_of(members)
    write_text(summary, summary_markdown(runs, table_rows(ROOT / options.table), options))
    if options.remove:
        for p in moving:
            p.unlink()
    print(f"{options.archive}: {len(members)} files of {len(runs)} runs ({len(moving)} moved from {options.results}"
          f"{'' if options.remove else ', left in place'}); {options.summary}")
    return runs


def main(argv: Optional[Sequence[str]] = None) -> None:
    archive_results(parse_config(Options, prog="tools/archive_results.py", description=__doc__.split("\n")[0],
                                 argv=argv))


if __name__ == "__main__":
    main()
