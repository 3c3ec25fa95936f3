"""Train the paper's CILRS camera agent with DAgger on LeaderboardLite's train split (agents/cilrs).

    python examples/train_cilrs_dagger.py --out runs/cilrs_drive                      # the drive preset: see below
    python examples/train_cilrs_dagger.py --preset smoke --out runs/cilrs_smoke      # minutes on 2 CPU cores
    python examples/train_cilrs_dagger.py --preset cpu --method dino --weights runs/dino/encoder.pt --out runs/cilrs_dino
    python examples/train_cilrs_dagger.py --preset cpu ... --out runs/cilrs_dino     # same command after a kill: resumes
    python -m benchmarks.leaderboard --agent cilrs:runs/cilrs_dino/agents/round_05/agent.pt --splits train test

Presets (explicit flags override them):
  drive  (the default) the recipe of docs/cilrs.md, which makes agents that complete routes on a CPU: the shipped
         supervised resnet18 frozen at 64 px, its un-pooled map read by a spatial head; round 0 drives every train
         route whole (~100 episodes, 208k frames) with recovery noise, in 8 lockstep episodes; 1 DAgger round of
         54k agent steps (episodes capped at 1200 steps), at most 32 % of its frames braking (as many as in the
         demonstrations); round 0 trains 10 epochs at lr 3e-4 (x0.1 from epoch 8), batch 256, and a DAgger round
         fine-tunes the last agent for 3 epochs at lr 3e-5, its epochs drawing a stop's frames half "go"; the
         agents act with CIL's standstill rule, and beside each agent.pt an agent_scored.pt acts with the overspeed
         (2 m/s) and restart (20 s) rules as well (the rounds drive without them). Its measured time and driving
         are in docs/cilrs.md.
  smoke  random resnet18 at 64 px, 300 demo frames, 2 DAgger rounds of 200 steps, 2 epochs, batch 32: checks
         the whole pipeline runs (its agents are far too undertrained to drive well).
  cpu    resnet18 at 96 px, 20k demo frames, 5 rounds of 20k steps, 10 epochs (x0.1 from epoch 8), batch 64.
         Its cost is estimated, not measured: at docs/reference.md §6's throughput (resnet18 96 px trains at ~94
         images/s on 2 cores) one epoch over 20k frames is ~4 min, so ~35 min of training in round 0, growing
         with the aggregated data.
  paper  the paper's settings: resnet50 at 128 px (shorter side), 20 epochs, lr 1e-4 x0.1 from epoch 15,
         batch 256, 5 DAgger rounds. The paper does not give its data sizes; 100k frames per round is our
         guess. A GPU job (10-25 h per round in the paper).

--mode frozen keeps f_E fixed and trains only the rest on its cached features (minutes per round on a CPU);
the study runs either mode for every pre-training method: python -m benchmarks.study --preset
smoke|lite|lite-frozen|lite-drive|full (lite-drive: this drive preset's recipe, 2 training seeds per method).

Outputs in --out: options.json, data/round_RR/ (shards), agents/round_RR/agent.pt (agents 0..rounds),
agents/round_RR/train_log.csv, dagger_log.csv. All options: --help.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Dict, Optional, Sequence

import torch

from agents.cilrs.collect import ConstantBeta, LinearBeta
from agents.cilrs.dagger import RETRAIN_CHOICES, DaggerOptions, DaggerTrainer
from agents.cilrs.experts import EXPERT_CHOICES, make_expert
from agents.cilrs.model import CILRSConfig, image_size_for
from agents.cilrs.train import TrainOptions
from agents.encoders import ARCHS, ENCODER_METHODS
from carlalite_env import DEFAULT_CONFIG, TRAFFIC
from carlalite_env.cli import build_parser, given_values, option

PRESETS: Dict[str, Dict[str, object]] = {
    "smoke": dict(method="random", arch="resnet18", image_size=64, store_size=64, rounds=2, demo_frames=300,
                  dagger_steps=200, max_episode_steps=150, epochs=2, batch_size=32, lr_step_epoch=2),
    "cpu": dict(arch="resnet18", image_size=96, store_size=96, rounds=5, demo_frames=20_000, dagger_steps=20_000,
                max_episode_steps=1000, epochs=10, batch_size=64, lr_step_epoch=8),
    "drive": dict(method="supervised", arch="resnet18", image_size=64, store_size=64, mode="frozen", pool="spatial",
                  standstill_rule=True, rounds=1, demo_frames=208_000, demo_cover=True, demo_noise=True,
                  dagger_steps=54_000, max_episode_steps=1200, epochs=10, batch_size=256, lr=3e-4, lr_step_epoch=8,
                  retrain="finetune", finetune_epochs=3, finetune_lr=3e-5, finetune_restart_share=0.5,
                  brake_share=0.32, n_envs=8, overspeed_margin=2.0, restart_after=20.0),
    "paper": {},
}
CHOICES = {"preset": tuple(PRESETS), "pool": ("avg", "spatial"), "mode": ("finetune", "frozen"), "method": ENCODER_METHODS, "arch": ARCHS, "expert": EXPERT_CHOICES,
           "retrain": RETRAIN_CHOICES, "freeze": ("none", "bn", "all"), "traffic": tuple(TRAFFIC), "env_mode": ("eval", "train")}


@dataclass(frozen=True)
class Options:
    """Options of examples/train_cilrs_dagger.py (defaults: the paper preset)."""

    preset: str = option("drive", "drive | smoke | cpu | paper: base values, overridden by any flag given",
                         choices=CHOICES["preset"])
    out: str = option("runs/cilrs_dagger", "run folder (re-run the same command to resume)")
    method: str = option("imagenet", "encoder pre-training: imagenet | supervised | dino | vpr | random",
                         choices=CHOICES["method"])
    arch: str = option("resnet50", "encoder: resnet18 | resnet34 | resnet50 (the paper: resnet50)",
                       choices=CHOICES["arch"])
    weights: str = option("", "encoder checkpoint (empty: the method's default; imagenet reads torchvision's cache "
                              "file)")
    freeze: str = option("none", "encoder: none (all trained, as the paper) | bn (BatchNorm fixed: small batches) | "
                                 "all",
                         choices=CHOICES["freeze"])
    pool: str = option("avg", "avg: f_E's pooled vector (the paper) | spatial: a head on f_E's un-pooled map "
                              "(docs/cilrs.md: what makes a frozen f_E's agent drive)", choices=CHOICES["pool"])
    standstill_rule: bool = option(False, "CIL's standstill rule when the agents act (DAgger rounds and the file "
                                          "the Leaderboard loads): below 2 m/s, when the speed head predicts over "
                                          "3 m/s, acc >= 0.4")
    overspeed_margin: float = option(0.0, "> 0: also write each agent's copy that acts with the overspeed rule at "
                                          "this margin [m/s] (agents/cilrs/rules.py); the rounds drive without it")
    restart_after: float = option(0.0, "> 0: ... and with the restart rule after standing this long [s]")
    image_size: int = option(128, "[px] shorter side of the resized camera (the camera is 144x256); smaller is faster")
    store_size: int = option(0, "[px] shorter side frames are stored at (0: full camera size); = image_size saves disk")
    expert: str = option("auto", "auto (coach if its file exists, else autopilot) | coach | autopilot",
                         choices=CHOICES["expert"])
    coach_path: str = option("", "coach file (empty: agents/coach/checkpoints/coach.zip)")
    rounds: int = option(5, "DAgger rounds after the demonstrations (agents 0..rounds)")
    demo_frames: int = option(100_000, "round 0: expert-driven frames, all kept")
    dagger_steps: int = option(100_000, "each later round: agent-driven steps (only disagreement frames are kept)")
    max_episode_steps: int = option(0, "cap per episode [steps at 10 Hz] (0: none); spreads a round over more routes")
    demo_cover: bool = option(False, "round 0 drives the train routes in turn, each whole (the cap applies to later "
                                     "rounds only); else random routes")
    random_share: float = option(0.0, "every round: this share of the episodes drive a fresh route of the train "
                                      "towns (route 'random') instead of a benchmark route")
    demo_noise: bool = option(False, "round 0: recovery noise in the executed steering, the coach's clean label "
                                     "(agents/cilrs/recovery.py)")
    dagger_noise_peak: tuple[float, ...] = option((), "rounds >= 1: recovery noise bursts of peak |steer offset| in "
                                                     "[LO, HI] on the agent's executed steering (none given: none); "
                                                     "docs/cilrs.md")
    n_envs: int = option(1, "collection episodes stepped in lockstep in one process (one batched expert/agent "
                            "forward a step; 8 is ~2.8x one at a time)")
    acc_threshold: float = option(0.2, "keep a frame if |acc_agent - acc_expert| > this (Roach: 0.2)")
    steer_threshold: float = option(0.1, "... or |steer_agent - steer_expert| > this (negative: acc only, as Roach)")
    beta: float = option(0.0, "probability the expert drives a step in rounds >= 1 (0: pure DAgger as the paper)")
    beta_rampdown_rounds: int = option(0, "> 0: beta_r = max(0, 1 - r / this) instead of the constant --beta")
    retrain: str = option("scratch", "scratch: fresh agent each round (paper) | finetune: continue from the last agent",
                          choices=CHOICES["retrain"])
    mode: str = option("finetune", "finetune: f_E trained (the paper) | frozen: f_E fixed, its features cached once "
                                   "per frame",
                       choices=CHOICES["mode"])
    frame_cap: int = option(0, "at most this many kept frames of each round >= 1 train (0: all; Roach adds ~20 % of "
                               "demo_frames)")
    brake_share: float = option(0.0, "at most this share of each round >= 1's training frames carry a braking label "
                                     "(acc < 0; 0: no limit); docs/cilrs.md, DAgger rounds")
    finetune_epochs: int = option(0, "with --retrain finetune: epochs of a round >= 1 (0: --epochs)")
    finetune_lr: float = option(0.0, "with --retrain finetune: its Adam learning rate, constant (0: --lr and its step)")
    finetune_restart_share: float = option(0.0, "with --retrain finetune: its epochs draw the standing frames (< 0.5 "
                                                "m/s) so that this share of them say go (0: as stored); docs/cilrs.md")
    epochs: int = option(20, "training epochs per round")
    batch_size: int = option(256, "training batch size")
    lr: float = option(1e-4, "Adam learning rate")
    lr_step_epoch: int = option(15, "lr x0.1 from this (1-based) epoch on")
    lambda_speed: float = option(0.05, "weight of the L1 speed-prediction loss (Roach: 0.05)")
    traffic: str = option(DEFAULT_CONFIG["traffic"], f"collection traffic: {' | '.join(TRAFFIC)}",
                          choices=CHOICES["traffic"])
    env_mode: str = option("eval", "eval: Leaderboard terminations | train: Roach's (end at collision/red light)",
                           choices=CHOICES["env_mode"])
    seed: int = option(0, "seeds episodes, minibatch order and initialisation")
    threads: int = option(1, "torch CPU threads (the machine is shared: keep 1)")


def parse_options(argv: Optional[Sequence[str]] = None) -> Options:
    """Options() < the preset's values < the flags given (--preset is a field: it is recorded with the rest)."""
    given = given_values(build_parser(Options, prog="python examples/train_cilrs_dagger.py", description=__doc__)
                         .parse_args(argv))
    return replace(Options(), **{**PRESETS[given.get("preset", Options.preset)], **given})


def _pair(flag: str, values: Sequence[float]) -> Optional[tuple]:
    if len(values) not in (0, 2):
        raise ValueError(f"{flag} takes two values, LO HI (or none), got {list(values)}")
    return tuple(values) or None


def build_trainer(o: Options, **overrides) -> DaggerTrainer:
    """The library objects these options describe (``overrides`` go to DaggerTrainer, e.g. env_fn in tests)."""
    size = image_size_for(o.image_size)
    model = CILRSConfig(method=o.method, arch=o.arch, weights=o.weights or None, image_size=size, pool=o.pool,
                        standstill_rule=o.standstill_rule,
                        freeze="all" if o.mode == "frozen" else o.freeze, seed=o.seed if o.method == "random" else None)
    train = TrainOptions(epochs=o.epochs, batch_size=o.batch_size, lr=o.lr, lr_step_epoch=o.lr_step_epoch,
                         lambda_speed=o.lambda_speed, seed=o.seed)
    finetune = replace(train, epochs=o.finetune_epochs or train.epochs, restart_share=o.finetune_restart_share,
                       **(dict(lr=o.finetune_lr, lr_gamma=1.0) if o.finetune_lr > 0 else {}))
    dagger = DaggerOptions(rounds=o.rounds, demo_frames=o.demo_frames, dagger_steps=o.dagger_steps,
                           max_episode_steps=o.max_episode_steps or None, acc_threshold=o.acc_threshold,
                           steer_threshold=o.steer_threshold if o.steer_threshold >= 0 else None,
                           retrain=o.retrain, traffic=o.traffic, env_mode=o.env_mode,
                           store_size=image_size_for(o.store_size) if o.store_size else None, seed=o.seed,
                           demo_cover=o.demo_cover, demo_noise=o.demo_noise, random_share=o.random_share,
                           dagger_noise_peak=_pair("--dagger-noise-peak", o.dagger_noise_peak))
    beta = LinearBeta(o.beta_rampdown_rounds) if o.beta_rampdown_rounds > 0 else ConstantBeta(o.beta)
    expert = overrides.pop("expert", None) or make_expert(o.expert, o.coach_path or None)
    cls = DaggerTrainer
    if o.mode == "frozen":  # agents/cilrs/frozen.py: the head trains on cached features
        from agents.cilrs.frozen import FrozenDaggerTrainer as cls
    return cls(out_dir=o.out, model_config=model, train_options=train, options=dagger, expert=expert,
               beta_schedule=beta, frame_cap=o.frame_cap or None, brake_share=o.brake_share or None,
               finetune_options=finetune, n_envs=o.n_envs, **overrides)


def main(argv: Optional[Sequence[str]] = None):
    o = parse_options(argv)
    torch.set_num_threads(o.threads)
    print("options:", dataclasses.asdict(o), flush=True)
    t0 = time.time()
    agents = build_trainer(o).run()
    print(f"done in {time.time() - t0:.0f} s; agents:", *map(str, agents), sep="\n  ")
    scored = scoring_copies(o, agents)
    if scored:
        print("each acting with the scoring rules (docs/cilrs.md, \"The restart rule\"):", *map(str, scored), sep="\n  ")
        print(f"score the last: python -m benchmarks.leaderboard --agent cilrs:{scored[-1]} --splits eval test "
              f"--seeds 0 1 2")
    return agents


def scoring_copies(o: Options, agents: Sequence[Path]) -> list:
    """Beside each agent file, a copy acting with the overspeed and restart rules the options set (same weights;
    the rounds were driven without them, as docs/cilrs.md measured): ``agent_scored.pt``. None set: none."""
    from agents.cilrs.rules import rules_on, with_acting_rules

    rules = rules_on(overspeed_margin=o.overspeed_margin if o.overspeed_margin > 0 else None,  # 0: off
                     restart_after_s=o.restart_after if o.restart_after > 0 else None)
    if not rules:
        return []
    out = []
    for a in agents:
        copy = with_acting_rules(a, **rules)
        out.append(copy.replace(Path(a).with_name("agent_scored.pt")))
    return out


if __name__ == "__main__":
    main()
