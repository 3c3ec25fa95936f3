"""The offline Leaderboard (lite): run an agent over every route of a split, for several seeds, and report the
Leaderboard metrics (README "Metrics") the way the paper names them.

    python -m benchmarks.leaderboard --agent autopilot --splits train test --seeds 0 1 2
    python -m benchmarks.leaderboard --agent cilrs:runs/cilrs_dino/agents/round_05/agent.pt --out runs/leaderboard/dino
writes into the run folder --out (default results/ for the autopilot and the coach, as their documented
commands; runs/leaderboard/<name> for a CILRS agent):
- <name>.episodes.jsonl  one row per finished (split, route, seed) episode, appended (and flushed) as it ends;
                         a rerun of the same command resumes from it and only runs the missing episodes;
- <name>.{json,csv,md}   once every episode is in: the rows, and a summary per split with mean +- std over
                         seeds of
  - success rate [%]        (the paper's "route completion": routes fully completed)
  - RC [%]                  (the paper's "distance completion": route distance completed, mean over routes)
  - driving score DS, infraction penalty, infractions per km by type
  - NPC-NPC collisions per km and blocked episodes (checks that the traffic itself is sane)
Agents: autopilot | coach[:path] (agents.load_coach) | cilrs:path. Episodes run in worker processes
(benchmarks/evaluation.py); a CILRS agent drives --episodes-per-worker episodes per worker on one batched
forward per step. --routes N takes N routes of each split spread over its towns in proportion. --routes-file PATH
scores a user's route file (docs/routes.md) beside them, as a table row of its own:

    python -m benchmarks.leaderboard --routes-file examples/routes/my_routes.json --splits train --routes 4
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np

from agents.hardware import PRECISION_CHOICES, check_precision, resolve_precision
from benchmarks.evaluation import AGENT_CHOICES, BACKENDS, INFRACTION_KEYS, EpisodeJob, run_episodes
from benchmarks.results_io import RESULTS, write_results
from carlalite_env import cli
from carlalite_env.atomic import atomic_path
from carlalite_env.cli import option
from carlalite_env.config import DEFAULT_CONFIG, TRAFFIC
from carlalite_env.digest import file_sha256
from carlalite_env.progress import progress_bar

__all__ = ["INFRACTION_KEYS", "LeaderboardOptions", "benchmark_weather", "run_leaderboard", "stratified_routes"]

PROG = "python -m benchmarks.leaderboard"
SPLITS = ("train", "eval", "test")
TRAFFIC_CHOICES = tuple(TRAFFIC)
SPLIT_WEATHER_NOTE = {"train": "train towns/routes, train weathers", "eval": "train routes, eval weathers",
                      "test": "test towns/routes, test weathers"}


@dataclass(frozen=True)
class LeaderboardOptions:
    """Options of python -m benchmarks.leaderboard (each field's help is its --flag's)."""

    agent: str = option("autopilot", AGENT_CHOICES)
    splits: tuple[str, ...] = option(("train", "test"), "splits to run", choices=SPLITS)
    seeds: tuple[int, ...] = option((0, 1, 2), "env reset seeds (the paper uses 3)")
    traffic: str = option(DEFAULT_CONFIG["traffic"], "traffic density", choices=TRAFFIC_CHOICES)
    routes: Optional[int] = option(None, "N routes of each split, spread over its towns in proportion (a quick look; "
                                       "None: all)")
    route_ids: Optional[tuple[str, ...]] = option(None, "these route ids instead of --routes, each driven in the "
                                                        "splits that hold it (eval holds the train routes)")
    workers: int = option(os.cpu_count() or 1, "worker processes (0: this process)")
    episodes_per_worker: int = option(8, "episodes a worker drives at once on one batched forward (agents with "
                                       "act_batch: CILRS); the others drive one at a time")
    backend: str = option("processes", "who runs the workers: processes (multiprocessing on the local machine) or ray "
                                       "(Ray actors on the cluster ray.init finds, else a local one; the ray extra)",
                          choices=BACKENDS)
    max_episode_steps: Optional[int] = option(None, "cap on an episode's env steps (a quick look; it changes the "
                                                  "results; None: the Leaderboard's own ends only)")
    max_episodes: Optional[int] = option(None, "run at most N new episodes now, then stop; rerunning resumes")
    routes_file: Optional[str] = option(None, "a route file (docs/routes.md) whose routes are driven with the same "
                                              "seeds and scored in a row of their own (each under its own weather, "
                                              "else its split tag's cycle); None: the benchmark's routes only")
    precision: str = option("fp32", "f_E's arithmetic for a cilrs agent (benchmarks.evaluation.CILRSPolicy): bf16 "
                                    "is ~2x fp32 on CPUs with bf16 units and several times slower without them; "
                                    "auto: bf16 where the CPU's flags name such units or the GPU supports it "
                                    "(agents/hardware.py)", choices=PRECISION_CHOICES)
    device: str = option("cpu", "where a cilrs agent's network runs", choices=("cpu", "cuda"))
    name: Optional[str] = option(None, "results file stem (None: leaderboard_<agent>)")
    out: Optional[str] = option(None, "run folder (None: results/ for autopilot/coach, "
                                    "runs/leaderboard/<name> otherwise)")

    def __post_init__(self):
        object.__setattr__(self, "splits", tuple(self.splits))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        if self.route_ids is not None:
            object.__setattr__(self, "route_ids", tuple(self.route_ids))
        bad = [s for s in self.splits if s not in SPLITS]
        if bad or not self.splits:
            raise ValueError(f"splits {list(self.splits)}; valid: {list(SPLITS)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r}; valid: {list(BACKENDS)}")
        if self.traffic not in TRAFFIC_CHOICES:
            raise ValueError(f"traffic {self.traffic!r}; valid: {list(TRAFFIC_CHOICES)}")
        if not self.seeds:
            raise ValueError("seeds: give at least one")
        check_precision(self.precision)
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device {self.device!r}; valid: ['cpu', 'cuda']")
        for k, low in (("routes", 1), ("max_episode_steps", 1), ("max_episodes", 0)):
            v = getattr(self, k)
            if v is not None and v < low:
                raise ValueError(f"{k} must be >= {low} (or left out), got {v}")
        if self.workers < 0 or self.episodes_per_worker < 1:
            raise ValueError(f"workers must be >= 0 and episodes_per_worker >= 1, got {self.workers}, "
                             f"{self.episodes_per_worker}")

    @property
    def stem(self) -> str:
        return self.name or "leaderboard_" + self.agent.split(":")[0]

    @property
    def out_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        return RESULTS if self.agent.split(":")[0] in ("autopilot", "coach") else Path("runs/leaderboard") / self.stem


# ------------------------------------------------------------------------------------------------ jobs

def benchmark_weather(split: str, route: str, seed: int) -> str:
    """The weather of (route, seed) in this benchmark: the split's weathers cycle over routes and seeds."""
    from carlalite_env.sensors.weather import SPLIT_WEATHERS

    ws = SPLIT_WEATHERS[split]
    return ws[(seed + sum(map(ord, route))) % len(ws)]


def stratified_routes(split: str, n: Optional[int] = None) -> list[str]:
    """N route ids of ``split`` spread over its towns in proportion to their route counts (all if n is None).

    Deterministic: the k-th route of a town with m routes is ranked at (k + 0.5) / m (ties in town order), a
    weighted round-robin, so any N takes the first routes of each town in the towns' shares (train N=4: one
    route of each of Town01/03/04/06; N=5 adds Town03's second, Town03 having 20 of the 50 routes).
    """
    from carlalite_env.world.routes import routes_of_split

    specs = routes_of_split(split)
    if n is None or n >= len(specs):
        return [r.id for r in specs]
    towns = sorted({r.town for r in specs})
    by_town = {t: [r.id for r in specs if r.town == t] for t in towns}
    ranked = sorted(((k + 0.5) / len(by_town[t]), ti, rid) for ti, t in enumerate(towns) for k, rid in enumerate(by_town[t]))
    chosen = {rid for _, _, rid in ranked[:n]}
    return [r.id for r in specs if r.id in chosen]


def subset_note(split: str, routes: list[str]) -> str:
    """'all 26 routes' or '8 of 50 routes, town-stratified (Town01 2, ...)'."""
    from carlalite_env.world.routes import all_routes, routes_of_split

    total = len(routes_of_split(split))
    if len(routes) == total:
        return f"all {total} routes"
    towns = [all_routes()[r].town for r in routes]
    counts = ", ".join(f"{t} {towns.count(t)}" for t in sorted(set(towns)))
    return f"{len(routes)} of {total} routes, town-stratified ({counts})"


def make_jobs(opts: LeaderboardOptions) -> tuple[list[EpisodeJob], dict]:
    """The (split, route, seed) episodes of a run, and the route ids per split (and per --routes-file row)."""
    routes = {split: stratified_routes(split, opts.routes) if opts.route_ids is None
              else [r for r in opts.route_ids if r in set(stratified_routes(split))] for split in opts.splits}
    empty = [s for s in opts.splits if not routes[s]]
    if opts.route_ids is not None and empty:
        raise ValueError(f"route_ids {list(opts.route_ids)} hold no route of split(s) {empty}; give routes of every "
                         f"split in {list(opts.splits)}")
    jobs = [EpisodeJob(split=split, route=r, seed=s, weather=benchmark_weather(split, r, s), traffic=opts.traffic,
                       max_episode_steps=opts.max_episode_steps)
            for split in opts.splits for s in opts.seeds for r in routes[split]]
    if opts.routes_file is not None:
        from carlalite_env.world.route_file import load_route_file

        specs = load_route_file(opts.routes_file)
        routes[routes_file_row(opts.routes_file)] = list(specs)
        jobs += [EpisodeJob(split=spec.split, route=rid, seed=s, traffic=opts.traffic,
                            weather=spec.weather or benchmark_weather(spec.split, rid, s),
                            max_episode_steps=opts.max_episode_steps, routes_file=str(opts.routes_file))
                 for s in opts.seeds for rid, spec in specs.items()]
    return jobs, routes


def routes_file_row(path) -> str:
    """The table row of a --routes-file's routes: the file's name."""
    return Path(path).name


def agent_policy(opts: LeaderboardOptions) -> tuple:
    """What drives ``opts.agent`` (its name, or a CILRSPolicy factory at the resolved precision and device) and
    what that adds to the episode log's header (nothing at fp32 on the CPU, so older logs resume)."""
    kind, _, path = opts.agent.partition(":")
    precision = resolve_precision(opts.precision, device=opts.device)
    if kind != "cilrs" or (precision == "fp32" and opts.device == "cpu"):
        return opts.agent, {}
    from benchmarks.evaluation import CILRSPolicy

    extra = {"precision": precision, **({"device": opts.device} if opts.device != "cpu" else {})}
    return functools.partial(CILRSPolicy, path=path, precision=precision, device=opts.device), extra


# ------------------------------------------------------------------------------------------------ episode log

def agent_fingerprint(agent: str) -> Optional[str]:
    """sha256 of the agent's file (None for the autopilot): a resumed run must score the same weights."""
    kind, _, path = agent.partition(":")
    if kind == "autopilot":
        return None
    if kind == "coach" and not path:
        from agents.coach.coach import DEFAULT_COACH_PATH

        path = str(DEFAULT_COACH_PATH)
    p = Path(path)
    return file_sha256(p) if p.is_file() else None


class EpisodeLog:
    """``<name>.episodes.jsonl``: a header line (what produced the rows), then one JSON row per episode."""

    def __init__(self, path: Path, header: dict):
        self.path = path
        self.rows: dict[tuple, dict] = {}
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_file():
            self._resume(header)
        else:
            self._rewrite(header)

    def _resume(self, header: dict):
        text = self.path.read_text()
        lines = text.split("\n")
        complete, tail = lines[:-1], lines[-1]  # a kill mid-write leaves a last line without its newline
        if not complete:
            self._rewrite(header)
            return
        old = json.loads(complete[0]).get("header")
        if old != header:
            raise ValueError(f"{self.path} holds episodes of another run ({old}); this command is {header}. "
                             f"Give another --out or --name, or delete the file to start over")
        for i, line in enumerate(complete[1:], start=2):
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{self.path} line {i} is not JSON ({e}); fix or delete the file") from e
            self.rows.setdefault((row["split"], row["route"], row["seed"]), row)
        if tail:  # drop the torn line so the next row starts on a line of its own
            self._rewrite(header)

    def _rewrite(self, header: dict):
        with atomic_path(self.path) as tmp, open(tmp, "w") as f:
            f.write(json.dumps({"header": header}) + "\n")
            for row in self.rows.values():
                f.write(json.dumps(row) + "\n")

    def append(self, row: dict):
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.rows.setdefault((row["split"], row["route"], row["seed"]), row)


# ------------------------------------------------------------------------------------------------ tables

def summarise(rows, split: Optional[str]):
    """Mean +- std over seeds of per-seed split means (as the paper's tables); split None: all the rows."""
    rs = [r for r in rows if split is None or r["split"] == split]
    seeds = sorted({r["seed"] for r in rs})
    per_seed = []
    for s in seeds:
        x = [r for r in rs if r["seed"] == s]
        km = sum(r["distance_km"] for r in x)
        d = {"success_rate": 100.0 * np.mean([r["success"] for r in x]),
             "route_completion": np.mean([r["route_completion"] for r in x]),
             "driving_score": np.mean([r["driving_score"] for r in x]),
             "infraction_penalty": np.mean([r["infraction_penalty"] for r in x]),
             "npc_collisions_per_km": sum(r["npc_collisions"] for r in x) / max(sum(r["npc_km"] for r in x), 1e-9),
             "blocked_episodes": sum(r["vehicle_blocked"] for r in x), "km": km, "routes": len(x)}
        for k in INFRACTION_KEYS:
            d[f"{k}_per_km"] = sum(r[k] for r in x) / max(km, 1e-9)
        per_seed.append(d)
    keys = per_seed[0].keys()
    return {k: {"mean": float(np.mean([p[k] for p in per_seed])), "std": float(np.std([p[k] for p in per_seed]))}
            for k in keys} | {"seeds": seeds}


def markdown(agent, traffic, summ):
    lines = [f"# Offline Leaderboard (lite): {agent}, {traffic} traffic", "",
             "Success rate = the paper's *route completion* (routes fully completed); RC = the paper's *distance "
             "completion* (mean % of route distance); DS = RC x infraction penalty (Leaderboard 1.0). "
             "Mean +- std over seeds.", "",
             "| split | routes | seeds | success rate % | RC % | DS | penalty | coll. ped/km | coll. veh/km | "
             "coll. layout/km | red light/km | stop/km | route dev/km | blocked eps | NPC-NPC coll per NPC-km |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(d, k, p=1):
        return f"{d[k]['mean']:.{p}f} +- {d[k]['std']:.{p}f}"

    for split, d in summ.items():
        note = SPLIT_WEATHER_NOTE.get(split, "routes file; each route's weather, else its split tag's")
        lines.append(f"| {split} ({note}) | {int(d['routes']['mean'])} | {len(d['seeds'])} | "
                     f"{f(d, 'success_rate')} | {f(d, 'route_completion')} | {f(d, 'driving_score')} | "
                     f"{f(d, 'infraction_penalty', 3)} | {f(d, 'collisions_pedestrian_per_km', 3)} | "
                     f"{f(d, 'collisions_vehicle_per_km', 3)} | {f(d, 'collisions_layout_per_km', 3)} | "
                     f"{f(d, 'red_light_per_km', 3)} | {f(d, 'stop_infraction_per_km', 3)} | "
                     f"{f(d, 'route_dev_per_km', 3)} | {f(d, 'blocked_episodes', 1)} | "
                     f"{f(d, 'npc_collisions_per_km', 3)} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ run

def run_leaderboard(opts: LeaderboardOptions, *, log=print, on_episode=None) -> Optional[dict]:
    """Run (or resume) the episodes of ``opts`` in its run folder; once all are in, write the tables and return
    the JSON payload (None while episodes are missing, after a --max-episodes stop). ``on_episode(row)`` runs
    after each new row is on disk (the study copies its rows to an archive as they come)."""
    jobs, routes = make_jobs(opts)
    policy, extra = agent_policy(opts)
    header = {"agent": opts.agent, "agent_sha256": agent_fingerprint(opts.agent), "traffic": opts.traffic,
              "max_episode_steps": opts.max_episode_steps, **extra}
    user_row = routes_file_row(opts.routes_file) if opts.routes_file is not None else None
    if user_row:  # a resumed run must drive the same route file
        header["routes_file"] = {"path": str(opts.routes_file), "sha256": file_sha256(opts.routes_file)}
    out = opts.out_dir
    episodes = EpisodeLog(out / f"{opts.stem}.episodes.jsonl", header)
    pending = [j for j in jobs if j.key not in episodes.rows]
    resumed = len(jobs) - len(pending)
    if resumed:
        log(f"resuming {episodes.path}: {resumed} of {len(jobs)} episodes already done")
    todo = pending if opts.max_episodes is None else pending[:opts.max_episodes]
    t0 = time.time()
    progress = progress_bar(total=len(todo), unit="episode", smoothing=0.0)
    say = getattr(progress, "write", log)  # tqdm.write keeps its bar below the episode lines
    for i, row in enumerate(run_episodes(policy, todo, workers=opts.workers, backend=opts.backend,
                                         episodes_per_worker=opts.episodes_per_worker)):
        episodes.append(row)
        if on_episode is not None:
            on_episode(row)
        progress.update(1)
        say(f"[{resumed + i + 1}/{len(jobs)}] {row['split']} {row['route']} seed {row['seed']}: "
                              f"RC {row['route_completion']} DS {row['driving_score']} {row['termination']}")
    progress.close()
    missing = len(pending) - len(todo)
    if missing:
        log(f"stopped after {len(todo)} new episodes (--max-episodes); {missing} left: rerun the same command")
        return None
    keys = {j.key for j in jobs}
    rows = sorted((r for k, r in episodes.rows.items() if k in keys), key=lambda r: (r["split"], r["route"], r["seed"]))
    user = set(routes.get(user_row, ()))
    summ = {s: summarise([r for r in rows if r["route"] not in user], s) for s in opts.splits}
    notes = [f"- {s}: {subset_note(s, routes[s])}" for s in opts.splits]
    if user_row:
        summ[user_row] = summarise([r for r in rows if r["route"] in user], None)
        towns = [r["town"] for r in rows if r["route"] in user and r["seed"] == opts.seeds[0]]
        notes.append(f"- {user_row}: {len(user)} routes of `{opts.routes_file}` "
                     f"({', '.join(f'{t} {towns.count(t)}' for t in sorted(set(towns)))})")
    if opts.max_episode_steps is not None:
        notes.append(f"- episodes capped at {opts.max_episode_steps} env steps (a quick look, not the Leaderboard)")
    md = (markdown(opts.agent, opts.traffic, summ) + "\n\nRoutes:\n" + "\n".join(notes)
          + f"\n\nWall time: {time.time() - t0:.0f} s with {opts.workers} workers, {opts.episodes_per_worker} episodes "
            f"per worker for batched agents (this invocation ran {len(todo)} episodes; {resumed} came from "
            f"`{episodes.path.name}`).")
    payload = {"agent": opts.agent, "agent_sha256": header["agent_sha256"], "traffic": opts.traffic,
               "max_episode_steps": opts.max_episode_steps, "routes": routes,
               "routes_note": {s: subset_note(s, routes[s]) for s in opts.splits}, "summary": summ}
    if opts.agent.startswith("cilrs:"):
        payload["precision"] = extra.get("precision", "fp32")
    if user_row:
        payload["routes_file"] = header["routes_file"]
    write_results(opts.stem, payload, md, rows, out_dir=out)
    log(md)
    return payload


# ------------------------------------------------------------------------------------------------ CLI

def build_parser() -> argparse.ArgumentParser:
    return cli.build_parser(LeaderboardOptions, prog=PROG, description=__doc__)


def parse_options(argv=None) -> LeaderboardOptions:
    return cli.parse_config(LeaderboardOptions, prog=PROG, description=__doc__, argv=argv)


def main(argv=None):
    run_leaderboard(parse_options(argv))


if __name__ == "__main__":
    main()
