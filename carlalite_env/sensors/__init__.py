"""Sensors: each turns the world into one observation key. The env calls, per sensor:
- reset(world, *, seed, weather) at each episode's start: seed (int) draws the sensor's own randomness for the
  episode (the camera's rain), weather is the episode's weather name (carlalite_env.sensors.weather);
- after_step(world) after each world step (for the history a sensor keeps);
- observe(world) -> the observation."""


def make_sensors(env) -> dict:
    """The sensors that env.obs_keys asks for."""
    out = {}
    if "bev" in env.obs_keys:
        from .bev import BevSensor

        out["bev"] = BevSensor(env.config["bev"])
    if "camera" in env.obs_keys:
        from .camera import CameraSensor

        out["camera"] = CameraSensor(env.config["camera"])
    return out
