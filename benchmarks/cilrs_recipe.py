"""A CILRS recipe that drives, staged and resumable: coach demonstrations on whole train routes with recovery
noise, a frozen pre-trained f_E whose un-pooled map is cached once per frame, a spatial head trained on it, and
DAgger rounds with the coach correcting the agent; each rung of the ablation ladder is a set of overrides.

    python -m benchmarks.cilrs_recipe run --out runs/recipe                        # all stages (resumes)
    python -m benchmarks.cilrs_recipe run --out runs/recipe --set rounds=0         # a rung: overrides
    python -m benchmarks.cilrs_recipe eval --agent runs/recipe/agents/round_03/agent.pt --seeds 0 1 2   # all 76 routes

Stages, each skipped when its output exists: demos (round 0: ``demo_episodes`` coach episodes, lockstep,
agents/cilrs/collect.py) -> features (f_E's map per frame, agents/cilrs/frozen.py's cache) -> fit round 0 ->
for r in 1..rounds: collect (the agent drives, the coach labels, critical frames kept) -> features -> fit.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from agents.cilrs.frozen import FeatureCache
from agents.hardware import resolve_precision
from carlalite_env.atomic import write_json
from carlalite_env.cli import parse_settings, replace_checked
from carlalite_env.config import DEFAULT_CONFIG


@dataclass(frozen=True)
class Recipe:
    """Every knob of the recipe (sizes in episodes / steps at 10 Hz)."""

    method: str = "supervised"  # f_E's pre-training (agents.encoders.ENCODER_METHODS)
    arch: str = "resnet18"
    image_size: int = 64  # [px] shorter side of the camera f_E sees (frames are stored at this size)
    pool: str = "spatial"  # avg: the paper's pooled f_E | spatial: a head on f_E's un-pooled layer4 map
    map_stride: int = 32  # spatial: f_E's output stride (16: layer4 dilated, a 4 x 8 map at 64 px; CILRSConfig)
    freeze: str = "all"  # all: f_E fixed, its map cached once per frame | "4": stem..layer3 fixed (their map cached),
    # layer4 fine-tuned with the head (CILRSConfig.freeze)
    fixed_bn: bool = False  # f_E's BatchNorm statistics stay the pre-trained ones while layer4 trains (CILRSConfig)
    train_precision: str = "fp32"  # fit's arithmetic: fp32 | bf16 (autocast) | auto (bf16 where the CPU has bf16 units)
    demo_episodes: int = 100  # round 0: coach episodes (route e % 50: each train route equally often)
    demo_max_steps: Optional[int] = None  # cap per demonstration episode (None: the whole route)
    demo_cover: bool = True  # True: episode e drives train route e % 50; False: a route drawn at random
    noise: bool = True  # recovery noise in the executed action, clean labels (agents/cilrs/recovery.py)
    noise_start_prob: float = 0.02
    noise_burst_steps: int = 10
    noise_steer_peak: Tuple[float, float] = (0.1, 0.3)
    rounds: int = 3  # DAgger rounds after round 0
    dagger_episodes: int = 50  # episodes the agent drives per round (routes drawn at random)
    dagger_max_steps: Optional[int] = 1200  # cap per DAgger episode
    keep: str = "disagree"  # DAgger frames kept: disagree (Roach's critical frames) | all
    retrain: str = "scratch"  # scratch | finetune (from the previous round's head)
    init_from: str = ""  # round 0 starts from this agent or head file's weights (same architecture; freeze may differ)
    epochs: int = 10  # over the aggregated frames, each round
    batch_size: int = 256
    lr: float = 3e-4
    lr_step_epoch: int = 8  # lr x0.1 from this (1-based) epoch
    speed_dropout: float = 0.0  # P(the speed input is zeroed) per training frame (the inertia problem)
    balance_commands: float = 0.0  # command-balanced epochs (agents.cilrs.train.TrainOptions.balance_commands)
    standstill_rule: bool = False  # the round's agents act with CIL's standstill rule: in DAgger collection, scoring
    traffic: str = DEFAULT_CONFIG["traffic"]
    n_envs: int = 8  # lockstep episodes per collection worker
    workers: int = 2  # collection processes
    seed: int = 0

    def __post_init__(self):
        from agents.hardware import check_precision

        check_precision(self.train_precision, name="train_precision")

    def with_overrides(self, **kw) -> "Recipe":
        return replace_checked(self, **kw)

    @property
    def store_size(self) -> Tuple[int, int]:
        from agents.cilrs.model import image_size_for

        return image_size_for(self.image_size)


# ---------------------------------------------------------------------------------------- worker factories
# module-level (picklable) so spawned collection workers can build their expert, env and agent

def _env_fn(traffic: str, noise: Optional[Dict[str, Any]], obs_keys: Sequence[str]):
    import gymnasium as gym

    import carlalite_env  # noqa: F401  (registers the id)
    from agents.cilrs.recovery import RecoveryNoise, RecoveryNoiseWrapper

    env = gym.make("LeaderboardLite-v0", split="train", traffic=traffic, mode="eval", obs_keys=list(obs_keys))
    return RecoveryNoiseWrapper(env, noise=RecoveryNoise(**noise)) if noise else env


@dataclass(frozen=True)
class _Make:
    traffic: str
    noise: Optional[Dict[str, Any]]
    agent_path: Optional[str] = None

    def __call__(self) -> Dict[str, Any]:
        from functools import partial

        from agents.cilrs.dagger import make_expert

        expert = make_expert("coach", log=lambda s: None)
        keys = ("camera", "speed", "command", *expert.obs_keys)
        parts: Dict[str, Any] = {"expert": expert, "env_fn": partial(_env_fn, self.traffic, self.noise, keys)}
        if self.agent_path:
            from benchmarks.evaluation import CILRSPolicy

            parts["agent"] = CILRSPolicy(path=self.agent_path)  # fp32 TorchScript: the features' own arithmetic
        return parts


# ------------------------------------------------------------------------------------------------- stages

class RecipeRun:
    """The stages of one recipe in ``out``. ``demos``: a data folder whose complete round_00 is this run's round 0
    (rungs that differ only after the demonstrations share them)."""

    def __init__(self, recipe: Recipe, out: str | Path, *, demos: Optional[str | Path] = None, log=print):
        self.recipe, self.out, self.log = recipe, Path(out), log
        self.data_dir = self.out / "data"
        self.demos = Path(demos) if demos else None
        self._cache = None  # built on first use (it loads f_E)

    def round_data_dir(self, k: int) -> Path:
        return self.demos if (k == 0 and self.demos is not None) else self.data_dir

    def noise(self) -> Optional[Dict[str, Any]]:
        r = self.recipe
        if not r.noise:
            return None
        return {"start_prob": r.noise_start_prob, "burst_steps": r.noise_burst_steps,
                "steer_peak": tuple(r.noise_steer_peak), "seed": r.seed}

    def collect_round(self, k: int) -> List[Dict[str, Any]]:
        import carlalite_env
        from agents.cilrs.collect import collect_parallel, plan_jobs
        from agents.cilrs.data import mark_round_complete, round_summary

        r = self.recipe
        if round_summary(self.round_data_dir(k), k) is not None:
            return []
        if k == 0 and self.demos is not None:
            raise FileNotFoundError(f"the shared demonstrations {self.demos}/round_00 are not complete")
        routes = carlalite_env.list_routes("train")
        if k == 0:
            jobs = plan_jobs(routes, r.demo_episodes, seed=r.seed, round_index=0, max_steps=r.demo_max_steps,
                             cover=r.demo_cover)
            make = _Make(r.traffic, self.noise())
            kw: Dict[str, Any] = {}
        else:
            jobs = plan_jobs(routes, r.dagger_episodes, seed=r.seed, round_index=k, max_steps=r.dagger_max_steps,
                             cover=False)
            make = _Make(r.traffic, None, str(self.agent_path(k - 1)))
            kw = {"keep": r.keep}
        t0 = time.time()
        metas = collect_parallel(jobs, make=make, workers=r.workers, data_dir=self.data_dir, round_index=k,
                                 n_envs=r.n_envs, store_size=r.store_size, log=self.log, **kw)
        visited = sum(m["visited_steps"] for m in metas)
        summary = {"round": k, "episodes": len(metas), "visited_steps": visited,
                   "frames_kept": sum(m["frames"] for m in metas), "seconds": round(time.time() - t0, 1),
                   "steps_per_s": round(visited / max(time.time() - t0, 1e-9), 1),
                   "terminations": _count(m["termination"] for m in metas)}
        mark_round_complete(self.data_dir, k, summary)
        self.log(f"round {k}: {json.dumps(summary)}")
        return metas

    def agent_path(self, k: int) -> Path:
        return self.out / "agents" / f"round_{k:02d}" / "agent.pt"

    def model_config(self):
        from agents.cilrs.model import CILRSConfig

        r = self.recipe
        return CILRSConfig(method=r.method, arch=r.arch, image_size=r.store_size, pool=r.pool, freeze=r.freeze,
                           map_stride=r.map_stride, standstill_rule=r.standstill_rule, fixed_bn=r.fixed_bn,
                           seed=r.seed if r.method == "random" else None)

    def cache(self):
        """f_E's features of every stored frame, computed by the fp32 TorchScript encoder the agent drives with."""
        import torch

        from agents.cilrs.model import CILRS
        from benchmarks.evaluation import CILRSPolicy

        if self._cache is None:
            with torch.random.fork_rng(devices=[]):
                fast = CILRS(self.model_config())
                if fast.frozen_stages == 5:  # the TorchScript f_E the agent drives with; a partly frozen f_E's fixed
                    fast = CILRSPolicy(model=fast).model  # stages run eager (~1e-6 from the scripted whole)
            tag = f"{self.recipe.method}-{self.recipe.arch}-{{}}-{self.recipe.image_size}"
            root = (self.demos.parent if self.demos else self.out) / "features"  # shared with the demos' own run

            def cache_of(model, name):
                return FeatureCache(model=model, cache_dir=root / name, own_dir=self.out / "features" / name,
                                       shared_data=self.demos, batch_size=64, log=self.log)

            if fast.frozen_stages < 5:  # the fixed stages' map, whatever the pool and stride after them
                self._cache = cache_of(fast, tag.format(f"stages{fast.frozen_stages}"))
            elif self.recipe.pool == "avg":  # the pooled feature is the mean of the cached map over its positions
                spatial = CILRSPolicy(model=CILRS(replace(self.model_config(), pool="spatial"))).model
                self._cache = PooledCache(cache_of(spatial, tag.format("spatial")), fast)
            else:
                pool = self.recipe.pool + ("" if self.recipe.map_stride == 32 else str(self.recipe.map_stride))
                self._cache = cache_of(fast, tag.format(pool))
        return self._cache

    def shards(self, k: int) -> List[Path]:
        from agents.cilrs.data import list_shards, round_dir

        return [s for j in range(k + 1) for s in list_shards(round_dir(self.round_data_dir(j), j))]

    def fit_round(self, k: int) -> Path:
        import torch

        from agents.cilrs.frozen import FeatureDataset
        from agents.cilrs.model import CILRS, load_cilrs, save_cilrs_head
        from agents.cilrs.train import TrainOptions, train_cilrs

        r = self.recipe
        path = self.agent_path(k)
        head = path.with_name("agent_head.pt")
        if head.is_file():
            return head
        t0 = time.time()
        shards = self.shards(k)
        self.cache().fill(shards)
        feat_s = time.time() - t0
        data = FeatureDataset(shards, self.cache())
        torch.manual_seed(r.seed + 1000 * k)
        if r.retrain == "finetune" and k > 0:
            model = load_cilrs(self.agent_path(k - 1) if self.agent_path(k - 1).is_file()
                               else self.agent_path(k - 1).with_name("agent_head.pt"))
        else:
            model = CILRS(self.model_config())
        if r.init_from and k == 0:  # e.g. a frozen-f_E agent whose layer4 now fine-tunes: it starts as that agent
            model.load_state_dict(load_cilrs(r.init_from).state_dict(), strict=True)
        amp = resolve_precision(r.train_precision, name="train_precision") == "bf16"
        opts = TrainOptions(epochs=r.epochs, batch_size=r.batch_size, lr=r.lr, lr_step_epoch=r.lr_step_epoch,
                            speed_dropout=r.speed_dropout, balance_commands=r.balance_commands, seed=r.seed + k, amp=amp)
        history = train_cilrs(model=model, dataset=data, options=opts, out_dir=path.parent, keep_state=False,
                              log=self.log, meta={"round": k, "frames": len(data), "recipe": dataclasses.asdict(r)})
        save_cilrs_head(model, head, meta={"round": k, "frames": len(data), "recipe": dataclasses.asdict(r),
                                           "final": history[-1], "feature_s": round(feat_s, 1),
                                           "fit_s": round(time.time() - t0 - feat_s, 1)})
        self.log(f"round {k}: fitted on {len(data)} frames (features {feat_s:.0f} s, fit "
                 f"{time.time() - t0 - feat_s:.0f} s): action L1 {history[-1]['action_l1']:.4f}")
        return head

    def run(self) -> Path:
        r = self.recipe
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / "recipe.json"
        now = json.loads(json.dumps(dataclasses.asdict(r)))
        if path.is_file():  # a resumed run must be the same recipe; only its number of rounds may grow
            then = {**now, **json.loads(path.read_text())}
            diff = sorted(k for k in now if k not in ("rounds", "workers", "n_envs") and then[k] != now[k])
            if diff:
                said = "; ".join(f"{k}: {then[k]!r} then, {now[k]!r} now" for k in diff)
                raise ValueError(f"{self.out} holds a run of another recipe ({said}); use another --out")
        write_json(path, now)
        head = None
        for k in range(r.rounds + 1):
            self.collect_round(k)
            head = self.fit_round(k)
        return head


class PooledCache:
    """A FeatureCache's face for a pooled (``pool="avg"``) agent over the spatial map cache: f_E's global average
    pool is the mean of its layer4 map over positions, so one extraction serves both rungs."""

    def __init__(self, spatial, model):
        self.spatial, self.model = spatial, model
        self.dim, self.dtype = int(spatial.model.map_shape[0]), np.float32  # the map's channels
        self.cache_dir = spatial.cache_dir

    def fill(self, shards):
        return self.spatial.fill(shards)

    def features(self, shard):
        m = np.asarray(self.spatial.features(shard), np.float32)
        c = self.dim
        return m.reshape(len(m), c, -1).mean(axis=2)


def _count(items) -> Dict[str, int]:
    out: Dict[str, int] = {}
    for x in items:
        out[str(x)] = out.get(str(x), 0) + 1
    return out


def main(argv: Optional[Sequence[str]] = None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.cilrs_recipe", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="collect one round's frames")
    c.add_argument("--out", required=True)
    c.add_argument("--round", type=int, default=0)
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    f = sub.add_parser("run", help="every stage (collect, features, fit per round); resumes")
    f.add_argument("--out", required=True)
    f.add_argument("--demos", default=None, help="a data folder whose round_00 is this run's demonstrations")
    f.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    e = sub.add_parser("eval", help="score an agent file on a town-stratified route subset (benchmarks.leaderboard)")
    e.add_argument("--agent", required=True)
    e.add_argument("--routes", type=int, default=None, help="N routes of each split (None: all 50 + 26)")
    e.add_argument("--seeds", type=int, nargs="+", default=[0])
    e.add_argument("--name", required=True)
    e.add_argument("--out", default="runs/recipe_eval")
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--standstill-rule", action="store_true",
                   help="act with CIL's standstill rule (below 2 m/s, predicted speed over 3 m/s: acc >= 0.4)")
    e.add_argument("--overspeed-margin", type=float, default=None, metavar="M",
                   help="act with the overspeed rule: faster than the speed head's reading + M m/s, acc <= -0.5")
    e.add_argument("--overspeed-brake", type=float, default=None, metavar="B",
                   help="the overspeed rule's brake: acc <= -B (default 0.5)")
    e.add_argument("--max-speed", type=float, default=None, metavar="V",
                   help="act with the speed limit: faster than V m/s, acc <= -B (the overspeed rule's brake)")
    e.add_argument("--restart-after", type=float, default=None, metavar="S",
                   help="act with the restart rule: standing (< 0.5 m/s) S seconds, acc >= 0.4 until over 2 m/s")
    e.add_argument("--splits", nargs="+", default=["eval", "test"], choices=["eval", "test"])
    h = sub.add_parser("held-out", help="round 0's head on all but every 10th demonstration episode: L1 on those")
    h.add_argument("--out", required=True)
    h.add_argument("--demos", default=None)
    h.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    lad = sub.add_parser("ladder", help="the ablation ladder: every rung trained (resumes), scored, one table")
    lad.add_argument("--root", default="runs/recipe")
    lad.add_argument("--rungs", nargs="+", default=[r.name for r in LADDER])
    lad.add_argument("--routes", type=int, default=12)
    lad.add_argument("--seeds", type=int, nargs="+", default=[0])
    lad.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    for p in (c, f, h, lad):
        p.add_argument("--threads", type=int, default=None,
                       help="torch threads of this process (default: torch's, one per core; give 1 when another "
                            "job shares the cores: two multi-threaded jobs on 2 cores stall each other)")
    args = ap.parse_args(argv)
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)
    if args.cmd == "ladder":
        run_ladder(args.root, base=_parse_sets(args.set), rungs=args.rungs, routes=args.routes, seeds=args.seeds)
        return
    if args.cmd == "eval":
        evaluate(args.agent, routes=args.routes, seeds=args.seeds, name=args.name, out=args.out, workers=args.workers,
                 standstill_rule=args.standstill_rule, overspeed_margin=args.overspeed_margin,
                 overspeed_brake=args.overspeed_brake, max_speed=args.max_speed, restart_after_s=args.restart_after,
                 splits=args.splits)
        return
    recipe = Recipe().with_overrides(**_parse_sets(args.set))
    run = RecipeRun(recipe, args.out, demos=getattr(args, "demos", None))
    if args.cmd == "collect":
        run.collect_round(args.round)
    elif args.cmd == "run":
        run.run()
    elif args.cmd == "held-out":
        held_out_l1(run)


def held_out_l1(run: "RecipeRun", *, val_every: int = 10, log=print) -> Dict[str, float]:
    """Fit round 0's head on all demonstration episodes but every ``val_every``-th and report its L1 to the coach on
    the held-out ones (acc and steer apart) beside a constant predictor's: a quick, driving-free check of what an
    encoder's features carry (held-out episodes are other routes' drives under other seeds)."""
    import torch

    from agents.cilrs.frozen import FeatureDataset
    from agents.cilrs.model import CILRS
    from agents.cilrs.train import TrainOptions, train_cilrs

    r = run.recipe
    shards = run.shards(0)
    run.cache().fill(shards)
    val = [s for i, s in enumerate(shards) if i % val_every == 0]
    fit = [s for i, s in enumerate(shards) if i % val_every != 0]
    train_data, val_data = FeatureDataset(fit, run.cache()), FeatureDataset(val, run.cache())
    torch.manual_seed(r.seed)
    model = CILRS(run.model_config())
    opts = TrainOptions(epochs=r.epochs, batch_size=r.batch_size, lr=r.lr, lr_step_epoch=r.lr_step_epoch,
                        speed_dropout=r.speed_dropout, balance_commands=r.balance_commands, seed=r.seed)
    t0 = time.time()
    train_cilrs(model=model, dataset=train_data, options=opts, out_dir=run.out / "held_out" / run.cache().cache_dir.name,
                keep_state=False, log=lambda s: None)
    model.eval()
    g = val_data.gather(np.arange(len(val_data)))
    with torch.no_grad():
        pred = model.from_frozen(torch.as_tensor(g["feature"]).float(), torch.as_tensor(g["speed"]),
                          torch.as_tensor(g["command"]))["action"].numpy()
    err = np.abs(pred - g["action"]).mean(axis=0)
    const = np.abs(g["action"] - train_data.gather(np.arange(len(train_data)))["action"].mean(axis=0)).mean(axis=0)
    out = {"method": r.method, "pool": r.pool, "train_frames": len(train_data), "val_frames": len(val_data),
           "l1_acc": float(err[0]), "l1_steer": float(err[1]), "const_acc": float(const[0]),
           "const_steer": float(const[1]), "fit_s": round(time.time() - t0, 1)}
    log(json.dumps(out))
    return out


@dataclass(frozen=True)
class Rung:
    """One rung of the ablation ladder: a recipe (overrides of ``Recipe()``) in run folder ``out`` (relative to
    the ladder's root; ``demos``: another rung's folder whose demonstrations it shares), scored at round ``round``;
    ``on``: the rung it changes one factor of."""

    name: str
    what: str
    out: str
    overrides: Tuple[Tuple[str, Any], ...] = ()
    demos: Optional[str] = None
    on: str = ""
    standstill_rule: bool = False  # the agent acts with CIL's standstill rule (no retraining)
    overspeed_margin: Optional[float] = None  # ... and with the overspeed rule at this margin [m/s]
    restart_after_s: Optional[float] = None  # ... and with the restart rule after standing this long [s]
    agent: str = ""  # a committed agent file scored as it is (no stages): the same agent on another machine

    @property
    def round(self) -> int:
        return int(dict(self.overrides).get("rounds", Recipe().rounds))


# From the lite study's recipe up, one factor at a time (docs/cilrs.md says why each rung is there).
LADDER = (
    Rung("lite-data", "lite's demonstrations: 17 episodes on random train routes, capped at 600 steps (10k "
         "frames); pooled f_E (the paper's head)", "lite",
         (("demo_episodes", 17), ("demo_max_steps", 600), ("demo_cover", False), ("pool", "avg"), ("rounds", 0))),
    Rung("whole-routes", "whole routes, each train route twice (100 episodes, 208k frames)", "avg",
         (("pool", "avg"), ("rounds", 0)), demos=".", on="lite-data"),
    Rung("spatial", "the spatial head on f_E's un-pooled map", ".", (("rounds", 0),), on="whole-routes"),
    Rung("speed-dropout", "speed dropout 0.5 (f_M reads speed 0 for half the frames)", "dropout",
         (("speed_dropout", 0.5), ("rounds", 0)), demos=".", on="spatial"),
    Rung("dagger-1", "1 DAgger round: the agent drives 50 episodes, the coach labels, critical frames kept", ".",
         (("rounds", 1),), on="spatial"),
    Rung("standstill-rule", "CIL's standstill rule when acting (below 2 m/s, predicted speed over 3 m/s: acc >= 0.4)",
         ".", (("rounds", 0),), on="spatial", standstill_rule=True),
    Rung("balanced", "command-balanced epochs (P(frame) ~ count(command)^-0.5; lane changes are ~1 % of frames)",
         "balanced", (("balance_commands", 0.5), ("rounds", 0)), demos=".", on="standstill-rule", standstill_rule=True),
    Rung("dagger-1-standstill", "the standstill rule on the dagger-1 agent", ".", (("rounds", 1),), on="dagger-1",
         standstill_rule=True),
    Rung("dilated", "layer4 dilated, same weights: a 4 x 8 map instead of 2 x 4 (output stride 16)", "dilated",
         (("map_stride", 16), ("rounds", 0)), demos=".", on="standstill-rule", standstill_rule=True),
    Rung("dilated-dagger-1", "1 DAgger round on the dilated agent, which drives it with the standstill rule",
         "dilated_dagger", (("map_stride", 16), ("standstill_rule", True), ("rounds", 1)), demos=".", on="dilated",
         standstill_rule=True),
    Rung("image-96", "frames stored and read at 96 x 171 instead of 64 x 114 (f_E's map 3 x 6); its own "
         "demonstrations, same routes and seeds", "image96", (("image_size", 96), ("rounds", 0)), on="standstill-rule",
         standstill_rule=True),
    Rung("layer4", "layer4 fine-tuned with the head on cached layer3 maps (stem..layer3 fixed), starting from the "
         "standstill-rule agent: 2 epochs, lr 1e-4 (x0.1 in the second), bf16 where the CPU has it", "layer4",
         (("freeze", "4"), ("rounds", 0), ("init_from", "agents/cilrs/checkpoints/recipe_spatial_r0.pt"), ("epochs", 2),
          ("lr", 1e-4), ("lr_step_epoch", 2), ("train_precision", "auto")), demos=".", on="standstill-rule",
         standstill_rule=True),
    Rung("layer4-fixed-bn", "as layer4, with layer4's BatchNorm statistics kept (eval mode), so the fit starts from "
         "the standstill-rule agent's own features", "layer4_bn",
         (("freeze", "4"), ("fixed_bn", True), ("rounds", 0), ("init_from", "agents/cilrs/checkpoints/recipe_spatial_r0.pt"),
          ("epochs", 2), ("lr", 1e-4), ("lr_step_epoch", 2), ("train_precision", "auto")), demos=".", on="layer4",
         standstill_rule=True),
    Rung("shipped-standstill", "the committed agents/cilrs/checkpoints/recipe_spatial_r0.pt (the standstill-rule "
         "rung's agent) scored again as it is: the same agent on this run's machine", "", on="standstill-rule",
         standstill_rule=True, agent="agents/cilrs/checkpoints/recipe_spatial_r0.pt"),
    Rung("image-96-dagger-1", "1 DAgger round on the image-96 agent, which drives it with the standstill rule",
         "image96_dagger", (("image_size", 96), ("standstill_rule", True), ("rounds", 1)), demos="image96",
         on="image-96", standstill_rule=True),
    # the drive preset's DAgger (examples/train_cilrs_dagger.py): its round changes several factors of dagger-1 at
    # once; docs/cilrs.md measures each on its own (fine-tuning, brake share, a stop's frames half go)
    Rung("drive-dagger-1", "the drive preset's round 1 (agents/cilrs/checkpoints/drive_dagger_r1.pt): 54k steps driven "
         "by agent 0 with the standstill rule, fine-tuned from it (3 epochs, 3e-5), braking frames <= 32 %, a stop's "
         "frames drawn half go", "", on="dagger-1-standstill", standstill_rule=True,
         agent="agents/cilrs/checkpoints/drive_dagger_r1.pt"),
    Rung("drive-dagger-2", "one more such round (agents/cilrs/checkpoints/drive_dagger_r2.pt): 54k steps driven by "
         "agent 1", "", on="drive-dagger-1", standstill_rule=True, agent="agents/cilrs/checkpoints/drive_dagger_r2.pt"),
    Rung("overspeed", "the overspeed rule on drive-dagger-1 (faster than the speed head reads + 2 m/s: acc <= -0.5)",
         "", on="drive-dagger-1", standstill_rule=True, overspeed_margin=2.0,
         agent="agents/cilrs/checkpoints/drive_dagger_r1.pt"),
    Rung("restart", "the restart rule on overspeed (standing 20 s: acc >= 0.4 until over 2 m/s)", "", on="overspeed",
         standstill_rule=True, overspeed_margin=2.0, restart_after_s=20.0,
         agent="agents/cilrs/checkpoints/drive_dagger_r1.pt"),
)


def run_ladder(root: str | Path, *, base: Dict[str, Any], rungs: Sequence[str], routes: Optional[int],
               seeds: Sequence[int], workers: int = 2, log=print) -> Path:
    """Every rung's stages (resumable), its agent scored on the same town-stratified routes and seeds, one table."""
    from agents.cilrs.model import read_cilrs_file
    from benchmarks.results_io import RESULTS, write_results

    root = Path(root)
    names = [r.name for r in LADDER]
    bad = [n for n in rungs if n not in names]
    if bad:
        raise ValueError(f"unknown rungs {bad}; valid: {names}")
    rows = []
    for rung in (r for r in LADDER if r.name in rungs):
        if rung.agent:
            head = Path(rung.agent)
        else:
            recipe = Recipe().with_overrides(**{**base, **dict(rung.overrides)})
            run = RecipeRun(recipe, root / rung.out, demos=(root / rung.demos / "data") if rung.demos else None, log=log)
            head = run.run()
        res = evaluate(str(head), routes=routes, seeds=seeds, name=f"ladder_{rung.name}",
                       out=str(root / "eval"), workers=workers, standstill_rule=rung.standstill_rule,
                       overspeed_margin=rung.overspeed_margin, restart_after_s=rung.restart_after_s)
        meta = read_cilrs_file(head)["meta"]
        for split, d in res["summary"].items():
            rows.append({"rung": rung.name, "on": rung.on, "what": rung.what, "split": split, "frames": meta["frames"],
                         "success_rate": round(d["success_rate"]["mean"], 1),
                         "route_completion": round(d["route_completion"]["mean"], 1),
                         "driving_score": round(d["driving_score"]["mean"], 1),
                         "blocked_episodes": int(round(d["blocked_episodes"]["mean"])),
                         "route_dev_per_km": round(d["route_dev_per_km"]["mean"], 3),
                         "collisions_vehicle_per_km": round(d["collisions_vehicle_per_km"]["mean"], 3),
                         "episodes": int(d["routes"]["mean"]) * len(seeds), "agent": str(head)})
    rows = merged_rows(rows, RESULTS / "cilrs_recipe" / "cilrs_ladder.json", routes=routes, seeds=seeds, base=base)
    md = ladder_markdown(rows, routes=routes, seeds=seeds)
    return write_results("cilrs_ladder", {"rows": rows, "routes": routes, "seeds": list(seeds), "base": base}, md, rows,
                         out_dir=RESULTS / "cilrs_recipe")


def merged_rows(rows: List[Dict[str, Any]], committed: Path, *, routes, seeds, base) -> List[Dict[str, Any]]:
    """This run's rows, each stamped with its command, beside the committed table's rows of the rungs it did not
    run when both score the same routes and seeds (a rung's stages take hours on a fresh machine; its row stays
    the command's that made it). Rows come out in the ladder's order."""
    from benchmarks.results_io import command_line, cpu_model

    for r in rows:
        r["command"], r["cpu"] = command_line(), cpu_model()
    ran = {r["rung"] for r in rows}
    kept: List[Dict[str, Any]] = []
    if committed.is_file():
        old = json.loads(committed.read_text())
        if (old.get("routes"), old.get("seeds"), old.get("base")) == (routes, list(seeds), base):
            kept = [{**r, "command": r.get("command", old.get("command", "")),
                     "cpu": r.get("cpu", old.get("machine", {}).get("cpu", ""))} for r in old["rows"] if r["rung"] not in ran]
    order = {r.name: i for i, r in enumerate(LADDER)}
    return sorted(kept + rows, key=lambda r: (order.get(r["rung"], len(order)), r["split"] != "eval"))


def ladder_markdown(rows: Sequence[Dict[str, Any]], *, routes: Optional[int], seeds: Sequence[int]) -> str:
    from benchmarks.leaderboard import stratified_routes, subset_note

    lines = ["# CILRS ablation ladder: from the lite study's recipe to an agent that drives", "",
             "Each rung changes one factor of the rung it names. Every rung's agent is scored on the same "
             f"town-stratified routes, seeds {list(seeds)}, busy traffic: eval = "
             f"{subset_note('eval', stratified_routes('eval', routes))} under the eval weathers; test = "
             f"{subset_note('test', stratified_routes('test', routes))} under the test weathers. "
             "Success = routes fully completed (the paper's route completion); RC = distance completion.", "",
             "| rung | changes one factor of | what | frames | eval success % | eval RC % | eval DS | eval blocked | "
             "test success % | test RC % | test DS | test blocked |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    by = {}
    for r in rows:
        by.setdefault(r["rung"], {})[r["split"]] = r
    for name, d in by.items():
        e, t = d.get("eval", {}), d.get("test", {})
        first = e or t
        lines.append(f"| {name} | {first['on'] or '-'} | {first['what']} | {first['frames']} | {e.get('success_rate', '-')} | "
                     f"{e.get('route_completion', '-')} | {e.get('driving_score', '-')} | {e.get('blocked_episodes', '-')} | "
                     f"{t.get('success_rate', '-')} | {t.get('route_completion', '-')} | {t.get('driving_score', '-')} | "
                     f"{t.get('blocked_episodes', '-')} |")
    commands = list(dict.fromkeys(r["command"] for r in rows if r.get("command")))
    if len(commands) > 1:  # rows kept from earlier runs (merged_rows): say which command made which
        lines += ["", "Rows by the command that made them:", ""]
        cpu = {r["command"]: r.get("cpu", "") for r in rows}
        lines += [f"- {', '.join(dict.fromkeys(r['rung'] for r in rows if r.get('command') == c))}: `{c}`"
                  + (f" ({cpu[c]})" if cpu.get(c) else "") for c in commands]
    return "\n".join(lines)


def evaluate(agent: str, *, routes: Optional[int], seeds: Sequence[int], name: str, out: str, workers: int = 2,
             episodes_per_worker: int = 16, standstill_rule: bool = False, overspeed_margin: Optional[float] = None,
             overspeed_brake: Optional[float] = None, max_speed: Optional[float] = None,
             restart_after_s: Optional[float] = None,
             splits: Sequence[str] = ("eval", "test")) -> Optional[Dict[str, Any]]:
    """The Leaderboard on the train routes under the eval weathers ("eval") and the test split; resumable."""
    from agents.cilrs.rules import rules_on, with_acting_rules
    from benchmarks.leaderboard import LeaderboardOptions, run_leaderboard

    rules = rules_on(standstill_rule=standstill_rule, overspeed_margin=overspeed_margin,
                     overspeed_brake=overspeed_brake, max_speed=max_speed, restart_after_s=restart_after_s)
    if rules:  # the copy goes with the run's outputs, never beside a committed agent
        agent = str(with_acting_rules(agent, out_dir=Path(out) / "standstill_agents", **rules))

    opts = LeaderboardOptions(agent=f"cilrs:{agent}", splits=tuple(splits), seeds=tuple(seeds), routes=routes,
                              workers=workers, episodes_per_worker=episodes_per_worker, name=name, out=out)
    return run_leaderboard(opts)


def _parse_sets(items: Sequence[str]) -> Dict[str, Any]:
    return parse_settings(Recipe(), items)


if __name__ == "__main__":
    main(sys.argv[1:])
