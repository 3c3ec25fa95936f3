"""A PPO run's stage: what a later machine needs to go on with a run whose checkpoints it does not have.

A checkpoint (``OUT/checkpoints/step_*.zip``, ~26 MB) holds the policy, Adam's two moments and pickled objects.
A stage holds only what is small and safe to load, so it can be committed between the stages of a long run:

    policy.zip     the policy (actor, critic, BEV extractor) in the safe coach format (agents/coach/coach_file.py)
    stage.json     the env steps it was trained for, and the checkpoint it came from
    options.json   the run's CoachTrainOptions (the first run's, as OUT/options.json)
    curve.csv      the learning curve so far (agents/coach/curve.py), when the run has one
    tensorboard/   the run's TensorBoard event files

``python -m agents.coach.stage export RUN DEST`` writes one from a run's newest checkpoint. A fresh run folder
given ``--from-stage DEST`` (examples/train_coach.py) starts where the stage ends: the same weights and step
count, so the critic warm-up, the anchor's decay and the curve's schedule go on from there. Adam's moments are
not kept: they restart at the stage boundary (at a fine-tune's learning rate, 1e-5, the first steps after the
restart move a weight by at most about that much). Everything else a resume takes from a checkpoint comes from
the options, which must be the stage's own.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

from carlalite_env.atomic import atomic_path

POLICY, META, OPTIONS, CURVE, TENSORBOARD = "policy.zip", "stage.json", "options.json", "curve.csv", "tensorboard"
# options that say where, how fast or how far a run goes, not what it trains: a stage goes on under other values
PLACE_FIELDS = ("out", "resume", "from_stage", "progress", "export", "device", "workers", "train_threads", "curve_policies",
                "total_steps", "checkpoint_every", "keep_checkpoints", "eval_every")


def export_stage(run: str | Path, dest: str | Path, *, checkpoint: Optional[str | Path] = None) -> Path:
    """Write the stage of ``run``'s newest checkpoint (or ``checkpoint``) into ``dest``; returns ``dest``."""
    from stable_baselines3 import PPO

    from agents.coach.coach_file import save_coach_file
    from agents.coach.train import list_checkpoints

    run, dest = Path(run), Path(dest)
    if checkpoint is None:
        found = list_checkpoints(run)
        if not found:
            raise FileNotFoundError(f"no checkpoint in {run / 'checkpoints'} to export a stage from")
        checkpoint = found[-1]
    # Our own checkpoint: PPO.load unpickles, which is acceptable here (train.py's resume does the same).
    model = PPO.load(checkpoint, device="cpu")
    dest.mkdir(parents=True, exist_ok=True)
    save_coach_file(model.policy, dest / POLICY)
    _copy(run / OPTIONS, dest / OPTIONS)
    if (run / CURVE).is_file():
        _copy(run / CURVE, dest / CURVE)
    if (run / TENSORBOARD).is_dir():
        shutil.rmtree(dest / TENSORBOARD, ignore_errors=True)
        shutil.copytree(run / TENSORBOARD, dest / TENSORBOARD)
    meta = {"num_timesteps": int(model.num_timesteps), "checkpoint": Path(checkpoint).name}
    _write_json(dest / META, meta)
    return dest


def read_stage(stage: str | Path) -> Dict[str, Any]:
    """stage.json and options.json of a stage folder; a clear error when one of its files is missing."""
    stage = Path(stage)
    missing = [n for n in (POLICY, META, OPTIONS) if not (stage / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{stage} is not a coach PPO stage: it lacks {', '.join(missing)} "
                                f"(write one with python -m agents.coach.stage export RUN {stage})")
    return {**json.loads((stage / META).read_text()), "options": json.loads((stage / OPTIONS).read_text())}


def check_stage_options(stage: str | Path, options: Any) -> None:
    """Refuse to continue a stage under options that train otherwise than the run that made it."""
    saved = read_stage(stage)["options"]
    now = json.loads(json.dumps(dataclasses.asdict(options)))  # tuples -> lists, as read back
    differ = [f"{k}: {saved.get(k)!r} then, {now[k]!r} now" for k in sorted(now)
              if k not in PLACE_FIELDS and k in saved and saved[k] != now[k]]
    if differ:
        raise ValueError(f"{stage} was trained with other options ({'; '.join(differ)}); give the stage's own "
                         f"(its {OPTIONS})")


def start_from_stage(model: Any, stage: str | Path, out: str | Path) -> int:
    """Load the stage's policy into a freshly built ``model`` and set its step count; seed ``out`` with the stage's
    options, curve and TensorBoard files. Returns the step count."""
    from agents.coach.train import load_policy_weights

    stage, out = Path(stage), Path(out)
    meta = read_stage(stage)
    load_policy_weights(model.policy, str(stage / POLICY))
    model.num_timesteps = int(meta["num_timesteps"])
    out.mkdir(parents=True, exist_ok=True)
    _copy(stage / OPTIONS, out / OPTIONS)
    if (stage / CURVE).is_file():
        _copy(stage / CURVE, out / CURVE)
    if (stage / TENSORBOARD).is_dir() and not (out / TENSORBOARD).exists():
        shutil.copytree(stage / TENSORBOARD, out / TENSORBOARD)
    return model.num_timesteps


def _copy(src: Path, dst: Path) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _write_json(path: Path, obj: Dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(obj, indent=2) + "\n")


def main(argv: Optional[Sequence[str]] = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m agents.coach.stage", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="write the stage of a run's newest checkpoint")
    ex.add_argument("run", help="the run folder (examples/train_coach.py --out)")
    ex.add_argument("dest", help="the stage folder to write")
    ex.add_argument("--checkpoint", default=None, help="this checkpoint instead of the newest")
    args = parser.parse_args(argv)
    dest = export_stage(args.run, args.dest, checkpoint=args.checkpoint)
    print(f"stage at {read_stage(dest)['num_timesteps']} env steps -> {dest}")
    return dest


if __name__ == "__main__":
    main()
