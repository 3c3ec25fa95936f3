"""Train the Roach-like coach with PPO on LeaderboardLite's train split.

    python examples/train_coach.py --total-steps 1000000 --n-envs 2 --out runs/coach
    python examples/train_coach.py --out runs/coach --resume            # after a kill
    tensorboard --logdir runs/coach/tensorboard

All options: python examples/train_coach.py --help (agents/coach/train.py TrainOptions).
"""
from agents.coach.train import main

if __name__ == "__main__":
    main()
