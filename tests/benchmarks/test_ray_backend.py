"""benchmarks.evaluation's Ray backend (the optional ``ray`` extra): a local Ray gives the rows of this process."""
import pytest

from benchmarks.evaluation import EpisodeJob, comparable, run_episodes

ray = pytest.importorskip("ray")


@pytest.fixture
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_actors_give_the_rows_of_this_process(local_ray):
    jobs = [EpisodeJob(split="train", route="Town01-train-01", seed=0, weather="WetNoon", max_episode_steps=30),
            EpisodeJob(split="test", route="Town02-test-00", seed=0, weather="WetSunset", max_episode_steps=30),
            EpisodeJob(split="test", route="Town05-test-00", seed=1, weather="WetSunset", max_episode_steps=20)]
    here = sorted(map(comparable, run_episodes("autopilot", jobs, workers=0)), key=lambda r: r["route"])
    on_ray = sorted(map(comparable, run_episodes("autopilot", jobs, workers=2, backend="ray")), key=lambda r: r["route"])
    assert on_ray == here and len(here) == 3
