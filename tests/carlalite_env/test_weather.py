"""Weathers as camera augmentation: each one changes the image, deterministically per seed; rain moves."""
import numpy as np
import pytest

from carlalite_env.config import DEFAULT_CONFIG
from carlalite_env.sensors.camera import CameraSensor
from carlalite_env.sensors.weather import SPLIT_WEATHERS, WEATHERS, WeatherAugmentation, apply_weather
from carlalite_env.world.routes import build_route, routes_of_split
from carlalite_env.world.town import load_town
from carlalite_env.world.world import World

RAINY = ("HardRainNoon", "SoftRainSunset")


@pytest.fixture(scope="module")
def scene():
    w = World(load_town("Town01"))
    w.reset(build_route(routes_of_split("train", "Town01")[0]), np.random.default_rng(1), 60, 60)
    for _ in range(30):
        w.step(np.array([0.0, 0.0]))
    cam = CameraSensor(DEFAULT_CONFIG["camera"])
    frame = cam.render_labelled(w)
    return cam, np.ascontiguousarray(frame[..., :3]), frame[..., 3], float(w.ego.heading)


def render(scene, weather, seed=0, step=0):
    cam, rgb, surface, yaw = scene
    return WeatherAugmentation(weather, seed, cam.height, cam.width, cam.horizon_v, cam.f)(rgb, step, surface, yaw)


def test_split_weathers_are_the_papers():
    assert SPLIT_WEATHERS["train"] == ("ClearNoon", "WetNoon", "HardRainNoon", "ClearSunset")
    assert SPLIT_WEATHERS["eval"] == ("WetNoon", "ClearSunset")
    assert SPLIT_WEATHERS["test"] == ("WetSunset", "SoftRainSunset")


def test_clear_noon_is_the_clean_frame(scene):
    assert np.array_equal(render(scene, "ClearNoon"), scene[1])


@pytest.mark.parametrize("weather", [w for w in WEATHERS if w != "ClearNoon"])
def test_each_weather_changes_the_image(scene, weather):
    out = render(scene, weather)
    assert out.shape == scene[1].shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - scene[1]).mean() > 4.0


def test_wet_road_is_darker_and_sunset_is_warmer(scene):
    cam, rgb, surface, _ = scene
    road = surface == 175  # plain asphalt (the camera's surface code for road)
    clear, wet = rgb.astype(float), render(scene, "WetNoon").astype(float)
    assert road.sum() > 500
    assert wet[road].mean() < clear[road].mean() - 5
    sunset = render(scene, "ClearSunset").astype(float)
    warm = lambda im: im[..., 0].mean() / im[..., 2].mean()  # noqa: E731
    assert warm(sunset) > warm(clear) + 0.2
    # the sky turns from blue to warm at the horizon
    sky = surface == 255
    assert sunset[sky][:, 2].mean() < clear[sky][:, 2].mean()


@pytest.mark.parametrize("weather", WEATHERS)
def test_deterministic_per_seed_and_step(scene, weather):
    a = render(scene, weather, seed=5, step=17)
    b = render(scene, weather, seed=5, step=17)
    assert np.array_equal(a, b)
    cam, rgb, surface, yaw = scene
    c = apply_weather(rgb, weather, 5, 17, road_mask=surface, horizon_row=cam.horizon_v, sky_mask=surface == 255,
                      yaw=yaw)
    assert np.array_equal(a, c)


@pytest.mark.parametrize("weather", RAINY)
def test_rain_moves_between_steps_and_differs_between_seeds(scene, weather):
    a, b = render(scene, weather, step=10), render(scene, weather, step=11)
    assert np.abs(a.astype(int) - b).mean() > 0.5
    assert not np.array_equal(render(scene, weather, seed=1, step=10), render(scene, weather, seed=2, step=10))


@pytest.mark.parametrize("weather", ["WetNoon", "ClearSunset", "WetSunset"])
def test_dry_or_rainless_weathers_hold_still(scene, weather):
    assert np.array_equal(render(scene, weather, step=3), render(scene, weather, step=4))


def test_unknown_weather_raises_naming_the_valid_ones(scene):
    with pytest.raises(ValueError) as e:
        render(scene, "FoggyMidnight")
    for name in WEATHERS:
        assert name in str(e.value)
    with pytest.raises(ValueError, match="ClearNoon"):
        apply_weather(scene[1], "clearnoon", 0, 0)


def test_apply_weather_without_masks(scene):
    out = apply_weather(scene[1], "HardRainNoon", np.random.default_rng(0), 3)
    assert out.shape == scene[1].shape and out.dtype == np.uint8
