"""The shipped coach's file format: a zip of ``config.json`` + ``policy.pth``, loadable without running code.

SB3's ``PPO.save`` zip stores cloudpickled objects (policy class, kwargs, schedules) in its ``data``
entry, so ``PPO.load`` executes whatever the file says. That is fine for our own resume checkpoints
(``agents/coach/train.py``), not for a coach file that travels. Here instead:
- ``config.json``: plain JSON; spaces as {"type": "Box", "shape", "dtype", "low", "high"} /
  {"type": "Discrete", "n"} / {"type": "Dict", "spaces"}, and the policy's keyword arguments;
- ``policy.pth``: the policy's ``state_dict``, read with ``torch.load(weights_only=True)``.
Only the keys the coach reads (``bev``, ``measurements``) are kept in the observation space.
"""
from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any, Dict, Union

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from agents.coach.policy import BevMeasurementsExtractor, CoachPolicy, coach_observation_space
from carlalite_env.atomic import atomic_path

FORMAT_NAME = "leaderboardlite-coach"
FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "policy.pth"
ACTIVATIONS = {"ReLU": nn.ReLU, "Tanh": nn.Tanh, "ELU": nn.ELU, "LeakyReLU": nn.LeakyReLU}
# The policy keywords a coach file may set; anything else in config.json is an error.
POLICY_KEYS = ("dist_type", "min_concentration", "net_arch", "activation_fn", "share_features_extractor",
               "log_std_init", "features_extractor_kwargs")


def _bound_to_json(bound: np.ndarray) -> Any:
    # JSON has no infinity: write it as the strings "inf" / "-inf"; a uniform bound as one number.
    def one(v: np.generic) -> Any:
        return str(v.item()) if np.isinf(v) else v.item()

    flat = np.asarray(bound).ravel()
    if np.all(flat == flat[0]):
        return one(flat[0])
    return [one(v) for v in flat]


def _bound_from_json(value: Any, shape, dtype) -> np.ndarray:
    values = np.asarray([float(v) for v in value] if isinstance(value, list) else float(value), dtype=np.float64)
    return np.broadcast_to(values.reshape(shape) if values.ndim else values, shape).astype(dtype)


def space_to_json(space: spaces.Space) -> Dict[str, Any]:
    """A gymnasium space as plain JSON data (Box, Discrete and Dict only)."""
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_json(s) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "dtype": np.dtype(space.dtype).name,
                "low": _bound_to_json(space.low), "high": _bound_to_json(space.high)}
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    raise ValueError(f"cannot describe {space} in a coach file; supported: Box, Discrete, Dict")


def space_from_json(data: Dict[str, Any]) -> spaces.Space:
    kind = data.get("type") if isinstance(data, dict) else None
    if kind == "Dict":
        return spaces.Dict({k: space_from_json(v) for k, v in data["spaces"].items()})
    if kind == "Box":
        shape, dtype = tuple(int(n) for n in data["shape"]), np.dtype(data["dtype"])
        return spaces.Box(low=_bound_from_json(data["low"], shape, dtype),
                          high=_bound_from_json(data["high"], shape, dtype), shape=shape, dtype=dtype)
    if kind == "Discrete":
        return spaces.Discrete(int(data["n"]), start=int(data.get("start", 0)))
    raise ValueError(f"unknown space description {data!r}; valid types: Box, Discrete, Dict")


def policy_config(policy: CoachPolicy) -> Dict[str, Any]:
    """The plain-JSON config that rebuilds ``policy`` (see ``build_policy``)."""
    if policy.features_extractor_class is not BevMeasurementsExtractor:
        raise ValueError(f"coach files hold BevMeasurementsExtractor policies, got {policy.features_extractor_class}")
    activation = policy.activation_fn.__name__
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation {activation} cannot be written; valid: {sorted(ACTIVATIONS)}")
    kwargs = dict(policy.features_extractor_kwargs)
    if "measurement_arch" in kwargs:
        kwargs["measurement_arch"] = list(kwargs["measurement_arch"])
    if "ignored_measurements" in kwargs:
        kwargs["ignored_measurements"] = [int(i) for i in kwargs["ignored_measurements"]]
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "observation_space": space_to_json(coach_observation_space(policy.observation_space)),
        "action_space": space_to_json(policy.action_space),
        "policy_kwargs": {
            "dist_type": policy.dist_type,
            "min_concentration": policy.min_concentration,
            "net_arch": policy.net_arch,
            "activation_fn": activation,
            "share_features_extractor": policy.share_features_extractor,
            "log_std_init": policy.log_std_init,
            "features_extractor_kwargs": kwargs,
        },
    }


def build_policy(config: Dict[str, Any], *, device: Union[str, th.device] = "cpu") -> CoachPolicy:
    """A freshly initialised ``CoachPolicy`` from a config written by ``policy_config``."""
    if not isinstance(config, dict) or config.get("format") != FORMAT_NAME:
        raise ValueError(f"not a coach config: 'format' must be {FORMAT_NAME!r}")
    if config.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"coach format_version {config.get('format_version')!r} unsupported; valid: {FORMAT_VERSION}")
    for key in ("observation_space", "action_space", "policy_kwargs"):
        if key not in config:
            raise ValueError(f"coach config lacks {key!r}")
    kwargs = dict(config["policy_kwargs"])
    unknown = sorted(set(kwargs) - set(POLICY_KEYS))
    if unknown:
        raise ValueError(f"unknown policy_kwargs {unknown} in coach config; valid: {list(POLICY_KEYS)}")
    activation = kwargs.pop("activation_fn", "ReLU")
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation_fn {activation!r}; valid: {sorted(ACTIVATIONS)}")
    policy = CoachPolicy(
        space_from_json(config["observation_space"]),
        space_from_json(config["action_space"]),
        lambda _: 0.0,  # no training from a coach file: the optimiser is unused
        activation_fn=ACTIVATIONS[activation],
        **kwargs,
    )
    return policy.to(device)


def save_coach_file(policy: CoachPolicy, path: Union[str, Path]) -> Path:
    """Write ``policy`` in the safe coach format, atomically (tmp file + os.replace)."""
    path = Path(path)
    config = json.dumps(policy_config(policy), indent=2, allow_nan=False)
    weights = io.BytesIO()
    th.save({k: v.detach().cpu() for k, v in policy.state_dict().items()}, weights)
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as archive:
        archive.writestr(CONFIG_NAME, config)
        archive.writestr(WEIGHTS_NAME, weights.getvalue())
    return path


def load_coach_file(path: Union[str, Path], *, device: Union[str, th.device] = "cpu") -> CoachPolicy:
    """Rebuild a ``CoachPolicy`` from a coach file; a corrupt or mismatched file raises ValueError."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if CONFIG_NAME not in names or WEIGHTS_NAME not in names:
                hint = " (an SB3 PPO.save checkpoint? convert it with agents.coach.train.export_checkpoint)" if "data" in names else ""
                raise ValueError(f"{path} is not a coach file: it needs {CONFIG_NAME} and {WEIGHTS_NAME}, "
                                 f"has {sorted(names)}{hint}")
            config = json.loads(archive.read(CONFIG_NAME).decode("utf-8"))
            weights = archive.read(WEIGHTS_NAME)
    except (zipfile.BadZipFile, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not a valid coach file: {err}") from err
    try:
        state = th.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except Exception as err:  # weights_only refuses anything but tensors and plain containers
        raise ValueError(f"{path}: {WEIGHTS_NAME} is not a plain state dict: {err}") from err
    try:
        policy = build_policy(config, device="cpu")
    except (KeyError, TypeError) as err:
        raise ValueError(f"{path}: bad coach config: {err!r}") from err
    check_state_dict(policy, state, path)
    policy.load_state_dict(state)
    return policy.to(device)


def check_state_dict(policy: nn.Module, state: Any, path: Path) -> None:
    if not isinstance(state, dict) or not all(isinstance(v, th.Tensor) for v in state.values()):
        raise ValueError(f"{path}: {WEIGHTS_NAME} must map parameter names to tensors")
    expected = policy.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    bad_shapes = {k: (tuple(state[k].shape), tuple(v.shape)) for k, v in expected.items()
                  if k in state and state[k].shape != v.shape}
    if missing or unexpected or bad_shapes:
        raise ValueError(
            f"{path}: weights do not match the config: missing keys {missing}, unexpected keys {unexpected}, "
            f"bad shapes (file, expected) {bad_shapes}"
        )
