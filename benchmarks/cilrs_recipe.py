"""A CILRS recipe that drives, staged and resumable: coach demonstrations on whole train routes with recovery
noise, a frozen pre-trained f_E whose un-pooled map is cached once per frame, a spatial head trained on it, and
DAgger rounds with the coach correcting the agent; each rung of the ablation ladder is a set of overrides.

    python -m benchmarks.cilrs_recipe run --out runs/recipe                        # all stages (resumes)
    python -m benchmarks.cilrs_recipe run --out runs/recipe --set rounds=0         # a rung: overrides
    python -m benchmarks.cilrs_recipe eval --agent runs/recipe/agents/round_03/agent.pt --routes all --seeds 0 1 2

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
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple



@dataclass(frozen=True)
class Recipe:
    """Every knob of the recipe (sizes in episodes / steps at 10 Hz)."""

    method: str = "supervised"  # f_E's pre-training (agents.encoders.ENCODER_METHODS)
    arch: str = "resnet18"
    image_size: int = 64  # [px] shorter side of the camera f_E sees (frames are stored at this size)
    pool: str = "spatial"  # avg: the paper's pooled f_E | spatial: a head on f_E's un-pooled layer4 map
    freeze: str = "all"  # all: f_E fixed, its map cached once per frame
    demo_episodes: int = 100  # round 0: coach episodes (route e % 50: each train route equally often)
    demo_max_steps: Optional[int] = None  # cap per demonstration episode (None: the whole route)
    noise: bool = True  # recovery noise in the executed action, clean labels (agents/cilrs/recovery.py)
    noise_start_prob: float = 0.02
    noise_burst_steps: int = 10
    noise_steer_peak: Tuple[float, float] = (0.1, 0.3)
    rounds: int = 3  # DAgger rounds after round 0
    dagger_episodes: int = 50  # episodes the agent drives per round (routes drawn at random)
    dagger_max_steps: Optional[int] = 1200  # cap per DAgger episode
    keep: str = "disagree"  # DAgger frames kept: disagree (Roach's critical frames) | all
    retrain: str = "scratch"  # scratch | finetune (from the previous round's head)
    epochs: int = 20
    batch_size: int = 256
    lr: float = 3e-4
    lr_step_epoch: int = 15
    speed_dropout: float = 0.0  # P(the speed input is zeroed) per training frame (the inertia problem)
    traffic: str = "busy"
    n_envs: int = 8  # lockstep episodes per collection worker
    workers: int = 2  # collection processes
    seed: int = 0

    def with_overrides(self, **kw) -> "Recipe":
        valid = {f.name for f in fields(self)}
        unknown = sorted(set(kw) - valid)
        if unknown:
            raise ValueError(f"unknown recipe settings {unknown}; valid: {sorted(valid)}")
        return replace(self, **kw)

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
    def __init__(self, recipe: Recipe, out: str | Path, log=print):
        self.recipe, self.out, self.log = recipe, Path(out), log
        self.data_dir = self.out / "data"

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
        if round_summary(self.data_dir, k) is not None:
            return []
        routes = carlalite_env.list_routes("train")
        if k == 0:
            jobs = plan_jobs(routes, r.demo_episodes, seed=r.seed, round_index=0, max_steps=r.demo_max_steps)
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
                           seed=r.seed if r.method == "random" else None)

    def cache(self):
        """f_E's features of every stored frame, computed by the fp32 TorchScript encoder the agent drives with."""
        import torch

        from agents.cilrs.frozen import FeatureCache
        from agents.cilrs.model import CILRS
        from benchmarks.evaluation import CILRSPolicy

        if getattr(self, "_cache", None) is None:
            with torch.random.fork_rng(devices=[]):
                fast = CILRSPolicy(model=CILRS(self.model_config())).model
            tag = f"{self.recipe.method}-{self.recipe.arch}-{self.recipe.pool}-{self.recipe.image_size}"
            self._cache = FeatureCache(model=fast, cache_dir=self.out / "features" / tag, batch_size=64, log=self.log)
        return self._cache

    def shards(self, k: int) -> List[Path]:
        from agents.cilrs.data import list_shards, round_dir

        return [s for j in range(k + 1) for s in list_shards(round_dir(self.data_dir, j))]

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
        opts = TrainOptions(epochs=r.epochs, batch_size=r.batch_size, lr=r.lr, lr_step_epoch=r.lr_step_epoch,
                            speed_dropout=r.speed_dropout, seed=r.seed + k)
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
        (self.out / "recipe.json").write_text(json.dumps(dataclasses.asdict(r), indent=1))
        head = None
        for k in range(r.rounds + 1):
            self.collect_round(k)
            head = self.fit_round(k)
        return head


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
    f.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    recipe = Recipe().with_overrides(**_parse_sets(args.set))
    run = RecipeRun(recipe, args.out)
    if args.cmd == "collect":
        run.collect_round(args.round)
    elif args.cmd == "run":
        run.run()


def _parse_sets(items: Sequence[str]) -> Dict[str, Any]:
    base = {f.name: f for f in fields(Recipe)}
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        if k not in base:
            raise ValueError(f"unknown recipe setting {k!r}; valid: {sorted(base)}")
        default = getattr(Recipe(), k)
        out[k] = None if v.lower() == "none" else (type(default)(v) if default is not None and not isinstance(default, (bool, tuple)) else json.loads(v) if not isinstance(default, bool) else v.lower() in ("1", "true", "yes"))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
