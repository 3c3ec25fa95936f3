"""How the coach's CNN computes: bfloat16 autocast and channels-last tensors, chosen per machine.

These are run-time settings of a policy, not part of its weights or its file: a coach trained in bfloat16 on a
CPU with bf16 units loads and runs in float32 anywhere. results/ppo_speed.md measures both levers.

- ``precision``: agents/hardware.py's settings. "fp32"; "bf16" runs the BEV extractor under ``torch.autocast``
  (weights, optimiser, heads and the action distribution stay float32); "auto" is bf16 on a CPU whose flags name
  bf16 units and fp32 elsewhere (``agents.hardware.resolve_precision``): a CPU without them emulates bf16, many
  times slower than fp32.
- ``channels_last``: the CNN's weights and the BEV in NHWC layout, which oneDNN's convolutions prefer.
"""
from __future__ import annotations

import torch as th

from agents.hardware import resolve_precision


def set_compute(policy, *, precision: str = "fp32", channels_last: bool = False) -> str:
    """Set how ``policy``'s features extractors compute (see the module doc); returns the precision resolved."""
    resolved = resolve_precision(precision, device=th.device(policy.device).type)
    extractors = {id(m): m for m in (policy.features_extractor, getattr(policy, "pi_features_extractor", None),
                                     getattr(policy, "vf_features_extractor", None)) if m is not None}
    for extractor in extractors.values():
        if not hasattr(extractor, "set_compute"):
            raise TypeError(f"{type(extractor).__name__} has no set_compute; precision and channels_last need the "
                            "coach's BevMeasurementsExtractor")
        extractor.set_compute(autocast_dtype=th.bfloat16 if resolved == "bf16" else None, channels_last=channels_last)
    return resolved
