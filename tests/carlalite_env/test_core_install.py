"""The env runs with the core set alone: no torch, torchvision, SB3 or imitation needed."""
import subprocess
import sys

CODE = """
import sys
for m in ("torch", "torchvision", "stable_baselines3", "imitation"):
    sys.modules[m] = None  # importing any of them now raises ImportError
import gymnasium as gym, numpy as np, carlalite_env
from agents.autopilot import Autopilot
env = gym.make("LeaderboardLite-v0", traffic="regular")
obs, info = env.reset(seed=0)
ap = Autopilot(env)
for _ in range(20):
    obs, r, term, trunc, info = env.step(ap.act(obs))
assert set(obs) == set(carlalite_env.OBS_KEYS)
print("ok")
"""


def test_env_and_autopilot_import_without_the_learning_extras():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=300,
                         env={"SDL_VIDEODRIVER": "offscreen", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
