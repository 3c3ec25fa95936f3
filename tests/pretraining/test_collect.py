"""The collector drives train conditions only, and tops a pool up on resume (pretraining/collect.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pretraining.collect import collect
from pretraining.pool import ImagePool
from pretraining.splits import TRAIN_TOWNS, TRAIN_WEATHERS, HeldOutConditionError
from tests_pretraining_helpers import ConstantPolicy  # noqa: F401  (placeholder replaced below)
