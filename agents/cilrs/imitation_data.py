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
``make_bc(..., loss="log_likelihood")`` keeps BC's own loss, the negative log-likelihood of the expert's action
(minus BC's small entropy bonus), for the study's "imitation BC (log-likelihood)" baseline row. With a ``model``
it is the same CILRS network as a diagonal Gaussian: mean = CILRS's action, a learned state-independent log-std
(``CILRSGaussianBCPolicy``, SB3's parameterisation for a Box action); no speed term. So that row differs from
the paper's rows only in the loss, and its agent file is a plain CILRS file (the mean: what a deterministic
agent drives). Without a model it is an SB3 ``ActorCriticPolicy`` on a CameraEncoderExtractor.
"""
from __future__ import annotations

import json
import time
import warnings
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

    def forward_obs(self, obs, *, amp: bool = False) -> Dict[str, torch.Tensor]:
        """CILRS's outputs (and the speed input, as "speed_in") on a BC batch of Dict observations."""
        dev = self.device
        speed = torch.as_tensor(obs["speed"], device=dev).float().reshape(-1)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
            out = self.model(torch.as_tensor(obs["camera"], device=dev), speed,
                             torch.as_tensor(obs["command"], device=dev))
        return {**out, "speed_in": speed}


class CILRSGaussianBCPolicy(CILRSBCPolicy):
    """CILRS as a diagonal Gaussian policy for BC's own log-likelihood loss (module docstring): BC's loss calculator
    calls ``evaluate_actions(obs, acts)`` -> (values, log_prob, entropy); values are unused by BC."""

    def __init__(self, *, model: CILRS, camera_shape: Sequence[int], log_std_init: float = 0.0, amp: bool = False):
        super().__init__(model=model, camera_shape=camera_shape)
        self.log_std = nn.Parameter(torch.full((2,), float(log_std_init)))
        self.amp = bool(amp)  # bf16 autocast of the network's forward (agents/cilrs/train.py's CPU path); the
        # Gaussian's log-density stays float32

    def evaluate_actions(self, obs, acts):
        self.model.train()  # a frozen f_E (freeze="all" / "bn") keeps its BatchNorm in eval mode (CILRS.train)
        mean = self.forward_obs(obs, amp=self.amp)["action"].float()
        dist = torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))
        acts = torch.as_tensor(acts, device=self.device).float()
        return None, dist.log_prob(acts).sum(-1), dist.entropy().sum(-1)


class CILRSLossCalculator:
    """BC's ``loss_calculator`` with the paper's loss: L1 action + lambda_S L1 speed (agents/cilrs/train.py)."""

    def __init__(self, *, lambda_speed: float = 0.05):
        self.lambda_speed = float(lambda_speed)

    def __call__(self, policy: CILRSBCPolicy, obs, acts):
        from imitation.algorithms.bc import BCTrainingMetrics

        model = policy.model
        model.train()
        out = policy.forward_obs(obs)
        speed = out["speed_in"]
        losses = cilrs_loss(pred_action=out["action"], target_action=torch.as_tensor(acts, device=policy.device).float(),
                            pred_speed=out["speed"], target_speed=speed / model.config.speed_scale,
                            lambda_speed=self.lambda_speed)
        zero = torch.zeros((), device=policy.device)
        # BC logs every field: neglogp carries the action L1 (the term in the loss's place), l2 the speed L1
        return BCTrainingMetrics(neglogp=losses["action_l1"], entropy=None, ent_loss=zero, prob_true_act=zero,
                                 l2_norm=losses["speed_l1"], l2_loss=self.lambda_speed * losses["speed_l1"],
                                 loss=losses["loss"])


def make_bc(*, transitions, rng: np.random.Generator, loss: str = "cilrs", model: Optional[CILRS] = None,
            batch_size: int = 32, lr: float = 1e-4, lambda_speed: float = 0.05, encoder_kwargs: Optional[dict] = None,
            custom_logger=None, amp: bool = False):
    """imitation's ``BC`` on ``transitions``. loss="cilrs": ``model`` (a CILRS) trained with the paper's loss;
    loss="log_likelihood": BC's own loss, on ``model`` as a Gaussian (``CILRSGaussianBCPolicy``) or, with no model,
    on an SB3 ActorCriticPolicy whose features are a CameraEncoderExtractor (``encoder_kwargs``: method, arch,
    weights, image_size, ...)."""
    from imitation.algorithms.bc import BC

    camera_shape = transitions.obs.get("camera").shape[1:]
    if loss == "cilrs":
        if model is None:
            raise ValueError("loss='cilrs' needs model=<a CILRS>")
        policy = CILRSBCPolicy(model=model, camera_shape=camera_shape)
        bc = BC(observation_space=policy.observation_space, action_space=ACTION_SPACE, rng=rng, policy=policy,
                demonstrations=transitions, batch_size=batch_size, optimizer_kwargs={"lr": lr}, device="cpu",
                custom_logger=custom_logger)
        bc.loss_calculator = CILRSLossCalculator(lambda_speed=lambda_speed)
        return bc
    if loss == "log_likelihood" and model is not None:
        policy = CILRSGaussianBCPolicy(model=model, camera_shape=camera_shape, amp=amp)
        return BC(observation_space=policy.observation_space, action_space=ACTION_SPACE, rng=rng, policy=policy,
                  demonstrations=transitions, batch_size=batch_size, optimizer_kwargs={"lr": lr}, device="cpu",
                custom_logger=custom_logger)
    if loss == "log_likelihood":
        from stable_baselines3.common.policies import ActorCriticPolicy

        from agents.encoders import CameraEncoderExtractor

        space = observation_space(camera_shape)
        policy = ActorCriticPolicy(observation_space=space, action_space=ACTION_SPACE, lr_schedule=lambda _: lr,
                                   features_extractor_class=CameraEncoderExtractor,
                                   features_extractor_kwargs={"method": "random", "arch": "resnet18", "seed": 0,
                                                              **(encoder_kwargs or {})})
        return BC(observation_space=space, action_space=ACTION_SPACE, rng=rng, policy=policy,
                  demonstrations=transitions, batch_size=batch_size, optimizer_kwargs={"lr": lr}, device="cpu",
                custom_logger=custom_logger)
    raise ValueError(f"loss={loss!r}; valid: ['cilrs', 'log_likelihood']")


def train_bc_baseline(*, shards: Sequence[Path], model: CILRS, out_dir: Path, epochs: int, batch_size: int, lr: float,
                      seed: int = 0, amp: bool = False, log=print) -> Dict[str, Any]:
    """The study's "imitation BC (log-likelihood)" row: imitation's ``BC`` with its own loss on ``model`` as a
    Gaussian (``make_bc(loss="log_likelihood", model=...)``), on the round-0 ``shards``, one ``BC.train`` call per
    epoch. After each epoch the state (model, log-std, optimizer, epoch) is written atomically to
    ``out_dir/bc_state.pt``, so a killed run resumes at its last finished epoch. Returns {"epochs": [per-epoch
    means of BC's metrics], "frames"}; the trained ``model`` is left in eval mode."""
    from imitation.util import logger as imit_logger

    from agents.encoders import atomic_torch_save

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    transitions = to_transitions(shards)
    torch.manual_seed(seed)  # BC's DataLoader shuffles with torch's global RNG
    bc = make_bc(transitions=transitions, rng=np.random.default_rng(seed), loss="log_likelihood", model=model,
                 batch_size=batch_size, lr=lr, amp=amp,
                 custom_logger=imit_logger.configure(folder=str(out_dir / "bc_log"), format_strs=["csv"]))
    state_path, history = out_dir / "bc_state.pt", []
    if state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        bc.policy.load_state_dict(st["policy"])
        bc.optimizer.load_state_dict(st["optimizer"])
        history = json.loads(st["history"])
        log(f"bc: resumed after epoch {len(history)}/{epochs}")
    for epoch in range(len(history), epochs):
        metrics: List[Dict[str, float]] = []
        orig = bc.loss_calculator

        def calc(policy, obs, acts):  # record each batch's metrics (BC's logger keeps only every 500th)
            m = orig(policy, obs, acts)
            metrics.append({"loss": float(m.loss.detach()), "neglogp": float(m.neglogp.detach()),
                            "entropy": float(m.entropy.detach()) if m.entropy is not None else float("nan")})
            return m

        bc.loss_calculator = calc
        t0 = time.time()
        try:
            with warnings.catch_warnings():  # BC's logger calls float() on the loss tensors (imitation bc.py:236)
                warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad")
                # BC re-unwraps each batch's observations, which its collate already made a plain dict of (imitation
                # data/types.py maybe_unwrap_dictobs): the dict passes through unchanged, once per batch
                warnings.filterwarnings("ignore", message="trying to unwrap object of type <class 'dict'>")
                bc.train(n_epochs=1, progress_bar=False, log_interval=10**9)
        finally:
            bc.loss_calculator = orig
        row = {k: float(np.mean([m[k] for m in metrics])) for k in metrics[0]}
        row.update(epoch=epoch + 1, seconds=round(time.time() - t0, 1),
                   std=[float(v) for v in bc.policy.log_std.detach().exp()])
        history.append(row)
        atomic_torch_save({"policy": bc.policy.state_dict(), "optimizer": bc.optimizer.state_dict(),
                           "history": json.dumps(history)}, state_path)
        log(f"  bc epoch {epoch + 1}/{epochs}: -log p {row['neglogp']:.3f}, std {row['std']}, {row['seconds']} s")
    model.eval()
    return {"epochs": history, "frames": int(len(transitions))}
