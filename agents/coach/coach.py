"""``Coach``: the trained privileged policy as the rest of the project uses it (labels, distillation)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
import torch as th

from agents.coach.coach_file import load_coach_file, save_coach_file
from agents.coach.policy import COACH_OBS_KEYS, CoachPolicy

DEFAULT_COACH_PATH = Path(__file__).resolve().parent / "checkpoints" / "coach.zip"
# The shipped coach is behaviour cloning + DAgger from the autopilot, no PPO (agents/coach/checkpoints/README.md).
TRAIN_COMMAND = ("python -m agents.coach.bc collect --out runs/coach_bc && python -m agents.coach.bc fit --out runs/coach_bc && "
                 "cp runs/coach_bc/bc_coach.zip agents/coach/checkpoints/coach.zip (a first clone of the autopilot; "
                 "the shipped coach's DAgger rounds: agents/coach/checkpoints/README.md)")

Obs = Dict[str, np.ndarray]


class Coach:
    """Wraps a ``CoachPolicy``. Observations are the env's Dict obs, single or batched; keys other
    than ``bev`` and ``measurements`` are ignored.

    :param policy: a trained ``CoachPolicy`` (``PPO.policy`` or one from ``load_coach``).
    """

    def __init__(self, *, policy: CoachPolicy):
        self.policy = policy
        self.policy.set_training_mode(False)

    @property
    def observation_space(self):
        return self.policy.observation_space

    @property
    def action_space(self):
        return self.policy.action_space

    @property
    def dist_type(self) -> str:
        return self.policy.dist_type

    def predict(self, obs: Obs, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> Tuple[np.ndarray, None]:
        """SB3-style: (action(s) in [-1, 1], None). Deterministic by default: the Beta mode."""
        _check_keys(obs)
        return self.policy.predict(obs, deterministic=deterministic)

    def _tensors(self, obs: Obs) -> Tuple[Dict[str, th.Tensor], bool]:
        _check_keys(obs)
        return self.policy.obs_to_tensor(obs)

    def action_distribution(self, obs: Obs) -> Dict[str, np.ndarray]:
        """Beta: {"alpha", "beta"}; Gaussian: {"mean", "std"}; each (action_dim,) or (batch, action_dim)."""
        return self._outputs(obs, value=False)

    def distribution_and_value(self, obs: Obs) -> Dict[str, np.ndarray]:
        """``action_distribution`` and ``value`` of the same observations from one pass of the extractor
        (shared by actor and critic, as SB3's ``ActorCriticPolicy.forward``)."""
        return self._outputs(obs, value=True)

    def _outputs(self, obs: Obs, *, value: bool) -> Dict[str, np.ndarray]:
        tensors, batched = self._tensors(obs)
        policy = self.policy
        with th.no_grad():
            features = policy.extract_features(tensors)
            if policy.share_features_extractor:
                latent_pi, latent_vf = policy.mlp_extractor(features)
            else:
                latent_pi = policy.mlp_extractor.forward_actor(features[0])
                latent_vf = policy.mlp_extractor.forward_critic(features[1])
            dist = policy._get_action_dist_from_latent(latent_pi)
            if self.dist_type == "beta":
                params = {"alpha": dist.alpha, "beta": dist.beta}
            else:
                params = {"mean": dist.distribution.mean, "std": dist.distribution.stddev}
            if value:
                params["value"] = policy.value_net(latent_vf).flatten()
        return {k: v.cpu().numpy() if batched else v.cpu().numpy()[0] for k, v in params.items()}

    def value(self, obs: Obs) -> Union[np.ndarray, float]:
        """The critic's state value: a float for one obs, (batch,) for a batch."""
        tensors, batched = self._tensors(obs)
        with th.no_grad():
            values = self.policy.predict_values(tensors).flatten().cpu().numpy()
        return values if batched else float(values[0])

    def save(self, path: Union[str, Path]) -> Path:
        """Write the safe coach file (config.json + policy.pth) that ``load_coach`` reads."""
        return save_coach_file(self.policy, path)


def _check_keys(obs: Obs) -> None:
    missing = [k for k in COACH_OBS_KEYS if k not in obs]
    if missing:
        raise KeyError(f"observation lacks {missing}; the coach reads {COACH_OBS_KEYS}, got {list(obs)}")


def load_coach(path: Optional[Union[str, Path]] = None, device: Union[str, th.device] = "cpu") -> Coach:
    """Load a coach file without executing anything from it (see ``coach_file.py``).

    :param path: a coach file; default ``agents/coach/checkpoints/coach.zip``.
    :raises FileNotFoundError: no file there (with the command that trains and exports one).
    :raises ValueError: the file is corrupt or its weights do not match its config.
    """
    path = Path(DEFAULT_COACH_PATH if path is None else path)
    if not path.is_file():
        raise FileNotFoundError(f"no coach file at {path}; train and export one with: {TRAIN_COMMAND}")
    return Coach(policy=load_coach_file(path, device=device))
