"""make_encoder's weight sources and CameraEncoderExtractor in SB3 (agents/encoders.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
import torchvision
from gymnasium import spaces

from agents.encoders import (
    ENCODER_METHODS,
    CameraEncoderExtractor,
    freeze_encoder,
    imagenet_weights_path,
    make_encoder,
    save_encoder_checkpoint,
)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _offline_hub(tmp_path, monkeypatch):
    """torch.hub.get_dir() follows TORCH_HOME: point it at an empty folder per test."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    torch.set_num_threads(1)


def _fake_imagenet_file(arch: str = "resnet18") -> None:
    """A torchvision-format file (with fc) where torchvision would cache the ImageNet weights."""
    path = imagenet_weights_path(arch)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(1)
    torch.save(getattr(torchvision.models, arch)(weights=None).state_dict(), path)


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


class FakeLeaderboardEnv(gym.Env):
    """The LeaderboardLite observation contract (camera, speed, command) with random frames."""

    def __init__(self, seed: int = 0) -> None:
        self.observation_space = spaces.Dict({
            "camera": spaces.Box(0, 255, (144, 256, 3), np.uint8),
            "speed": spaces.Box(0, np.inf, (1,), np.float32),
            "command": spaces.Discrete(6),
        })
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self._rng = np.random.default_rng(seed)
        self._t = 0

    def _obs(self) -> dict:
        return {"camera": self._rng.integers(0, 256, (144, 256, 3), dtype=np.uint8),
                "speed": np.array([self._rng.uniform(0, 8)], np.float32), "command": int(self._rng.integers(6))}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        self._t += 1
        return self._obs(), float(-abs(action[0])), False, self._t >= 20, {}


# --- make_encoder ------------------------------------------------------------------------------------------


def test_bad_method_or_arch_names_the_choices():
    with pytest.raises(ValueError, match="imagenet.*supervised.*dino.*vpr.*random"):
        make_encoder("simclr")
    with pytest.raises(ValueError, match="resnet18.*resnet34.*resnet50"):
        make_encoder("random", arch="vit_b_16")


@pytest.mark.parametrize("arch,dim", [("resnet18", 512), ("resnet34", 512), ("resnet50", 2048)])
def test_backbone_outputs_pooled_vector_of_out_dim(arch, dim):
    enc = make_encoder("random", arch).eval()
    assert enc.out_dim == dim
    assert enc(torch.zeros(2, 3, 32, 32)).shape == (2, dim)
    assert not any(k.startswith("fc.") for k in enc.state_dict())


@pytest.mark.parametrize("method", ["supervised", "dino", "vpr"])
def test_each_method_loads_a_checkpoint_it_wrote(tmp_path, method):
    src = make_encoder("random", "resnet18", seed=3)
    path = save_encoder_checkpoint(tmp_path / f"{method}.pth", encoder=src, method=method, meta={"step": np.int64(7)})
    loaded = make_encoder(method, "resnet18", weights=path)
    assert _same_weights(src, loaded)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write left no temporary file
    raw = torch.load(path, weights_only=True)
    assert raw["arch"] == "resnet18" and raw["method"] == method and raw["meta"] == {"step": 7}


def test_imagenet_missing_file_says_which_file_to_put_where():
    expected = imagenet_weights_path("resnet50")
    assert expected.name == "resnet50-11ad3fa6.pth" and expected.parent.name == "checkpoints"
    with pytest.raises(FileNotFoundError) as err:
        make_encoder("imagenet", "resnet50")
    assert str(expected) in str(err.value) and "ResNet50_Weights.IMAGENET1K_V2" in str(err.value)


def test_imagenet_loads_torchvision_file_from_hub_cache_or_path(tmp_path):
    _fake_imagenet_file("resnet18")
    enc = make_encoder("imagenet", "resnet18")
    tv = torchvision.models.resnet18(weights=None)
    tv.load_state_dict(torch.load(imagenet_weights_path("resnet18"), weights_only=True))
    assert torch.equal(enc.conv1.weight, tv.conv1.weight) and torch.equal(enc.layer4[1].bn2.running_var, tv.layer4[1].bn2.running_var)
    assert _same_weights(enc, make_encoder("imagenet", "resnet18", weights=imagenet_weights_path("resnet18")))


def test_dino_loads_official_formats(tmp_path):
    tv = torchvision.models.resnet18(weights=None)
    plain = {k: v for k, v in tv.state_dict().items() if not k.startswith("fc.")}  # dino_resnet50_pretrain.pth style
    torch.save(plain, tmp_path / "dino_plain.pth")
    enc = make_encoder("dino", "resnet18", weights=tmp_path / "dino_plain.pth")
    assert torch.equal(enc.layer2[0].conv1.weight, tv.layer2[0].conv1.weight)
    full = {"teacher": {**{f"module.backbone.{k}": v for k, v in plain.items()}, "module.head.mlp.0.weight": torch.zeros(2, 2)}}
    torch.save(full, tmp_path / "dino_full.pth")  # a DINO training checkpoint
    assert _same_weights(enc, make_encoder("dino", "resnet18", weights=tmp_path / "dino_full.pth"))


def test_mismatched_file_names_missing_and_unexpected_keys(tmp_path):
    state = make_encoder("random", "resnet18").state_dict()
    del state["layer3.0.conv1.weight"]
    state["extra.weight"] = torch.zeros(1)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"missing keys \['layer3.0.conv1.weight'\].*unexpected keys \['extra.weight'\]"):
        make_encoder("dino", "resnet18", weights=tmp_path / "bad.pth")
    torch.save({k: v for k, v in torchvision.models.resnet50().state_dict().items()}, tmp_path / "rn50.pth")
    with pytest.raises(ValueError, match="missing keys|wrong shapes"):
        make_encoder("dino", "resnet18", weights=tmp_path / "rn50.pth")


def test_project_checkpoint_method_and_arch_are_checked(tmp_path):
    path = save_encoder_checkpoint(tmp_path / "vpr.pth", encoder=make_encoder("random", "resnet18"), method="vpr")
    with pytest.raises(ValueError, match="'vpr' encoder, not 'dino'"):
        make_encoder("dino", "resnet18", weights=path)
    with pytest.raises(ValueError, match="resnet18 encoder, but arch='resnet34'"):
        make_encoder("vpr", "resnet34", weights=path)
    with pytest.raises(ValueError, match="needs weights=.*no shipped vpr_resnet34.pth"):
        make_encoder("vpr", "resnet34")  # resnet18 is shipped (tests/agents/test_shipped_encoders.py)
    torch.save(make_encoder("random", "resnet18").state_dict(), tmp_path / "plain.pth")
    with pytest.raises(ValueError, match="not a LeaderboardLite encoder checkpoint"):
        make_encoder("supervised", "resnet18", weights=tmp_path / "plain.pth")


def test_freeze_options():
    enc = make_encoder("random", "resnet18")
    freeze_encoder(enc, 2)  # stem + layer1
    assert not enc.conv1.weight.requires_grad and not enc.layer1[0].conv1.weight.requires_grad
    assert enc.layer2[0].conv1.weight.requires_grad
    enc = make_encoder("random", "resnet18")
    freeze_encoder(enc, "all")
    assert not any(p.requires_grad for p in enc.parameters())
    with pytest.raises(ValueError, match="none.*all.*bn"):
        freeze_encoder(make_encoder("random", "resnet18"), "half")


# --- CameraEncoderExtractor --------------------------------------------------------------------------------


def _space(channels_first: bool) -> spaces.Dict:
    shape = (3, 144, 256) if channels_first else (144, 256, 3)
    return spaces.Dict({"camera": spaces.Box(0, 255, shape, np.uint8), "speed": spaces.Box(0, np.inf, (1,), np.float32),
                        "command": spaces.Discrete(6)})


def test_extractor_sizes_itself_and_reads_both_layouts_and_scales(rng):
    img = torch.from_numpy(rng.integers(0, 256, (2, 144, 256, 3), dtype=np.uint8))
    speed, cmd = torch.tensor([[1.0], [3.0]]), torch.tensor([2, 5])
    last = CameraEncoderExtractor(_space(False), method="random", seed=0, image_size=32).eval()
    first = CameraEncoderExtractor(_space(True), method="random", seed=0, image_size=32).eval()
    first.load_state_dict(last.state_dict())
    assert last.features_dim == 512 + 128 and last.image_size == (32, 57)
    onehot = torch.nn.functional.one_hot(cmd, 6).float()
    with torch.no_grad():
        sb3_like = last({"camera": img.float() / 255, "speed": speed, "command": onehot})  # what SB3 hands over
        raw = last({"camera": img, "speed": speed, "command": cmd})  # uint8 and an index, outside SB3
        chw = first({"camera": img.permute(0, 3, 1, 2).float() / 255, "speed": speed, "command": onehot})
    torch.testing.assert_close(sb3_like, raw)
    torch.testing.assert_close(sb3_like, chw)
    unscaled = CameraEncoderExtractor(_space(False), method="random", seed=0, image_size=32, normalize_images=False).eval()
    unscaled.load_state_dict(last.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(unscaled({"camera": img.float(), "speed": speed, "command": onehot}), sb3_like)
    no_meas = CameraEncoderExtractor(_space(False), method="random", use_measurements=False)
    assert no_meas.features_dim == 512


def test_extractor_bn_freeze_keeps_running_stats():
    ext = CameraEncoderExtractor(_space(False), method="random", freeze="bn", image_size=32).train()
    before = ext.encoder.bn1.running_mean.clone()
    ext({"camera": torch.rand(4, 144, 256, 3), "speed": torch.ones(4, 1), "command": torch.eye(6)[:4]})
    assert torch.equal(before, ext.encoder.bn1.running_mean) and ext.encoder.conv1.weight.requires_grad


@pytest.mark.parametrize("method", ENCODER_METHODS)
def test_each_method_trains_in_sb3_ppo_on_the_dict_space(tmp_path, method):
    from stable_baselines3 import PPO

    weights = None
    if method == "imagenet":
        _fake_imagenet_file("resnet18")
    elif method != "random":
        weights = save_encoder_checkpoint(tmp_path / "enc.pth", encoder=make_encoder("random", "resnet18"), method=method)
    model = PPO("MultiInputPolicy", FakeLeaderboardEnv(), n_steps=16, batch_size=8, n_epochs=1, device="cpu", seed=0,
                policy_kwargs=dict(features_extractor_class=CameraEncoderExtractor,
                                   features_extractor_kwargs=dict(method=method, arch="resnet18", weights=weights,
                                                                  image_size=24, freeze="bn")))
    before = model.policy.features_extractor.measurement_mlp[0].weight.clone()
    model.learn(total_timesteps=32)
    assert model.num_timesteps == 32
    assert not torch.equal(before, model.policy.features_extractor.measurement_mlp[0].weight)
    assert model.policy.features_extractor.channels_first  # SB3 transposed the camera for the policy


# --- the real env ------------------------------------------------------------------------------------------


def _real_env_or_skip():
    try:
        import carlalite_env  # noqa: F401

        env = gym.make("LeaderboardLite-v0", split="train", town="Town01", weather="ClearNoon", traffic="empty",
                       obs_keys=["camera", "speed", "command"])
        obs, _ = env.reset(seed=0)
        env.step(env.action_space.sample())
    except Exception as e:  # the env is being written in parallel: skip until it steps
        pytest.skip(f"LeaderboardLite-v0 not usable yet: {type(e).__name__}: {e}")
    return env


@pytest.mark.parametrize("method", ENCODER_METHODS)
def test_each_method_trains_in_ppo_on_the_real_env(tmp_path, method):
    from stable_baselines3 import PPO

    env = _real_env_or_skip()
    weights = None
    if method == "imagenet":
        _fake_imagenet_file("resnet18")
    elif method != "random":
        weights = save_encoder_checkpoint(tmp_path / "enc.pth", encoder=make_encoder("random", "resnet18"), method=method)
    model = PPO("MultiInputPolicy", env, n_steps=16, batch_size=8, n_epochs=1, device="cpu", seed=0,
                policy_kwargs=dict(features_extractor_class=CameraEncoderExtractor,
                                   features_extractor_kwargs=dict(method=method, arch="resnet18", weights=weights,
                                                                  image_size=32)))
    model.learn(total_timesteps=16)
    assert model.num_timesteps == 16
    env.close()
