"""The paper's CILRS agent (docs/reference.md §1; paper §3.2 eqs. 3-4, §4.1):

    a_hat(X, u) = sum_i c_i * b_i( f_J( f_E(X), f_M(u) ) ),      u = (speed, one-hot command)

- f_E: ``agents.encoders.make_encoder(method, arch, weights)``: the same torchvision ResNet for every
  pre-training method, global-average-pooled (512-d for resnet18/34, 2048-d for resnet50). The camera is
  resized to ``image_size`` and ImageNet-normalised, as the torchvision/DINO weights expect.
- f_M: 2 FC layers of 128 on (speed / speed_scale, one-hot command) (7 inputs).
- f_J: concat -> FC 512, 512, 256.
- f_A: 6 branches (one per command, carlalite_env.COMMAND_NAMES), each FC 256, 256, 2.
- ReLU after every FC layer except the branch outputs (paper §4.1).
- c_i: the one-hot command, so only the current command's branch reaches the output and gets a gradient
  (the paper's "non-corresponding branches are zeroed out").
- Speed head (CILRS, Codevilla et al. 2019): FC 256, 256, 1 on f_E's features, predicting speed / speed_scale
  for the L1 speed regulariser lambda_S * |s_hat - s| (paper eq. 7).
- ``pool="spatial"`` (not the paper's): f_E's un-pooled layer4 map (512 x 2 x 4 for resnet18 at 64 x 114) goes
  through a neck (1x1 conv to ``neck_channels``, ReLU, flatten, FC ``neck_dim``, ReLU) instead of global
  average pooling, so where things are in the image (the lane's edges, a car ahead in this lane or the next)
  reaches f_J. With a frozen f_E the map is cached once per frame and only the neck and the head train
  (docs/cilrs.md). ``map_stride=16`` runs layer4 dilated, same weights: a 4 x 8 map at 64 x 114.

Action range: the branch outputs are linear, as the paper specifies (no activation on the last layer), and
are trained with L1 against labels in [-1, 1]; ``predict`` clips them to the action box [-1, 1]^2
(acc, steer). A tanh would change the paper's architecture and slow learning near the box's edges (full
brake, full steer), where the expert's labels often sit.

Agent file (``save_cilrs`` / ``load_cilrs``): one ``torch.save``'d dict, read with
``torch.load(weights_only=True)`` so loading never runs code from the file::

    {"format": "leaderboardlite.cilrs/1",
     "config": "<JSON of CILRSConfig>",       # a plain JSON string
     "state_dict": {...},                      # CILRS.state_dict(), CPU tensors
     "meta": "<JSON>"}                         # free-form: round, epoch, losses, data size

written atomically (temporary file + os.replace). The encoder's pre-training weights live in the state
dict, so the file is self-contained; ``config.weights`` only records where they came from.

Head file (``save_cilrs_head``), for an agent whose f_E is frozen (``freeze="all"``): everything but f_E, in
half precision (3.5 MB for resnet18 instead of 52 MB), plus a digest of f_E's tensors::

    {"format": "leaderboardlite.cilrs-head/1", "config": ..., "state_dict": {non-f_E tensors}, "meta": ...,
     "encoder_sha256": "<hex>"}

With f_E partly frozen (``freeze="k"``: its first k stages fixed, the rest fine-tuned) the file also holds the
trained stages (layer4 of resnet18: +17 MB in float16), and the digest covers the fixed stages only.

``load_cilrs`` reads both. For a head file it rebuilds f_E from the config (its weights file, else the method's
shipped file, or the seeded random init) and refuses one whose digest differs. This is how the study commits
its frozen-mode agents (benchmarks/study.py's stage archive).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agents.encoders import (ARCHS, ENCODER_METHODS, STAGE_PREFIXES, ImageNormalize, atomic_torch_save, dilate_last_stage,
                             freeze_encoder, make_encoder)
from agents.cilrs.rules import apply_acting_rules
from carlalite_env.config import DEFAULT_CONFIG

AGENT_FORMAT = "leaderboardlite.cilrs/1"
HEAD_FORMAT = "leaderboardlite.cilrs-head/1"
HEAD_PREFIXES = ("neck.", "measurements.", "join.", "branches.", "speed_head.")  # the trained parts of a frozen agent
N_COMMANDS = 6  # carlalite_env.COMMAND_NAMES (Roach's remap of CARLA's RoadOption)
OBS_KEYS = ("camera", "speed", "command")  # all the agent ever reads
POOL_CHOICES = ("avg", "spatial")
MAP_STRIDES = (32, 16)  # f_E's output stride with pool="spatial": 16 dilates layer4
FREEZE_CHOICES = ("none", "bn", "all", "1", "2", "3", "4")  # "k": f_E's first k stages (stem, layer1..) fixed


@dataclass(frozen=True)
class CILRSConfig:
    """Architecture of a CILRS agent. Layer widths default to the paper's (docs/reference.md §1)."""

    method: str = "imagenet"  # where f_E's weights come from (agents.encoders.ENCODER_METHODS)
    arch: str = "resnet50"  # f_E's torchvision ResNet (paper: resnet50; resnet18/34 for CPU runs)
    weights: Optional[str] = None  # f_E's pre-training checkpoint (None: the method's default); provenance only once saved
    image_size: Tuple[int, int] = (128, 228)  # (h, w) [px] the camera is resized to (paper: "smaller than 224")
    measurement_dims: Tuple[int, ...] = (128, 128)  # f_M
    join_dims: Tuple[int, ...] = (512, 512, 256)  # f_J
    branch_dims: Tuple[int, ...] = (256, 256)  # hidden layers of each f_A branch; its output layer has 2 units
    speed_dims: Tuple[int, ...] = (256, 256)  # hidden layers of the speed head; output 1
    n_commands: int = N_COMMANDS
    speed_scale: float = 12.0  # [m/s] speed input and speed target are divided by this (keeps them O(1))
    freeze: str = "none"  # f_E fine-tuning: none (the paper: all trained) | bn (BatchNorm fixed, for small CPU batches) | all
    # | "1".."4": the first k of f_E's 5 stages (stem, layer1..layer4) fixed, the rest trained ("4": layer4 only)
    seed: Optional[int] = None  # init seed of f_E for method="random"
    pool: str = "avg"  # avg: f_E's global average pool (the paper) | spatial: a neck on f_E's un-pooled map
    neck_channels: int = 64  # spatial: 1x1 conv channels on the map
    neck_dim: int = 512  # spatial: the neck's output, f_E's feature for f_J and the speed head
    map_stride: int = 32  # spatial: f_E's output stride; 16 runs layer4 dilated (agents.encoders.dilate_last_stage)
    fixed_bn: bool = False  # f_E's BatchNorm keeps its pre-trained statistics (eval mode) while its stages train: a
    # head fitted on the frozen f_E then starts from the same features (freeze="k" from a freeze="all" agent)
    standstill_rule: bool = False  # CIL's inertia rule when acting (agents/cilrs/rules.py); training never sees it
    overspeed_margin: Optional[float] = None  # [m/s] when acting: faster than the speed head's reading + this, acc is
    # at most -overspeed_brake (the image says slow down where the action branch goes on: docs/cilrs.md); None: off
    overspeed_brake: float = 0.5
    max_speed: Optional[float] = None  # [m/s] when acting: faster than this, acc is at most -overspeed_brake (a
    # controller's speed limit: agents/cilrs/rules.py); None: off
    restart_after_s: Optional[float] = None  # [s] when acting: standing (< STAND_SPEED) this long, acc is at least
    # RESTART_ACC until the car passes GO_SPEED (agents/cilrs/rules.py). Needs each episode's memory; None: off

    def __post_init__(self):
        if self.method not in ENCODER_METHODS:
            raise ValueError(f"method={self.method!r}; valid: {list(ENCODER_METHODS)}")
        if self.arch not in ARCHS:
            raise ValueError(f"arch={self.arch!r}; valid: {list(ARCHS)}")
        size = tuple(int(v) for v in self.image_size)
        if len(size) != 2 or min(size) < 16:
            raise ValueError(f"image_size must be (h, w) with both >= 16 px, got {self.image_size!r}")
        object.__setattr__(self, "image_size", size)
        for name in ("measurement_dims", "join_dims", "branch_dims", "speed_dims"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if self.speed_scale <= 0:
            raise ValueError("speed_scale must be > 0")
        if self.freeze not in FREEZE_CHOICES:
            raise ValueError(f"freeze={self.freeze!r}; valid: {list(FREEZE_CHOICES)} ('k': f_E's first k stages fixed)")
        if self.pool not in POOL_CHOICES:
            raise ValueError(f"pool={self.pool!r}; valid: {list(POOL_CHOICES)}")
        if self.map_stride not in MAP_STRIDES:
            raise ValueError(f"map_stride={self.map_stride!r}; valid: {list(MAP_STRIDES)}")
        if self.overspeed_margin is not None and (self.overspeed_margin < 0 or not 0 <= self.overspeed_brake <= 1):
            raise ValueError(f"overspeed_margin must be >= 0 (or None: off) and 0 <= overspeed_brake <= 1, got "
                             f"{self.overspeed_margin}, {self.overspeed_brake}")
        if self.max_speed is not None and (not self.max_speed > 0 or not 0 <= self.overspeed_brake <= 1):
            raise ValueError(f"max_speed must be > 0 m/s (or None: off) and 0 <= overspeed_brake <= 1, got "
                             f"{self.max_speed}, {self.overspeed_brake}")
        if self.restart_after_s is not None and not self.restart_after_s > 0:
            raise ValueError(f"restart_after_s must be > 0 (or None: off), got {self.restart_after_s}")
        if self.map_stride != 32 and self.pool != "spatial":
            raise ValueError(f"map_stride={self.map_stride} needs pool='spatial' (the paper's pooled f_E keeps 32)")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "CILRSConfig":
        data = json.loads(text)
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - valid
        if unknown:
            raise ValueError(f"unknown CILRS config keys {sorted(unknown)}; valid: {sorted(valid)}")
        return cls(**data)


def image_size_for(size: Union[int, Sequence[int]], camera_hw: Optional[Sequence[int]] = None) -> Tuple[int, int]:
    """The (h, w) [px] frames are resized to: an int is the camera's shorter side (aspect kept, like torchvision's
    Resize), (h, w) is exact. ``camera_hw``: the camera's (h, w) (None: the env's default camera,
    ``carlalite_env.config.DEFAULT_CONFIG["camera"]``). The one conversion the agent, its data and the study use."""
    if isinstance(size, (int, np.integer)):
        if camera_hw is None:
            camera_hw = (DEFAULT_CONFIG["camera"]["height"], DEFAULT_CONFIG["camera"]["width"])
        h, w = int(camera_hw[0]), int(camera_hw[1])
        s = int(size) / min(h, w)
        return (max(1, round(h * s)), max(1, round(w * s)))
    h, w = size
    return (int(h), int(w))


def resize_frames(camera: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, h, w) in [0, 1]. The one resize used by the agent and by the
    dataset writer (``store_size``), so stored frames and live frames go through the same filter."""
    x = camera.permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    return x


def mlp(in_dim: int, dims: Sequence[int], *, last_activation: bool) -> nn.Sequential:
    """FC layers of widths ``dims`` with ReLU after each (after the last one only if ``last_activation``)."""
    layers = []
    for i, d in enumerate(dims):
        layers.append(nn.Linear(in_dim, d))
        if last_activation or i < len(dims) - 1:
            layers.append(nn.ReLU())
        in_dim = d
    return nn.Sequential(*layers)


class CILRS(nn.Module):
    """The CILRS network and its SB3-style ``predict``. Build with ``CILRS(config)``; ``encoder`` overrides
    f_E (e.g. a freshly pre-trained backbone) instead of ``make_encoder(config.method, ...)``."""

    episode_memory = True  # act_batch takes one dict per episode that it keeps between steps (the restart rule)

    def __init__(self, config: CILRSConfig, *, encoder: Optional[nn.Module] = None, load_encoder_weights: bool = True):
        super().__init__()
        self.config = config
        if encoder is None:
            if load_encoder_weights:
                kw = {"seed": config.seed} if (config.method == "random" and config.seed is not None) else {}
                encoder = make_encoder(config.method, config.arch, config.weights, **kw)
            else:  # the architecture only: its weights come from an agent file's state dict
                encoder = make_encoder("random", config.arch)
        self.normalize = ImageNormalize()
        self.encoder = encoder  # f_E
        feat = int(encoder.out_dim)
        if config.map_stride == 16:
            dilate_last_stage(encoder)
        if config.pool == "spatial":
            was_training = encoder.training
            with torch.no_grad():  # in eval mode: a forward in train mode would move BatchNorm's running statistics
                self.map_shape = tuple(encoder.eval().forward_map(torch.zeros(1, 3, *config.image_size)).shape[1:])
            encoder.train(was_training)
            c, h, w = self.map_shape
            self.neck = nn.Sequential(nn.Conv2d(c, config.neck_channels, 1), nn.ReLU(), nn.Flatten(),
                                      nn.Linear(config.neck_channels * h * w, config.neck_dim), nn.ReLU())
            feat = config.neck_dim
        self.measurements = mlp(1 + config.n_commands, config.measurement_dims, last_activation=True)  # f_M
        self.join = mlp(feat + config.measurement_dims[-1], config.join_dims, last_activation=True)  # f_J
        self.branches = nn.ModuleList(  # f_A: one per command, linear output
            [mlp(config.join_dims[-1], (*config.branch_dims, 2), last_activation=False) for _ in range(config.n_commands)]
        )
        self.speed_head = mlp(feat, (*config.speed_dims, 1), last_activation=False)
        self._eval_modules = freeze_encoder(self.encoder, config.freeze) if hasattr(self.encoder, "stages") else []
        if config.fixed_bn:
            self._eval_modules += [m for m in self.encoder.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        k = self.frozen_stages
        if 0 < k < 5:  # what a partly frozen f_E's fixed stages output: the cached input of its trained stages
            with torch.no_grad():
                self.frozen_shape = tuple(encoder.eval().forward_stages(torch.zeros(1, 3, *config.image_size), 0, k)
                                          .shape[1:])
        self.train()  # a frozen f_E's BatchNorm is in eval mode from the start, not only after the first .train()

    def train(self, mode: bool = True) -> "CILRS":
        super().train(mode)
        for m in self._eval_modules:  # frozen BatchNorm keeps its (pre-training) running statistics
            m.eval()
        return self

    # ------------------------------------------------------------------------------------------- forward
    def forward(self, camera: torch.Tensor, speed: torch.Tensor, command: torch.Tensor) -> Dict[str, torch.Tensor]:
        """camera uint8 (B, H, W, 3); speed (B,) or (B, 1) [m/s]; command (B,) int in 0..5.

        Returns {"action": (B, 2) the command's branch (unclipped), "branches": (B, 6, 2) all of them,
        "speed": (B,) predicted speed / speed_scale}.
        """
        return self.head(self.encode(camera), speed, command)

    def encode(self, camera: torch.Tensor) -> torch.Tensor:
        """f_E(X): camera uint8 (B, H, W, 3) -> features (B, out_dim). With ``freeze="all"`` (eval-mode BN, no
        gradient) this is a fixed function of the frame, so it can be computed once and cached
        (agents/cilrs/frozen.py)."""
        x = self.normalize(resize_frames(camera, self.config.image_size))
        return self.encoder.forward_map(x) if self.config.pool == "spatial" else self.encoder(x)

    @property
    def frozen_stages(self) -> int:
        """How many of f_E's 5 stages are fixed functions of the frame (5: all; 0: f_E trains, or only its BN is
        fixed, which still changes nothing a cache could hold)."""
        f = self.config.freeze
        return 5 if f == "all" else (int(f) if f.isdigit() else 0)

    def encode_frozen(self, camera: torch.Tensor) -> torch.Tensor:
        """The fixed part of the network on camera uint8 (B, H, W, 3): f_E(X) with ``freeze="all"`` (``encode``),
        the output of the first k stages with ``freeze="k"``. It is computed once per frame and cached
        (agents/cilrs/frozen.py); ``from_frozen`` runs the rest."""
        k = self.frozen_stages
        if k == 0:
            raise ValueError(f"freeze={self.config.freeze!r} fixes no stage of f_E: nothing to cache")
        if k == 5:
            return self.encode(camera)
        return self.encoder.forward_stages(self.normalize(resize_frames(camera, self.config.image_size)), 0, k)

    def from_frozen(self, feat: torch.Tensor, speed: torch.Tensor, command: torch.Tensor) -> Dict[str, torch.Tensor]:
        """``forward`` from ``encode_frozen``'s output (flattened or not): the trained stages of f_E, then ``head``."""
        k = self.frozen_stages
        if k == 0:
            raise ValueError(f"freeze={self.config.freeze!r} fixes no stage of f_E: there are no cached features to run from")
        if k == 5:
            return self.head(feat, speed, command)
        fmap = self.encoder.forward_stages(feat.reshape(len(feat), *self.frozen_shape), k, 5)
        return self.head(fmap if self.config.pool == "spatial" else fmap.mean(dim=(2, 3)), speed, command)

    def head(self, feat: torch.Tensor, speed: torch.Tensor, command: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Everything after f_E (f_M, f_J, the branches, the speed head) on features (B, out_dim), or on f_E's
        map (B, C, h, w) or its flattened (B, C*h*w) with ``pool="spatial"``; as ``forward``."""
        cfg = self.config
        if cfg.pool == "spatial":
            feat = self.neck(feat.reshape(len(feat), *self.map_shape))
        command = command.long().reshape(-1)
        if command.numel() and (int(command.min()) < 0 or int(command.max()) >= cfg.n_commands):
            raise ValueError(f"command must lie in 0..{cfg.n_commands - 1}, got {command.tolist()}")
        one_hot = F.one_hot(command, cfg.n_commands).to(feat.dtype)  # c_i of eq. 4
        u = torch.cat([speed.reshape(-1, 1).to(feat.dtype) / cfg.speed_scale, one_hot], dim=1)
        j = self.join(torch.cat([feat, self.measurements(u)], dim=1))
        branches = torch.stack([b(j) for b in self.branches], dim=1)  # (B, n_commands, 2)
        action = (one_hot.unsqueeze(-1) * branches).sum(dim=1)  # eq. 4: sum_i c_i b_i
        return {"action": action, "branches": branches, "speed": self.speed_head(feat).squeeze(-1)}

    # ------------------------------------------------------------------------------------------- predict
    def predict(self, observation: Mapping[str, Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """SB3-style: (action(s) in [-1, 1]^2, state) for one Dict obs or a batch (leading axis). The state is None
        unless the restart rule is on; then it is each episode's standing steps, to pass back with the next
        observation (and ``episode_start`` True where an episode begins), as SB3's recurrent policies take it.

        Reads ``camera`` (H, W, 3) uint8, ``speed`` (1,) and ``command`` (int); other keys are ignored.
        The agent is deterministic, so ``deterministic`` has no effect (kept for the SB3 signature).
        """
        missing = [k for k in OBS_KEYS if k not in observation]
        if missing:
            raise KeyError(f"observation lacks {missing}; the CILRS agent reads {list(OBS_KEYS)}, got {list(observation)}")
        camera = np.asarray(observation["camera"])
        batched = camera.ndim == 4
        if camera.ndim not in (3, 4) or camera.shape[-1] != 3:
            raise ValueError(f"camera must be (H, W, 3) or (B, H, W, 3) uint8, got {camera.shape}")
        camera = camera if batched else camera[None]
        n = len(camera)
        speed = np.asarray(observation["speed"], np.float32).reshape(n)
        command = np.asarray(observation["command"], np.int64).reshape(n)
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                device = next(self.parameters()).device
                out = self(torch.as_tensor(np.ascontiguousarray(camera), device=device),
                           torch.as_tensor(speed, device=device), torch.as_tensor(command, device=device))
        finally:
            self.train(was_training)
        memory = None
        if self.config.restart_after_s is not None:  # SB3's recurrent contract: state in, state out
            standing = np.zeros(n, np.int64) if state is None else np.asarray(state, np.int64).reshape(n).copy()
            if episode_start is not None:
                standing[np.asarray(episode_start, bool).reshape(n)] = 0
            memory = [{"standing_steps": int(v)} for v in standing]
        action = self._act(out, speed, memory)
        state = None if memory is None else np.array([m["standing_steps"] for m in memory], np.int64)
        return (action if batched else action[0]), state

    def act_batch(self, obs_list: Sequence[Mapping[str, Any]],
                  memory: Optional[Sequence[Dict[str, Any]]] = None) -> np.ndarray:
        """Actions (N, 2) in [-1, 1]^2 for N Dict observations of N episodes, in one forward (eval mode, no
        autograd): the batched evaluation of benchmarks.evaluation. Row i equals ``predict(obs_list[i])`` up to
        float rounding (a batch of N runs other conv kernels than a batch of 1: ~1e-8 apart). ``memory``: one dict
        per episode, empty at its start, that the agent keeps between steps (the restart rule's clock)."""
        if not len(obs_list):
            return np.zeros((0, 2), np.float32)
        missing = [k for k in OBS_KEYS if k not in obs_list[0]]
        if missing:
            raise KeyError(f"observation lacks {missing}; the CILRS agent reads {list(OBS_KEYS)}, got {list(obs_list[0])}")
        camera = np.stack([np.asarray(o["camera"]) for o in obs_list])
        if camera.ndim != 4 or camera.shape[-1] != 3:
            raise ValueError(f"each camera must be (H, W, 3) uint8, got {camera.shape[1:]}")
        speed = np.array([np.asarray(o["speed"], np.float32).reshape(()) for o in obs_list], np.float32)
        command = np.array([int(np.asarray(o["command"]).reshape(())) for o in obs_list], np.int64)
        was_training = self.training
        if was_training:  # (walking the modules costs ~2 ms a call: the evaluation engine keeps it in eval mode)
            self.eval()
        try:
            with torch.inference_mode():
                device = next(self.parameters()).device
                out = self(torch.as_tensor(camera, device=device), torch.as_tensor(speed, device=device),
                           torch.as_tensor(command, device=device))
        finally:
            if was_training:
                self.train(True)
        return self._act(out, speed, memory)

    def _act(self, out: Dict[str, torch.Tensor], speed: np.ndarray,
             memory: Optional[Sequence[Dict[str, Any]]] = None) -> np.ndarray:
        """The branch's action clipped to the box, with the config's acting rules on top (agents/cilrs/rules.py:
        standstill, overspeed, restart; ``memory`` is each episode's, for the restart rule)."""
        action = np.clip(out["action"].float().cpu().numpy().astype(np.float32), -1.0, 1.0)
        c = self.config
        predicted = out["speed"].float().cpu().numpy().reshape(-1) * c.speed_scale  # [m/s], the speed head's reading
        return apply_acting_rules(c, action, predicted, speed, memory)


# ----------------------------------------------------------------------------------------------- files

def save_cilrs(model: CILRS, path: Union[str, os.PathLike], *, meta: Optional[Mapping[str, Any]] = None) -> Path:
    """Write ``model`` as an agent file (module docstring), atomically."""
    payload = {
        "format": AGENT_FORMAT,
        "config": model.config.to_json(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": json.dumps(dict(meta or {}), default=str, sort_keys=True),
    }
    return atomic_torch_save(payload, path)


def frozen_prefixes(config: CILRSConfig) -> Tuple[str, ...]:
    """f_E's state-dict prefixes that a head file leaves out and rebuilds: all of f_E with ``freeze="all"``, its
    first k stages with ``freeze="k"``."""
    if config.freeze == "all":
        return ("",)
    if config.freeze.isdigit():
        return tuple(p for stage in STAGE_PREFIXES[:int(config.freeze)] for p in stage)
    raise ValueError(f"a head file needs a fixed f_E (freeze 'all' or '1'..'4'), this agent has freeze={config.freeze!r}: "
                     "use save_cilrs")


def encoder_digest(encoder: nn.Module, prefixes: Sequence[str] = ("",)) -> str:
    """sha256 of f_E's tensors whose names start with one of ``prefixes`` (default: all), names, shapes and float32
    values, sorted by name: the same number for the same weights however they were loaded."""
    h = hashlib.sha256()
    for k, v in sorted(encoder.state_dict().items()):
        if not k.startswith(tuple(prefixes)):
            continue
        v = v.detach().cpu()
        v = v.float() if v.is_floating_point() else v
        h.update(f"{k}:{tuple(v.shape)}:{v.dtype}".encode())
        h.update(v.contiguous().numpy().tobytes())
    return h.hexdigest()


def save_cilrs_head(model: CILRS, path: Union[str, os.PathLike], *, meta: Optional[Mapping[str, Any]] = None,
                    half: bool = True) -> Path:
    """Write a frozen-f_E agent as a head file (module docstring): f_E's fixed stages left out (all of f_E with
    ``freeze="all"``), the trained tensors in float16 (``half=False``: as trained, float32, twice the size; the
    rounding moves a closed-loop score by a route or two, docs/cilrs.md)."""
    fixed = tuple(f"encoder.{p}" for p in frozen_prefixes(model.config))
    trained = (*HEAD_PREFIXES, "encoder.") if half else ()  # in float16; the rest (the input normalisation) as it is
    state = {k: (v.detach().cpu().half() if k.startswith(trained) and v.is_floating_point() else v.detach().cpu())
             for k, v in model.state_dict().items() if not k.startswith(fixed)}
    payload = {"format": HEAD_FORMAT, "config": model.config.to_json(), "state_dict": state,
               "encoder_sha256": encoder_digest(model.encoder, frozen_prefixes(model.config)),
               "meta": json.dumps(dict(meta or getattr(model, "meta", {}) or {}), default=str, sort_keys=True)}
    return atomic_torch_save(payload, path)


def read_cilrs_file(path: Union[str, os.PathLike]) -> Dict[str, Any]:
    """The agent file's contents {"config": CILRSConfig, "state_dict", "meta": dict, "encoder_sha256": str or
    None (head files only)}; clear errors otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no CILRS agent file at {path} (train one with examples/train_cilrs_dagger.py)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, corrupt, or a pickle that would need code to load
        raise ValueError(f"{path} is not a readable CILRS agent file (torch.load(weights_only=True) failed: {e})") from e
    if not (isinstance(obj, dict) and obj.get("format") in (AGENT_FORMAT, HEAD_FORMAT)):
        raise ValueError(f"{path} is not a CILRS agent file: expected a dict with format {AGENT_FORMAT!r} or "
                         f"{HEAD_FORMAT!r} (written by agents.cilrs.save_cilrs / save_cilrs_head)")
    try:
        config = CILRSConfig.from_json(obj["config"])
        meta = json.loads(obj.get("meta") or "{}")
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: bad CILRS config in the agent file: {e}") from e
    return {"config": config, "state_dict": obj["state_dict"], "meta": meta,
            "encoder_sha256": obj.get("encoder_sha256") if obj["format"] == HEAD_FORMAT else None}


def _rebuild_frozen_encoder(config: CILRSConfig, digest: str, path: Path) -> nn.Module:
    """f_E of a head file: from its recorded weights file if it is here, else the method's default (shipped file,
    seeded random init); it must match the recorded digest."""
    tried = []
    for weights in dict.fromkeys([config.weights, None]):
        if weights is not None and not Path(weights).is_file():
            tried.append(f"{weights} (absent)")
            continue
        kw = {"seed": config.seed} if (config.method == "random" and config.seed is not None) else {}
        try:
            enc = make_encoder(config.method, config.arch, None if config.method == "random" else weights, **kw)
        except (FileNotFoundError, ValueError) as e:
            tried.append(f"{weights or 'default'} ({e})")
            continue
        if encoder_digest(enc, frozen_prefixes(config)) == digest:
            return enc
        tried.append(f"{weights or 'the ' + config.method + ' default'} (other weights: digest differs)")
    raise ValueError(f"{path}: head file of a frozen {config.method}/{config.arch} agent, but no encoder here matches "
                     f"its f_E (sha256 {digest[:12]}...); tried {tried}")


def load_cilrs(path: Union[str, os.PathLike], device: Union[str, torch.device] = "cpu") -> CILRS:
    """Load an agent file or a head file into a ``CILRS`` in eval mode. Raises FileNotFoundError / ValueError
    (corrupt file, other format, weights that do not match the config naming the offending keys, or a head
    file whose f_E cannot be rebuilt here)."""
    path = Path(path)
    content = read_cilrs_file(path)
    config, state = content["config"], dict(content["state_dict"])
    if content["encoder_sha256"] is not None:
        encoder = _rebuild_frozen_encoder(config, content["encoder_sha256"], path)
        model = CILRS(config, encoder=encoder)
        state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}  # float16 in the file
        state.update({f"encoder.{k}": v for k, v in encoder.state_dict().items() if f"encoder.{k}" not in state})
    else:
        model = CILRS(config, load_encoder_weights=False)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or wrong:
        raise ValueError(f"{path}: weights do not match its config {config}: missing {missing[:6]}, "
                         f"unexpected {unexpected[:6]}, wrong shapes {wrong[:6]}")
    model.load_state_dict(state, strict=True)
    model.meta = content["meta"]
    return model.to(device).eval()
