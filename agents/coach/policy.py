"""The coach's network: Roach's XtMaCNN on the privileged BEV + measurements (docs/reference.md §3).

``BevMeasurementsExtractor`` is an SB3 features extractor; ``CoachPolicy`` is SB3's ``ActorCriticPolicy``
with Roach's heads (policy and value MLPs 256, 256, ReLU) and, by default, Roach's Beta action
distribution (``agents/coach/distributions.py``).

BEV scaling: SB3's ``is_image_space`` checks channels only when asked (``check_channels=True``); its
default, used by ``preprocess_obs``, accepts any 3-D uint8 Box bounded by [0, 255]. The 15-channel
BEV Box(0, 255, (15, 96, 96), uint8) therefore *is* an image to SB3 and arrives here already divided by
255 (Roach divides by 255 too). It is also recognised as channel-first (smallest dim first), so SB3 does
not wrap the env in ``VecTransposeImage``. A uint8 BEV whose bounds are not [0, 255] is not an image to
SB3; the extractor then divides by 255 itself.
"""
from __future__ import annotations

from functools import partial
from typing import Any, Dict, List, Optional, Sequence, Type, Union

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from agents.coach.distributions import BetaDistribution

BEV_KEY = "bev"
MEASUREMENTS_KEY = "measurements"
COACH_OBS_KEYS = (BEV_KEY, MEASUREMENTS_KEY)  # the only keys the coach reads

# XtMaCNN conv stack (docs/reference.md §3): (out_channels, kernel, stride).
XTMA_CONVS = ((8, 5, 2), (16, 5, 2), (32, 5, 2), (64, 3, 2), (128, 3, 2), (256, 3, 1))
PADDINGS = ("half", "none")
DIST_TYPES = ("beta", "gaussian")


class BevMeasurementsExtractor(BaseFeaturesExtractor):
    """XtMaCNN: BEV conv stack + measurement MLP, concatenated -> FC 512 -> FC ``features_dim``.

    Reads only ``bev`` and ``measurements``; any other key of the Dict observation (camera, speed,
    command, ...) is ignored, so the coach can act on and label states visited by a camera agent.

    :param observation_space: a Dict space with ``bev`` (C, H, W) and ``measurements`` (M,).
    :param features_dim: output size (Roach: 256).
    :param measurement_arch: hidden sizes of the measurement MLP (Roach: 256, 256).
    :param padding: "half" pads every conv by kernel // 2: needed at our 96 px BEV, where Roach's
        unpadded stack shrinks 96 -> 46 -> 21 -> 9 -> 4 -> 1 and the last 3x3 conv has nothing left;
        with "half" it gives 96 -> 48 -> 24 -> 12 -> 6 -> 3 -> 3 (256 x 3 x 3 = 2304 features).
        "none" is Roach's exact stack (valid convs, 192 px -> 2 x 2).
    :param convs: the conv stack as (out_channels, kernel, stride) rows; default Roach's ``XTMA_CONVS``
        (benchmarks/ppo_speed.py measures a stack sized for 96 px against it).
    :param ignored_measurements: indices of measurement fields zeroed before the MLP. A policy cloned
        from demonstrations that sees its own previous action (``last_acc``, ``last_steer``: fields 3, 4)
        learns to copy it (the "copycat" problem of behaviour cloning, Wen et al. 2020) and then never
        corrects a drift; the BC warm start (``agents/coach/bc``) therefore hides them. Roach (pure RL)
        reads them all: the default ().
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        *,
        features_dim: int = 256,
        measurement_arch: Sequence[int] = (256, 256),
        padding: str = "half",
        convs: Sequence[Sequence[int]] = XTMA_CONVS,
        ignored_measurements: Sequence[int] = (),
    ):
        _check_coach_space(observation_space)
        if padding not in PADDINGS:
            raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
        super().__init__(observation_space, features_dim)
        bev_space = observation_space[BEV_KEY]
        n_channels = bev_space.shape[0]
        if not convs or any(len(row) != 3 or min(int(v) for v in row) < 1 for row in convs):
            raise ValueError(f"convs must be rows of 3 positive ints (out_channels, kernel, stride), got {convs!r}")
        layers: List[nn.Module] = []
        for out_channels, kernel, stride in (tuple(int(v) for v in row) for row in convs):
            pad = kernel // 2 if padding == "half" else 0
            layers += [nn.Conv2d(n_channels, out_channels, kernel, stride=stride, padding=pad), nn.ReLU()]
            n_channels = out_channels
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        # Size the flatten from the space itself (SB3 NatureCNN's trick) so any BEV size works.
        with th.no_grad():
            try:
                n_flatten = self.cnn(th.zeros((1, *bev_space.shape))).shape[1]
            except RuntimeError as err:
                raise ValueError(
                    f"BEV of shape {bev_space.shape} is too small for padding={padding!r}; "
                    f"use one of {PADDINGS} that fits (\"half\" works from 1 px)"
                ) from err

        mlp: List[nn.Module] = []
        in_dim = observation_space[MEASUREMENTS_KEY].shape[0]
        bad = [i for i in ignored_measurements if not 0 <= int(i) < in_dim]
        if bad:
            raise ValueError(f"ignored_measurements {bad} out of range: measurements have {in_dim} fields")
        keep = th.ones(in_dim)
        keep[[int(i) for i in ignored_measurements]] = 0.0
        self.register_buffer("measurement_keep", keep, persistent=False)  # not in the state dict: set by the config
        for width in measurement_arch:
            mlp += [nn.Linear(in_dim, width), nn.ReLU()]
            in_dim = width
        self.measurement_mlp = nn.Sequential(*mlp)
        self.join = nn.Sequential(
            nn.Linear(n_flatten + in_dim, 512), nn.ReLU(), nn.Linear(512, features_dim), nn.ReLU()
        )
        # SB3 divides image spaces by 255 before we see them; otherwise we must (see the module doc).
        self.scale_bev = bev_space.dtype == np.uint8 and not is_image_space(bev_space)
        self.n_flatten = n_flatten
        self.autocast_dtype: Optional[th.dtype] = None  # run-time settings (agents/coach/precision.py)
        self.channels_last = False

    def set_compute(self, *, autocast_dtype: Optional[th.dtype] = None, channels_last: bool = False) -> None:
        """Autocast dtype (None: float32) and memory layout of the forward; the output is float32 either way."""
        self.autocast_dtype, self.channels_last = autocast_dtype, bool(channels_last)
        self.cnn.to(memory_format=th.channels_last if channels_last else th.contiguous_format)

    def forward(self, observations: Dict[str, th.Tensor]) -> th.Tensor:
        bev = observations[BEV_KEY].float()
        if self.scale_bev:
            bev = bev / 255.0
        if self.channels_last:
            bev = bev.contiguous(memory_format=th.channels_last)
        with th.autocast(device_type=bev.device.type, dtype=self.autocast_dtype or th.bfloat16,
                         enabled=self.autocast_dtype is not None):
            bev_features = self.cnn(bev)
            measurement_features = self.measurement_mlp(observations[MEASUREMENTS_KEY].float() * self.measurement_keep)
            features = self.join(th.cat([bev_features, measurement_features], dim=1))
        return features.float()


def _check_coach_space(observation_space: spaces.Space) -> None:
    if not isinstance(observation_space, spaces.Dict):
        raise ValueError(f"the coach needs a Dict observation space with keys {COACH_OBS_KEYS}, got {observation_space}")
    missing = [k for k in COACH_OBS_KEYS if k not in observation_space.spaces]
    if missing:
        raise ValueError(
            f"observation space lacks {missing}; the coach needs {COACH_OBS_KEYS}, has {list(observation_space.spaces)}"
        )
    bev, meas = observation_space[BEV_KEY], observation_space[MEASUREMENTS_KEY]
    if not (isinstance(bev, spaces.Box) and len(bev.shape) == 3):
        raise ValueError(f"'{BEV_KEY}' must be a channel-first Box (C, H, W), got {bev}")
    if not (isinstance(meas, spaces.Box) and len(meas.shape) == 1):
        raise ValueError(f"'{MEASUREMENTS_KEY}' must be a 1-D Box, got {meas}")


def coach_observation_space(observation_space: spaces.Dict) -> spaces.Dict:
    """The sub-space the coach reads (``bev``, ``measurements``) of an env's Dict space."""
    _check_coach_space(observation_space)
    return spaces.Dict({k: observation_space[k] for k in COACH_OBS_KEYS})


class CoachPolicy(ActorCriticPolicy):
    """SB3 actor-critic with Roach's XtMaCNN extractor, 256-256 ReLU heads and a Beta distribution.

    :param dist_type: "beta" (Roach) or "gaussian" = SB3's ``DiagGaussianDistribution``, *unsquashed*:
        SB3 clips its samples to the box before ``env.step`` and in ``predict``, while PPO's log-prob
        is evaluated on the unclipped sample (SB3 only squashes with gSDE). For comparisons only.
    :param min_concentration: Beta only; alpha, beta = softplus(.) + this (1.0: unimodal; Roach: 0.0).
    Other keywords are ``ActorCriticPolicy``'s; defaults follow Roach (net_arch pi/vf 256, 256, ReLU).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        *,
        dist_type: str = "beta",
        min_concentration: float = 1.0,
        net_arch: Optional[Union[List[int], Dict[str, List[int]]]] = None,
        activation_fn: Type[nn.Module] = nn.ReLU,
        features_extractor_class: Type[BaseFeaturesExtractor] = BevMeasurementsExtractor,
        normalize_images: bool = True,
        **kwargs: Any,
    ):
        if dist_type not in DIST_TYPES:
            raise ValueError(f"dist_type must be one of {DIST_TYPES}, got {dist_type!r}")
        if dist_type == "beta":
            if kwargs.get("use_sde"):
                raise ValueError("use_sde=True needs dist_type='gaussian'")
            if not (
                isinstance(action_space, spaces.Box)
                and np.all(action_space.low == -1.0)
                and np.all(action_space.high == 1.0)
            ):
                raise ValueError(f"the Beta coach maps (0, 1) to a Box(-1, 1) action space, got {action_space}")
        if not normalize_images:
            raise ValueError("CoachPolicy needs normalize_images=True: the BEV is uint8 and must be divided by 255")
        # Plain attributes read by _build, which ActorCriticPolicy.__init__ calls.
        self.dist_type = dist_type
        self.min_concentration = float(min_concentration)
        if net_arch is None:
            net_arch = dict(pi=[256, 256], vf=[256, 256])
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            normalize_images=normalize_images,
            **kwargs,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        if self.dist_type != "beta":
            super()._build(lr_schedule)
            return
        # ActorCriticPolicy._build dispatches on SB3's own distributions only; this mirrors it for Beta.
        self.action_dist = BetaDistribution(int(np.prod(self.action_space.shape)), min_concentration=self.min_concentration)
        self._build_mlp_extractor()
        self.action_net = self.action_dist.proba_distribution_net(latent_dim=self.mlp_extractor.latent_dim_pi)
        self.value_net = nn.Linear(self.mlp_extractor.latent_dim_vf, 1)
        if self.ortho_init:
            # SB3's gains; 0.01 on the Beta head starts every state near alpha = beta = softplus(0) + 1.
            module_gains = {self.mlp_extractor: np.sqrt(2), self.action_net: 0.01, self.value_net: 1.0}
            if self.share_features_extractor:
                module_gains[self.features_extractor] = np.sqrt(2)
            else:
                module_gains[self.pi_features_extractor] = np.sqrt(2)
                module_gains[self.vf_features_extractor] = np.sqrt(2)
            for module, gain in module_gains.items():
                module.apply(partial(self.init_weights, gain=gain))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_action_dist_from_latent(self, latent_pi: th.Tensor) -> Distribution:
        if self.dist_type != "beta":
            return super()._get_action_dist_from_latent(latent_pi)
        alpha, beta = self.action_net(latent_pi)
        return self.action_dist.proba_distribution(alpha, beta)

    def _get_constructor_parameters(self) -> Dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(dist_type=self.dist_type, min_concentration=self.min_concentration)
        return data

    def obs_to_tensor(self, observation):
        # Accept the env's full Dict obs (camera, ...): keep only the keys this policy was built on.
        if isinstance(observation, dict) and isinstance(self.observation_space, spaces.Dict):
            observation = {k: v for k, v in observation.items() if k in self.observation_space.spaces}
        return super().obs_to_tensor(observation)
