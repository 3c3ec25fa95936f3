"""The paper's CILRS camera agent and its DAgger training (docs/reference.md §1, §3).

    model.py   CILRS network (f_E, f_M, f_J, 6 branches f_A, speed head), predict, save_cilrs / load_cilrs
    data.py    on-disk DAgger data: FrameRecord, append-only round/episode shards, FrameDataset
    train.py   supervised training (L1 action + lambda_S L1 speed), per-epoch checkpoint and resume
    dagger.py  experts (coach, autopilot), beta schedules, disagreement rule, DaggerTrainer (resumable)

CLI: examples/train_cilrs_dagger.py. Benchmark an agent file: python -m benchmarks.leaderboard --agent cilrs:PATH
"""
from agents.cilrs.model import CILRS, CILRSConfig, image_size_for, load_cilrs, save_cilrs

__all__ = ["CILRS", "CILRSConfig", "image_size_for", "load_cilrs", "save_cilrs"]
