"""What the camera and BEV A/B fixtures keep of a frame, and the tolerance they compare it with.

Exact pixel hashes hold only on the CPU that wrote them: float rounding that differs in the last bits (numpy's
SIMD paths, libm) can move a coordinate across a pixel boundary and flip a line of pixels. The fixtures keep
instead what such a flip barely moves, with tolerances measured against it (tests/carlalite_env/test_frame_digest.py
shows both sides on real frames):

- images (camera frames, ground textures, the BEV's town layers): the mean of every BLOCK x BLOCK block per
  channel (uint8) and each channel's mean. Nudging the ego by 1e-6 m or 1e-8 rad (a million times float rounding)
  moves no camera block by more than 0.1 level, 1e-4 m by up to 3; moving it 0.5 m moves blocks by 20 to 80.
  Tolerance: BLOCK_TOL levels on any block, MEAN_TOL on a channel's mean (LAYER_MEAN_TOL for the town layers).
- BEV frames (binary-ish masks, 15 x 96 x 96): the whole frame, zlib-packed (about 100 bytes a frame). A pixel may
  differ only next to a pixel of its new value in the fixture's frame (an edge that moved by one pixel), and at
  most FLIP_TOL of them per channel: 1e-8 rad flips up to 48 pixels of one edge in Town03, moving the ego 0.5 m
  sideways flips about 1000 across channels, a layer turned off empties its interior.
"""
from __future__ import annotations

import base64
import zlib

import numpy as np

BLOCK_TOL = 8.0  # [levels of 255] largest change of one block mean
MEAN_TOL = 0.5  # [levels of 255] largest change of one channel's mean
# [levels of 255] a town layer's mean (1-5 Mpx): a road edge of 1000 px flipped moves it by 0.2; leaving out the
# broken lane lines moves Town03's marks by 0.42, Town05's by 0.54 (its 32 px blocks by only 5 to 7 levels)
LAYER_MEAN_TOL = 0.2
FLIP_TOL = 96  # [px] BEV pixels a channel may flip (one BEV row or column: an edge on a pixel boundary)


def pack(a: np.ndarray) -> dict:
    """A uint8 array as JSON: its shape and its zlib-compressed bytes in base64."""
    a = np.ascontiguousarray(a, np.uint8)
    return {"shape": list(a.shape), "zlib": base64.b64encode(zlib.compress(a.tobytes(), 9)).decode()}


def unpack(d: dict) -> np.ndarray:
    raw = np.frombuffer(zlib.decompress(base64.b64decode(d["zlib"])), np.uint8)
    if "levels" not in d:
        return raw.reshape(d["shape"])
    n = int(np.prod(d["shape"]))
    planes = np.unpackbits(raw.reshape(_bits(len(d["levels"])), -1), axis=1)[:, :n]
    codes = sum(p.astype(np.int64) << b for b, p in enumerate(planes))
    return np.asarray(d["levels"], np.uint8)[codes].reshape(d["shape"])


def _bits(n_levels: int) -> int:
    return max((n_levels - 1).bit_length(), 1)


def pack_levels(a: np.ndarray) -> dict:
    """pack() for an array of few distinct values (the BEV's masks: 0, 255 and the light levels): the values, and
    each pixel's index among them as bit planes (a BEV frame packs to about 100 bytes)."""
    a = np.ascontiguousarray(a, np.uint8)
    levels, codes = np.unique(a, return_inverse=True)
    planes = np.packbits(np.stack([(codes >> b) & 1 for b in range(_bits(len(levels)))]).astype(np.uint8), axis=1)
    return {"shape": list(a.shape), "levels": levels.tolist(),
            "zlib": base64.b64encode(zlib.compress(planes.tobytes(), 9)).decode()}


def _channels_first(img: np.ndarray) -> np.ndarray:
    """(C, H, W) float from a (H, W) image, a (H, W, C) one with C <= 4 (camera, texture) or a (C, H, W) one (BEV)."""
    a = np.asarray(img, np.float64)
    if a.ndim == 2:
        return a[None]
    return a if a.shape[-1] > 4 else a.transpose(2, 0, 1)


def block_means(img: np.ndarray, block: int) -> np.ndarray:
    """(C, ceil(H / block), ceil(W / block)) means of the image's blocks (the last row/column of blocks may be
    narrower)."""
    a = _channels_first(img)
    C, H, W = a.shape
    rows, cols = -(-H // block), -(-W // block)
    s = np.add.reduceat(np.add.reduceat(a, np.arange(0, H, block), axis=1), np.arange(0, W, block), axis=2)
    h = np.minimum(np.arange(1, rows + 1) * block, H) - np.arange(rows) * block
    w = np.minimum(np.arange(1, cols + 1) * block, W) - np.arange(cols) * block
    return s / (h[:, None] * w[None, :])


def image_digest(images, block: int) -> dict:
    """The digest of a sequence of same-shaped images: their block means (one packed stack) and channel means."""
    return {"block": block, "blocks": pack(np.stack([np.rint(block_means(im, block)) for im in images])),
            "mean": [[round(float(m), 3) for m in _channels_first(im).mean(axis=(1, 2))] for im in images]}


def image_mismatch(images, want: dict, mean_tol: float = MEAN_TOL) -> str | None:
    """Why the images are not those of the digest want (None: they are, within BLOCK_TOL and mean_tol)."""
    ref_all = unpack(want["blocks"]).astype(np.float64)
    if len(images) != len(ref_all):
        return f"{len(images)} images, fixture {len(ref_all)}"
    for k, (img, ref, ref_mean) in enumerate(zip(images, ref_all, want["mean"])):
        got = block_means(img, want["block"])
        if got.shape != ref.shape:
            return f"image {k}: blocks of shape {got.shape}, fixture {ref.shape}"
        d = np.abs(got - ref)
        if d.max() > BLOCK_TOL:
            c, i, j = np.unravel_index(int(np.argmax(d)), d.shape)
            return f"image {k}: block (channel {c}, row {i}, col {j}) moved by {d.max():.1f} levels (tolerance {BLOCK_TOL})"
        dm = np.abs(_channels_first(img).mean(axis=(1, 2)) - np.asarray(ref_mean))
        if dm.max() > mean_tol:
            return f"image {k}: channel {int(np.argmax(dm))} mean moved by {dm.max():.2f} levels (tolerance {mean_tol})"
    return None


def mask_mismatch(got: np.ndarray, want: np.ndarray) -> str | None:
    """Why BEV frame got is not want (None: at most FLIP_TOL pixels per channel differ, each beside a pixel of
    its new value in want)."""
    if got.shape != want.shape:
        return f"shape {got.shape}, fixture {want.shape}"
    diff = got != want
    if not diff.any():
        return None
    per_channel = diff.reshape(len(diff), -1).sum(1)
    if per_channel.max() > FLIP_TOL:
        c = int(np.argmax(per_channel))
        return f"channel {c}: {per_channel[c]} pixels differ (tolerance {FLIP_TOL})"
    # beside: want holds got's value within one pixel (8-neighbourhood), as where an edge moved by a pixel
    padded = np.pad(want, ((0, 0), (1, 1), (1, 1)), mode="edge")
    H, W = want.shape[1:]
    beside = np.zeros_like(diff)
    for di in (0, 1, 2):
        for dj in (0, 1, 2):
            beside |= padded[:, di:di + H, dj:dj + W] == got
    lone = diff & ~beside
    if lone.any():
        c, i, j = (int(v[0]) for v in np.nonzero(lone))
        return (f"channel {c}: {int(lone.sum())} pixels changed away from any edge, first at row {i}, col {j} "
                f"({want[c, i, j]} -> {got[c, i, j]})")
    return None


def fixture_mismatches(frames: dict, want: dict, entry_mismatches) -> list[str]:
    """Where a run's entries differ from a fixture's (empty: they match): the same entry names, then
    ``entry_mismatches(key, got, want[key]) -> list[str]`` for each."""
    if sorted(frames) != sorted(want):
        return [f"entries {sorted(frames)}, fixture {sorted(want)}"]
    return [why for key, got in frames.items() for why in entry_mismatches(key, got, want[key])]
