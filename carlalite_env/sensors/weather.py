"""The paper's weathers (its Table 1) and their split; the image augmentation that renders them.

A weather is composed of parts, applied in this order to a clean (ClearNoon) camera frame:
- time of day: a colour grade (light colour and level) and the sky (gradient, clouds kept); at sunset a low
  sun in the west with its glare when the camera looks towards it;
- overcast (with rain): a grey sky, less saturation and contrast, a dimmer scene;
- wet road: darker, specular ground that mirrors what stands above it (the frame flipped about the horizon,
  blurred and dimmed), strongest at grazing angles (Fresnel) and on puddles; the camera's surface channel
  says how much each ground pixel reflects;
- rain: distance fog towards the horizon, a slight blur, streaks that fall from frame to frame (two layers
  precomputed per episode and shifted each step), and drops on the lens that change every few seconds.
Deterministic for a given (seed, step). Camera only: the BEV is unaffected.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

WEATHERS = ("ClearNoon", "WetNoon", "HardRainNoon", "ClearSunset", "WetSunset", "SoftRainSunset")
SPLIT_WEATHERS = {
    "train": ("ClearNoon", "WetNoon", "HardRainNoon", "ClearSunset"),
    "eval": ("WetNoon", "ClearSunset"),
    "test": ("WetSunset", "SoftRainSunset"),
}

SKY_NOON = ((78, 128, 205), (196, 214, 232))  # RGB at the top of the frame, at the horizon (the clean render)
SKY_SUNSET = ((62, 70, 128), (252, 160, 92))
SKY_OVERCAST = ((118, 124, 134), (176, 180, 186))
SUN_AZIMUTH = np.radians(170.0)  # [rad] CCW from east: the setting sun, a little north of west
SUN_ELEVATION = np.radians(4.0)  # [rad] above the horizon at sunset
DROP_EPOCH = 25  # [steps] lens drops are redrawn this often (2.5 s at 10 Hz)


@dataclass(frozen=True)
class WeatherSpec:
    """The parts of a weather; 0 leaves a part out."""

    time_of_day: str  # "noon" | "sunset"
    overcast: float  # 0..1 grey sky, flat light
    wetness: float  # 0..1 wet, reflecting ground
    rain: float  # 0..1 (soft rain ~0.45, hard rain 1)


WEATHER_SPECS = {
    "ClearNoon": WeatherSpec("noon", 0.0, 0.0, 0.0),
    "WetNoon": WeatherSpec("noon", 0.0, 1.0, 0.0),
    "HardRainNoon": WeatherSpec("noon", 1.0, 1.0, 1.0),
    "ClearSunset": WeatherSpec("sunset", 0.0, 0.0, 0.0),
    "WetSunset": WeatherSpec("sunset", 0.0, 1.0, 0.0),
    "SoftRainSunset": WeatherSpec("sunset", 0.6, 0.85, 0.45),
}
# colour grade per time of day: per-channel gain and offset applied to the clean noon frame
GRADE = {"noon": (np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.0, 0.0])),
         "sunset": (np.array([1.02, 0.74, 0.56]), np.array([10.0, 4.0, 8.0]))}


def weather_spec(weather: str) -> WeatherSpec:
    if weather not in WEATHER_SPECS:
        raise ValueError(f"unknown weather {weather!r}; valid: {WEATHERS}")
    return WEATHER_SPECS[weather]


def _u8_map(x):
    """A contiguous uint8 image from a float array (weights of cv2.multiply(..., scale=1/255), offsets)."""
    return np.ascontiguousarray(np.clip(np.round(x), 0, 255)).astype(np.uint8)


def rgba_grade(grade) -> np.ndarray:
    """A 3 x 4 colour grade (per channel: gains, offset) as cv2.transform's 4 x 5 matrix for RGBA images, the
    fourth channel kept."""
    g = np.asarray(grade, np.float32).reshape(3, 4)
    m = np.zeros((4, 5), np.float32)
    m[:3, :3], m[:3, 4], m[3, 3] = g[:, :3], g[:, 3], 1.0
    return m


def _gradient(top, horizon, rows):
    t = np.linspace(0, 1, max(rows, 1), dtype=np.float32)[:, None, None]
    return np.asarray(top, np.float32) * (1 - t) + np.asarray(horizon, np.float32) * t


class WeatherAugmentation:
    """Renders one weather on the camera frames of one episode.

    weather: a name of WEATHERS; seed: the episode seed (rain streaks, drops); height, width: frame size [px];
    horizon_v: image row of the horizon (continuous, may be fractional); f: focal length [px] (sun position).
    Call with (rgb (H, W, 3) uint8, step, surface=(H, W) uint8 or None, yaw=camera heading [rad]).
    surface is the camera's fourth channel: 0 an object, 1..250 ground reflectance, 255 sky; without it the
    rows above the horizon count as sky and every row below it as road.
    """

    def __init__(self, weather: str, seed: int, height: int, width: int, horizon_v: float, f: float):
        self.name = weather
        self.spec = spec = weather_spec(weather)
        self.seed = int(seed)
        self.H, self.W = H, W = int(height), int(width)
        self.horizon_v, self.f = float(horizon_v), float(f)
        self.ground_row = g = int(np.clip(np.floor(horizon_v) + 1, 0, H))
        gain, bias = GRADE[spec.time_of_day]
        ov = spec.overcast
        # light: a per-channel gain and offset; overcast dims (lum_gain), flattens (contrast c about 128) and
        # desaturates (sat) it; all as one affine colour transform:
        # out = diag(gain * lum_gain * c) (sat I + (1 - sat) 1 luma^T) x + gain * lum_gain * 128 (1 - c) + bias
        lum_gain, c, sat = 1.0 - 0.22 * ov, 1.0 - 0.3 * ov, 1.0 - 0.45 * ov
        luma = np.array([0.299, 0.587, 0.114])
        S = sat * np.eye(3) + (1 - sat) * np.outer(np.ones(3), luma)
        A = np.diag(gain * lum_gain * c) @ S
        b = gain * lum_gain * 128 * (1 - c) + bias
        self.grade = np.column_stack([A, b]).astype(np.float32)
        self.grade_identity = bool(np.allclose(self.grade, np.column_stack([np.eye(3), np.zeros(3)])))
        # sky: clean gradient -> this weather's gradient, clouds kept as deviations (fewer under overcast); per
        # row (g, 1, 3), broadcast to a width when first needed (the frame's, or the camera's sky panorama)
        clean = _gradient(*SKY_NOON, g)
        clean_graded = np.clip(clean @ A.T.astype(np.float32) + b.astype(np.float32), 0, 255)
        top, hor = SKY_NOON if spec.time_of_day == "noon" else SKY_SUNSET
        tgt = _gradient(top, hor, g) * (1 - ov) + _gradient(*SKY_OVERCAST, g) * ov
        shift = tgt - clean_graded  # added to graded sky pixels
        self._sky_rows = (np.clip(shift, 0, 255).astype(np.uint8), np.clip(-shift, 0, 255).astype(np.uint8),
                          np.clip(tgt, 0, 255).astype(np.uint8))
        self._sky_maps = {}
        self.sky_keep = 1.0 - 0.5 * ov  # overcast: clouds melt into the grey
        self.identity = spec == WEATHER_SPECS["ClearNoon"]
        rows = np.arange(H, dtype=np.float32) + 0.5
        # wet ground: mirror rows about the horizon; Fresnel: strong at grazing angles (far), weak underfoot
        src = np.floor(2 * self.horizon_v - rows[g:]).astype(np.int64)
        self.mirror_valid = (src >= 0).astype(np.float32)
        self.mirror_src = np.clip(src, 0, max(g - 1, 0))
        depth = (rows[g:] - self.horizon_v) / max(H - self.horizon_v, 1.0)  # 0 at horizon, 1 at the bottom
        self.fresnel = (0.62 * (1 - depth) ** 2 + 0.10).astype(np.float32) * self.mirror_valid
        # rain: fog peaked at the horizon, streak layers, drop layers
        fog = spec.rain * (0.06 + 0.30 * np.exp(-np.abs(rows - self.horizon_v) / (0.22 * H)))
        fog_col = np.array(SKY_OVERCAST[1], np.float32) * (0.75 if spec.time_of_day == "sunset" else 0.95)
        self.fog_keep_f = (1 - fog).astype(np.float32)  # img * keep (folded into the lens-drop maps) + fog colour
        self.fog_add = _u8_map(np.broadcast_to(fog[:, None, None] * fog_col, (H, W, 3)))
        self.soften = 0.5 * spec.rain  # a slight blur: (1 - soften) identity + soften box 3x3
        # wet ground per surface value (0..255): reflection weight (times Fresnel per row) and darkening
        resp = np.arange(256, dtype=np.float32) / 250.0
        resp[251:] = 0  # sky
        # as uint8 (x / 255) look-up tables and a Fresnel map: cv2.LUT and cv2.multiply beat float math here
        self.wet_w = _u8_map(255 * spec.wetness * resp * resp)
        self.wet_dark = _u8_map(255 * (1.0 - 0.38 * spec.wetness * resp))
        self.fresnel_map = _u8_map(np.broadcast_to(255 * self.fresnel[:, None], (H - g, W)))
        self.sun = spec.time_of_day == "sunset" and ov < 0.9
        if self.sun:
            yy, xx = np.mgrid[-H:H, -W:W].astype(np.float32)
            r = np.sqrt(xx ** 2 + yy ** 2)
            tint = np.array([1.0, 0.78, 0.5], np.float32) * (1 - ov)
            # the disc shows only where the sky does (buildings hide the sun); the halo is lens glare
            self.sun_disc = np.clip((255 * np.exp(-(r / (0.045 * W)) ** 4))[..., None] * tint, 0, 255).astype(np.uint8)
            self.glow = np.clip((70 * np.exp(-(r / (0.10 * W)) ** 2) + 38 * np.exp(-(r / (0.40 * W)) ** 1.5))[..., None]
                                * tint, 0, 255).astype(np.uint8)
        if spec.rain > 0:
            rng = np.random.default_rng(self.seed)
            self.wind = float(rng.uniform(-0.35, 0.35))  # streak slant dx/dy
            self.layers = [self._streaks(rng, int(200 * spec.rain), (10, 24), (28, 50), 2 * H, 38.0),
                           self._streaks(rng, int(700 * spec.rain), (3, 8), (12, 24), 2 * H, 14.0)]
            self._drops = {}

    # ------------------------------------------------- light and sky (also folded into the camera's render)
    def grade_image(self, img: np.ndarray) -> np.ndarray:
        """The colour grade of a uint8 image (..., 3) or (..., 4) (a fourth channel is kept)."""
        if self.grade_identity:
            return img.copy()
        return cv2.transform(img, self.grade if img.shape[-1] == 3 else rgba_grade(self.grade))

    def sky(self, top: np.ndarray) -> np.ndarray:
        """This weather's sky from graded clean sky rows (ground_row, w, 3) uint8 of any width w: the gradient
        swapped, clouds kept as deviations from the clean one."""
        w = top.shape[1]
        if w not in self._sky_maps:
            self._sky_maps[w] = [np.ascontiguousarray(np.broadcast_to(r, (len(r), w, 3)))
                                 for r in self._sky_rows]
        add, sub, target = self._sky_maps[w]
        new = cv2.subtract(cv2.add(top, add), sub)
        if self.sky_keep < 1.0:
            new = cv2.addWeighted(new, self.sky_keep, target, 1.0 - self.sky_keep, 0.0)
        return new

    # -------------------------------------------------------------------- rain parts
    def _streaks(self, rng, n, length, level, period, speed):
        """A streak layer periodic in both directions (period rows, W columns) and its fall speed [px/step]."""
        layer = np.zeros((period, self.W), np.uint8)
        y = rng.uniform(0, period, n)
        x = rng.uniform(0, self.W, n)
        ln = rng.uniform(*length, n)
        lv = rng.uniform(*level, n)
        for yi, xi, li, vi in zip(y, x, ln, lv):
            for oy in (0, -period):
                for ox in (0, -self.W, self.W):
                    p0 = (int((xi + ox) * 16), int((yi + oy) * 16))
                    p1 = (int((xi + ox + self.wind * li) * 16), int((yi + oy + li) * 16))
                    cv2.line(layer, p0, p1, int(vi), 1, cv2.LINE_AA, 4)
        return np.ascontiguousarray(np.tile(layer[..., None], (2, 2, 3))), speed  # RGB: no per-frame conversion

    def _drop_layer(self, epoch):
        if epoch not in self._drops:
            rng = np.random.default_rng([self.seed, epoch])
            a = np.zeros((self.H, self.W), np.float32)
            for _ in range(int(rng.integers(3, 8) + 10 * self.spec.rain)):
                c = (int(rng.uniform(0, self.W)), int(rng.uniform(0, self.H)))
                cv2.circle(a, c, int(rng.uniform(2.5, 8.0)), float(rng.uniform(0.6, 0.95)), -1, cv2.LINE_AA)
            a = cv2.GaussianBlur(a, (0, 0), 1.2)[..., None]
            # a drop shows the scene blurred and a little brighter (it gathers light); the rain fog's keep factor
            # (per row) is folded into both weights: out = (img (1 - a) + blurred a) keep + fog colour
            keep = self.fog_keep_f[:, None, None]
            self._drops = {epoch: (_u8_map(np.repeat(a, 3, -1) * 255 * 1.08 * keep),
                                   _u8_map(np.repeat(1 - a, 3, -1) * 255 * keep))}
        return self._drops[epoch]

    # ----------------------------------------------------------------------- apply
    def __call__(self, rgb: np.ndarray, step: int, surface: np.ndarray | None = None, yaw: float = 0.0,
                 lit: bool = False):
        """lit: the frame was drawn in this weather's light and sky already (the camera folds grade_image and
        sky into its render, once per episode, instead of two full-frame passes per frame)."""
        if rgb.shape != (self.H, self.W, 3):
            raise ValueError(f"frame shape {rgb.shape}; this weather was built for {(self.H, self.W, 3)}")
        if self.identity:
            return np.ascontiguousarray(rgb)
        spec, g, H, W = self.spec, self.ground_row, self.H, self.W
        if surface is None:
            surface = np.zeros((H, W), np.uint8)
            surface[:g] = 255
            surface[g:] = 175
        sky = np.ascontiguousarray(surface[:g] == 255).view(np.uint8)
        if lit or self.grade_identity:
            img = np.array(rgb)  # a contiguous copy: the passes below work in place
        else:  # light: the colour grade (one affine transform)
            img = cv2.transform(np.ascontiguousarray(rgb), self.grade)
        top = img[:g]
        if not lit:  # sky: this weather's gradient
            cv2.copyTo(self.sky(top), sky, top)
        # low sun: its disc where the sky shows, its glare everywhere (before the wet road mirrors it)
        if self.sun:
            rel = float((SUN_AZIMUTH - yaw + np.pi) % (2 * np.pi) - np.pi)
            if abs(rel) < np.radians(75):
                u = W / 2 - self.f * np.tan(rel)
                v = self.horizon_v - self.f * np.tan(SUN_ELEVATION)
                x0, y0 = int(round(W - u)), int(round(H - v))
                if 0 <= x0 <= W and 0 <= y0 <= H:
                    cv2.add(top, self.sun_disc[y0:y0 + g, x0:x0 + W], top, mask=sky)
                    cv2.add(img, self.glow[y0:y0 + H, x0:x0 + W], img)
        # wet ground: darker, and mirroring the frame about the horizon, strongest far away (Fresnel)
        if spec.wetness > 0 and 0 < g < H:
            surf = np.ascontiguousarray(surface[g:])
            w = cv2.multiply(cv2.LUT(surf, self.wet_w), self.fresnel_map, scale=1 / 255)  # reflection weight
            keep = cv2.multiply(cv2.LUT(surf, self.wet_dark), 255 - w, scale=1 / 255)  # darkened, less what reflects
            refl = cv2.blur(img[self.mirror_src], (3, 7) if spec.rain else (1, 5))
            kw, ww = cv2.cvtColor(keep, cv2.COLOR_GRAY2RGB), cv2.cvtColor(w, cv2.COLOR_GRAY2RGB)
            img[g:] = cv2.add(cv2.multiply(img[g:], kw, scale=1 / 255), cv2.multiply(refl, ww, scale=1 / 255))
        # rain: fog towards the horizon, a slight blur, drops on the lens, falling streaks
        if spec.rain > 0:
            img = cv2.addWeighted(img, 1.0 - self.soften, cv2.blur(img, (3, 3)), self.soften, 0.0)
            a, a_inv = self._drop_layer(int(step) // DROP_EPOCH)
            small = cv2.resize(img, (W // 8, H // 8), interpolation=cv2.INTER_AREA)  # 8: area's fast path
            heavy = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
            img = cv2.add(cv2.multiply(img, a_inv, scale=1 / 255), cv2.multiply(heavy, a, scale=1 / 255))
            cv2.add(img, self.fog_add, img)  # the fog's colour (its keep factor is in the drop maps)
            for layer, speed in self.layers:  # tiled 2 x 2: a shifted window is a view, no copy
                P = layer.shape[0] // 2
                oy = int(round(step * speed)) % P
                ox = int(round(step * speed * self.wind)) % W
                cv2.add(img, layer[P - oy:P - oy + H, W - ox:2 * W - ox], img)
        return img


@functools.lru_cache(maxsize=16)
def _cached(weather, seed, height, width, horizon_v, f):
    return WeatherAugmentation(weather, seed, height, width, horizon_v, f)


def apply_weather(frame: np.ndarray, weather: str, rng_or_seed, step: int, road_mask=None, horizon_row=None,
                  sky_mask=None, yaw: float = 0.0, fov_deg: float = 100.0) -> np.ndarray:
    """One frame under a weather (functional form of WeatherAugmentation).

    frame: (H, W, 3) uint8 RGB clean frame; rng_or_seed: an int seed or a np.random.Generator (one seed is
    drawn from it); step: the env step (rain moves with it); road_mask: (H, W) bool (road) or uint8 (ground
    reflectance 1..250, as the camera's surface channel); horizon_row: image row of the horizon (default
    0.4 H); sky_mask: (H, W) bool (default: rows above the horizon that road_mask does not mark).
    """
    weather_spec(weather)
    H, W = frame.shape[:2]
    seed = int(rng_or_seed.integers(2**31)) if isinstance(rng_or_seed, np.random.Generator) else int(rng_or_seed)
    hv = float(0.4 * H if horizon_row is None else horizon_row)
    f = (W / 2) / np.tan(np.radians(fov_deg) / 2)
    aug = _cached(weather, seed, H, W, hv, f)
    g = aug.ground_row
    surface = None
    if road_mask is not None or sky_mask is not None:
        surface = np.zeros((H, W), np.uint8)
        if road_mask is not None:
            rm = np.asarray(road_mask)
            surface[:] = rm.astype(np.uint8) * 175 if rm.dtype == bool else rm
        if sky_mask is None:
            sky_mask = np.zeros((H, W), bool)
            sky_mask[:g] = surface[:g] == 0
        surface[np.asarray(sky_mask, bool)] = 255
    return aug(frame, step, surface=surface, yaw=yaw)
