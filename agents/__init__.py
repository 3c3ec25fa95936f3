"""Agents: the rule-based autopilot, the Roach-like coach, vision encoders as SB3 feature extractors, and the
CILRS agent trained by DAgger (agents/cilrs).

Torch-based parts import lazily, so `from agents.autopilot import Autopilot` needs only the env's core set.
"""
from .autopilot import Autopilot

_LAZY = {
    "load_coach": ("agents.coach", "load_coach"),
    "Coach": ("agents.coach", "Coach"),
    "make_encoder": ("agents.encoders", "make_encoder"),
    "CameraEncoderExtractor": ("agents.encoders", "CameraEncoderExtractor"),
    "load_cilrs": ("agents.cilrs", "load_cilrs"),
    "CILRS": ("agents.cilrs", "CILRS"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'agents' has no attribute {name!r}")


__all__ = ["Autopilot", *_LAZY]
