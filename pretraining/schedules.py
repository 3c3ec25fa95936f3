"""Schedules as pure functions of the step (lightly's ``cosine_schedule``; DINO's utils.cosine_scheduler)."""

from __future__ import annotations

import math


def cosine_schedule(step: int, max_steps: int, start_value: float, end_value: float) -> float:
    """Cosine from ``start_value`` at step 0 to ``end_value`` at step ``max_steps - 1`` (clamped after).

    DINO's teacher momentum: cosine_schedule(step, total, 0.996, 1.0) (paper eq. 2, docs/reference.md §4).
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if max_steps == 1 or step >= max_steps - 1:
        return float(end_value)
    step = max(0, step)
    return float(end_value - (end_value - start_value) * (math.cos(math.pi * step / (max_steps - 1)) + 1) / 2)


def warmup_cosine_schedule(
    step: int, *, total_steps: int, warmup_steps: int, base_value: float, final_value: float, start_warmup_value: float = 0.0
) -> float:
    """Linear warm-up from ``start_warmup_value`` to ``base_value``, then cosine to ``final_value`` (DINO's lr)."""
    if step < warmup_steps:
        return float(start_warmup_value + (base_value - start_warmup_value) * step / warmup_steps)
    return cosine_schedule(step - warmup_steps, max(1, total_steps - warmup_steps), base_value, final_value)


def teacher_temp_schedule(step: int, *, warmup_steps: int, warmup_temp: float = 0.04, temp: float = 0.04) -> float:
    """Teacher temperature: linear from ``warmup_temp`` to ``temp`` over ``warmup_steps``, then constant.

    DINO warms 0.04 -> 0.07 on longer runs; a too high teacher temperature early makes training collapse.
    """
    if warmup_steps <= 0 or step >= warmup_steps:
        return float(temp)
    return float(warmup_temp + (temp - warmup_temp) * max(0, step) / warmup_steps)
