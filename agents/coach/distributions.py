"""Roach's Beta action distribution as an SB3 ``Distribution`` (docs/reference.md §3).

Each action dimension is an independent Beta(alpha, beta) on x in (0, 1), mapped to the action box by
a = 2x - 1 (acc, steer in [-1, 1]). The Beta has bounded support, so unlike a Gaussian no action mass
is wasted outside the box and no clipping bias enters PPO (Roach's motivation, Zhang et al. 2021).

Conventions (be exact, tests check them against ``scipy.stats.beta(alpha, beta, loc=-1, scale=2)``):
- ``sample``/``mode``/``actions_from_params`` return actions in **a-space** [-1, 1]: that is what SB3's
  PPO stores in its rollout buffer and hands back to ``log_prob``.
- ``log_prob(a)`` is the density in a-space: log p_x((a + 1) / 2) - log 2 per dimension (the constant
  Jacobian of a = 2x - 1). Roach evaluates it in x-space; PPO's ratio exp(logp_new - logp_old) is the
  same either way, but this one is a true density on the box.
- ``entropy()`` is the differential entropy in a-space: H_x + log 2 per dimension, so its gradient (the
  entropy bonus) equals Roach's.

Concentrations: alpha, beta = softplus(linear(latent)) + ``min_concentration``. With the default 1.0 both
exceed 1, so each density is unimodal with an interior mode and zero at the ends (finite log-prob
near a = +-1). Note: Roach's public code (agents/rl_birdview/models/distributions.py, also in MILE) uses
plain softplus (offset 0), allowing U-shaped and boundary-peaked Betas; its exploration targets such
as "go" = Beta(2.5, 1) sit on that boundary. ``min_concentration=0.0`` reproduces Roach exactly.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch as th
from stable_baselines3.common.distributions import Distribution, sum_independent_dims
from torch import nn
from torch.distributions import Beta
from torch.nn import functional as F

# Samples and evaluated actions are kept this far from x = 0 / 1 so log-probs stay finite (Roach: 1e-7;
# 1e-6 is the smallest margin float32 still resolves next to 1.0 with room to spare).
X_EPS = 1e-6


class BetaHead(nn.Module):
    """Latent -> (alpha, beta), each (batch, action_dim): softplus(linear) + min_concentration."""

    def __init__(self, *, latent_dim: int, action_dim: int, min_concentration: float):
        super().__init__()
        self.alpha_net = nn.Linear(latent_dim, action_dim)
        self.beta_net = nn.Linear(latent_dim, action_dim)
        self.min_concentration = min_concentration

    def forward(self, latent: th.Tensor) -> Tuple[th.Tensor, th.Tensor]:
        alpha = F.softplus(self.alpha_net(latent)) + self.min_concentration
        beta = F.softplus(self.beta_net(latent)) + self.min_concentration
        return alpha, beta


def action_to_unit(actions: th.Tensor) -> th.Tensor:
    """a in [-1, 1] -> x in [X_EPS, 1 - X_EPS]."""
    return ((actions + 1.0) / 2.0).clamp(X_EPS, 1.0 - X_EPS)


def unit_to_action(x: th.Tensor) -> th.Tensor:
    """x in [0, 1] -> a = 2x - 1 in [-1, 1]."""
    return 2.0 * x - 1.0


class BetaDistribution(Distribution):
    """Independent Beta per action dimension, actions in [-1, 1] (see the module doc for conventions).

    :param action_dim: number of action dimensions (2 for (acc, steer)).
    :param min_concentration: added to softplus for alpha and beta; 1.0 keeps every density unimodal,
        0.0 is Roach's original parameterisation.
    """

    def __init__(self, action_dim: int, *, min_concentration: float = 1.0):
        super().__init__()
        if min_concentration < 0:
            raise ValueError(f"min_concentration must be >= 0, got {min_concentration}")
        self.action_dim = action_dim
        self.min_concentration = float(min_concentration)
        self.distribution: Optional[Beta] = None

    def proba_distribution_net(self, latent_dim: int) -> BetaHead:
        return BetaHead(latent_dim=latent_dim, action_dim=self.action_dim, min_concentration=self.min_concentration)

    def proba_distribution(self, alpha: th.Tensor, beta: th.Tensor) -> "BetaDistribution":
        self.distribution = Beta(alpha, beta)
        return self

    @property
    def alpha(self) -> th.Tensor:
        """Concentration on x (pulls towards a = +1), shape (batch, action_dim); for distillation."""
        return self.distribution.concentration1

    @property
    def beta(self) -> th.Tensor:
        """Concentration on 1 - x (pulls towards a = -1), shape (batch, action_dim)."""
        return self.distribution.concentration0

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        # Density in a-space: the Jacobian |dx/da| = 1/2 contributes -log 2 per dimension.
        log_prob_x = self.distribution.log_prob(action_to_unit(actions))
        return sum_independent_dims(log_prob_x - math.log(2.0))

    def entropy(self) -> th.Tensor:
        return sum_independent_dims(self.distribution.entropy() + math.log(2.0))

    def sample(self) -> th.Tensor:
        # rsample keeps the reparameterised gradient (Roach), useful for distillation losses.
        x = self.distribution.rsample().clamp(X_EPS, 1.0 - X_EPS)
        return unit_to_action(x)

    def mode(self) -> th.Tensor:
        # Roach's rule: interior mode (a-1)/(a+b-2) when both > 1; the density peaks at x = 0 / 1 when
        # only one side is <= 1; the mean when both are <= 1 (flat or U-shaped, no single mode).
        alpha, beta = self.alpha, self.beta
        interior = (alpha - 1.0) / (alpha + beta - 2.0).clamp_min(1e-12)
        x = th.where((alpha > 1) & (beta > 1), interior, self.distribution.mean)
        x = th.where((alpha <= 1) & (beta > 1), th.zeros_like(x), x)
        x = th.where((alpha > 1) & (beta <= 1), th.ones_like(x), x)
        return unit_to_action(x)

    def actions_from_params(self, alpha: th.Tensor, beta: th.Tensor, deterministic: bool = False) -> th.Tensor:
        self.proba_distribution(alpha, beta)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, alpha: th.Tensor, beta: th.Tensor) -> Tuple[th.Tensor, th.Tensor]:
        actions = self.actions_from_params(alpha, beta)
        return actions, self.log_prob(actions)
