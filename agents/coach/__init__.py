"""The Roach-like coach: PPO on the privileged BEV + measurements (REFERENCE §3).

``load_coach()`` gives a ``Coach`` with ``predict``, ``action_distribution`` and ``value``;
``agents.coach.train`` trains one (``examples/train_coach.py``).
"""
from agents.coach.coach import DEFAULT_COACH_PATH, Coach, load_coach
from agents.coach.distributions import BetaDistribution
from agents.coach.policy import BevMeasurementsExtractor, CoachPolicy

__all__ = ["Coach", "load_coach", "DEFAULT_COACH_PATH", "CoachPolicy", "BevMeasurementsExtractor", "BetaDistribution"]
