"""The experts that label DAgger's visited states (docs/reference.md §1, §3; paper §3.2).

An expert is any object with ``name``, ``obs_keys`` (the observation keys it reads) and ``label(env, obs) ->
action`` (the env is passed so a privileged expert can read its state). Optional:
``label_batch(envs, obs_list) -> (N, 2)`` labels the lockstep episodes of agents/cilrs/collect.py in one call;
``distill_targets(obs) -> {"coach_alpha", "coach_beta", "coach_value"}`` gives what is stored for later
distillation (Roach's IL agent; agents/cilrs/data.py). The agent itself only ever sees ``camera``, ``speed`` and
``command``.

    CoachExpert      the PPO coach (agents.coach), from bev + measurements
    AutopilotExpert  the privileged rule-based driver (agents.autopilot)
    make_expert      "auto": the coach file when it exists, else the autopilot
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Protocol, Sequence, Tuple, runtime_checkable

import numpy as np

EXPERT_CHOICES = ("auto", "coach", "autopilot")


@runtime_checkable
class Expert(Protocol):
    name: str
    obs_keys: Tuple[str, ...]

    def label(self, env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray: ...


class CoachExpert:
    """The Roach-like coach (``agents.load_coach``): deterministic Beta mode from bev + measurements."""

    name = "coach"
    obs_keys = ("bev", "measurements")

    def __init__(self, coach: Any):
        self.coach = coach

    def label(self, env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        return np.asarray(self.coach.predict(obs, deterministic=True)[0], np.float32)

    def label_batch(self, envs: Sequence[Any], obs_list: Sequence[Mapping[str, np.ndarray]]) -> np.ndarray:
        """(N, 2) labels of N episodes' observations in one forward (agents/cilrs/collect.py)."""
        batch = {k: np.stack([np.asarray(o[k]) for o in obs_list]) for k in self.obs_keys}
        return np.asarray(self.coach.predict(batch, deterministic=True)[0], np.float32).reshape(len(obs_list), 2)

    def distill_targets(self, obs: Mapping[str, np.ndarray]) -> Dict[str, np.ndarray]:
        return {k: v[0] for k, v in self.distill_batch([obs]).items()}

    def distill_batch(self, obs_list: Sequence[Mapping[str, np.ndarray]]) -> Dict[str, np.ndarray]:
        """Beta parameters (N, 2) and value (N,) of N observations, from one forward of the coach."""
        batch = {k: np.stack([np.asarray(o[k]) for o in obs_list]) for k in self.obs_keys}
        out = self.coach.distribution_and_value(batch)
        if "alpha" not in out:  # a Gaussian coach has no Beta parameters to distil
            return {}
        return {"coach_alpha": out["alpha"], "coach_beta": out["beta"],
                "coach_value": np.asarray(out["value"], np.float32)}


class AutopilotExpert:
    """The rule-based privileged autopilot (``agents.autopilot``); reads the world, not the observation."""

    name = "autopilot"
    obs_keys: Tuple[str, ...] = ()

    def __init__(self, **autopilot_kwargs: Any):
        self._kwargs = autopilot_kwargs
        self._by_env: Dict[int, Any] = {}

    def label(self, env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        from agents.autopilot import Autopilot

        pilot = self._by_env.get(id(env))
        if pilot is None or pilot.env is not env:
            pilot = self._by_env[id(env)] = Autopilot(env, **self._kwargs)
        return np.asarray(pilot.act(obs), np.float32)


def make_expert(kind: str = "auto", coach_path: Optional[str] = None, *, log: Callable[[str], None] = print) -> Expert:
    """``auto``: the coach file (``coach_path`` or agents/coach/checkpoints/coach.zip) if it exists, else the
    autopilot (with a note); ``coach``: that file, or FileNotFoundError; ``autopilot``: the autopilot."""
    if kind not in EXPERT_CHOICES:
        raise ValueError(f"expert={kind!r}; valid: {list(EXPERT_CHOICES)}")
    if kind == "autopilot":
        return AutopilotExpert()
    from agents.coach.coach import DEFAULT_COACH_PATH, load_coach

    path = Path(coach_path) if coach_path else DEFAULT_COACH_PATH
    if kind == "auto" and not path.is_file():
        log(f"note: no coach file at {path}; the autopilot is the DAgger expert instead")
        return AutopilotExpert()
    return CoachExpert(load_coach(path))

