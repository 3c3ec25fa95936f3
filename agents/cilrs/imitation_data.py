"""The study's demonstrations and DAgger data as the imitation library's types (imitation 1.0.1,
``imitation.data.types``), so any imitation algorithm can train on them; and round 0 through imitation's ``BC``
trainer with the paper's loss.

Observations are ``DictObs`` with the agent's keys (``camera`` (T, H, W, 3) uint8, ``speed`` (T, 1) float32,
``command`` (T,) int64: the env's own Dict space, ``observation_space``), actions the expert's labels (T, 2).

    shard_trajectory(shard)   a round-0 shard (an episode the expert drove, every frame kept) -> ``Trajectory``:
                              T frames, T - 1 actions (a Trajectory holds one observation more than actions; the
                              last frame's label is dropped); ``terminal`` from the shard's termination
    to_transitions(shards)    any shards -> ``Transitions`` (what ``BC`` consumes). Round 0: next_obs is the next
                              stored frame of the episode, dones True at its last frame. Rounds >= 1 keep only the
                              disagreement frames, which are not consecutive, so each is a one-step transition
                              (next_obs = obs, done True): the (state, expert label) pairs DAgger aggregates.
                              infos carry round, route and the agent's own action.

``BC`` with the paper's loss: BC calls ``self.loss_calculator(policy, obs, acts)`` and optimises
``policy.parameters()``; it needs of the policy only ``observation_space``, ``action_space``, ``.to(device)``,
``.device`` and the parameters (imitation/algorithms/bc.py, ``BC.__init__`` and ``BC.train``). So
``CILRSBCPolicy`` (a CILRS in that shape) with ``CILRSLossCalculator`` (L1 action + lambda_S L1 speed, eq. 5-7,
``agents.cilrs.train.cilrs_loss``) trains the paper's network through BC unchanged; ``make_bc`` builds it.
What BC cannot carry is the data volume: ``Transitions`` holds obs and next_obs as whole in-memory arrays
(``transitions_nbytes``: 2 x frames x H x W x 3 bytes of camera for round 0), where agents/cilrs/data.py
memory-maps shards; and imitation's ``DAgger`` rejects Dict observations (``assert isinstance(obs, np.ndarray)``
at imitation/algorithms/dagger.py:224), so the DAgger loop stays agents/cilrs/dagger.py's.
``make_bc(..., loss="log_likelihood")`` keeps BC's own loss (negative log-likelihood of an SB3
``ActorCriticPolicy`` with a CameraEncoderExtractor) for an "imitation BC (log-likelihood)" baseline row.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from agents.cilrs.conditions import check_training_shards
from agents.cilrs.model import CILRS
from agents.cilrs.train import cilrs_loss

AGENT_KEYS = ("camera", "speed", "command")


def observation_space(camera_shape: Sequence[int]) -> spaces.Dict:
    """The agent's part of LeaderboardLite's observation space at the stored camera size (H, W, 3)."""
    return spaces.Dict({"camera": spaces.Box(0, 255, tuple(camera_shape), np.uint8),
                        "command": spaces.Discrete(6),
                        "speed": spaces.Box(0.0, np.inf, (1,), np.float32)})


ACTION_SPACE = spaces.Box(-1.0, 1.0, (2,), np.float32)


def _load(shard: Path) -> Dict[str, np.ndarray]:
    shard = Path(shard)
    return {"camera": np.load(shard / "camera.npy"), "speed": np.load(shard / "speed.npy").reshape(-1, 1),
            "command": np.load(shard / "command.npy"), "action": np.load(shard / "action.npy"),
            "agent_action": np.load(shard / "agent_action.npy")}


def _meta(shard: Path) -> Dict[str, Any]:
    return json.loads((Path(shard) / "meta.json").read_text())


def shard_trajectory(shard: Path):
    """A round-0 shard as an imitation ``Trajectory`` with DictObs observations (module docstring)."""
    from imitation.data.types import DictObs, Trajectory

    meta = _meta(shard)
    if int(meta.get("round", 0)) != 0:
        raise ValueError(f"{shard} is a DAgger round {meta['round']} shard: its kept frames are not consecutive, so "
                         f"it is no trajectory; use to_transitions")
    a = _load(shard)
    if len(a["action"]) < 2:
        raise ValueError(f"{shard} holds {len(a['action'])} frame(s); a Trajectory needs 2 at least")
    obs = DictObs({k: a[k] for k in AGENT_KEYS})
    infos = np.array([{"route": meta.get("route"), "weather": meta.get("weather")}] * (len(a["action"]) - 1))
    terminal = meta.get("termination") not in (None, "step_budget")
    return Trajectory(obs=obs, acts=a["action"][:-1], infos=infos, terminal=terminal)


def to_transitions(shards: Sequence[Path], *, check_conditions: bool = True):
    """Shards of any rounds as one imitation ``Transitions`` (module docstring)."""
    from imitation.data.types import DictObs, Transitions

    shards = [Path(s) for s in shards]
    if check_conditions:
        check_training_shards(shards, stage="imitation transitions")
    obs: Dict[str, List[np.ndarray]] = {k: [] for k in AGENT_KEYS}
    nxt: Dict[str, List[np.ndarray]] = {k: [] for k in AGENT_KEYS}
    acts, dones, infos = [], [], []
    for s in shards:
        a, meta = _load(s), _meta(s)
        n = len(a["action"])
        if n == 0:
            continue
        r = int(meta.get("round", 0))
        follow = np.minimum(np.arange(n) + 1, n - 1) if r == 0 else np.arange(n)
        done = np.zeros(n, bool) if r == 0 else np.ones(n, bool)
        done[-1] = True
        for k in AGENT_KEYS:
            obs[k].append(a[k])
            nxt[k].append(a[k][follow])
        acts.append(a["action"])
        dones.append(done)
        infos += [{"round": r, "route": meta.get("route"), "agent_action": a["agent_action"][i]} for i in range(n)]
    if not acts:
        raise ValueError("no frames in the given shards")
    cat = lambda d: DictObs({k: np.concatenate(v) for k, v in d.items()})  # noqa: E731
    return Transitions(obs=cat(obs), acts=np.concatenate(acts).astype(np.float32), infos=np.array(infos),
                       next_obs=cat(nxt), dones=np.concatenate(dones))


def transitions_nbytes(frames: int, camera_shape: Sequence[int]) -> int:
    """Bytes of camera ``Transitions`` hold in memory for ``frames`` frames (obs + next_obs)."""
    return 2 * int(frames) * int(np.prod(camera_shape))


class CILRSBCPolicy(nn.Module):
    """A CILRS agent in the shape imitation's BC needs of a policy (module docstring)."""

    def __init__(self, *, model: CILRS, camera_shape: Sequence[int]):
        super().__init__()
        self.model = model
        self.observation_space = observation_space(camera_shape)
        self.action_space = ACTION_SPACE

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device


class CILRSLossCalculator:
    """BC's ``loss_calculator`` with the paper's loss: L1 action + lambda_S L1 speed (agents/cilrs/train.py)."""

    def __init__(self, *, lambda_speed: float = 0.05):
        self.lambda_speed = float(lambda_speed)

    def __call__(self, policy: CILRSBCPolicy, obs, acts):
        from imitation.algorithms.bc import BCTrainingMetrics

        model = policy.model
        model.train()
        speed = torch.as_tensor(obs["speed"], device=policy.device).float().reshape(-1)
        out = model(torch.as_tensor(obs["camera"], device=policy.device), speed,
                    torch.as_tensor(obs["command"], device=policy.device))
        losses = cilrs_loss(pred_action=out["action"], target_action=torch.as_tensor(acts, device=policy.device).float(),
                            pred_speed=out["speed"], target_speed=speed / model.config.speed_scale,
                            lambda_speed=self.lambda_speed)
        zero = torch.zeros((), device=policy.device)
        # BC logs every field: neglogp carries the action L1 (the term in the loss's place), l2 the speed L1
        return BCTrainingMetrics(neglogp=losses["action_l1"], entropy=None, ent_loss=zero, prob_true_act=zero,
                                 l2_norm=losses["speed_l1"], l2_loss=self.lambda_speed * losses["speed_l1"],
                                 loss=losses["loss"])


def make_bc(*, transitions, rng: np.random.Generator, loss: str = "cilrs", model: Optional[CILRS] = None,
            batch_size: int = 32, lr: float = 1e-4, lambda_speed: float = 0.05, encoder_kwargs: Optional[dict] = None):
    """imitation's ``BC`` on ``transitions``. loss="cilrs": ``model`` (a CILRS) trained with the paper's loss;
    loss="log_likelihood": BC's own loss on an SB3 ActorCriticPolicy whose features are a CameraEncoderExtractor
    (``encoder_kwargs``: method, arch, weights, image_size, ...)."""
    from imitation.algorithms.bc import BC

    camera_shape = transitions.obs.get("camera").shape[1:]
    if loss == "cilrs":
        if model is None:
            raise ValueError("loss='cilrs' needs model=<a CILRS>")
        policy = CILRSBCPolicy(model=model, camera_shape=camera_shape)
        bc = BC(observation_space=policy.observation_space, action_space=ACTION_SPACE, rng=rng, policy=policy,
                demonstrations=transitions, batch_size=batch_size, optimizer_kwargs={"lr": lr}, device="cpu")
        bc.loss_calculator = CILRSLossCalculator(lambda_speed=lambda_speed)
        return bc
    if loss == "log_likelihood":
        from stable_baselines3.common.policies import ActorCriticPolicy

        from agents.encoders import CameraEncoderExtractor

        space = observation_space(camera_shape)
        policy = ActorCriticPolicy(observation_space=space, action_space=ACTION_SPACE, lr_schedule=lambda _: lr,
                                   features_extractor_class=CameraEncoderExtractor,
                                   features_extractor_kwargs={"method": "random", "arch": "resnet18", "seed": 0,
                                                              **(encoder_kwargs or {})})
        return BC(observation_space=space, action_space=ACTION_SPACE, rng=rng, policy=policy,
                  demonstrations=transitions, batch_size=batch_size, optimizer_kwargs={"lr": lr}, device="cpu")
    raise ValueError(f"loss={loss!r}; valid: ['cilrs', 'log_likelihood']")
