"""The paper's CILRS camera agent and its DAgger training (docs/reference.md §1, §3).

    model.py       CILRS network (f_E, f_M, f_J, 6 branches f_A, speed head), predict, save_cilrs / load_cilrs,
                   image_size_for (the one size resolver, from the env's camera size)
    data.py        on-disk DAgger data: FrameRecord, append-only round/episode shards, FrameDataset; the
                   LabelledFrames protocol every training set declares
    rules.py       the acting rules on top of the network's action (standstill, overspeed, restart),
                   with_acting_rules (a copy of an agent file with other rules)
    experts.py     the labelling experts (coach, autopilot), make_expert
    collect.py     the collector: lockstep episodes, beta schedules, the disagreement rule, one shard per episode
    train.py       supervised training (L1 action + lambda_S L1 speed), per-epoch checkpoint and resume
    dagger.py      DaggerTrainer (resumable rounds: collect, then train), DaggerOptions
    frozen.py      the frozen-encoder mode: FeatureCache, FeatureDataset, FrozenDaggerTrainer

CLI: examples/train_cilrs_dagger.py. Benchmark an agent file: python -m benchmarks.leaderboard --agent cilrs:PATH
"""
from agents.cilrs.model import CILRS, CILRSConfig, image_size_for, load_cilrs, save_cilrs

__all__ = ["CILRS", "CILRSConfig", "image_size_for", "load_cilrs", "save_cilrs"]
