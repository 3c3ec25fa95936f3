"""An out-of-domain labelled corpus for supervised pre-training: FractalDB-style fractal classes.

The paper's supervised baseline pre-trains on ImageNet, which is not available offline. Formula-driven
supervised learning (Kataoka et al., "Pre-training without Natural Images", ACCV 2020: FractalDB) replaces it:
each class is an iterated function system (IFS) of 2-8 random affine maps, and ResNets pre-trained on such
classes transfer close to ImageNet pre-training. What is done here:

  * Maps: sampled by their singular values as Anderson & Farrell ("Improving Fractal Pre-training", WACV 2022,
    github.com/catalys1/fractal-pretraining): A = R(theta) diag(s1, s2) R(phi) D (D a random sign flip),
    0 <= s2 <= s1 <= 1 (contractive), translation in [-1, 1]^2, and the "sigma-factor"
    sum_i (s1_i + 2 s2_i) drawn in [(5 + n) / 2, (6 + n) / 2] for n maps (their release's default; 3.5-4 for
    two maps, their best complexity). Maps are picked with probability proportional to |det A| (FractalDB).
  * Filling rate (FractalDB): a class is kept when its points, drawn one pixel each into a ``size`` x ``size``
    binary image scaled to the points' bounding box, cover at least ``min_fill`` (0.2) of the pixels.
  * Separability guard (documented rule of this repo): the new class's binary render is compared with every
    kept class's render under the four flips (flips are an augmentation, so a flipped twin is the same class),
    and the class is rejected when the best intersection-over-union exceeds ``max_iou`` (0.5).
  * Intra-class variation: FractalDB's "weight" setting: one parameter of one map is scaled by a factor drawn in
    [1 - weight/2, 1 + weight/2] (weight 0.4: 0.8..1.2), redrawn while the map stops being contractive; then the
    drawing style: one-pixel points or a random 3x3 patch per point (FractalDB's patch rendering), binary or
    density-graded intensity, grey or a colour per map, black or a random two-colour gradient background
    (Anderson & Farrell's colour and background augmentation), random horizontal/vertical flips.

Images are drawn at twice the size and area-downsampled (anti-aliasing). Everything is deterministic per seed:
classes come from one stream (so the first k classes do not depend on how many are asked for) and image i of
class c from its own stream (seed, c, i), so a resumed or topped-up folder holds the same bytes.

Output: an ImageFolder that ``python -m pretraining.supervised --image-folder OUT`` reads (OUT/train/<class>/
and OUT/val/<class>/, pretraining.pool.image_folder_dataset), a ``.complete`` marker in OUT/train/<class>/ once
both halves of a class are written (rerun = top up the unmarked classes), and OUT/meta.json with the config,
seed and the classes' maps.

CLI: python -m pretraining.fractal --out runs/fractaldb --classes 100 --per-class 300 --size 72 --seed 0
(``write_contact_sheet`` draws docs/fractal_classes.png from a written folder.)
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from numba import njit
from tqdm import tqdm

from carlalite_env.atomic import is_temporary, write_bytes, write_text
from carlalite_env.cli import option

META_FORMAT = "leaderboardlite.fractaldb/1"
MARKER = ".complete"  # not an image extension: ImageFolder ignores it
_FLIPS = ((False, False), (True, False), (False, True), (True, True))  # (horizontal, vertical)


@dataclasses.dataclass(frozen=True)
class FractalClass:
    """One class: an IFS of n affine maps x -> A x + b, ``params[i] = [[a, b, e], [c, d, f]]``."""

    index: int
    params: np.ndarray  # (n, 2, 3) float64
    probs: np.ndarray  # (n,) map probabilities, proportional to |det A|
    sigma_factor: float
    fill: float  # filling rate of the class's own render

    def to_json(self) -> dict:
        return {"index": self.index, "params": self.params.round(12).tolist(), "probs": self.probs.round(12).tolist(),
                "sigma_factor": round(self.sigma_factor, 6), "fill": round(self.fill, 6)}


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """What the corpus's images share (one set per folder, recorded in meta.json)."""

    size: int = 72
    n_points: int = 40_000  # chaos-game points per image (drawn at 2 x size)
    weight: float = 0.4  # FractalDB's intra-class weight: one parameter scaled in [1 - w/2, 1 + w/2]
    p_patch: float = 0.5  # share of images drawn with a random 3x3 patch per point
    p_colour: float = 0.5  # share of images coloured per map (else grey)
    p_background: float = 0.5  # share of images on a random gradient background (else black)
    p_flip: float = 0.5  # probability of each flip (horizontal, vertical)

    def __post_init__(self) -> None:
        if self.size < 8 or self.n_points < 100:
            raise ValueError(f"size must be >= 8 and n_points >= 100, got size={self.size}, n_points={self.n_points}")
        if not 0.0 <= self.weight < 1.0:
            raise ValueError(f"weight must be in [0, 1), got {self.weight}")
        for name in ("p_patch", "p_colour", "p_background", "p_flip"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")


# ---------------------------------------------------------------------------------------------------- sampling


def _singular_values(n: int, sigma_factor: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) singular values with 0 <= s2 <= s1 <= 1 and sum(s1 + 2 s2) = sigma_factor.

    The sum is split among the maps at random (each share <= 3, the most a contraction can take); a share a is
    then split as s1 in [max(a/3, a-2), min(a, 1)], s2 = (a - s1)/2, which keeps both constraints.
    """
    if not 0.0 < sigma_factor < 3.0 * n:
        raise ValueError(f"sigma_factor must be in (0, {3 * n}) for {n} maps, got {sigma_factor}")
    while True:
        shares = sigma_factor * rng.dirichlet(np.ones(n))
        if shares.max() <= 3.0:
            break
    s1 = rng.uniform(np.maximum(shares / 3.0, shares - 2.0), np.minimum(shares, 1.0))
    return np.stack([s1, (shares - s1) / 2.0], axis=1)


def sample_maps(n: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """n random contractive affine maps (n, 2, 3) and their sigma-factor (Anderson & Farrell)."""
    if not 1 <= n <= 16:
        raise ValueError(f"n must be in [1, 16] maps, got {n}")
    sigma_factor = float(rng.uniform((5 + n) / 2, (6 + n) / 2))
    s = _singular_values(n, sigma_factor, rng)
    params = np.empty((n, 2, 3))
    for i in range(n):
        t, p = rng.uniform(-np.pi, np.pi, 2)
        rot_t = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        rot_p = np.array([[np.cos(p), -np.sin(p)], [np.sin(p), np.cos(p)]])
        signs = np.diag(rng.choice([-1.0, 1.0], size=2))
        params[i, :, :2] = rot_t @ np.diag(s[i]) @ rot_p @ signs
    params[:, :, 2] = rng.uniform(-1.0, 1.0, (n, 2))
    return params, sigma_factor


def map_probs(params: np.ndarray) -> np.ndarray:
    """Map probabilities proportional to |det A| (FractalDB), with a floor so that no map is never drawn."""
    det = np.abs(params[:, 0, 0] * params[:, 1, 1] - params[:, 0, 1] * params[:, 1, 0])
    det = np.maximum(det, 1e-3 * max(det.max(), 1e-12))
    return det / det.sum()


# ---------------------------------------------------------------------------------------------------- renderer


@njit(cache=True)
def _chaos_game(params, cum_probs, u):
    """Points of the attractor by random iteration; u[k] in [0, 1) picks the k-th map. Returns (xy, map index)."""
    n_points = u.shape[0]
    xy = np.empty((n_points, 2))
    which = np.empty(n_points, dtype=np.int8)
    # start on the fixed point of map 0, which lies on the attractor (no burn-in needed)
    a, b, e = params[0, 0, 0], params[0, 0, 1], params[0, 0, 2]
    c, d, f = params[0, 1, 0], params[0, 1, 1], params[0, 1, 2]
    den = (1.0 - a) * (1.0 - d) - b * c
    x = ((1.0 - d) * e + b * f) / den
    y = ((1.0 - a) * f + c * e) / den
    m = cum_probs.shape[0]
    for k in range(n_points):
        j = 0
        while j < m - 1 and u[k] >= cum_probs[j]:
            j += 1
        xt = params[j, 0, 0] * x + params[j, 0, 1] * y + params[j, 0, 2]
        y = params[j, 1, 0] * x + params[j, 1, 1] * y + params[j, 1, 2]
        x = xt
        xy[k, 0] = x
        xy[k, 1] = y
        which[k] = j
    return xy, which


@njit(cache=True)
def _splat(xy, which, size, patch):
    """Count points per pixel of a size x size grid fitted to the points' bounding box (each axis stretched to
    fill the frame, as FractalDB), each point drawn as the offsets in ``patch``; also the last map per pixel."""
    counts = np.zeros((size, size), dtype=np.float32)
    last = np.zeros((size, size), dtype=np.int8)
    x0, x1, y0, y1 = xy[0, 0], xy[0, 0], xy[0, 1], xy[0, 1]
    for k in range(xy.shape[0]):
        x0 = min(x0, xy[k, 0])
        x1 = max(x1, xy[k, 0])
        y0 = min(y0, xy[k, 1])
        y1 = max(y1, xy[k, 1])
    sx = (size - 1) / max(x1 - x0, 1e-12)
    sy = (size - 1) / max(y1 - y0, 1e-12)
    for k in range(xy.shape[0]):
        col = int((xy[k, 0] - x0) * sx + 0.5)
        row = int((y1 - xy[k, 1]) * sy + 0.5)  # y up
        for q in range(patch.shape[0]):
            r = row + patch[q, 0]
            cc = col + patch[q, 1]
            if 0 <= r < size and 0 <= cc < size:
                counts[r, cc] += 1.0
                last[r, cc] = which[k]
    return counts, last


_ONE_POINT = np.zeros((1, 2), dtype=np.int64)


def render_points(params: np.ndarray, *, size: int, n_points: int, rng: np.random.Generator,
                  patch: np.ndarray = _ONE_POINT) -> tuple[np.ndarray, np.ndarray]:
    """(counts, last map) of the IFS on a size x size grid: the chaos game with map draws from ``rng``."""
    probs = map_probs(params)
    xy, which = _chaos_game(np.ascontiguousarray(params, dtype=np.float64), np.cumsum(probs), rng.random(n_points))
    if not np.isfinite(xy).all():
        raise ValueError("the IFS diverged (a map is not contractive)")
    return _splat(xy, which, size, patch)


def filling_rate(params: np.ndarray, *, size: int, n_points: int, seed: int = 0) -> float:
    """FractalDB's filling rate: share of the size x size pixels that one-pixel points cover."""
    counts, _ = render_points(params, size=size, n_points=n_points, rng=np.random.default_rng(seed))
    return float((counts > 0).mean())


def _mask(params: np.ndarray, *, size: int, n_points: int) -> np.ndarray:
    counts, _ = render_points(params, size=size, n_points=n_points, rng=np.random.default_rng(0))
    return counts > 0


def max_flip_iou(mask: np.ndarray, others: list[np.ndarray]) -> float:
    """The largest IoU of ``mask`` with any of ``others`` under the four flips (0 if there are none)."""
    best = 0.0
    for h, v in _FLIPS:
        m = mask[:, ::-1] if h else mask
        m = m[::-1] if v else m
        for o in others:
            best = max(best, float((m & o).sum() / max((m | o).sum(), 1)))
    return best


def sample_classes(n_classes: int, *, seed: int, size: int = 72, n_points: int = 40_000, min_fill: float = 0.2,
                   max_iou: float = 0.5, max_tries: int = 200_000) -> list[FractalClass]:
    """``n_classes`` IFS classes from ``seed``: 2-8 maps each, kept when the filling rate is >= min_fill and the
    best flip-IoU with every earlier class is <= max_iou. One stream, so the classes are a prefix of a longer run's."""
    if n_classes < 1:
        raise ValueError(f"n_classes must be >= 1, got {n_classes}")
    if not 0.0 <= min_fill < 1.0 or not 0.0 < max_iou <= 1.0:
        raise ValueError(f"min_fill must be in [0, 1) and max_iou in (0, 1], got {min_fill}, {max_iou}")
    rng = np.random.default_rng([seed, 0])
    fill_points = n_points // 4  # the filling rate is counted at 1 x size (images are drawn at 2 x size)
    classes: list[FractalClass] = []
    masks: list[np.ndarray] = []
    for _ in range(max_tries):
        params, sigma_factor = sample_maps(int(rng.integers(2, 9)), rng)
        fill = filling_rate(params, size=size, n_points=fill_points)
        if fill < min_fill:
            continue
        mask = _mask(params, size=size, n_points=fill_points)
        if max_flip_iou(mask, masks) > max_iou:
            continue
        classes.append(FractalClass(index=len(classes), params=params, probs=map_probs(params),
                                    sigma_factor=sigma_factor, fill=fill))
        masks.append(mask)
        if len(classes) == n_classes:
            return classes
    raise RuntimeError(f"found only {len(classes)} of {n_classes} classes in {max_tries} tries; "
                       f"lower min_fill ({min_fill}) or raise max_iou ({max_iou})")


def perturb(params: np.ndarray, *, weight: float, rng: np.random.Generator, tries: int = 20) -> np.ndarray:
    """FractalDB's intra-class variation: one parameter of one map times a factor in [1 - w/2, 1 + w/2],
    redrawn while that map is not contractive (largest singular value > 1); unchanged after ``tries``."""
    for _ in range(tries):
        out = params.copy()
        i, j, k = int(rng.integers(len(params))), int(rng.integers(2)), int(rng.integers(3))
        out[i, j, k] *= rng.uniform(1.0 - weight / 2, 1.0 + weight / 2)
        if np.linalg.norm(out[i, :, :2], 2) <= 1.0:
            return out
    return params.copy()


def _hsv(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """HSV in [0, 1] -> RGB float32 in [0, 1] (cv2's float HSV takes hue in degrees)."""
    hsv = np.stack([h * 360.0, s, v], axis=-1).astype(np.float32).reshape(-1, 1, 3)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).reshape(np.shape(h) + (3,))


@njit(cache=True)
def _composite(counts, last, palette, graded, bg_ends, direction):
    """Foreground over background in one pass: colour = palette[last map], opacity 1 (binary) or 0.25..1 by log
    density (graded); the background is a linear gradient bg_ends[0] -> bg_ends[1] along ``direction``."""
    size = counts.shape[0]
    img = np.empty((size, size, 3), dtype=np.float32)
    log_max = np.log1p(max(counts.max(), 1.0))
    for r in range(size):
        for c in range(size):
            t = 0.5 + (c / (size - 1) - 0.5) * direction[0] + (r / (size - 1) - 0.5) * direction[1]
            t = min(max(t, 0.0), 1.0)
            n = counts[r, c]
            a = 0.0
            if n > 0:
                a = 0.25 + 0.75 * np.log1p(n) / log_max if graded else 1.0
            for ch in range(3):
                bg = bg_ends[0, ch] * (1.0 - t) + bg_ends[1, ch] * t
                img[r, c, ch] = bg * (1.0 - a) + palette[last[r, c], ch] * a
    return img


def render_image(cls: FractalClass, *, settings: RenderSettings, rng: np.random.Generator) -> np.ndarray:
    """One (size, size, 3) uint8 image of ``cls``: perturbed maps, then a random drawing style."""
    big = 2 * settings.size
    params = perturb(cls.params, weight=settings.weight, rng=rng)
    if rng.random() < settings.p_patch:  # a random 3x3 patch per point (at least one cell)
        cells = np.argwhere(rng.random((3, 3)) < 0.5)
        patch = (cells if len(cells) else np.array([[1, 1]])) - 1
    else:
        patch = _ONE_POINT
    counts, last = render_points(params, size=big, n_points=settings.n_points, rng=rng, patch=patch.astype(np.int64))
    graded = bool(rng.random() < 0.5)
    n_maps = len(params)
    if rng.random() < settings.p_colour:  # a colour per map
        palette = _hsv(rng.random(n_maps), rng.uniform(0.4, 1.0, n_maps), rng.uniform(0.7, 1.0, n_maps))
    else:  # one grey
        palette = np.full((n_maps, 3), rng.uniform(0.7, 1.0), dtype=np.float32)
    if rng.random() < settings.p_background:  # a dark two-colour gradient in a random direction
        bg_ends = _hsv(rng.random(2), rng.uniform(0.0, 1.0, 2), rng.uniform(0.0, 0.45, 2))
        ang = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(ang), np.sin(ang)])
    else:
        bg_ends, direction = np.zeros((2, 3), dtype=np.float32), np.zeros(2)
    img = _composite(counts, last, palette, graded, bg_ends, direction)
    img = cv2.resize(img, (settings.size, settings.size), interpolation=cv2.INTER_AREA)
    if rng.random() < settings.p_flip:
        img = img[:, ::-1]
    if rng.random() < settings.p_flip:
        img = img[::-1]
    return np.ascontiguousarray(np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8))


def image_rng(seed: int, class_index: int, image_index: int) -> np.random.Generator:
    """The stream of image ``image_index`` of class ``class_index`` (independent of the order of rendering)."""
    return np.random.default_rng([seed, 1, class_index, image_index])


# ---------------------------------------------------------------------------------------------------- folder


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    write_bytes(path, buf.tobytes())


def class_name(index: int) -> str:
    return f"{index:04d}"  # zero-padded: ImageFolder sorts class names, so label k is class k


def write_fractal_folder(out: str | os.PathLike, *, n_classes: int, images_per_class: int, size: int = 72, seed: int,
                         val_fraction: float = 0.1, n_points: int = 40_000, weight: float = 0.4, min_fill: float = 0.2,
                         max_iou: float = 0.5, progress: bool = True) -> dict:
    """Render (or top up) an ImageFolder of fractal classes at ``out`` and return a summary with the speed.

    out/train/<class>/<i>.png and out/val/<class>/<i>.png (the last ``val_fraction`` of each class's images);
    a class is done when out/train/<class>/.complete exists, so a rerun renders only the missing classes. A rerun
    must use the same settings (meta.json), except that ``n_classes`` may grow.
    """
    if images_per_class < 2:
        raise ValueError(f"images_per_class must be >= 2, got {images_per_class}")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    settings = RenderSettings(size=size, n_points=n_points, weight=weight)
    n_val = min(images_per_class - 1, max(1, round(val_fraction * images_per_class)))
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    for p in root.rglob("*"):  # a killed writer's half PNG keeps its suffix: ImageFolder would read it
        if p.is_file() and is_temporary(p):
            p.unlink()
    config = {"images_per_class": images_per_class, "seed": seed, "val_fraction": val_fraction, "n_val": n_val,
              "min_fill": min_fill, "max_iou": max_iou, "settings": dataclasses.asdict(settings)}
    meta_path = root / "meta.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        diff = sorted(k for k in config if old.get("config", {}).get(k) != config[k])
        if diff:
            raise ValueError(f"{root} was rendered with other settings ({diff}); use the same ones or another --out")
        if n_classes < old["n_classes"]:
            raise ValueError(f"{root} holds {old['n_classes']} classes; n_classes={n_classes} cannot shrink it")

    t0 = time.perf_counter()
    classes = sample_classes(n_classes, seed=seed, size=size, n_points=n_points, min_fill=min_fill, max_iou=max_iou)
    sample_s = time.perf_counter() - t0

    def write_meta(complete: bool, **extra) -> None:
        meta = {"format": META_FORMAT, "n_classes": n_classes, "config": config, "complete": complete,
                "classes": [c.to_json() for c in classes], **extra}
        write_text(meta_path, json.dumps(meta, indent=1))

    write_meta(False)
    todo = [c for c in classes if not (root / "train" / class_name(c.index) / MARKER).exists()]
    render_s, write_s, n_images = 0.0, 0.0, 0
    bar = tqdm(total=len(todo) * images_per_class, desc="fractals", unit="img", disable=not progress, dynamic_ncols=True)
    for c in todo:
        dirs = {s: root / s / class_name(c.index) for s in ("train", "val")}
        for d in dirs.values():
            d.mkdir(parents=True, exist_ok=True)
        for i in range(images_per_class):
            t = time.perf_counter()
            image = render_image(c, settings=settings, rng=image_rng(seed, c.index, i))
            t2 = time.perf_counter()
            _write_png(dirs["val" if i >= images_per_class - n_val else "train"] / f"{i:05d}.png", image)
            render_s, write_s, n_images = render_s + t2 - t, write_s + time.perf_counter() - t2, n_images + 1
            bar.update(1)
        write_bytes(dirs["train"] / MARKER, b"")
        bar.set_postfix(render_img_s=f"{n_images / max(render_s, 1e-9):.0f}")
    bar.close()
    summary = {"out": str(root), "n_classes": n_classes, "images_per_class": images_per_class,
               "rendered_classes": len(todo), "rendered_images": n_images, "class_sampling_s": round(sample_s, 2),
               "render_images_per_s": round(n_images / render_s, 1) if n_images else None,
               "render_and_write_images_per_s": round(n_images / (render_s + write_s), 1) if n_images else None}
    write_meta(True, last_run=summary)
    return summary


def write_contact_sheet(root: str | os.PathLike, path: str | os.PathLike, *, n_classes: int = 10, per_class: int = 6,
                        scale: int = 2, gap: int = 2) -> Path:
    """A PNG of the first ``per_class`` training images of the first ``n_classes`` classes of a written folder
    (one row per class), each tile enlarged ``scale`` x (nearest), for docs."""
    rows = []
    for k in range(n_classes):
        files = sorted(f for f in (Path(root) / "train" / class_name(k)).glob("*.png") if not is_temporary(f))[:per_class]
        if len(files) < per_class:
            raise ValueError(f"class {class_name(k)} of {root} has {len(files)} training images, fewer than {per_class}")
        tiles = [cv2.imread(str(f)) for f in files]
        tiles = [cv2.resize(t, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) for t in tiles]
        pad = np.full((tiles[0].shape[0], gap, 3), 255, dtype=np.uint8)
        rows.append(np.concatenate([x for t in tiles for x in (t, pad)][:-1], axis=1))
        rows.append(np.full((gap, rows[-1].shape[1], 3), 255, dtype=np.uint8))
    ok, buf = cv2.imencode(".png", np.concatenate(rows[:-1], axis=0))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    write_bytes(Path(path), buf.tobytes())
    return Path(path)


# ---------------------------------------------------------------------------------------------------- CLI


@dataclasses.dataclass
class FractalConfig:
    """Options of a corpus rendering."""

    out: str = option("runs/fractaldb", "output folder: train/<class>/, val/<class>/, meta.json (rerun tops it up)")
    classes: int = option(100, "number of IFS classes")
    per_class: int = option(300, "images per class (train + val)")
    size: int = option(72, "square image side [px]; the encoders train at 72 px (the shorter side of 72x128 frames)")
    seed: int = option(0, "seed of the classes and images (same seed -> the same bytes)")
    val_fraction: float = option(0.1, "share of each class's images written to val/")
    points: int = option(40_000, "chaos-game points per image (drawn at 2 x size, then area-downsampled)")
    weight: float = option(0.4, "FractalDB intra-class weight: one map parameter scaled in [1 - w/2, 1 + w/2]")
    min_fill: float = option(0.2, "FractalDB filling rate a class must reach (share of pixels its points cover)")
    max_iou: float = option(0.5, "reject a class whose render overlaps an earlier one's (any flip) above this IoU")


def main(argv: list[str] | None = None) -> dict:
    from carlalite_env.cli import parse_config

    cfg = parse_config(FractalConfig, prog="python -m pretraining.fractal", argv=argv,
                       description="Render a FractalDB-style ImageFolder (IFS classes) for "
                                   "python -m pretraining.supervised --image-folder OUT.")
    summary = write_fractal_folder(cfg.out, n_classes=cfg.classes, images_per_class=cfg.per_class, size=cfg.size,
                                   seed=cfg.seed, val_fraction=cfg.val_fraction, n_points=cfg.points,
                                   weight=cfg.weight, min_fill=cfg.min_fill, max_iou=cfg.max_iou)
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
