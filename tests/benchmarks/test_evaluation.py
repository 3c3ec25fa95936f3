"""benchmarks.evaluation: lockstep episodes give the rows of episodes run one at a time; CILRS's act_batch."""
import numpy as np
import pytest

from benchmarks.evaluation import EpisodeJob, comparable, episode_row, run_episodes
from carlalite_env.env import LeaderboardLiteEnv


class LaneKeeper:
    """A deterministic camera agent whose act depends on its own observation only: steers onto the route from the
    heading error and lateral offset and drives ~6 m/s, minus a camera-brightness term (so a camera frame drawn
    wrong by a neighbour episode in the same process would change the trajectory)."""

    obs_keys = ("camera", "measurements", "speed", "command")

    def act(self, obs):
        m, v = obs["measurements"], float(obs["speed"][0])
        bright = float(obs["camera"][::8, ::8].mean()) / 255.0
        acc = np.clip(0.5 * (6.0 - v) - 0.5 * (bright - 0.5), -1, 1)
        return np.array([acc, np.clip(1.2 * m[5] - 0.25 * m[6], -1, 1)], np.float32)

    def episode_actor(self, env):
        return self.act

    def act_batch(self, obs_list):
        return np.stack([self.act(o) for o in obs_list])


def sequential_row(policy, job):
    """One episode alone, as benchmarks.leaderboard ran them before the engine: a fresh env, act per step."""
    env = LeaderboardLiteEnv(split=job.split, traffic=job.traffic, obs_keys=list(policy.obs_keys),
                             max_episode_steps=job.max_episode_steps)
    act = policy.episode_actor(env)
    obs, info = env.reset(seed=job.seed, options={"route": job.route, "weather": job.weather})
    steps = 0
    while True:
        obs, _, term, trunc, info = env.step(act(obs))
        steps += 1
        if term or trunc:
            return episode_row(job, info, steps, 1.0)


# different caps end the episodes at different steps: slots empty and refill mid-run, across splits and towns
JOBS = [EpisodeJob(split="train", route="Town01-train-00", seed=0, weather="WetNoon", max_episode_steps=70),
        EpisodeJob(split="test", route="Town05-test-01", seed=1, weather="WetSunset", max_episode_steps=40),
        EpisodeJob(split="train", route="Town03-train-04", seed=2, weather="ClearSunset", max_episode_steps=55)]


def test_lockstep_batches_give_the_rows_of_episodes_run_alone():
    policy = LaneKeeper()
    expected = {j.key: comparable(sequential_row(policy, j)) for j in JOBS}
    rows = list(run_episodes(LaneKeeper, JOBS, workers=0, episodes_per_worker=2, torch_threads=None))
    assert [r["steps"] for r in rows] == [40, 70, 55]  # finishing order: the 2-slot batch refilled once
    assert {(r["split"], r["route"], r["seed"]): comparable(r) for r in rows} == expected
    assert any(r["route_completion"] > 2.0 for r in rows)  # the lane keeper drives: a real trajectory is compared


class Counter(LaneKeeper):
    """A policy with ``episode_memory``: counts its steps in each episode's memory and stops at the 5th, so an
    episode's memory that leaked into another, or outlived its episode, would change that episode's row."""

    episode_memory = True

    def act_batch(self, obs_list, memory=None):
        acts = super().act_batch(obs_list)
        for a, m in zip(acts, memory):
            m["n"] = m.get("n", 0) + 1
            if m["n"] >= 5:
                a[0] = -1.0
        return acts


def test_each_episode_gets_its_own_memory_in_the_lockstep_batch():
    rows = list(run_episodes(Counter, JOBS, workers=0, episodes_per_worker=2, torch_threads=None))
    alone = [list(run_episodes(Counter, [j], workers=0, episodes_per_worker=1, torch_threads=None))[0] for j in JOBS]
    assert sorted(map(comparable, rows), key=str) == sorted(map(comparable, alone), key=str)


def test_worker_processes_give_the_same_rows():
    jobs = [EpisodeJob(split="train", route="Town01-train-01", seed=0, weather="WetNoon", max_episode_steps=30),
            EpisodeJob(split="test", route="Town02-test-00", seed=0, weather="WetSunset", max_episode_steps=30)]
    here = sorted(map(comparable, run_episodes("autopilot", jobs, workers=0)), key=lambda r: r["route"])
    spawned = sorted(map(comparable, run_episodes("autopilot", jobs, workers=2)), key=lambda r: r["route"])
    assert here == spawned and len(here) == 2


def test_bad_agent_names_the_choices():
    with pytest.raises(ValueError, match="autopilot"):
        list(run_episodes("cilrs", JOBS[:1], workers=0))


def test_cilrs_act_batch_is_predict_row_by_row():
    torch = pytest.importorskip("torch")
    from agents.cilrs import CILRS, CILRSConfig
    from benchmarks.evaluation import CILRSPolicy

    model = CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(32, 56), seed=0))
    rng = np.random.default_rng(0)
    obs = [{"camera": rng.integers(0, 256, (144, 256, 3), dtype=np.uint8), "speed": np.array([s], np.float32),
            "command": c} for s, c in ((0.0, 3), (4.0, 0), (9.5, 5))]
    one = np.stack([model.predict(o)[0] for o in obs])
    model.train()
    batch = model.act_batch(obs)
    assert model.training  # act_batch puts the model back in the mode it found
    assert batch.shape == (3, 2) and batch.dtype == np.float32
    np.testing.assert_allclose(batch, one, atol=1e-5)
    fast = CILRSPolicy(model=model)  # the engine's default: the encoder frozen by TorchScript
    np.testing.assert_allclose(fast.act_batch(obs), one, atol=1e-4)
    assert not isinstance(model.encoder, torch.jit.ScriptModule)  # the caller's model is left as it was
    half = CILRSPolicy(model=model, precision="bf16")  # bfloat16 f_E: close to float32, not equal
    np.testing.assert_allclose(half.act_batch(obs), one, atol=0.02, rtol=0.05)
    assert next(model.encoder.parameters()).dtype == torch.float32
    with pytest.raises(ValueError, match="fp32"):
        CILRSPolicy(model=model, precision="fp16")
    with pytest.raises(ValueError, match="cuda"):
        CILRSPolicy(model=model, device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA"):
            CILRSPolicy(model=model, device="cuda")
    assert model.act_batch([]).shape == (0, 2)
    with pytest.raises(KeyError, match="camera"):
        model.act_batch([{"speed": np.zeros(1), "command": 0}])
