"""The FractalDB-style corpus (pretraining/fractal.py): deterministic per seed, FractalDB's filling rate, classes
separable by construction, and a folder that pretraining.supervised's ImageFolder reader loads."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pretraining import fractal
from pretraining.pool import image_folder_dataset

TINY = dict(size=16, n_points=2000)  # a 16 px image of 2000 points renders in well under a millisecond


def _folder_bytes(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.png"))}


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        fractal.write_fractal_folder(tmp_path / name, n_classes=3, images_per_class=4, seed=seed, progress=False, **TINY)
    a, b, c = (_folder_bytes(tmp_path / n) for n in "abc")
    assert len(a) == 12 and a == b
    assert a.keys() == c.keys() and all(a[k] != c[k] for k in a)
    meta = [json.loads((tmp_path / n / "meta.json").read_text()) for n in "abc"]
    assert meta[0]["classes"] == meta[1]["classes"] != meta[2]["classes"]
    assert meta[0]["complete"] and meta[0]["config"]["seed"] == 0


def test_classes_are_a_prefix_of_a_longer_run():
    short, long = fractal.sample_classes(3, seed=5, **TINY), fractal.sample_classes(6, seed=5, **TINY)
    assert all(np.array_equal(s.params, l.params) for s, l in zip(short, long))


def test_every_kept_class_passes_the_filling_rate_and_the_iou_guard():
    size, n_points = 32, 4000
    classes = fractal.sample_classes(8, seed=0, size=size, n_points=n_points, min_fill=0.2, max_iou=0.5)
    masks = []
    for c in classes:
        assert 2 <= len(c.params) <= 8 and np.isclose(c.probs.sum(), 1.0)
        assert c.fill >= 0.2
        assert fractal.filling_rate(c.params, size=size, n_points=n_points // 4) == c.fill  # as recorded
        mask = fractal.render_points(c.params, size=size, n_points=n_points // 4, rng=np.random.default_rng(0))[0] > 0
        assert fractal.max_flip_iou(mask, masks) <= 0.5
        masks.append(mask)


def test_a_rejected_fill_is_really_below_the_rate():
    # a single tiny contraction collapses to a dot: its filling rate is far below FractalDB's 0.2
    dot = np.array([[[0.01, 0.0, 0.0], [0.0, 0.01, 0.0]], [[0.01, 0.0, 1.0], [0.0, 0.01, 1.0]]])
    assert fractal.filling_rate(dot, size=32, n_points=1000) < 0.05


def test_classes_separable_by_a_1nn_on_fresh_perturbed_renders():
    """1-NN (IoU of binary renders, best flip) from 8 train variants per class to 8 fresh variants: the intra-class
    variation (FractalDB weight 0.4) stays well inside the class."""
    size, n_points, n_classes = 32, 4000, 6
    classes = fractal.sample_classes(n_classes, seed=0, size=size, n_points=n_points)

    def variants(c, start):
        out = []
        for i in range(start, start + 8):
            rng = fractal.image_rng(0, c.index, i)
            params = fractal.perturb(c.params, weight=0.4, rng=rng)
            out.append(fractal.render_points(params, size=size, n_points=n_points // 4, rng=rng)[0] > 0)
        return out

    train = [(m, c.index) for c in classes for m in variants(c, 0)]
    test = [(m, c.index) for c in classes for m in variants(c, 100)]
    correct = 0
    for mask, label in test:
        scores = [fractal.max_flip_iou(mask, [t]) for t, _ in train]
        correct += train[int(np.argmax(scores))][1] == label
    assert correct / len(test) >= 0.9  # chance is 1/6


def test_images_vary_within_a_class_and_have_the_right_shape():
    c = fractal.sample_classes(1, seed=0, **TINY)[0]
    settings = fractal.RenderSettings(**TINY)
    images = [fractal.render_image(c, settings=settings, rng=fractal.image_rng(0, 0, i)) for i in range(6)]
    assert all(im.shape == (16, 16, 3) and im.dtype == np.uint8 for im in images)
    assert len({im.tobytes() for im in images}) == 6
    assert all(im.max() > 100 for im in images)  # the fractal is drawn bright


def test_folder_loads_as_imagefolder_and_a_rerun_tops_up(tmp_path):
    out = tmp_path / "fdb"
    s = fractal.write_fractal_folder(out, n_classes=3, images_per_class=10, seed=0, progress=False, **TINY)
    assert s["rendered_images"] == 30 and s["render_images_per_s"] > 0
    train, val = image_folder_dataset(out / "train"), image_folder_dataset(out / "val")
    assert train.classes == val.classes == ["0000", "0001", "0002"]
    assert len(train) == 27 and len(val) == 3  # the marker file is not an image
    x, y = train[0]
    assert x.size == (16, 16) and y == 0
    before = _folder_bytes(out)
    (out / "train" / "0001" / fractal.MARKER).unlink()
    (out / "train" / "0001" / "00002.png").unlink()
    s = fractal.write_fractal_folder(out, n_classes=4, images_per_class=10, seed=0, progress=False, **TINY)
    assert s["rendered_classes"] == 2  # the unmarked class and the new one
    after = _folder_bytes(out)
    assert {k: after[k] for k in before} == before and len(after) == 40
    with pytest.raises(ValueError, match="other settings"):
        fractal.write_fractal_folder(out, n_classes=4, images_per_class=12, seed=0, progress=False, **TINY)
    with pytest.raises(ValueError, match="cannot shrink"):
        fractal.write_fractal_folder(out, n_classes=2, images_per_class=10, seed=0, progress=False, **TINY)


def test_cli_writes_the_folder(tmp_path, capsys):
    fractal.main(["--out", str(tmp_path / "f"), "--classes", "2", "--per-class", "3", "--size", "16",
                  "--points", "2000", "--seed", "3"])
    printed = json.loads(capsys.readouterr().out)
    assert printed["rendered_images"] == 6 and (tmp_path / "f" / "val" / "0001" / "00002.png").exists()


def test_bad_settings_name_the_valid_range():
    with pytest.raises(ValueError, match="weight must be in"):
        fractal.RenderSettings(weight=1.5)
    with pytest.raises(ValueError, match="images_per_class must be"):
        fractal.write_fractal_folder("unused", n_classes=1, images_per_class=1, seed=0)


def test_supervised_fractal_preset_trains_on_the_folder(tmp_path):
    from pretraining.supervised import config_from_preset, train_supervised

    fractal.write_fractal_folder(tmp_path / "fdb", n_classes=3, images_per_class=10, seed=0, progress=False, **TINY)
    cfg = config_from_preset("fractal", image_folder=str(tmp_path / "fdb"), out=str(tmp_path / "sup"), image_size=16,
                             batch_size=8, max_steps=2, device="cpu")
    assert cfg.arch == "resnet18" and cfg.epochs == 4 and cfg.batch_size == 8
    summary = train_supervised(cfg, progress=False)
    assert summary["steps"] == 2 and (tmp_path / "sup" / "encoder.pth").exists()
