"""The coach's report: the coach vs autopilot table (from the benchmark JSONs) and the learning-curve PNG.

    python -m agents.coach.report table --coach results/coach_d4b_seed012.json \\
        --autopilot results/leaderboard_autopilot.json \\
        --extra-from results/coach_vs_autopilot.md --out results/coach_vs_autopilot.md
    python -m agents.coach.report curve --bc-log runs/coach_bc/bc_log.csv --ppo-tensorboard runs/coach_ppo/tensorboard \\
        --out docs/coach_learning_curve.png

Every number comes from the files named on the command line (which the output cites); none is typed in. A
results JSON can sit inside an archive: ``results/archive/coach_runs.tar.gz/coach_bc8_seed012.json`` is that member
of the archive ``tools/archive_results.py`` moved the per-experiment runs into.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from carlalite_env.atomic import atomic_path, is_temporary
from carlalite_env.cli import REQUIRED, option, parse_command
from carlalite_env.digest import file_sha256

# (summary key, column title, decimals)
TABLE_METRICS = (("success_rate", "success rate %", 1), ("route_completion", "RC %", 1), ("driving_score", "DS", 1),
                 ("infraction_penalty", "penalty", 3), ("collisions_vehicle_per_km", "coll. veh/km", 3),
                 ("collisions_pedestrian_per_km", "coll. ped/km", 3), ("collisions_layout_per_km", "coll. layout/km", 3),
                 ("red_light_per_km", "red light/km", 3), ("stop_infraction_per_km", "stop/km", 3),
                 ("route_dev_per_km", "route dev/km", 3), ("blocked_episodes", "blocked eps", 1))
QUALITY_BAR = {"route_completion": 95.0, "success_rate": 90.0, "driving_score": 85.0}  # GitHub issue 4


def comparison_table(results: Dict[str, dict], sources: Dict[str, str]) -> str:
    """Markdown: one row per (split, agent) from benchmarks.leaderboard JSON payloads, plus the quality bar."""
    splits = [s for s in ("train", "eval", "test") if any(s in r["summary"] for r in results.values())]
    lines = ["# Coach vs autopilot, offline Leaderboard (lite)", "",
             "Mean +- std over seeds (std 0.0 with one seed). Sources: "
             + "; ".join(f"{a}: `{p}` (`{results[a].get('command', '?')}`)" for a, p in sources.items()) + ".", "",
             "| split | agent | traffic | seeds | " + " | ".join(t for _, t, _ in TABLE_METRICS) + " | quality bar met |",
             "|---|---|---|---|" + "---|" * len(TABLE_METRICS) + "---|"]
    for split in splits:
        for agent, res in results.items():
            d = res["summary"].get(split)
            if d is None:
                continue
            cells = [f"{d[k]['mean']:.{p}f} +- {d[k]['std']:.{p}f}" for k, _, p in TABLE_METRICS]
            met = all(d[k]["mean"] >= bar for k, bar in QUALITY_BAR.items())
            lines.append(f"| {split} | {agent} | {res.get('traffic', '?')} | {len(d['seeds'])} | " + " | ".join(cells)
                         + f" | {'yes' if met else 'no'} |")
    lines += ["", "Quality bar (issue 4): " + ", ".join(f"{k} >= {v:g}" for k, v in QUALITY_BAR.items()) + "."]
    return "\n".join(lines)


def read_sources(table_md: str) -> Dict[str, str]:
    """{agent: results JSON} from the Sources line `comparison_table` wrote, in its order: a regenerated table
    can keep every row of the last one without retyping them."""
    import re

    line = next((ln for ln in table_md.splitlines() if "Sources: " in ln), "")
    return dict(re.findall(r"(?:Sources: |; )([\w.+-]+): `([^`]+)`", line))


ARCHIVE_SUFFIXES = (".tar.gz", ".tgz")


def load_result(path: str) -> dict:
    """A benchmarks.leaderboard JSON: a file, or ``ARCHIVE.tar.gz/MEMBER`` (a member of that archive)."""
    if Path(path).is_file():
        return json.loads(Path(path).read_text())
    parts = Path(path).parts
    for i in range(len(parts) - 1, 0, -1):
        archive, member = Path(*parts[:i]), "/".join(parts[i:])
        if archive.name.endswith(ARCHIVE_SUFFIXES) and archive.is_file():
            import tarfile

            with tarfile.open(archive, "r:gz") as tar:
                try:
                    return json.loads(tar.extractfile(member).read())
                except KeyError:
                    raise FileNotFoundError(f"{archive} has no member {member!r}") from None
    raise FileNotFoundError(f"no results file {path}: give a JSON file or ARCHIVE{ARCHIVE_SUFFIXES[0]}/MEMBER.json "
                            f"(archived coach runs: results/archive/coach_runs.tar.gz, listed in results/archive/coach_runs.md)")


def read_bc_log(path: Path) -> List[dict]:
    with open(path) as f:
        return [{k: (float(v) if k != "split" and v != "" else v) for k, v in row.items()} for row in csv.DictReader(f)]


def read_bc_progress(path: Path) -> List[dict]:
    """The running-mean lines ``epoch E step S nll=.. mode_mse=.. ... (T s)`` that ``bc fit`` prints."""
    import re

    rows = []
    for line in Path(path).read_text().splitlines():
        m = re.match(r"epoch (\d+) step (\d+) (.*) \((\d+) s\)$", line)
        if m:
            terms = dict(kv.split("=") for kv in m.group(3).split())
            rows.append({"epoch": int(m.group(1)), "step": int(m.group(2)), **{k: float(v) for k, v in terms.items()}})
    return rows


def read_scalars(tensorboard: Path, tags: Sequence[str]) -> Dict[str, List[tuple]]:
    """{tag: [(step, value), ...]} over all event files under ``tensorboard`` (resumed runs append)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: Dict[str, List[tuple]] = {t: [] for t in tags}
    for events in sorted(Path(tensorboard).rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in tags:
            if tag in acc.Tags()["scalars"]:
                out[tag] += [(e.step, e.value) for e in acc.Scalars(tag)]
    return {t: sorted(set(v)) for t, v in out.items()}


def learning_curve(*, bc_logs: Sequence[Path], ppo_tensorboard: Optional[Path], out: Path, title: str = "",
                   bc_stdouts: Sequence[Path] = ()) -> Path:
    """BC losses vs gradient steps (left; successive fits, e.g. DAgger rounds, one after the other) and PPO
    episode reward / route completion vs env steps (right; left out when there is no PPO log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if ppo_tensorboard else 1, figsize=(11, 4) if ppo_tensorboard else (6.5, 4),
                             squeeze=False)
    ax = axes[0, 0]
    offset = 0
    for i, bc_log in enumerate(bc_logs):
        rows = read_bc_log(bc_log)
        for split, style in (("train", "o"), ("val", "s")):
            r = [x for x in rows if x["split"] == split]
            if r:
                ax.plot([offset + x["step"] for x in r], [x["nll"] + x["mode_mse"] for x in r], style, ms=8,
                        color="C0" if split == "train" else "C1",
                        label=f"actor loss, {split} (start / end of epoch)" if i == 0 else None)
        progress = read_bc_progress(bc_stdouts[i]) if i < len(bc_stdouts) else []
        if progress:
            ax.plot([offset + x["step"] for x in progress], [x["nll"] + x["mode_mse"] for x in progress], "-", color="C0",
                    alpha=0.6, label="actor loss, train (running mean in the epoch)" if i == 0 else None)
        if i:
            ax.axvline(offset, color="grey", ls=":", label="the next fit starts from the last one's weights" if i == 1 else None)
        offset += int(max(x["step"] for x in rows))
    ax.set_xlabel("BC gradient steps (batch 256)")
    ax.set_ylabel("Beta NLL + mode MSE")
    ax.set_title("behaviour cloning from the autopilot")
    ax.legend(loc="lower left", fontsize=8)
    ax.grid(alpha=0.3)
    if not ppo_tensorboard:
        return _save_figure(fig, out, title)
    ax = axes[0, 1]
    scalars = read_scalars(ppo_tensorboard, ["rollout/ep_rew_mean", "rollout/route_completion"])
    rew, rc = scalars.get("rollout/ep_rew_mean", []), scalars.get("rollout/route_completion", [])
    if rew:
        ax.plot(*zip(*rew), "-o", color="C0", label="episode reward (mean)")
    ax.set_xlabel("PPO env steps (fine-tuning from BC)")
    ax.set_ylabel("episode reward", color="C0")
    ax.grid(alpha=0.3)
    if rc:
        ax2 = ax.twinx()
        ax2.plot(*zip(*rc), "-s", color="C1", label="route completion %")
        ax2.set_ylabel("route completion % (train mode)", color="C1")
    ax.set_title("PPO fine-tuning (train split, train-mode terminations)" if rew else "PPO fine-tuning: no log")
    return _save_figure(fig, out, title)


def _save_figure(fig, out: Path, title: str) -> Path:
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(out) as tmp:  # a reader never sees half a PNG
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return out


def provenance(*, coach_file: Path, bc_run: Path, ppo_run: Optional[Path], commands: Sequence[str], shipped: str,
               earlier_fits: Sequence[Path] = (), fit_stdouts: Sequence[Optional[Path]] = (),
               previous: Optional[Path] = None) -> dict:
    """What made the shipped coach, read from the run folders: commands, options, data, steps and wall times.

    fit_stdouts: each fit's printed log, in the order of earlier_fits then bc_run (None where there is none): its
    line "BC on N train frames, M val frames (K shards)" records what the fit read. previous: an earlier
    provenance JSON whose fits and demonstration passes came first (their logs may be overwritten since)."""
    import re

    def load(path: Path):
        return json.loads(path.read_text()) if path.is_file() else None

    def fit_summary(folder: Path) -> dict:
        rows = read_bc_log(folder / "bc_log.csv")
        train_rows = [r for r in rows if r["split"] == "train"]
        val_rows = [r for r in rows if r["split"] == "val"]
        return {"options": load(folder / "fit_options.json"), "gradient_steps": int(train_rows[-1]["step"]),
                "epochs_done": int(train_rows[-1]["epoch"]), "wall_s": train_rows[-1]["wall_s"],
                "train_loss_first_last": [train_rows[0]["loss"], train_rows[-1]["loss"]],
                "train_nll_first_last": [train_rows[0]["nll"], train_rows[-1]["nll"]],
                "train_mode_mse_first_last": [train_rows[0]["mode_mse"], train_rows[-1]["mode_mse"]],
                "val_nll_first_last": [val_rows[0]["nll"], val_rows[-1]["nll"]] if val_rows else None,
                "val_mode_mse_first_last": [val_rows[0]["mode_mse"], val_rows[-1]["mode_mse"]] if val_rows else None}

    passes = [{"options": load(o), "summary": {k: v for k, v in (load(o.with_name(o.name.replace("options", "summary"))) or {}).items()
                                                  if k != "episodes"}}
              for o in sorted(bc_run.glob("collect_options*.json"))]
    data = bc_run / "data"
    frames = sum(int(np.load(s / "actions.npy", mmap_mode="r").shape[0]) for s in data.iterdir()
                 if s.is_dir() and not is_temporary(s)) if data.is_dir() else None
    fits = [fit_summary(f) for f in [*earlier_fits, bc_run]]
    for fit, out in zip(fits, fit_stdouts):
        m = re.search(r"BC on (\d+) train frames, (\d+) val frames \((\d+) shards\)", out.read_text()) if out else None
        if m:
            fit["data"] = {"train_frames": int(m.group(1)), "val_frames": int(m.group(2)), "shards": int(m.group(3)),
                           "source": str(out)}
    if previous is not None:  # its fits and passes came first; its commands are passed again by the caller
        prev = json.loads(Path(previous).read_text())
        before = prev.get("behaviour_cloning", [])
        fits = [*(before if isinstance(before, list) else [before]), *fits]
        passes = [*prev.get("demonstrations", {}).get("passes", []), *passes]
    info = {
        "file": str(coach_file), "bytes": coach_file.stat().st_size,
        "sha256": file_sha256(coach_file), "shipped": shipped, "commands": list(commands),
        "demonstrations": {"passes": passes, "frames": frames},
        "behaviour_cloning": fits,  # in order; the last made the file
    }
    if ppo_run is not None and (ppo_run / "options.json").is_file():
        scalars = read_scalars(ppo_run / "tensorboard", ["time/overall_steps_per_s", "rollout/ep_rew_mean"])
        sps = scalars["time/overall_steps_per_s"]
        info["ppo_fine_tuning"] = {"options": load(ppo_run / "options.json"),
                                   "env_steps": sps[-1][0] if sps else 0,
                                   "overall_steps_per_s_last": sps[-1][1] if sps else None,
                                   "ep_rew_mean_first_last": ([scalars["rollout/ep_rew_mean"][0][1],
                                                               scalars["rollout/ep_rew_mean"][-1][1]]
                                                              if scalars["rollout/ep_rew_mean"] else None)}
    return info


@dataclass(frozen=True, kw_only=True)
class TableOptions:
    coach: str = option(REQUIRED, "the coach's results JSON (results/<name>.json)")
    autopilot: str = option(REQUIRED, "the autopilot's results JSON")
    extra: tuple[str, ...] = option((), "more rows as NAME=PATH (a JSON, or ARCHIVE.tar.gz/MEMBER.json; e.g. "
                                        "coach_bc_only=...json)")
    extra_from: Optional[str] = option(None, "an earlier table (Markdown) whose rows stay, after --extra's and without "
                                             "its coach/autopilot")
    out: Optional[str] = option(None, "also write the table here (Markdown)")


@dataclass(frozen=True, kw_only=True)
class CurveOptions:
    bc_log: tuple[str, ...] = option(REQUIRED, "bc_log.csv of each agents.coach.bc fit, in order")
    ppo_tensorboard: Optional[str] = option(None, "the PPO run's tensorboard/ folder (optional)")
    out: str = option("docs/coach_learning_curve.png", "the PNG to write")
    title: str = option("", "the figure's title")
    bc_stdout: tuple[str, ...] = option((), "each fit's printed log (same order), for running losses")


@dataclass(frozen=True, kw_only=True)
class ProvenanceOptions:
    coach_file: str = option("agents/coach/checkpoints/coach.zip", "the coach file described")
    bc_run: str = option("runs/coach_bc", "the last BC fit's run folder")
    ppo_run: Optional[str] = option(None, "the PPO run folder, if PPO fine-tuned it")
    shipped: str = option(REQUIRED, "which policy the coach file holds and why (one line)")
    commands: tuple[str, ...] = option(REQUIRED, "the commands that made it, in order")
    out: str = option("agents/coach/checkpoints/coach_provenance.json", "the JSON to write")
    earlier_fits: tuple[str, ...] = option((), "folders with the bc_log.csv / fit_options.json of earlier rounds")
    fit_stdouts: tuple[str, ...] = option((), "each fit's printed log (earlier fits, then --bc-run), for the data it "
                                              "read")
    previous: Optional[str] = option(None, "an earlier provenance JSON whose fits came first")


COMMANDS = {"table": (TableOptions, "coach vs autopilot Markdown table from benchmarks.leaderboard JSONs"),
            "curve": (CurveOptions, "learning-curve PNG from the BC CSV log and PPO TensorBoard events"),
            "provenance": (ProvenanceOptions, "JSON of what made the shipped coach (commands, options, steps, wall times)")}


def main(argv: Optional[Sequence[str]] = None):
    command, args = parse_command(COMMANDS, prog="python -m agents.coach.report", description=__doc__, argv=argv)
    if command == "provenance":
        info = provenance(coach_file=Path(args.coach_file), bc_run=Path(args.bc_run),
                          ppo_run=args.ppo_run and Path(args.ppo_run), commands=args.commands, shipped=args.shipped,
                          earlier_fits=[Path(f) for f in args.earlier_fits],
                          fit_stdouts=[Path(f) for f in args.fit_stdouts], previous=args.previous and Path(args.previous))
        Path(args.out).write_text(json.dumps(info, indent=1) + "\n")
        print(json.dumps(info, indent=1))
        return
    if command == "table":
        extras = dict(e.split("=", 1) for e in args.extra)
        if args.extra_from:  # the earlier rows, except those now given again (by name or by file)
            given = {args.coach, args.autopilot, *extras.values()}
            extras.update({a: p for a, p in read_sources(Path(args.extra_from).read_text()).items()
                           if a not in ("coach", "autopilot") and a not in extras and p not in given})
        sources = {"coach": args.coach, **extras, "autopilot": args.autopilot}
        results = {a: load_result(p) for a, p in sources.items()}
        md = comparison_table(results, sources)
        print(md)
        if args.out:
            Path(args.out).write_text(f"<!-- made by: python -m agents.coach.report table (see Sources) -->\n\n{md}\n")
    else:
        print(learning_curve(bc_logs=[Path(p) for p in args.bc_log], out=Path(args.out), title=args.title,
                             ppo_tensorboard=args.ppo_tensorboard and Path(args.ppo_tensorboard),
                             bc_stdouts=[Path(p) for p in args.bc_stdout]))


if __name__ == "__main__":
    main()
