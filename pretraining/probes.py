"""Linear driving probes on frozen encoder features: how well a pre-trained encoder's pooled features predict
driving facts, on held-out drives of the train towns and on the test towns under the test weathers.

Probe data: camera frames (72x128, cv2 INTER_AREA as pretraining/collect.py) from autopilot drives in busy
traffic, in two domains:

    train   train-split routes (train towns) under the train weathers (pretraining/splits.py), seeds disjoint
            from the pre-training pool's (the pool uses seed 0, the probes 1000 by default)
    test    test-split routes (Town02, Town05, Town04's test routes) under the test weathers

Per-frame labels (``ProbeFrame``): the traffic light ahead on the route (none/green/yellow/red, the env's
``info["scene"]["light_ahead"]``), a hazard (a vehicle or walker on the route within 20 m: ``world.hazards()``),
a junction ahead (a junction connector lane on the route within 20 m, the ego on one counting as 0 m), and the
shipped coach's deterministic action (acc, steer) on that step's BEV + measurements while the autopilot drives.

Store layout (one shard per drive, written as pretraining/pool.py writes its shards)::

    probes.json                 {"format": "leaderboardlite.probes/1", "image_shape": [72, 128, 3]}
    train/drive_000000.npy      (N, H, W, 3) uint8 frames of drive 0 (temp name, then os.replace)
    train/drive_000000.json     {"n": N, "frames": [ProbeFrame as dict]}   <- the shard's commit marker
    test/...
    features/<encoder key>_<data key>.pt   cached pooled features (benchmarks/representation.py)

Probes: logistic regression (full-batch L-BFGS, L2, class-balanced loss) scored by balanced accuracy, and
ridge regression for the coach's (acc, steer) scored by R^2 and MAE; both on features standardised with the
fit set's mean/std. The L2 strength is picked on the fit drives the probe seed leaves out. The fitting function
refuses any frame from a test town, test route or test weather. Place recognition: Recall@1/5 of held-out
drives' frames against the other drives of their domain (pretraining/vpr/recall.py), positives within 5 m and
30 degrees, cosine similarity of L2-normalised pooled features.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from carlalite_env.atomic import atomic_path, is_temporary, write_text
from carlalite_env.config import DEFAULT_CONFIG
from pretraining.pool import open_manifest
from pretraining.splits import TEST_WEATHERS, TRAIN_WEATHERS, HeldOutConditionError, check_train_condition

PROBE_FORMAT = "leaderboardlite.probes/1"
DOMAINS = ("train", "test")
DOMAIN_WEATHERS = {"train": TRAIN_WEATHERS, "test": TEST_WEATHERS}  # the env split of a domain is its name
OBS_KEYS = ("camera", "bev", "measurements", "speed")  # the coach reads bev + measurements (agents/coach)
HAZARD_M = 20.0  # [m] a vehicle or walker on the route this close counts as a hazard
JUNCTION_M = 20.0  # [m] a junction connector on the route this close counts as a junction ahead
LOOK_AHEAD_M = 50.0  # [m] distances beyond this are stored as inf (world.hazards' default reach)
LIGHT_CLASSES = ("none", "green", "yellow", "red")  # info["scene"]["light_ahead"] 0..3
CLASSIFICATION_TASKS = {"light": LIGHT_CLASSES, "hazard": ("clear", "hazard"), "junction": ("road", "junction")}
REGRESSION_TARGETS = ("acc", "steer")  # the coach's action, one ridge regression for both
PROBE_TASKS = (*CLASSIFICATION_TASKS, "action")
LOGISTIC_L2 = (1e-4, 1e-3, 1e-2, 1e-1)  # L2 on the weights of the mean loss; picked on left-out fit drives
RIDGE_ALPHA = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)  # ridge penalty on standardised features (per frame);
# the largest ones all but predict the fit set's mean, so a useless feature set can fall back to R^2 ~ 0
_SHARD_RE = re.compile(r"^drive_(\d{6})\.json$")


# ------------------------------------------------------------------------------------------------ labels


def junction_ahead_m(*, lane_is_connector: np.ndarray, route_lane: np.ndarray, route_s: np.ndarray, k: int,
                     max_m: float = LOOK_AHEAD_M) -> float:
    """Distance [m] along the route from point ``k`` to the first point on a junction connector lane, 0 when
    point ``k`` is on one; inf if none within ``max_m``. (Route points are DS = 0.5 m apart; ``route_s`` is their
    arc length, so lane changes are measured right too.)"""
    end = int(np.searchsorted(route_s, route_s[k] + max_m, side="right"))
    hit = np.flatnonzero(lane_is_connector[route_lane[k:end]])
    return float(route_s[k + hit[0]] - route_s[k]) if len(hit) else math.inf


def world_junction_ahead_m(world: Any, max_m: float = LOOK_AHEAD_M) -> float:
    """``junction_ahead_m`` for the ego of a carlalite_env World (its route and nearest route point)."""
    r = world.route
    return junction_ahead_m(lane_is_connector=world.town.lane_is_connector, route_lane=r.lane, route_s=r.s,
                            k=int(world.k), max_m=max_m)


def is_hazard(vehicle_ahead_m: float, walker_ahead_m: float, within_m: float = HAZARD_M) -> bool:
    """A vehicle or walker on the route within ``within_m`` (world.hazards' along-route distances)."""
    return bool(min(vehicle_ahead_m, walker_ahead_m) < within_m)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProbeFrame:
    """Labels of one probe frame (the env's info and world at that step, and the coach's action on it)."""

    domain: str  # "train" | "test"
    drive: int  # drive id, unique within the domain
    step: int  # env step of the drive
    town: str
    weather: str
    route: str
    split: str  # env split the frame was driven in ("train" | "test")
    pose: tuple[float, float, float]  # (x [m], y [m], yaw [rad]) in the town frame
    speed: float = 0.0  # [m/s]
    command: int = 3
    light: int = 0  # 0 none, 1 green, 2 yellow, 3 red
    vehicle_ahead_m: float = math.inf  # along the route; inf beyond LOOK_AHEAD_M
    walker_ahead_m: float = math.inf
    junction_ahead_m: float = math.inf
    in_junction: bool = False
    coach_acc: float = 0.0  # the shipped coach's deterministic action on this step's BEV + measurements
    coach_steer: float = 0.0
    autopilot_acc: float = 0.0  # the action the autopilot took from this frame
    autopilot_steer: float = 0.0

    def __post_init__(self) -> None:
        if self.domain not in DOMAINS:
            raise ValueError(f"domain must be one of {list(DOMAINS)}, got {self.domain!r}")
        if len(self.pose) != 3:
            raise ValueError(f"pose must be (x, y, yaw), got {self.pose!r}")
        object.__setattr__(self, "pose", tuple(float(v) for v in self.pose))
        if self.light not in range(len(LIGHT_CLASSES)):
            raise ValueError(f"light must be 0..3 ({', '.join(LIGHT_CLASSES)}), got {self.light!r}")

    @property
    def hazard(self) -> bool:
        return is_hazard(self.vehicle_ahead_m, self.walker_ahead_m)

    @property
    def junction(self) -> bool:
        return self.junction_ahead_m < JUNCTION_M

    def label(self, task: str) -> int | tuple[float, float]:
        """Class index of a classification task, or (acc, steer) for "action"."""
        if task == "light":
            return int(self.light)
        if task == "hazard":
            return int(self.hazard)
        if task == "junction":
            return int(self.junction)
        if task == "action":
            return (float(self.coach_acc), float(self.coach_steer))
        raise ValueError(f"task={task!r} is not valid; choose one of {list(PROBE_TASKS)}")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["pose"] = list(self.pose)
        return {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in d.items()}  # plain JSON

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "ProbeFrame":
        d = dict(d)
        d["pose"] = tuple(d["pose"])
        for k in ("vehicle_ahead_m", "walker_ahead_m", "junction_ahead_m"):
            d[k] = math.inf if d.get(k) is None else float(d[k])
        return cls(**d)


def labels(frames: Sequence[ProbeFrame], task: str) -> torch.Tensor:
    """(N,) int64 class indices, or (N, 2) float32 (acc, steer) for "action"."""
    if task not in PROBE_TASKS:
        raise ValueError(f"task={task!r} is not valid; choose one of {list(PROBE_TASKS)}")
    if task == "action":
        return torch.tensor([f.label(task) for f in frames], dtype=torch.float32).reshape(-1, 2)
    return torch.tensor([f.label(task) for f in frames], dtype=torch.int64)


# ------------------------------------------------------------------------------------------------- store


class ProbeStore:
    """Read and append the drives of a probe data folder (layout in the module docstring)."""

    def __init__(self, root: str | os.PathLike, *, image_shape: Sequence[int] | None = None) -> None:
        self.root = Path(root)
        self.image_shape = open_manifest(
            self.root / "probes.json", fmt=PROBE_FORMAT, image_shape=image_shape,
            missing=f"no probe data at {root} (collect it: python -m benchmarks.representation collect)")

    def _dir(self, domain: str) -> Path:
        if domain not in DOMAINS:
            raise ValueError(f"domain={domain!r} is not valid; choose one of {list(DOMAINS)}")
        return self.root / domain

    def drives(self, domain: str) -> list[int]:
        """Committed drive ids of a domain (a drive counts once its JSON index exists)."""
        d = self._dir(domain)
        return sorted(int(m.group(1)) for p in d.iterdir() if (m := _SHARD_RE.match(p.name))) if d.is_dir() else []

    def _index(self, domain: str, drive: int) -> dict:
        return json.loads((self._dir(domain) / f"drive_{drive:06d}.json").read_text())

    def frames(self, domain: str) -> list[ProbeFrame]:
        return [ProbeFrame.from_json(r) for i in self.drives(domain) for r in self._index(domain, i)["frames"]]

    def n_frames(self, domain: str) -> int:
        return sum(int(self._index(domain, i)["n"]) for i in self.drives(domain))

    def next_drive(self, domain: str) -> int:
        return max(self.drives(domain), default=-1) + 1

    def image_batches(self, domain: str, *, batch_size: int) -> Iterator[np.ndarray]:
        """The domain's frames in ``frames(domain)`` order, as (batch_size, H, W, 3) uint8 arrays (the last may be
        shorter); a batch spans drives."""
        buf: list[np.ndarray] = []
        for i in self.drives(domain):
            arr = np.load(self._dir(domain) / f"drive_{i:06d}.npy", mmap_mode="r")
            for j in range(len(arr)):
                buf.append(np.asarray(arr[j]))
                if len(buf) == batch_size:
                    yield np.stack(buf)
                    buf = []
        if buf:
            yield np.stack(buf)

    def fingerprint(self) -> str:
        """sha256 of every committed index (labels, poses, drive ids): names the data in feature caches."""
        h = hashlib.sha256(json.dumps(list(self.image_shape)).encode())
        for domain in DOMAINS:
            for i in self.drives(domain):
                h.update(f"{domain}/{i}".encode())
                h.update((self._dir(domain) / f"drive_{i:06d}.json").read_bytes())
        return h.hexdigest()

    def add_drive(self, domain: str, images: np.ndarray, frames: Sequence[ProbeFrame]) -> int:
        """Write one drive atomically (images, then the index as its commit marker); return its id."""
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.shape[1:] != self.image_shape or len(images) != len(frames):
            raise ValueError(f"images must be uint8 (N, {', '.join(map(str, self.image_shape))}) with one per frame; "
                             f"got {images.dtype} {images.shape} for {len(frames)} frames")
        if any(f.domain != domain for f in frames):
            raise ValueError(f"every frame of a {domain!r} drive must have domain={domain!r}")
        d = self._dir(domain)
        d.mkdir(parents=True, exist_ok=True)
        committed = set(self.drives(domain))
        for p in d.iterdir():  # what a killed writer left: temp files, images whose index never landed
            m = re.match(r"^drive_(\d{6})\.npy$", p.name)
            if is_temporary(p) or (m and int(m.group(1)) not in committed):
                p.unlink(missing_ok=True)
        drive = self.next_drive(domain)
        npy = d / f"drive_{drive:06d}.npy"
        with atomic_path(npy, fsync=True) as tmp, open(tmp, "wb") as f:
            np.save(f, images)
        write_text(d / f"drive_{drive:06d}.json", json.dumps({"n": len(frames), "frames": [f.to_json() for f in frames]}),
                   fsync=True)
        return drive


# ----------------------------------------------------------------------------------------------- collect


def default_make_env(*, split: str, traffic: str) -> Any:
    from carlalite_env.env import LeaderboardLiteEnv

    return LeaderboardLiteEnv(split=split, traffic=traffic, obs_keys=list(OBS_KEYS))


def _resize(image: np.ndarray, size: Sequence[int]) -> np.ndarray:
    from pretraining.collect import _resize as resize  # the pool's resize (cv2 INTER_AREA)

    return resize(image, tuple(size))


def collect_probe_data(
    *,
    out: str | os.PathLike,
    frames_per_domain: int,
    domains: Sequence[str] = DOMAINS,
    traffic: str = DEFAULT_CONFIG["traffic"],
    frame_skip: int = 5,
    max_drive_steps: int = 800,
    seed: int = 1000,
    image_size: tuple[int, int] = (72, 128),
    coach: Any = None,
    make_env: Callable[..., Any] = default_make_env,
    progress: bool = True,
) -> ProbeStore:
    """Top the store at ``out`` up to ``frames_per_domain`` frames per domain; return it.

    Drive d of a domain drives the autopilot on a route of town ``towns[d % len(towns)]`` (several drives per
    town), route and weather drawn by ``default_rng([seed, domain index, d])``, so a resumed run drives exactly
    the drives an uninterrupted one would. Every ``frame_skip``-th step is kept. ``coach``: an agents.Coach
    (default: agents.load_coach(), the shipped coach).
    """
    from tqdm import tqdm

    from agents.autopilot import Autopilot
    from carlalite_env.world.routes import routes_of_split

    for domain in domains:
        if domain not in DOMAINS:
            raise ValueError(f"domain={domain!r} is not valid; choose one of {list(DOMAINS)}")
    if frames_per_domain < 1 or frame_skip < 1 or max_drive_steps < 1:
        raise ValueError(f"frames_per_domain, frame_skip and max_drive_steps must be >= 1, got "
                         f"{frames_per_domain}, {frame_skip}, {max_drive_steps}")
    if seed == 0:
        raise ValueError("seed=0 is the pre-training pool's seed (pretraining.collect); use another, e.g. 1000")
    if coach is None:
        from agents import load_coach

        coach = load_coach()
    store = ProbeStore(out, image_shape=(*image_size, 3))
    for domain in domains:
        routes = routes_of_split(domain)
        towns = sorted({r.town for r in routes})
        weathers = DOMAIN_WEATHERS[domain]
        have = store.n_frames(domain)
        if have >= frames_per_domain:
            continue
        env = make_env(split=domain, traffic=traffic)
        bar = tqdm(total=frames_per_domain, initial=have, desc=f"probe data {domain}", disable=not progress,
                   dynamic_ncols=True)
        try:
            while have < frames_per_domain:
                drive = store.next_drive(domain)
                rng = np.random.default_rng([seed, DOMAINS.index(domain), drive])
                town = towns[drive % len(towns)]
                town_routes = [r.id for r in routes if r.town == town]
                route = town_routes[int(rng.integers(len(town_routes)))]
                weather = weathers[int(rng.integers(len(weathers)))]
                images, frames = _drive(env, coach, domain=domain, drive=drive, route=route, weather=weather,
                                        reset_seed=int(rng.integers(2**31)), frame_skip=frame_skip,
                                        max_steps=max_drive_steps, max_frames=frames_per_domain - have,
                                        image_size=image_size, autopilot=Autopilot)
                if frames:
                    store.add_drive(domain, images, frames)  # a kill loses at most the current drive
                    have += len(frames)
                    bar.update(len(frames))
        finally:
            bar.close()
            env.close()
    return store


def _drive(env: Any, coach: Any, *, domain: str, drive: int, route: str, weather: str, reset_seed: int,
           frame_skip: int, max_steps: int, max_frames: int, image_size: Sequence[int],
           autopilot: Callable[[Any], Any]) -> tuple[np.ndarray, list[ProbeFrame]]:
    """One autopilot drive; the labelled frames it keeps."""
    obs, info = env.reset(seed=reset_seed, options={"route": route, "weather": weather})
    if domain == "train":  # the env reports what it drove: a train frame must be a training condition
        check_train_condition(town=info["town"], weather=info["weather"], split="train")
    elif info["weather"] not in TEST_WEATHERS:
        raise HeldOutConditionError(f"a test-domain frame has weather {info['weather']!r}; test weathers: "
                                    f"{list(TEST_WEATHERS)}")
    policy = autopilot(env)
    world = env.unwrapped.world
    images, rows, bevs, meas = [], [], [], []
    for t in range(max_steps):
        action = np.asarray(policy.act(obs), dtype=np.float32)
        if t % frame_skip == 0:
            scene = info["scene"]
            images.append(_resize(np.asarray(obs["camera"]), image_size))
            bevs.append(np.asarray(obs["bev"]))
            meas.append(np.asarray(obs["measurements"]))
            rows.append(dict(
                domain=domain, drive=drive, step=t, town=str(info["town"]), weather=str(info["weather"]),
                route=str(info["route"]), split=domain, pose=tuple(np.asarray(info["pose"], float).tolist()),
                speed=float(np.asarray(obs["speed"]).reshape(-1)[0]), command=int(info["command"]),
                light=int(scene["light_ahead"]), vehicle_ahead_m=_within(scene["vehicle_ahead_m"]),
                walker_ahead_m=_within(scene["walker_ahead_m"]), junction_ahead_m=world_junction_ahead_m(world),
                in_junction=bool(scene["in_junction"]), autopilot_acc=float(action[0]),
                autopilot_steer=float(action[1])))
            if len(rows) >= max_frames:
                break
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    if not rows:
        return np.zeros((0, *image_size, 3), np.uint8), []
    coach_actions, _ = coach.predict({"bev": np.stack(bevs), "measurements": np.stack(meas)}, deterministic=True)
    coach_actions = np.asarray(coach_actions, dtype=np.float64).reshape(len(rows), 2)
    frames = [ProbeFrame(**r, coach_acc=float(a[0]), coach_steer=float(a[1])) for r, a in zip(rows, coach_actions)]
    return np.stack(images), frames


def _within(metres: float) -> float:
    return float(metres) if metres <= LOOK_AHEAD_M else math.inf


def describe(store: ProbeStore) -> dict:
    """Frames, drives, towns, weathers and class counts per domain (the class balance of each probe)."""
    out = {}
    for domain in DOMAINS:
        frames = store.frames(domain)
        d: dict[str, Any] = {"frames": len(frames), "drives": len({f.drive for f in frames}),
                             "towns": _counts(f.town for f in frames), "weathers": _counts(f.weather for f in frames)}
        for task, classes in CLASSIFICATION_TASKS.items():
            d[task] = {c: sum(f.label(task) == i for f in frames) for i, c in enumerate(classes)}
        if frames:
            acts = labels(frames, "action").numpy()
            d["action"] = {f"{n}_{s}": round(float(fn(acts[:, j])), 4) for j, n in enumerate(REGRESSION_TARGETS)
                           for s, fn in (("mean", np.mean), ("std", np.std))}
        out[domain] = d
    return out


def _counts(values: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items()))


# --------------------------------------------------------------------------------------------- features


@torch.no_grad()
def encode_store(encoder: torch.nn.Module, store: ProbeStore, *, batch_size: int = 64,
                 progress: bool = True) -> dict[str, torch.Tensor]:
    """Pooled features of every frame per domain (``store.frames`` order): eval mode, full frame, ImageNet-
    normalised as the encoders are trained (agents.encoders.IMAGENET_MEAN/STD)."""
    from tqdm import tqdm

    from agents.encoders import ImageNormalize

    was_training = encoder.training
    encoder.eval()
    normalize = ImageNormalize()
    out = {}
    for domain in DOMAINS:
        feats = []
        n = store.n_frames(domain)
        with tqdm(total=n, desc=f"features {domain}", disable=not progress, dynamic_ncols=True) as bar:
            for batch in store.image_batches(domain, batch_size=batch_size):
                x = torch.from_numpy(np.ascontiguousarray(batch)).permute(0, 3, 1, 2).float() / 255.0
                feats.append(encoder(normalize(x)).float())
                bar.update(len(batch))
        out[domain] = torch.cat(feats) if feats else torch.zeros(0, getattr(encoder, "out_dim", 0))
    encoder.train(was_training)
    return out


# ---------------------------------------------------------------------------------------------- probes


@dataclasses.dataclass(frozen=True, kw_only=True)
class LinearProbe:
    """A linear map on standardised features: class logits ("light", "hazard", "junction") or (acc, steer)."""

    task: str
    mean: torch.Tensor  # (D,) the fit set's feature mean
    std: torch.Tensor  # (D,) and standard deviation
    weight: torch.Tensor  # (D, C) or (D, 2)
    bias: torch.Tensor  # (C,) or (2,)
    l2: float  # the penalty it was fit with

    def output(self, features: torch.Tensor) -> torch.Tensor:
        return ((features.float() - self.mean) / self.std) @ self.weight + self.bias

    def predict(self, features: torch.Tensor) -> torch.Tensor:
        """Class indices (N,), or (N, 2) (acc, steer) for "action"."""
        out = self.output(features)
        return out if self.task == "action" else out.argmax(dim=1)


def check_fit_frames(frames: Sequence[ProbeFrame]) -> None:
    """Raise HeldOutConditionError (a ValueError) naming the town/weather of any frame that is not a training
    condition: probes are fit on train towns, train routes and train weathers only (pretraining/splits.py)."""
    for town, weather, split, domain in sorted({(f.town, f.weather, f.split, f.domain) for f in frames}):
        try:
            if domain != "train":
                raise HeldOutConditionError(f"domain={domain!r}: probes are fit on the train domain only")
            check_train_condition(town=town, weather=weather, split=split)
        except HeldOutConditionError as e:
            raise HeldOutConditionError(f"probe fit refuses a frame of town {town!r}, weather {weather!r} "
                                        f"(split {split!r}): {e}") from None


def fit_probe(*, task: str, features: torch.Tensor, frames: Sequence[ProbeFrame], l2: float, seed: int,
              max_iter: int = 200) -> LinearProbe:
    """Fit a linear probe for ``task`` on ``features`` (N, D) of ``frames`` (train-domain frames only).

    Classification: multinomial logistic regression, full-batch L-BFGS, class-balanced cross-entropy (each
    present class weighs the same, as scikit-learn's class_weight="balanced", to match the balanced-accuracy
    score) + l2 * ||W||^2. "action": ridge regression, closed form, penalty l2 per frame. ``seed`` draws the
    initial weights.
    """
    check_fit_frames(frames)
    if len(frames) != len(features) or len(frames) == 0:
        raise ValueError(f"need one feature row per frame and at least one frame; got {len(features)} rows, "
                         f"{len(frames)} frames")
    x = features.float()
    mean, std = x.mean(dim=0), x.std(dim=0, unbiased=False).clamp_min(1e-6)  # constant features stay 0
    z = (x - mean) / std
    y = labels(frames, task)
    if task == "action":
        n, d = z.shape
        y_mean = y.mean(dim=0)
        a = z.T.double() @ z.double() / n + l2 * torch.eye(d, dtype=torch.float64)
        w = torch.linalg.solve(a, z.T.double() @ (y - y_mean).double() / n).float()
        return LinearProbe(task=task, mean=mean, std=std, weight=w, bias=y_mean, l2=float(l2))
    n_classes = len(CLASSIFICATION_TASKS[task])
    counts = torch.bincount(y, minlength=n_classes).float()
    class_w = torch.where(counts > 0, len(y) / (counts.clamp_min(1) * (counts > 0).sum()), torch.zeros(()))
    gen = torch.Generator().manual_seed(int(seed))
    w = (0.01 * torch.randn(z.shape[1], n_classes, generator=gen)).requires_grad_(True)
    b = torch.zeros(n_classes, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=max_iter, history_size=20, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-7, tolerance_change=1e-10)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(z @ w + b, y, weight=class_w) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return LinearProbe(task=task, mean=mean, std=std, weight=w.detach(), bias=b.detach(), l2=float(l2))


def balanced_accuracy(y_true: torch.Tensor, y_pred: torch.Tensor) -> float:
    """Mean recall over the classes present in ``y_true`` (scikit-learn's balanced_accuracy_score); nan if empty."""
    classes = torch.unique(y_true)
    if len(classes) == 0:
        return math.nan
    return float(torch.stack([(y_pred[y_true == c] == c).float().mean() for c in classes]).mean())


def r2_score(y_true: torch.Tensor, y_pred: torch.Tensor) -> float:
    """1 - SS_res / SS_tot around the scored set's own mean; nan if the targets are constant or absent."""
    ss_tot = float(((y_true - y_true.mean()) ** 2).sum()) if len(y_true) else 0.0
    return 1.0 - float(((y_true - y_pred) ** 2).sum()) / ss_tot if ss_tot > 0 else math.nan


def score_probe(probe: LinearProbe, features: torch.Tensor, frames: Sequence[ProbeFrame]) -> dict[str, float]:
    """{"balanced_accuracy"} for a classification probe; {"acc_r2", "steer_r2", "acc_mae", "steer_mae"}."""
    y = labels(frames, probe.task)
    if len(frames) == 0:
        return ({"balanced_accuracy": math.nan} if probe.task != "action"
                else {f"{t}_{m}": math.nan for t in REGRESSION_TARGETS for m in ("r2", "mae")})
    pred = probe.predict(features)
    if probe.task != "action":
        return {"balanced_accuracy": balanced_accuracy(y, pred)}
    out = {}
    for j, t in enumerate(REGRESSION_TARGETS):
        out[f"{t}_r2"] = r2_score(y[:, j], pred[:, j])
        out[f"{t}_mae"] = float((y[:, j] - pred[:, j]).abs().mean())
    return out


def _selection_score(task: str, scores: Mapping[str, float]) -> float:
    if task == "action":
        r2 = [scores[f"{t}_r2"] for t in REGRESSION_TARGETS if math.isfinite(scores[f"{t}_r2"])]
        return float(np.mean(r2)) if r2 else math.nan
    return scores["balanced_accuracy"]


def split_train_drives(frames: Sequence[ProbeFrame], *, held_out_fraction: float = 0.3,
                       seed: int = 0) -> tuple[list[int], list[int]]:
    """(fit drives, held-out drives) of the train domain: per town ``held_out_fraction`` of its drives (at least
    one where a town has two or more) held out, so every town is scored; the same split for every encoder."""
    if not 0.0 < held_out_fraction < 1.0:
        raise ValueError(f"held_out_fraction must be in (0, 1), got {held_out_fraction}")
    rng = np.random.default_rng(seed)
    by_town: dict[str, list[int]] = {}
    for f in frames:
        if f.drive not in by_town.setdefault(f.town, []):
            by_town[f.town].append(f.drive)
    held: list[int] = []
    for town in sorted(by_town):
        drives = sorted(by_town[town])
        if len(drives) >= 2:
            n = max(1, int(round(held_out_fraction * len(drives))))
            held += [int(d) for d in rng.choice(drives, size=min(n, len(drives) - 1), replace=False)]
    every = sorted({d for ds in by_town.values() for d in ds})
    if not held and len(every) >= 2:  # towns of one drive each (a tiny store): hold out one drive anyway
        held = [int(rng.choice(every))]
    if not held:
        raise ValueError(f"need at least 2 train-domain drives to hold some out; got {len(every)}")
    return [d for d in every if d not in held], sorted(held)


def evaluate_probes(
    features: Mapping[str, torch.Tensor], frames: Mapping[str, Sequence[ProbeFrame]], *, seeds: Sequence[int] = (0, 1, 2),
    subsample: float = 0.8, held_out_fraction: float = 0.3, split_seed: int = 0, progress: bool = False,
) -> dict:
    """Every probe task, fit on train-domain fit drives and scored on the held-out train drives ("train") and
    on the test domain ("test"), for each probe seed; plus their mean and std over seeds.

    A seed draws ``subsample`` of the fit drives to fit on; the fit drives it leaves out pick the L2 strength
    (LOGISTIC_L2 / RIDGE_ALPHA; the middle one when none is left out).
    Returns {"per_seed": {seed: {task: {domain: scores}}}, "summary": {task: {domain: {metric: {mean, std}}}},
    "fit_drives", "held_out_drives"}.
    """
    from tqdm import tqdm

    train_frames = list(frames["train"])
    fit_drives, held_drives = split_train_drives(train_frames, held_out_fraction=held_out_fraction, seed=split_seed)
    drive_of = np.array([f.drive for f in train_frames])
    score_sets = {"train": np.flatnonzero(np.isin(drive_of, held_drives)), "test": None}
    per_seed: dict[int, dict] = {}
    jobs = [(s, t) for s in seeds for t in PROBE_TASKS]
    for seed, task in tqdm(jobs, desc="probes", disable=not progress, dynamic_ncols=True):
        rng = np.random.default_rng([int(seed), 7])
        n_sub = max(1, int(round(subsample * len(fit_drives))))
        sub = rng.choice(fit_drives, size=n_sub, replace=False)
        val = [d for d in fit_drives if d not in sub]
        fit_idx, val_idx = np.flatnonzero(np.isin(drive_of, sub)), np.flatnonzero(np.isin(drive_of, val))
        fx, ff = features["train"][fit_idx], [train_frames[i] for i in fit_idx]
        grid = RIDGE_ALPHA if task == "action" else LOGISTIC_L2
        if len(val_idx):
            vx, vf = features["train"][val_idx], [train_frames[i] for i in val_idx]
            probes = [fit_probe(task=task, features=fx, frames=ff, l2=l2, seed=int(seed)) for l2 in grid]
            sel = [_selection_score(task, score_probe(p, vx, vf)) for p in probes]
            probe = probes[int(np.nanargmax(sel))] if not np.all(np.isnan(sel)) else probes[len(grid) // 2]
        else:
            probe = fit_probe(task=task, features=fx, frames=ff, l2=grid[len(grid) // 2], seed=int(seed))
        res = per_seed.setdefault(int(seed), {}).setdefault(task, {})
        for domain, idx in score_sets.items():
            dfr = list(frames[domain]) if idx is None else [train_frames[i] for i in idx]
            dx = features[domain] if idx is None else features["train"][idx]
            res[domain] = {**score_probe(probe, dx, dfr), "l2": probe.l2}
    summary: dict = {}
    for task in PROBE_TASKS:
        for domain in score_sets:
            metrics = [m for m in per_seed[int(seeds[0])][task][domain] if m != "l2"]
            summary.setdefault(task, {})[domain] = {
                m: _mean_std([per_seed[int(s)][task][domain][m] for s in seeds]) for m in metrics}
    return {"per_seed": per_seed, "summary": summary, "fit_drives": fit_drives, "held_out_drives": held_drives}


def _mean_std(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    if np.all(np.isnan(v)):
        return {"mean": math.nan, "std": math.nan}
    return {"mean": float(np.nanmean(v)), "std": float(np.nanstd(v))}


# ------------------------------------------------------------------------------------ place recognition


def place_recall(features: torch.Tensor, frames: Sequence[ProbeFrame], *, query_drives: Sequence[int],
                 ks: Sequence[int] = (1, 5), radius_m: float = 5.0, max_yaw_deg: float = 30.0) -> dict:
    """Recall@K of each query drive's frames against all other drives of the same domain (cosine similarity of
    L2-normalised features; recall_at_k ranks by Euclidean distance, the same order on unit vectors). A positive
    is in the same town within ``radius_m`` and ``max_yaw_deg``; queries without one are left out (as
    pretraining/vpr/recall.py). Returns {"R@k": recall, "queries": queries scored}; nan recalls if none."""
    from pretraining.vpr.mining import positive_mask
    from pretraining.vpr.recall import recall_at_k

    desc = F.normalize(features.float(), dim=1)
    drive = np.array([f.drive for f in frames])
    poses = np.array([f.pose for f in frames], dtype=np.float64).reshape(-1, 3)
    towns = np.array([f.town for f in frames])
    hits = {int(k): 0.0 for k in ks}
    n_scored = 0
    for d in sorted(set(int(v) for v in query_drives)):
        q, db = np.flatnonzero(drive == d), np.flatnonzero(drive != d)
        if not len(q) or not len(db):
            continue
        pos = positive_mask(poses[q], poses[db], query_towns=towns[q], db_towns=towns[db],
                            radius_m=radius_m, max_yaw_rad=np.deg2rad(max_yaw_deg))
        n = int(pos.any(axis=1).sum())
        if n == 0:
            continue
        rec = recall_at_k(desc[q], desc[db], pos, ks=ks)
        for k in hits:
            hits[k] += rec[k] * n
        n_scored += n
    return {**{f"R@{k}": (hits[k] / n_scored if n_scored else math.nan) for k in hits}, "queries": n_scored}
