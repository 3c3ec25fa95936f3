"""The shipped encoders (agents/encoder_weights/): each loads with weights_only and gives its recorded features."""

from __future__ import annotations

import json

import pytest
import torch

from agents.encoders import ENCODER_METHODS, SHIPPED_DIR, make_encoder, shipped_weights_path
from carlalite_env.digest import file_sha256
from pretraining.ship import reference_features

CARDS = json.loads((SHIPPED_DIR / "cards.json").read_text())


def test_every_pre_trained_method_ships_a_resnet18_and_the_set_stays_small():
    shipped = {c["method"] for c in CARDS}
    assert shipped == {"supervised", "supervised_scene", "dino", "dino_supinit", "vpr"}
    assert shipped <= set(ENCODER_METHODS)
    # The budget is ~100 MB for all shipped weights; five half-precision ResNet-18s are 106.9 MiB, the
    # fifth (dino_supinit) taken over dropping the from-scratch dino the study ran (agents/encoder_weights/README.md).
    assert sum(c["bytes"] for c in CARDS) < 110 * 2**20


@pytest.mark.parametrize("card", CARDS, ids=lambda c: c["file"])
def test_shipped_file_loads_without_code_and_reproduces_its_features(card):
    path = SHIPPED_DIR / card["file"]
    assert path == shipped_weights_path(card["method"], card["arch"]) and file_sha256(path) == card["sha256"]
    obj = torch.load(path, map_location="cpu", weights_only=True)  # plain tensors and containers only
    assert obj["method"] == card["method"] and obj["meta"]["dtype"] == "float16"
    encoder = make_encoder(card["method"], card["arch"])  # no weights: the shipped file
    assert next(encoder.parameters()).dtype == torch.float32
    got = torch.tensor(reference_features(encoder))
    want = torch.tensor(obj["meta"]["fixed_frame_features"])
    assert torch.allclose(got, want, atol=1e-4, rtol=1e-3)


def test_a_method_without_a_shipped_file_names_what_is_shipped():
    with pytest.raises(ValueError, match="no shipped dino_resnet50.pth"):
        make_encoder("dino", "resnet50")
    with pytest.raises(ValueError, match=r"python -m pretraining.dino --init supervised"):
        make_encoder("dino_supinit", "resnet50")  # labels first, then DINO: the command says so


def test_a_card_probe_line_quotes_its_table_row_and_both_gates():
    from pretraining.ship import probe_line

    row = {"encoder": "vpr", "gate": "fail (3/5)", "gate_classification": "pass (3/3)"}
    for dom in ("train", "test"):
        row.update({f"{k}_{dom}_mean": 0.5 for k in ("light", "hazard", "junction", "acc_r2", "steer_r2")})
        row[f"R@1_{dom}"] = 0.9
    line = probe_line({"command": "python -m benchmarks.representation table", "rows": [row]}, "vpr")
    assert line.startswith("train: balanced acc light 0.500") and "R@1 0.900" in line
    assert line.endswith("fail (3/5), pass (3/3) on the 3 classification probes (python -m benchmarks.representation table)")
    with pytest.raises(ValueError, match=r"\['vpr'\]"):
        probe_line({"command": "c", "rows": [row]}, "dino")


def test_default_weights_path_is_what_make_encoder_loads_without_weights():
    from agents.encoders import default_weights_path, imagenet_weights_path

    assert default_weights_path("vpr", "resnet18") == shipped_weights_path("vpr", "resnet18")
    assert default_weights_path("imagenet", "resnet18") == imagenet_weights_path("resnet18")
    with pytest.raises(ValueError, match="random"):
        default_weights_path("random", "resnet18")
    with pytest.raises(ValueError, match="dino_supinit"):
        default_weights_path("sift", "resnet18")  # the error names the valid methods
