"""The A/B fixtures' tolerance (frame_digest.py) on real frames: what float rounding on another CPU can do passes,
a real change of the picture fails."""
import gymnasium as gym
import numpy as np
import pytest

import carlalite_env  # noqa: F401  (registers the id)
from tests.carlalite_env.frame_digest import (LAYER_MEAN_TOL, image_digest, image_mismatch, mask_mismatch, pack,
                                              pack_levels, unpack)
from tests.carlalite_env.test_camera_ab import pursuit_action

ROUNDING = (-1e-6, -1e-8)  # [m, rad] along the heading and of the heading: a million times float rounding
MOVES = {"0.5 m ahead": (0.5, 0.0), "0.5 m to the right": (0.0, 0.5)}


def drive(route, seed, obs_key, steps):
    env = gym.make("LeaderboardLite-v0", split="train", route=route, weather="ClearNoon", traffic="busy",
                   obs_keys=[obs_key]).unwrapped
    env.reset(seed=seed)
    for k in range(steps):
        env.step(pursuit_action(env.world, k))
    return env


def moved(env, obs_key, ahead=0.0, right=0.0, turn=0.0):
    """The sensor's frame with the ego moved (ahead, right) [m] and turned by turn [rad], then put back."""
    w = env.world
    p, h = w.ego.position.copy(), float(w.ego.heading)
    w.ego.position = p + ahead * np.array([np.cos(h), np.sin(h)]) + right * np.array([np.sin(h), -np.cos(h)])
    w.ego.heading = h + turn
    try:
        return env.sensors[obs_key].observe(w)
    finally:
        w.ego.position, w.ego.heading = p, h


def test_pack_round_trips_any_uint8_array_and_few_level_masks(rng):
    a = rng.integers(0, 256, (3, 7, 5), dtype=np.uint8)
    assert np.array_equal(unpack(pack(a)), a)
    for levels in ([0, 255], [0, 80, 170, 255], [0, 120, 255, 3, 9], [7]):
        m = rng.choice(np.array(levels, np.uint8), (4, 15, 9, 11))
        assert np.array_equal(unpack(pack_levels(m)), m)


@pytest.fixture(scope="module")
def camera_env():
    env = drive("Town01-train-00", 0, "camera", 12)
    yield env
    env.close()


def test_camera_digest_holds_under_rounding_and_catches_a_moved_ego(camera_env):
    ref = camera_env.sensors["camera"].observe(camera_env.world)
    want = image_digest([ref], 16)
    assert image_mismatch([moved(camera_env, "camera", ROUNDING[0], turn=ROUNDING[1])], want) is None
    for name, (ahead, right) in MOVES.items():
        assert image_mismatch([moved(camera_env, "camera", ahead, right)], want) is not None, name


@pytest.fixture(scope="module")
def bev_env():
    env = drive("Town03-train-04", 2, "bev", 12)  # roads on the grid's axes: edges on pixel boundaries
    yield env
    env.close()


def test_bev_tolerance_takes_an_edge_that_rounding_moves_by_a_pixel(bev_env):
    ref = bev_env.sensors["bev"].observe(bev_env.world)
    nudged = moved(bev_env, "bev", ROUNDING[0], turn=ROUNDING[1])
    assert (nudged != ref).sum() > 0  # the nudge does flip pixels here: an exact hash would fail
    assert mask_mismatch(nudged, ref) is None


def test_bev_tolerance_catches_a_moved_ego_and_a_layer_turned_off(bev_env):
    ref = bev_env.sensors["bev"].observe(bev_env.world)
    for name, (ahead, right) in MOVES.items():
        assert mask_mismatch(moved(bev_env, "bev", ahead, right), ref) is not None, name
    for layer, name in ((0, "road"), (1, "route"), (2, "lane markings"), (3, "vehicles")):
        off = ref.copy()
        off[layer] = 0
        assert ref[layer].any() and mask_mismatch(off, ref) is not None, name


def test_town_layer_digest_catches_the_broken_lane_lines_left_out():
    from carlalite_env.sensors.bev import static_layers
    from carlalite_env.world.town import load_town

    _, marks, _ = static_layers(load_town("Town03"), 2.5)
    want = image_digest([marks], 32)
    edge = marks.copy()
    edge[np.nonzero(marks.any(1))[0][0]] = 0  # the first marked row gone: a whole edge moved by a pixel
    assert image_mismatch([edge], want, LAYER_MEAN_TOL) is None
    assert image_mismatch([np.where(marks == 120, 0, marks)], want, LAYER_MEAN_TOL) is not None
