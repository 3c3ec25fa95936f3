"""The CILRS agent's acting rules: what it does on top of its network's action, reading only its own outputs, the
speed input and (the restart rule) its own memory of the episode. Training never sees them; an agent file carries
them in its ``CILRSConfig`` (docs/cilrs.md, "Acting rules").

- standstill (``standstill_rule``): CIL's inertia rule. Below GO_SPEED, where the speed head reads over 3 m/s off
  the image, acc is at least RESTART_ACC: the image says go where the speed input says stay.
- overspeed (``overspeed_margin``): its mirror. Faster than the speed head's reading plus the margin, acc is at
  most -``overspeed_brake``: the image says slow down (a bend ahead) where the action branch goes on.
- speed limit (``max_speed``): faster than max_speed, acc is at most -``overspeed_brake``, whatever the network
  says: the speed limit of a CARLA agent's controller. Where the camera sees a bend too late, the car meets it no
  faster than this.
- restart (``restart_after_s``): standing (below STAND_SPEED) that long, acc is at least RESTART_ACC until the car
  passes GO_SPEED. A stop the camera does not settle ends (a light a few pixels wide at 64 px); the Leaderboard
  ends an episode blocked after 180 s. It needs each episode's memory: ``memory``, one dict per episode.

``with_acting_rules`` writes a copy of an agent file with other rules (same weights, no training).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

# [m/s], and the env's control step [s] (carlalite_env/env.py: 10 Hz)
STAND_SPEED, GO_SPEED, RESTART_ACC, STEP_S = 0.5, 2.0, 0.4, 0.1
PREDICTED_GO = 3.0  # [m/s] the standstill rule's reading of the speed head (CIL's)
RULE_FIELDS = ("standstill_rule", "overspeed_margin", "overspeed_brake", "max_speed", "restart_after_s")


def apply_acting_rules(config: Any, action: np.ndarray, predicted: np.ndarray, speed: np.ndarray,
                       memory: Optional[Sequence[Dict[str, Any]]] = None) -> np.ndarray:
    """``action`` (N, 2), in place and returned, with the rules of ``config`` (a CILRSConfig) on it; ``predicted``
    the speed head's reading [m/s], ``speed`` the speed input [m/s]. The restart rule counts each episode's
    standing steps in its ``memory`` dict; the count holds between STAND_SPEED and GO_SPEED, so a restart goes on
    until the car moves."""
    speed = np.asarray(speed, np.float32).reshape(-1)
    if config.restart_after_s is not None:
        if memory is None or len(memory) != len(action):
            raise ValueError(f"restart_after_s={config.restart_after_s} needs one memory dict per episode "
                             f"(act_batch(obs_list, memory=[{{}}, ...]) or predict's state), got "
                             f"{'none' if memory is None else len(memory)} for {len(action)} episodes")
        wait = int(round(config.restart_after_s / STEP_S))  # steps: a count has no float drift over a long stop
        for i, (m, v) in enumerate(zip(memory, speed)):
            n = m.get("standing_steps", 0)
            n = n + 1 if v < STAND_SPEED else (0 if v > GO_SPEED else n)
            m["standing_steps"] = n
            if n >= wait:
                action[i, 0] = max(action[i, 0], RESTART_ACC)
    if config.standstill_rule:
        go = (speed < GO_SPEED) & (predicted > PREDICTED_GO)
        action[go, 0] = np.maximum(action[go, 0], RESTART_ACC)
    if config.overspeed_margin is not None:
        slow = speed > predicted + config.overspeed_margin
        action[slow, 0] = np.minimum(action[slow, 0], -config.overspeed_brake)
    if config.max_speed is not None:
        fast = speed > config.max_speed
        action[fast, 0] = np.minimum(action[fast, 0], -config.overspeed_brake)
    return action


def rules_on(**settings) -> Dict[str, Any]:
    """The acting rules among ``settings`` (RULE_FIELDS of ``CILRSConfig``) that are on: None or False is off.
    Raises on a name that is not a rule."""
    bad = sorted(set(settings) - set(RULE_FIELDS))
    if bad:
        raise ValueError(f"unknown acting rules {bad}; valid: {list(RULE_FIELDS)}")
    return {k: v for k, v in settings.items() if v is not None and v is not False}


def with_acting_rules(agent: Union[str, os.PathLike], out_dir: Optional[Union[str, os.PathLike]] = None,
                      **rules) -> Path:
    """A copy of an agent file whose agent acts with other acting rules (RULE_FIELDS of ``CILRSConfig``); the
    weights are the same, so no training: ``<stem>_<digest of its path>_<rules>.pt`` in ``out_dir`` (None: beside
    it), made again when the agent file is newer than the copy. The copy keeps the file's kind and precision: an
    agent file stays one, a head file stays a head file, in float16 only where the source is."""
    from agents.cilrs.model import load_cilrs, read_cilrs_file, save_cilrs, save_cilrs_head

    rules_on(**rules)  # the names checked
    agent = Path(agent)
    tag = hashlib.sha1(str(agent.resolve()).encode()).hexdigest()[:8]  # two runs' agent_head.pt: two copies
    what = "_".join("standstill" if k == "standstill_rule" else f"{k}{v}" for k, v in sorted(rules.items()))
    out = (Path(out_dir) if out_dir is not None else agent.parent) / f"{agent.stem}_{tag}_{what}.pt"
    if not out.is_file() or out.stat().st_mtime < agent.stat().st_mtime:
        model = load_cilrs(agent)
        model.config = replace(model.config, **rules)
        meta = {**model.meta, "acting_rules_on": str(agent), "acting_rules": json.dumps(rules)}
        source = read_cilrs_file(agent)
        if source["encoder_sha256"] is not None:  # a head file (only those carry f_E's digest)
            half = any(str(v.dtype) == "torch.float16" for v in source["state_dict"].values())
            save_cilrs_head(model, out, meta=meta, half=half)
        else:
            save_cilrs(model, out, meta=meta)
    return out


def with_standstill_rule(agent: Union[str, os.PathLike], out_dir: Optional[Union[str, os.PathLike]] = None) -> Path:
    """A copy of an agent file whose agent acts with CIL's standstill rule."""
    return with_acting_rules(agent, out_dir, standstill_rule=True)
