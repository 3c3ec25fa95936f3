"""Sensors: each turns the world into one observation key. A sensor has reset(env), after_step(env) (for
history it keeps) and observe(env)."""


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
