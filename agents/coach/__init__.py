"""The Roach-like coach: Roach's network and Beta policy on the privileged BEV + measurements (docs/reference.md §3).

``load_coach()`` gives a ``Coach`` with ``predict``, ``action_distribution`` and ``value``. The shipped one is
cloned from the autopilot with DAgger rounds (``agents.coach.bc``); ``agents.coach.train`` trains or fine-tunes
one with PPO (``examples/train_coach.py``).
"""
from agents.coach.coach import DEFAULT_COACH_PATH, Coach, load_coach
from agents.coach.distributions import BetaDistribution
from agents.coach.policy import BevMeasurementsExtractor, CoachPolicy

__all__ = ["Coach", "load_coach", "DEFAULT_COACH_PATH", "CoachPolicy", "BevMeasurementsExtractor", "BetaDistribution"]
