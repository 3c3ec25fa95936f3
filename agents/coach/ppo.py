"""The PPO algorithm the coach trains with: SB3's ``PPO`` plus optional behaviour-cloning steps (``PPOWithBC``) and
the terms of fine-tuning a cloned coach (``CoachPPO``: critic warm-up, an anchor to the starting policy, Roach's
exploration term; docs/coach.md "Fine-tuning the cloned coach with PPO"). agents/coach/train.py builds, checkpoints
and resumes it; this module holds the update.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.utils import explained_variance
from torch.distributions import Beta, Normal, kl_divergence
from torch.nn import functional as F

from agents.coach.coach_file import check_state_dict
from carlalite_env.atomic import atomic_path

ANCHOR_FILE = "anchor_policy.pth"  # the starting policy's weights, written at a fresh run's start (anchor_coef > 0)
# Roach's exploration targets (carla-roach agents/rl_birdview/models/distributions.py, the Beta's
# acc_/steer_exploration_dist) as (action dim, alpha, beta) of a Beta on x = (a + 1) / 2; alpha pulls to a = +1.
EXPLORE_TARGETS = {"go": (0, 2.5, 1.0), "stop": (0, 1.0, 1.5), "turn": (1, 1.0, 1.0)}
# The target of the steps before an episode ends, by the train-mode env's info["termination"] (Roach's
# carla_gym/.../terminal/valeo.py: blocked -> go, lateral distance -> turn, red light, collision, stop sign -> stop).
# Completed, route_timeout and max_episode_steps ends suggest nothing.
EXPLORE_SUGGEST = {"vehicle_blocked": "go", "lateral_deviation": "turn", "route_dev": "turn",
                   "collisions_vehicle": "stop", "collisions_pedestrian": "stop", "collisions_layout": "stop",
                   "red_light": "stop", "stop_infraction": "stop"}
# Settings of the update that a resumed run takes from its checkpoint (as SB3's own hyper-parameters).
FINE_TUNE_FIELDS = ("critic_warmup_steps", "anchor_coef", "anchor_decay_steps", "explore_coef", "explore_steps")


class PPOWithBC(PPO):
    """PPO whose every update is followed by behaviour-cloning steps on demonstrations (the autopilot's labels, as
    agents/coach/bc fits them): RL fine-tuning of a cloned coach drifts from the clone's stops and yields
    faster than it learns them back (runs/coach_ppo1: red lights 0.04 -> 0.4-0.6 /km in 150-260k steps), and the
    cloning steps hold it near them while PPO fixes what cloning missed. Not part of Roach; off unless bc_data is set.
    The demonstrations are not saved with the model: ``attach_demonstrations`` again after ``load``."""

    bc_data = None

    def attach_demonstrations(self, folder: str, *, steps: int, standing: str, seed: int, layout_mirror: float = 0.0,
                              layout_mix: float = 0.0) -> None:
        from agents.coach.demos import DemoDataset

        self.bc_data = DemoDataset.from_folder(Path(folder))
        keep, go_keep = (int(x) for x in standing.split(","))
        self.bc_idx = np.flatnonzero(self.bc_data.standing_mask(keep, go_keep)) if keep else np.arange(len(self.bc_data))
        self.bc_steps, self.bc_rng, self.bc_layout_mirror = steps, np.random.default_rng(seed), layout_mirror
        self.bc_layout_mix = layout_mix
        print(f"behaviour cloning after each update: {steps} steps on {len(self.bc_idx)} frames of {folder}")

    def _excluded_save_params(self):
        return [*super()._excluded_save_params(), "bc_data", "bc_idx", "bc_steps", "bc_rng", "bc_layout_mirror",
                "bc_layout_mix"]

    def _bc_batch(self, run: int = 16):
        """batch_size frames as runs of `run` consecutive demonstration frames (a cold memory map reads runs
        ~50x faster than scattered rows)."""
        first = self.bc_rng.choice(len(self.bc_idx) - run, self.batch_size // run)
        from agents.coach.bc import augment_layout

        batch = self.bc_data.gather(self.bc_idx[(first[:, None] + np.arange(run)).ravel()])
        return dict(batch, bev=augment_layout(batch["bev"], lambda _: self.bc_rng, mirror=self.bc_layout_mirror,
                                              mix=self.bc_layout_mix))

    def train(self) -> None:
        super().train()
        self._bc_update()

    def _bc_update(self) -> None:
        if self.bc_data is None:
            return
        from agents.coach.bc import bc_losses

        self.policy.set_training_mode(True)
        nll = []
        for _ in range(self.bc_steps):
            loss, terms = bc_losses(self.policy, self._bc_batch(), mode_coef=1.0, value_coef=0.0)
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            nll.append(terms["nll"])
        self.logger.record("train/bc_nll", float(np.mean(nll)))


class IndexedDictRolloutBuffer(DictRolloutBuffer):
    """SB3's Dict rollout buffer that keeps the flat indices of the minibatch it handed out last, so an update can
    add per-sample terms (the anchor's and the exploration targets, flattened with ``swap_and_flatten`` as the
    buffer flattens its own arrays)."""

    batch_inds: Optional[np.ndarray] = None

    def _get_samples(self, batch_inds, env=None):
        self.batch_inds = batch_inds
        return super()._get_samples(batch_inds, env)


class ExploreSuggestions(BaseCallback):
    """Marks, per env, the last ``model.explore_steps`` transitions of an episode that an infraction ended (the
    one that ended it included) with Roach's target for it (``EXPLORE_SUGGEST``). Roach marks them in its rollout
    buffer as the episode ends (carla-roach ppo_buffer.py ``add``); as there, marking reaches back to the rollout's
    start at most. ``CoachPPO`` adds this callback to ``learn`` when explore_coef > 0."""

    def _on_rollout_start(self) -> None:
        m = self.model
        shape = (m.n_steps, m.n_envs, int(np.prod(m.action_space.shape)))
        m._explore = dict(alpha=np.ones(shape, np.float32), beta=np.ones(shape, np.float32),
                          mask=np.zeros(shape, np.float32))

    def _on_step(self) -> bool:
        m = self.model
        pos = m.rollout_buffer.pos  # the index this step's transition is about to take
        for i, (done, info) in enumerate(zip(self.locals["dones"], self.locals["infos"])):
            target = EXPLORE_SUGGEST.get(info.get("termination")) if done else None
            if target is not None:
                dim, alpha, beta = EXPLORE_TARGETS[target]
                steps = slice(max(0, pos + 1 - m.explore_steps), pos + 1)
                m._explore["alpha"][steps, i, dim], m._explore["beta"][steps, i, dim] = alpha, beta
                m._explore["mask"][steps, i, dim] = 1.0
        return True


def evaluate_actions_and_distribution(policy, obs, actions: th.Tensor, *, freeze_actor: bool = False):
    """SB3's ``ActorCriticPolicy.evaluate_actions`` (values, log_prob, entropy) plus the torch distribution, for the
    update's KL terms. ``freeze_actor``: the features extractor and the actor run without autograd, so that only the
    value head (``mlp_extractor.value_net``, ``value_net``) gets gradients (the critic warm-up)."""
    with th.set_grad_enabled(th.is_grad_enabled() and not freeze_actor):
        features = policy.extract_features(obs)
        pi_features, vf_features = (features, features) if policy.share_features_extractor else features
        distribution = policy._get_action_dist_from_latent(policy.mlp_extractor.forward_actor(pi_features))
        log_prob, entropy = distribution.log_prob(actions), distribution.entropy()
    values = policy.value_net(policy.mlp_extractor.forward_critic(vf_features))
    return values, log_prob, entropy, distribution.distribution


def value_head_parameters(policy) -> List[th.nn.Parameter]:
    """What the critic warm-up trains: the value MLP and its output layer. The coach's features extractor is shared
    with the actor (Roach's policy shares it too), so it stays frozen: the warm-up fits a value to the clone's features
    without moving what the clone acts on. A separate critic extractor (share_features_extractor=False) stays frozen
    as well."""
    return [*policy.mlp_extractor.value_net.parameters(), *policy.value_net.parameters()]


def distribution_params(dist) -> th.Tensor:
    """(batch, 2, action_dim): a Beta's (alpha, beta) or a Normal's (loc, scale)."""
    if isinstance(dist, Beta):
        return th.stack([dist.concentration1, dist.concentration0], dim=1)
    return th.stack([dist.loc, dist.scale], dim=1)


def distribution_from_params(kind: type, params: th.Tensor):
    return kind(params[:, 0], params[:, 1])


class CoachPPO(PPOWithBC):
    """``PPOWithBC`` plus what fine-tuning a cloned coach with PPO takes (docs/coach.md "Fine-tuning the cloned coach
    with PPO"). Each is off by default; with all off, ``train`` is SB3's own update.

    - Critic warm-up (``critic_warmup_steps``): the clone comes with an untrained or BC-fitted critic, whose advantages
      would push a good actor off course in the first updates. Every update whose rollout starts before
      critic_warmup_steps env steps trains only ``value_head_parameters`` (with the value loss alone); the actor's
      parameters get no gradient, so Adam leaves them bit for bit, and no behaviour-cloning steps run.
    - Anchor (``anchor_coef``, ``anchor_decay_steps``): adds w(t) x KL(pi_start || pi_theta), summed over the action
      dimensions and averaged over the minibatch, on the rollout's observations. pi_start is ``anchor_policy``, the
      frozen starting policy (``set_anchor``). The forward KL is the kickstarting / policy-distillation loss (Schmitt
      et al. 2018; Roach's own distillation is cross-entropy to its expert): it penalises pi_theta for dropping any
      action the clone takes (braking at a red light), where the reverse KL would let it keep one of the clone's
      modes. w(t) = anchor_coef x max(0, 1 - t / anchor_decay_steps), t = env steps past the critic warm-up
      (anchor_decay_steps 0: w = anchor_coef throughout). The anchor's action distributions are computed once a
      rollout (one forward of the frozen policy over it), not once a minibatch.
    - Roach's exploration term (``explore_coef``, ``explore_steps``): explore_coef x mean over the minibatch and the
      action dimensions of KL(pi_theta || target) on the steps that ``ExploreSuggestions`` marked, as Roach's
      ``exploration_loss`` (carla-roach ppo_policy.py / distributions.py: unmarked dimensions count 0). Beta only.

    Logged: train/critic_warmup (1 during the warm-up), train/anchor_kl, train/anchor_coef, train/explore_loss,
    train/explore_share (share of the rollout's samples with a target). Checkpoints stay SB3 zips that
    ``stable_baselines3.PPO.load`` reads; the anchor is not in them: ``train`` keeps it in OUT/anchor_policy.pth.
    """

    # Class defaults: checkpoints saved before these settings existed load with them off.
    critic_warmup_steps = 0
    anchor_coef = 0.0
    anchor_decay_steps = 0
    explore_coef = 0.0
    explore_steps = 100
    anchor_policy = None
    _explore = None

    def __init__(self, *args, critic_warmup_steps: int = 0, anchor_coef: float = 0.0, anchor_decay_steps: int = 0,
                 explore_coef: float = 0.0, explore_steps: int = 100, **kwargs):
        kwargs.setdefault("rollout_buffer_class", IndexedDictRolloutBuffer)
        super().__init__(*args, **kwargs)
        self.critic_warmup_steps, self.anchor_coef, self.anchor_decay_steps = critic_warmup_steps, anchor_coef, \
            anchor_decay_steps
        self.explore_coef, self.explore_steps = explore_coef, explore_steps

    def _setup_model(self) -> None:
        # A checkpoint saved with SB3's buffer (before IndexedDictRolloutBuffer) gets the indexed one.
        if self.rollout_buffer_class in (None, DictRolloutBuffer):
            self.rollout_buffer_class = IndexedDictRolloutBuffer
        super()._setup_model()

    def _excluded_save_params(self):
        return [*super()._excluded_save_params(), "anchor_policy", "_explore", "eval_seconds"]

    def _init_callback(self, callback, progress_bar: bool = False) -> BaseCallback:
        if self.explore_coef > 0:
            if callback is None:
                callback = []
            elif not isinstance(callback, list):
                callback = [callback if isinstance(callback, BaseCallback) else ConvertCallback(callback)]
            callback = [*callback, ExploreSuggestions()]
        return super()._init_callback(callback, progress_bar)

    def set_anchor(self, state: Dict[str, th.Tensor]) -> None:
        """Freeze a copy of the policy holding ``state`` (the starting policy's weights) as the anchor."""
        with th.random.fork_rng(devices=[]):  # building it draws init weights: keep the run's RNG as it was
            anchor = type(self.policy)(**self.policy._get_constructor_parameters()).to(self.device)
        check_state_dict(anchor, state, "the anchor policy")
        anchor.load_state_dict(state)
        anchor.set_training_mode(False)
        self.anchor_policy = anchor.requires_grad_(False)

    def anchor_weight(self, num_timesteps: Optional[int] = None) -> float:
        """w(t) of the anchor at ``num_timesteps`` (default: now); 0 without an anchor_coef."""
        t = max(0, (self.num_timesteps if num_timesteps is None else num_timesteps) - self.critic_warmup_steps)
        if self.anchor_decay_steps <= 0:
            return float(self.anchor_coef)
        return float(self.anchor_coef) * max(0.0, 1.0 - t / self.anchor_decay_steps)

    def in_critic_warmup(self) -> bool:
        """Whether the update of the rollout just collected is a warm-up one (its rollout began before the limit)."""
        return self.num_timesteps - self.n_steps * self.n_envs < self.critic_warmup_steps

    def anchor_kl(self, obs) -> th.Tensor:
        """KL(pi_start || pi_theta) per observation of a batch (tensors, as the rollout buffer's); no gradient."""
        with th.no_grad():
            start = self.anchor_policy.get_distribution(obs).distribution
            now = self.policy.get_distribution(obs).distribution
            return kl_divergence(start, now).sum(dim=-1)

    def _rollout_anchor_params(self) -> th.Tensor:
        """The anchor's distribution parameters on every sample of the rollout, flattened as the buffer flattens."""
        buf = self.rollout_buffer
        if buf.generator_ready:
            raise RuntimeError("the rollout buffer was flattened before the anchor saw it")
        chunk, parts = max(1, self.batch_size // buf.n_envs), []
        with th.no_grad():
            for s in range(0, buf.buffer_size, chunk):
                obs = {k: th.as_tensor(v[s:s + chunk].reshape(-1, *v.shape[2:]), device=self.device)
                       for k, v in buf.observations.items()}
                parts.append(distribution_params(self.anchor_policy.get_distribution(obs).distribution))
        params = th.cat(parts).reshape(buf.buffer_size, buf.n_envs, *parts[0].shape[1:])
        return params.transpose(0, 1).reshape(-1, *parts[0].shape[1:])

    def train(self) -> None:
        warmup = self.in_critic_warmup()
        if warmup or self.anchor_policy is not None or self.explore_coef > 0:
            self._fine_tune_update(warmup)
        else:
            PPO.train(self)
        if self.critic_warmup_steps:
            self.logger.record("train/critic_warmup", float(warmup))
        if not warmup:
            self._bc_update()

    def _fine_tune_update(self, warmup: bool) -> None:
        """SB3 2.2's ``PPO.train``, line for line, plus the terms of the class doc."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)
        clip_range_vf = None if self.clip_range_vf is None else self.clip_range_vf(self._current_progress_remaining)
        buf = self.rollout_buffer
        anchor = self.anchor_policy is not None and not warmup
        explore = self.explore_coef > 0 and self._explore is not None and not warmup
        if self.anchor_policy is not None:
            weight = self.anchor_weight()
            self.logger.record("train/anchor_coef", weight)
        if anchor:
            anchor_params = self._rollout_anchor_params()
            anchor_kind = Beta if self.policy.dist_type == "beta" else Normal
        if explore:
            targets = {k: th.as_tensor(buf.swap_and_flatten(v), device=self.device) for k, v in self._explore.items()}
            self.logger.record("train/explore_share", float(targets["mask"].amax(dim=1).mean()))
        critic = value_head_parameters(self.policy) if warmup else None
        entropy_losses, pg_losses, value_losses, clip_fractions, anchor_kls, explore_losses = [], [], [], [], [], []
        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            for rollout_data in buf.get(self.batch_size):
                inds = th.as_tensor(buf.batch_inds, device=self.device)
                values, log_prob, entropy, dist = evaluate_actions_and_distribution(
                    self.policy, rollout_data.observations, rollout_data.actions, freeze_actor=warmup)
                values = values.flatten()
                advantages = rollout_data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                ratio = th.exp(log_prob - rollout_data.old_log_prob)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()
                pg_losses.append(policy_loss.item())
                clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
                if clip_range_vf is None:
                    values_pred = values
                else:
                    values_pred = rollout_data.old_values + th.clamp(values - rollout_data.old_values, -clip_range_vf,
                                                                     clip_range_vf)
                value_loss = F.mse_loss(rollout_data.returns, values_pred)
                value_losses.append(value_loss.item())
                entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)
                entropy_losses.append(entropy_loss.item())
                if warmup:
                    loss = self.vf_coef * value_loss
                else:
                    loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                if anchor:
                    kl = kl_divergence(distribution_from_params(anchor_kind, anchor_params[inds]), dist).sum(-1).mean()
                    anchor_kls.append(kl.item())
                    loss = loss + weight * kl
                if explore:
                    mask = targets["mask"][inds]
                    kl = kl_divergence(dist, Beta(targets["alpha"][inds], targets["beta"][inds]))
                    explore_loss = (kl * mask).mean()
                    explore_losses.append(explore_loss.item())
                    loss = loss + self.explore_coef * explore_loss
                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    break
                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(critic if warmup else self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break
        explained_var = explained_variance(buf.values.flatten(), buf.returns.flatten())
        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        if anchor_kls:
            self.logger.record("train/anchor_kl", np.mean(anchor_kls))
        if explore_losses:
            self.logger.record("train/explore_loss", np.mean(explore_losses))
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)


def save_anchor(policy, path: Path) -> Path:
    """The starting policy's float32 weights, atomically (read back with ``load_anchor``)."""
    state = {k: v.detach().cpu().contiguous().clone() for k, v in policy.state_dict().items()}
    with atomic_path(path) as tmp:
        th.save(state, tmp)
    return path

def load_anchor(path: Path, device) -> Dict[str, th.Tensor]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: a run with anchor_coef > 0 writes the starting policy there at "
                                "its start and rebuilds its anchor from it on --resume (or from the first run's "
                                "init_from in options.json, which is not here either); restore one, or start a fresh "
                                "run (another --out)")
    return th.load(path, map_location=device, weights_only=True)
