"""benchmarks.evaluation's Ray backend (the ``ray`` extra, which `make test` installs): a local Ray gives the rows
of this process and of the process pool."""
import pytest

from benchmarks.evaluation import EpisodeJob, comparable, run_episodes

ray = pytest.importorskip("ray")


@pytest.fixture
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_actors_give_the_rows_of_this_process_and_of_the_process_pool(local_ray):
    jobs = [EpisodeJob(split="train", route="Town01-train-01", seed=0, weather="WetNoon", max_episode_steps=30),
            EpisodeJob(split="test", route="Town02-test-00", seed=0, weather="WetSunset", max_episode_steps=30),
            EpisodeJob(split="test", route="Town05-test-00", seed=1, weather="WetSunset", max_episode_steps=20)]

    def rows(**kw):
        return sorted(map(comparable, run_episodes("autopilot", jobs, **kw)), key=lambda r: r["route"])

    here = rows(workers=0)
    assert len(here) == 3 and any(r["route_completion"] > 0 for r in here)  # a real drive is compared
    assert rows(workers=2, backend="ray") == here
    assert rows(workers=2, backend="processes") == here
