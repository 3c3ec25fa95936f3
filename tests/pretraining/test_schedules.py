"""Schedules are pure functions of the step (pretraining/schedules.py)."""

import numpy as np
import pytest

from pretraining.schedules import cosine_schedule, teacher_temp_schedule, warmup_cosine_schedule


def test_teacher_momentum_endpoints_and_monotonic():
    vals = [cosine_schedule(s, 100, 0.996, 1.0) for s in range(100)]
    assert vals[0] == pytest.approx(0.996) and vals[-1] == pytest.approx(1.0)
    assert np.all(np.diff(vals) >= 0)
    assert cosine_schedule(500, 100, 0.996, 1.0) == 1.0  # clamped after the end
    assert cosine_schedule(49.5, 100, 0.996, 1.0) == pytest.approx(0.998, abs=1e-6)  # half way


def test_lr_warmup_then_cosine():
    f = lambda s: warmup_cosine_schedule(s, total_steps=110, warmup_steps=10, base_value=1.0, final_value=0.01)  # noqa: E731
    assert f(0) == 0.0 and f(5) == pytest.approx(0.5) and f(10) == pytest.approx(1.0) and f(109) == pytest.approx(0.01)
    assert np.all(np.diff([f(s) for s in range(10, 110)]) <= 0)


def test_teacher_temp_warmup():
    assert teacher_temp_schedule(0, warmup_steps=30, warmup_temp=0.04, temp=0.07) == pytest.approx(0.04)
    assert teacher_temp_schedule(15, warmup_steps=30, warmup_temp=0.04, temp=0.07) == pytest.approx(0.055)
    assert teacher_temp_schedule(99, warmup_steps=30, warmup_temp=0.04, temp=0.07) == pytest.approx(0.07)
