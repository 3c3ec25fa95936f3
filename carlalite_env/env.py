"""LeaderboardLite-v0: drive a route of the offline Leaderboard (lite) in busy traffic, scored as Leaderboard 1.0.

Observation (a Dict; `obs_keys` picks a subset):
- camera: (H, W, 3) uint8 front RGB under the episode's weather;  bev: (15, S, S) uint8 privileged BEV;
- speed: (1,) [m/s];  command: Discrete(6) RoadOption (carlalite_env.COMMAND_NAMES);
- measurements: (8,) float32, fields carlalite_env.MEASUREMENT_FIELDS.
Action: Box(-1, 1, (2,)) = (acc, steer), see carlalite_env.world.world for the physical mapping. Values outside
[-1, 1] are clipped (documented behaviour); a wrong shape or a NaN raises ValueError.
Control at 10 Hz (dt = 0.1 s).
Routes: a benchmark route id (reset option or config "route"), "random" for a fresh route in the split's
towns each reset, as Roach trains its coach (train/eval split only; never a test-only junction movement), the id of
a route in the config's routes_file, or a route written inline as a dict in a route file's forms (docs/routes.md).
"""
from __future__ import annotations

from types import MappingProxyType

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import MEASUREMENT_FIELDS, TRAFFIC, make_config
from .reward import roach_reward
from .sensors.weather import SPLIT_WEATHERS
from .world.route_file import load_route_file, parse_route, spec_fits_split
from .world.routes import RANDOM_ROUTE, RouteSpec, all_routes, build_route, random_route, routes_of_split
from .world.town import load_town
from .world.world import MAX_STEER, World

SEVERE = {"collisions_vehicle", "collisions_pedestrian", "collisions_layout", "red_light"}
N_BEV_CHANNELS = 15


class LeaderboardLiteEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **config):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}; valid: {self.metadata['render_modes']} or None")
        self.config = make_config(**config)
        self.render_mode = render_mode
        cfg = self.config
        self._benchmark_routes = routes_of_split(cfg["split"], cfg["town"])
        if cfg["town"] is not None and not self._benchmark_routes:
            towns = sorted({r.town for r in routes_of_split(cfg["split"])})
            raise ValueError(f"town {cfg['town']!r} has no {cfg['split']} routes; valid: {towns}")
        self._user_routes = {} if cfg["routes_file"] is None else load_route_file(cfg["routes_file"])
        self._routes = self._benchmark_routes  # the draw when no route is given
        if self._user_routes:
            self._routes = [r for r in self._user_routes.values()
                            if spec_fits_split(r, cfg["split"]) and cfg["town"] in (None, r.town)]
            if not self._routes:
                have = sorted({(r.split, r.town) for r in self._user_routes.values()})
                raise ValueError(f"routes_file {cfg['routes_file']}: no route for split {cfg['split']!r}"
                                 f"{' in ' + cfg['town'] if cfg['town'] else ''}; its routes' (split, town): {have}")
        self.route_spec: RouteSpec | None = None  # the episode's route, set by reset
        if cfg["route"] is not None:
            self._route_spec(cfg["route"])
        if cfg["weather"] is not None:
            self._check_weather(cfg["weather"])
        self.obs_keys = cfg["obs_keys"]
        self.observation_space = self._make_observation_space()
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._worlds: dict[str, World] = {}
        self._sensors = {}
        self.world: World | None = None
        self._viewer = None

    # ---------------------------------------------------------------- spaces
    def _make_observation_space(self):
        cam, bev = self.config["camera"], self.config["bev"]
        all_spaces = {
            "camera": spaces.Box(0, 255, (cam["height"], cam["width"], 3), np.uint8),
            "speed": spaces.Box(0.0, np.inf, (1,), np.float32),
            "command": spaces.Discrete(6),
            "measurements": spaces.Box(-np.inf, np.inf, (len(MEASUREMENT_FIELDS),), np.float32),
            "bev": spaces.Box(0, 255, (N_BEV_CHANNELS, bev["size"], bev["size"]), np.uint8),
        }
        return spaces.Dict({k: all_spaces[k] for k in self.obs_keys})

    def _route_spec(self, route) -> RouteSpec | None:
        """The RouteSpec of a route id or of an inline route (a dict in a route file's forms); None for "random"."""
        split, town = self.config["split"], self.config["town"]
        if route == RANDOM_ROUTE:
            if split == "test":
                raise ValueError(f"route {RANDOM_ROUTE!r} is for training: the train or eval split, not 'test'")
            return None
        if isinstance(route, dict):
            entry = dict(route)
            spec = parse_route(entry, str(entry.pop("id", "inline")))
        elif route in self._user_routes:
            spec = self._user_routes[route]
        else:
            valid = [r.id for r in self._benchmark_routes]
            if route not in valid:
                user = [r.id for r in self._routes if r.id in self._user_routes]
                raise ValueError(f"route {route!r} is not a {split} route{' of ' + town if town else ''}; valid: "
                                 f"{valid + user}, or an inline route (docs/routes.md)")
            return all_routes()[route]
        if not spec_fits_split(spec, split):
            raise ValueError(f"route {spec.id!r} is tagged split {spec.split!r}: an env of split {split!r} drives "
                             f"{'test' if split == 'test' else 'train'} routes (the leakage rule of the benchmark's own)")
        if town is not None and spec.town != town:
            raise ValueError(f"route {spec.id!r} is in {spec.town}; this env drives {town} (config town)")
        return spec

    def _check_weather(self, weather):
        valid = SPLIT_WEATHERS[self.config["split"]]
        if weather not in valid:
            raise ValueError(f"weather {weather!r} is not a {self.config['split']} weather; valid: {valid}")

    # ----------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"route", "weather"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: ['route', 'weather']")
        rng = self.np_random
        route = options.get("route") or self.config["route"]
        if route is None:
            spec = self._routes[int(rng.integers(len(self._routes)))]
        else:
            spec = self._route_spec(route)
        weather = options.get("weather") or self.config["weather"] or (spec.weather if spec is not None else None)
        if weather is None:
            ws = SPLIT_WEATHERS[self.config["split"]]
            weather = ws[int(rng.integers(len(ws)))]
        self._check_weather(weather)
        if spec is None:  # "random": training on fresh routes of the split's towns (Roach)
            towns = sorted({r.town for r in self._benchmark_routes})
            spec = random_route(self.config["split"], towns[int(rng.integers(len(towns)))], rng)
        route_id = spec.id
        town = load_town(spec.town)
        if spec.town not in self._worlds:
            self._worlds[spec.town] = World(town)
        self.world = self._worlds[spec.town]
        scale = TRAFFIC[self.config["traffic"]]
        ref = town.spec.get("carla_busy", {})
        ratio = town.total_lane_km / ref.get("lane_km_estimate", town.total_lane_km)
        n_veh = int(round(scale * ref.get("vehicles", 0) * ratio))
        n_walk = int(round(scale * ref.get("walkers", 0) * ratio))
        mode = self.config["mode"]
        self.world.reset(build_route(spec), np.random.default_rng(int(rng.integers(2**63))), n_veh, n_walk,
                         blocked_s=self.config["train_blocked_s"] if mode == "train" else 180.0)
        self.route_id, self.weather, self.town_name, self.route_spec = route_id, weather, spec.town, spec
        self._last_steer = None
        self._steps = 0
        sensor_seed = int(rng.integers(2**31))  # the sensors' own randomness this episode (the camera's rain)
        self._ensure_sensors()
        for s in self._sensors.values():
            s.reset(self.world, seed=sensor_seed, weather=weather)
        obs = self._observe()
        return obs, self._info({}, None)

    def _ensure_sensors(self):
        from .sensors import make_sensors  # sensors are optional extras of the world

        for key, sensor in make_sensors(self).items():
            if key not in self._sensors:
                self._sensors[key] = sensor

    @property
    def sensors(self) -> MappingProxyType:
        """The env's sensors by observation key ("camera", "bev"; those obs_keys asks for, made at the first
        reset), read-only: renderers and benchmarks use them (carlalite_env/sensors/__init__.py has their API)."""
        return MappingProxyType(self._sensors)

    # ------------------------------------------------------------------ step
    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,) = (acc, steer); got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite; got {a}")
        a = np.clip(a, -1.0, 1.0)  # documented: out-of-range actions are clipped to the box
        w = self.world
        events = w.step(a)
        self._steps += 1
        for s in self._sensors.values():
            s.after_step(w)
        terminated, truncated, reason = False, False, w.done_reason
        severe = False
        if w.done:
            truncated = reason == "route_timeout"
            terminated = not truncated
        if self.config["mode"] == "train" and not terminated:
            bad = [e for e in events if e in SEVERE or e == "stop_infraction"]
            if bad:
                terminated, reason, severe = True, bad[0], bad[0] in SEVERE
            elif abs(w.lateral_offset) >= self.config["train_max_lateral_m"]:
                terminated, reason = True, "lateral_deviation"
        elif terminated and reason in SEVERE:
            severe = True
        cap = self.config["max_episode_steps"]
        if cap is not None and self._steps >= cap and not terminated:
            truncated, reason = True, reason or "max_episode_steps"
        hazards = w.hazards()
        end_penalty = terminated and reason != "completed"
        reward, terms = roach_reward(speed=w.ego.speed, lateral_offset=w.lateral_offset,
                                     heading_error=w.heading_error, steer=float(a[1]), last_steer=self._last_steer,
                                     hazards=hazards, terminal=end_penalty, severe=severe,
                                     weights=self.config["reward"], events=events)
        self._last_steer = float(a[1])
        obs = self._observe()
        info = self._info(terms, reason if (terminated or truncated) else None, hazards, events)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    # ----------------------------------------------------------- observation
    def _observe(self):
        w = self.world
        obs = {}
        keys = self.obs_keys
        if "speed" in keys:
            obs["speed"] = np.array([w.ego.speed], np.float32)
        if "command" in keys:
            obs["command"] = w.command
        if "measurements" in keys:
            obs["measurements"] = self.measurements()
        for key, sensor in self._sensors.items():
            obs[key] = sensor.observe(w)
        return obs

    def measurements(self) -> np.ndarray:
        w = self.world
        v = w.ego.speed
        beta = np.arctan(0.5 * np.tan(-w.last_action[1] * MAX_STEER))
        limit = w.town.lane_speed_limit[w.route.lane[w.k]]
        return np.array([v, v * np.cos(beta), v * np.sin(beta), w.last_action[0], w.last_action[1],
                         w.heading_error, w.lateral_offset, limit], np.float32)

    def _info(self, reward_terms, reason, hazards=None, events=()):
        w = self.world
        hz = hazards if hazards is not None else w.hazards()
        return {
            "town": self.town_name,
            "route": self.route_id,
            "weather": self.weather,
            "pose": np.array([w.ego.position[0], w.ego.position[1], w.ego.heading]),
            "command": w.command,
            "metrics": w.stats.metrics(),
            "events": list(events),
            "termination": reason,
            "reward_terms": reward_terms,
            "scene": {
                "in_junction": w.in_junction,
                "light_ahead": 0 if hz.light_state < 0 else hz.light_state + 1,
                "vehicle_ahead_m": hz.vehicle_m,
                "walker_near": bool(hz.walker_m < 20.0),
                "walker_ahead_m": hz.walker_m,  # along the route, as vehicle_ahead_m (probe labels)
            },
            "npc_collisions": w.npc_collisions,
            "npc_km": w.traffic.distance_m / 1000.0 if w.traffic.n else 0.0,
            "time_s": w.time,
        }

    # ---------------------------------------------------------------- render
    def render(self):
        if self.render_mode is None:
            return None
        from .render import render_frame

        frame = render_frame(self)
        if self.render_mode == "rgb_array":
            return frame
        self._show(frame)

    def _show(self, frame):
        import pygame  # the human viewer is a pygame window, as highway-env's

        if self._viewer is None:
            pygame.init()
            pygame.display.set_caption("LeaderboardLite-v0")
            self._viewer = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
        surf = pygame.surfarray.make_surface(frame.swapaxes(0, 1))
        self._viewer.blit(surf, (0, 0))
        pygame.event.pump()
        pygame.display.flip()

    def close(self):
        if self._viewer is not None:
            import pygame

            pygame.display.quit()
            self._viewer = None
