"""The coach's learning curve: Leaderboard numbers on a fixed set of train routes against env steps.

``CoachTrainOptions.eval_every`` turns it on (agents/coach/train.py). At the start of a run, at the first update
boundary past each multiple of eval_every env steps, and at the end, ``LearningCurve`` drives the current policy
deterministically over ``eval_routes`` (one episode a route, seeds fixed, under the Leaderboard's rules: mode
"eval"), appends a row to OUT/curve.csv and redraws OUT/curve.png. A row holds the routes' success %, driving score
and route completion (means), their infractions (counts), and over the rollout the update learnt from: the mean of
each reward term a step (the env's info["reward_terms"]), the mean episode return and how its episodes ended
(``ends_<reason>``: the env's info["termination"]). agents/ does not import benchmarks/, so this is a small loop of
its own over the env's info["metrics"] (carlalite_env/metrics.py), the numbers benchmarks/leaderboard.py averages.

curve.csv is only ever appended to (rewritten whole and atomically each time). A resumed run evaluates again the
steps after its checkpoint, and ``read_curve`` lets those rows replace the killed run's.

    python tools/coach_curve.py runs/coach_ft/curve.csv --out docs/coach_ppo_curve.png
"""
from __future__ import annotations

import csv
import io
import math
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from carlalite_env.atomic import atomic_path, write_text

# One short train route per junction kind (turn @ the approach's control), from ``junction_kinds``:
# left: signal, stop, none; right: signal, stop, none; straight: signal, stop (no short route has an uncontrolled
# straight: Town04-train-00 does, at 1.2 km); 2.8 km in all, over the four train towns.
EVAL_ROUTES = ("Town01-train-01", "Town01-train-05", "Town03-train-13", "Town04-train-04", "Town04-train-06",
               "Town06-train-07")
SUMMARY_FIELDS = ("num_timesteps", "episodes", "success", "driving_score", "route_completion")
NOT_TERMS = ("term_v_desired",)  # info["reward_terms"] also reports the desired speed [m/s]: in the CSV, not the plot


def junction_kinds(route_id: str) -> Counter:
    """The junctions a route crosses, as "turn@control" (turn: left/right/straight/follow; control of the lane
    entering the junction: signal/stop/none), counted."""
    from carlalite_env import load_town
    from carlalite_env.world.routes import all_routes

    routes = all_routes()
    if route_id not in routes:
        raise ValueError(f"unknown route {route_id!r}; valid: {', '.join(routes)}")
    spec = routes[route_id]
    town = load_town(spec.town)
    lanes = [town.lanes[town.lane_by_id(i)] for i in spec.lanes]
    return Counter(f"{ln.turn}@{prev.control}" for prev, ln in zip(lanes, lanes[1:]) if ln.kind == "connector")


def drive_routes(policy, env, routes: Sequence[str], *, seed: int) -> Dict[str, float]:
    """One deterministic episode per route (route j resets with seed + j): success % and the means of driving score
    and route completion, plus each infraction's count over the routes (``inf_<name>``)."""
    per_route, infractions = [], Counter()
    for j, route in enumerate(routes):
        obs, _ = env.reset(seed=seed + j, options={"route": route})
        done = False
        while not done:
            action, _ = policy.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        if "metrics" not in info:
            raise KeyError(f"the env's info has no 'metrics' (LeaderboardLite's info['metrics'], "
                           f"carlalite_env/metrics.py); it has {sorted(info)}")
        m = info["metrics"]
        per_route.append((float(m["success"]), float(m["driving_score"]), float(m["route_completion"])))
        infractions.update({f"inf_{k}": int(v) for k, v in m.get("infractions", {}).items()})
    success, ds, rc = np.mean(per_route, axis=0) if per_route else (math.nan,) * 3
    return {"episodes": len(per_route), "success": 100.0 * success, "driving_score": ds, "route_completion": rc,
            **dict(sorted(infractions.items()))}


def _rows_of(path: Path) -> List[Dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def append_row(path: Path, row: Dict[str, float]) -> None:
    """Add ``row`` under the rows ``path`` holds (the header grows to the union of the keys, in first-seen order)."""
    rows = [*_rows_of(path), {k: f"{v:.6g}" if isinstance(v, float) else str(v) for k, v in row.items()}]
    fields = list(dict.fromkeys(k for r in rows for k in r))
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=fields, restval="")
    writer.writeheader()
    writer.writerows(rows)
    write_text(path, text.getvalue())


def read_curve(path) -> List[Dict[str, float]]:
    """curve.csv's rows as floats (blank: nan), in step order. A row at step t replaces the earlier rows at t and
    after: those of a run that was killed and resumed from an earlier checkpoint."""
    rows: List[Dict[str, float]] = []
    for raw in _rows_of(Path(path)):
        try:
            row = {k: float(v) if v not in ("", None) else math.nan for k, v in raw.items()}
        except ValueError:
            continue
        rows = [r for r in rows if r["num_timesteps"] < row["num_timesteps"]]
        rows.append(row)
    return rows


def plot_curve(rows: Sequence[Dict[str, float]], png, *, title: str = "") -> Path:
    """Two panels against env steps: success %, DS and RC of the eval routes; the rollout's mean reward terms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["num_timesteps"] for r in rows], float)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for key, label in (("success", "success %"), ("driving_score", "driving score"),
                       ("route_completion", "route completion %")):
        top.plot(steps, [r.get(key, math.nan) for r in rows], marker="o", label=label)
    n = int(rows[-1]["episodes"]) if rows and not math.isnan(rows[-1].get("episodes", math.nan)) else 0
    top.set_ylabel(f"eval routes ({n}, deterministic)")
    top.set_ylim(-2, 102)
    top.legend(loc="best")
    top.grid(alpha=0.3)
    terms = [k for k in dict.fromkeys(k for r in rows for k in r) if k.startswith("term_") and k not in NOT_TERMS]
    for key in terms:
        bottom.plot(steps, [r.get(key, math.nan) for r in rows], marker=".", label=key[len("term_"):])
    bottom.set_ylabel("rollout: mean reward term per step")
    bottom.set_xlabel("env steps")
    if terms:
        bottom.legend(loc="best", fontsize="small")
    bottom.grid(alpha=0.3)
    fig.suptitle(title or "coach learning curve")
    fig.tight_layout()
    png = Path(png)
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return png


class LearningCurve(BaseCallback):
    """Evaluates on ``routes`` at the start, at the first update boundary past each multiple of ``every`` env steps
    and at the end; writes OUT/curve.csv, OUT/curve.png and TensorBoard's eval/success, eval/driving_score,
    eval/route_completion, time/eval_s. Put it after the callbacks that read the update's logged values: it dumps the
    logger, so that the eval values land at their own step (the update's pending train/ values go with them). The
    seconds it spends add up in ``model.eval_seconds`` (wall, CPU of this process), which the trainer's rates leave out.

    :param make_env: builds the evaluation env (Leaderboard rules), once, at the first evaluation.
    :param save_policies: also write the policy of each point as a coach file, OUT/curve_policies/step_N.zip, so
        that the curve's best point can be scored and shipped, not only its last.
    """

    def __init__(self, *, out: Path, every: int, routes: Sequence[str], seed: int, make_env: Callable,
                 save_policies: bool = False):
        super().__init__()
        if every < 1:
            raise ValueError(f"every must be >= 1 env steps, got {every}")
        self.out, self.every, self.routes, self.seed, self.make_env = Path(out), every, tuple(routes), seed, make_env
        self.csv, self.png = self.out / "curve.csv", self.out / "curve.png"
        self.save_policies = save_policies
        self.env = None
        self.last: Optional[int] = None
        self._reset_rollout()

    def _reset_rollout(self) -> None:
        self.term_sums: Dict[str, float] = {}
        self.term_steps = 0
        self.ends: Counter = Counter()

    def _on_training_start(self) -> None:
        now = self.model.num_timesteps
        self.last = max((int(r["num_timesteps"]) for r in read_curve(self.csv) if r["num_timesteps"] <= now),
                        default=None)
        if self.last is None:
            self.evaluate()  # the starting policy: the curve's first point

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps // self.every > self.last // self.every:
            self.evaluate()
        self._reset_rollout()

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            terms = info.get("reward_terms") or {}
            for name, value in terms.items():
                self.term_sums[name] = self.term_sums.get(name, 0.0) + float(value)
            self.term_steps += bool(terms)
            if done:
                self.ends[f"ends_{info.get('termination') or 'unknown'}"] += 1
        return True

    def _on_training_end(self) -> None:
        if self.last != self.model.num_timesteps:
            self.evaluate()
        if self.env is not None:
            self.env.close()
            self.env = None

    def evaluate(self) -> Dict[str, float]:
        wall, cpu = time.perf_counter(), time.process_time()
        if self.env is None:
            self.env = self.make_env()
        step = int(self.model.num_timesteps)
        row = {"num_timesteps": step, **drive_routes(self.model.policy, self.env, self.routes, seed=self.seed)}
        if self.term_steps:
            row.update({f"term_{k}": v / self.term_steps for k, v in self.term_sums.items()})
        returns = [ep["r"] for ep in self.model.ep_info_buffer or []]
        if returns and step:
            row["ep_rew_mean"] = float(np.mean(returns))
        row.update(sorted(self.ends.items()))
        append_row(self.csv, row)
        if self.save_policies:
            from agents.coach.coach_file import save_coach_file

            save_coach_file(self.model.policy, self.out / "curve_policies" / f"step_{step:09d}.zip")
        plot_curve(read_curve(self.csv), self.png, title=f"{self.out}: {len(self.routes)} train routes")
        for key in SUMMARY_FIELDS[2:]:
            self.logger.record(f"eval/{key}", row[key])
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        self.logger.record("time/eval_s", wall)
        self.logger.dump(step)
        spent = getattr(self.model, "eval_seconds", (0.0, 0.0))
        self.model.eval_seconds = (spent[0] + wall, spent[1] + cpu)
        self.last = step
        print(f"learning curve at {step} env steps: success {row['success']:.1f} %, DS {row['driving_score']:.1f}, "
              f"RC {row['route_completion']:.1f} ({self.csv})")
        return row
