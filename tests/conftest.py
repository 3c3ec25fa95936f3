import os

# highway-env/pygame: with SDL's "dummy" driver its image observations come back all zeros (docs/reference.md §6)
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(0)
