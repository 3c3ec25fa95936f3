"""The committed CILRS agent (agents/cilrs/checkpoints/): its head file loads without code, rebuilds f_E from the
shipped encoder it was trained on (digest-checked), and acts in the action box, with and without the standstill
rule."""
from pathlib import Path

import numpy as np

from agents.cilrs import load_cilrs
from agents.cilrs.rules import with_standstill_rule

SHIPPED = Path(__file__).resolve().parents[2] / "agents" / "cilrs" / "checkpoints" / "recipe_spatial_r0.pt"


def test_shipped_recipe_agent_loads_and_acts(tmp_path):
    agent = load_cilrs(SHIPPED)
    assert agent.config.pool == "spatial" and agent.config.freeze == "all" and agent.config.method == "supervised"
    rng = np.random.default_rng(0)
    obs = [{"camera": rng.integers(0, 255, (144, 256, 3), dtype=np.uint8), "speed": np.array([0.0], np.float32),
            "command": c} for c in range(6)]
    actions = agent.act_batch(obs)
    assert actions.shape == (6, 2) and np.all(np.abs(actions) <= 1.0)
    copy = tmp_path / SHIPPED.name
    copy.write_bytes(SHIPPED.read_bytes())
    ruled = load_cilrs(with_standstill_rule(copy))
    assert ruled.config.standstill_rule
    assert np.all(ruled.act_batch(obs)[:, 0] >= actions[:, 0])  # the rule only ever raises acc
    np.testing.assert_allclose(ruled.act_batch(obs)[:, 1], actions[:, 1])
