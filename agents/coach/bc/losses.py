"""The behaviour-cloning loss of one batch (fit, and PPO's cloning steps in ``agents/coach/train.py``).

The actor maximises the Beta log-likelihood of the label (clipped to [-LABEL_CLIP, LABEL_CLIP], where the
unimodal Beta's density stays finite) plus ``mode_coef`` x MSE between the Beta mode (the deterministic action
the coach drives with) and the label. The value head is regressed on the discounted returns from *detached*
features, so a PPO fine-tune (``agents/coach/train.py --init-from``) would start with a sensible critic
without the regression's large gradients having reshaped the actor's features.
"""
from __future__ import annotations

from typing import Dict, Tuple

import numpy as np
import torch as th

from agents.coach.demos import BRAKE_LABEL, STOPPED_MPS
from agents.coach.policy import BEV_KEY, MEASUREMENTS_KEY, CoachPolicy

LABEL_CLIP = 0.98  # Beta targets inside (-1, 1): its log-density is -inf at the box's ends


def bc_losses(policy: CoachPolicy, batch: Dict[str, np.ndarray], *, mode_coef: float, value_coef: float,
              brake_weight: float = 1.0) -> Tuple[th.Tensor, Dict[str, float]]:
    """(total loss, named terms) of one batch: Beta NLL + mode MSE (actor), value MSE on detached features.

    brake_weight: the actor terms of a moving car whose label brakes (speed >= STOPPED_MPS, acc < BRAKE_LABEL:
    ~5 % of the autopilot's frames, which a cloned coach brakes for too softly) count that many times the rest
    (weights normalised to mean 1 in the batch; the reported nll / mode_mse stay unweighted means). The shipped
    coach's fits 8 and 9 use 1.5 (``agents/coach/checkpoints/README.md``)."""
    obs, _ = policy.obs_to_tensor({BEV_KEY: batch["bev"], MEASUREMENTS_KEY: batch["measurements"]})
    target = th.as_tensor(np.clip(batch["actions"], -LABEL_CLIP, LABEL_CLIP), dtype=th.float32)
    features = policy.extract_features(obs)
    if not policy.share_features_extractor:
        features = features[0]
    latent_pi = policy.mlp_extractor.forward_actor(features)
    dist = policy._get_action_dist_from_latent(latent_pi)
    nll_i = -dist.log_prob(target)
    mse_i = ((dist.mode() - target) ** 2).sum(dim=1)
    nll, mode_mse = nll_i.mean(), mse_i.mean()
    if brake_weight != 1.0:
        speed = th.as_tensor(batch["measurements"][:, 0], dtype=th.float32)
        w = th.where((speed >= STOPPED_MPS) & (target[:, 0] < BRAKE_LABEL), float(brake_weight), th.ones(len(target)))
        w = w / w.mean()
        loss = (w * nll_i).mean() + mode_coef * (w * mse_i).mean()
    else:
        loss = nll + mode_coef * mode_mse
    terms = {"nll": nll.item(), "mode_mse": mode_mse.item()}
    if value_coef > 0:
        values = policy.value_net(policy.mlp_extractor.forward_critic(features.detach())).flatten()
        value_mse = ((values - th.as_tensor(batch["returns"], dtype=th.float32)) ** 2).mean()
        loss = loss + value_coef * value_mse
        terms["value_mse"] = value_mse.item()
    terms["loss"] = loss.item()
    return loss, terms
