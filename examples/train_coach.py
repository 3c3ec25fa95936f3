"""Train the Roach-like coach with PPO on LeaderboardLite's train split.

    python examples/train_coach.py --total-steps 1000000 --n-envs 2 --out runs/coach
    python examples/train_coach.py --out runs/coach --resume            # after a kill
    tensorboard --logdir runs/coach/tensorboard

On a 2-core CPU, warm-start from the behaviour-cloned coach (python -m agents.coach.bc) instead of from scratch:

    python -m agents.coach.bc collect --out runs/coach_bc && python -m agents.coach.bc fit --out runs/coach_bc
    python examples/train_coach.py --init-from runs/coach_bc/bc_coach.zip --learning-rate 3e-5 --out runs/coach_ppo

All options: python examples/train_coach.py --help (agents/coach/train.py CoachTrainOptions).
"""
from agents.coach.train import main

if __name__ == "__main__":
    main(prog="python examples/train_coach.py")
