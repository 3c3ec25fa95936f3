"""The CILRS agent: the paper's layer sizes (docs/reference.md §1), branch selection, predict, agent files."""
import numpy as np
import pytest
import torch
from torch import nn

from agents.cilrs import CILRS, CILRSConfig, image_size_for, load_cilrs, save_cilrs
from agents.cilrs.model import AGENT_FORMAT




def tiny(arch="resnet18", **kw):
    torch.manual_seed(0)
    return CILRS(CILRSConfig(method="random", arch=arch, image_size=(32, 48), seed=0, **kw)).eval()


def obs_batch(rng, n=5, commands=None):
    return {"camera": rng.integers(0, 256, (n, 36, 64, 3), dtype=np.uint8),
            "speed": rng.uniform(0, 8, (n, 1)).astype(np.float32),
            "command": np.asarray(commands if commands is not None else rng.integers(0, 6, n))}


def linears(seq):
    return [(m.in_features, m.out_features) for m in seq if isinstance(m, nn.Linear)]


def relu_after_each_linear(seq):
    mods = list(seq)
    return [i + 1 < len(mods) and isinstance(mods[i + 1], nn.ReLU) for i, m in enumerate(mods) if isinstance(m, nn.Linear)]


@pytest.mark.parametrize("arch,feat", [("resnet18", 512), ("resnet50", 2048)])
def test_layer_sizes_are_the_papers(arch, feat):
    m = tiny(arch)
    assert m.encoder.arch == arch and m.encoder.out_dim == feat
    assert linears(m.measurements) == [(1 + 6, 128), (128, 128)]  # f_M: speed + one-hot command -> 2 x FC 128
    assert linears(m.join) == [(feat + 128, 512), (512, 512), (512, 256)]  # f_J: FC 512, 512, 256
    assert len(m.branches) == 6
    for b in m.branches:  # f_A: FC 256, 256, 2 per command
        assert linears(b) == [(256, 256), (256, 256), (256, 2)]
        assert relu_after_each_linear(b) == [True, True, False]  # no activation on the branch output
    assert relu_after_each_linear(m.measurements) == [True, True]
    assert relu_after_each_linear(m.join) == [True, True, True]
    assert linears(m.speed_head) == [(feat, 256), (256, 256), (256, 1)]


def test_the_commands_branch_is_selected(rng):
    m = tiny()
    obs = obs_batch(rng, n=6, commands=[0, 1, 2, 3, 4, 5])
    cam, speed, cmd = (torch.as_tensor(obs[k]) for k in ("camera", "speed", "command"))
    with torch.no_grad():
        out = m(cam, speed, cmd)
        np.testing.assert_allclose(out["action"], out["branches"][torch.arange(6), cmd], rtol=0, atol=0)
        before = m.predict(obs)[0]
        # change every branch except command 2's: the frame with command 2 must not move, the others must
        for i, b in enumerate(m.branches):
            if i != 2:
                b[-1].bias.add_(0.3)
        after = m.predict(obs)[0]
    np.testing.assert_array_equal(after[2], before[2])
    assert np.all(np.abs(after[[0, 1, 3, 4, 5]] - before[[0, 1, 3, 4, 5]]) > 1e-3)


def test_other_branches_get_no_gradient(rng):
    m = tiny().train()
    obs = obs_batch(rng, n=4, commands=[3, 3, 3, 3])
    out = m(*(torch.as_tensor(obs[k]) for k in ("camera", "speed", "command")))
    out["action"].sum().backward()
    for i, b in enumerate(m.branches):
        g = b[0].weight.grad
        assert (g is not None and g.abs().sum() > 0) if i == 3 else (g is None or g.abs().sum() == 0)


def test_predict_single_and_batched_and_clipped(rng):
    m = tiny()
    obs = obs_batch(rng, n=3)
    batch_action, state = m.predict(obs, deterministic=True)
    assert state is None and batch_action.shape == (3, 2) and batch_action.dtype == np.float32
    one = {"camera": obs["camera"][1], "speed": obs["speed"][1], "command": int(obs["command"][1]), "bev": None}
    np.testing.assert_allclose(m.predict(one)[0], batch_action[1], atol=1e-5)
    with torch.no_grad():
        for b in m.branches:
            b[-1].bias.fill_(5.0)
    assert np.all(m.predict(obs)[0] == 1.0)  # linear outputs, clipped to the action box by predict
    with pytest.raises(KeyError, match="camera"):
        m.predict({"speed": obs["speed"], "command": obs["command"]})


def test_image_size_for_keeps_the_aspect():
    assert image_size_for(96) == (96, 171)
    assert image_size_for(128) == (128, 228)
    assert image_size_for((64, 80)) == (64, 80)


def test_save_load_round_trip_gives_identical_predictions(tmp_path, rng):
    m = tiny()
    obs = obs_batch(rng)
    path = save_cilrs(m, tmp_path / "a" / "agent.pt", meta={"round": 3})
    assert not list(path.parent.glob(".*tmp*"))  # atomic: no temporary file left behind
    back = load_cilrs(path)
    assert back.config == m.config and back.meta == {"round": 3}
    np.testing.assert_array_equal(back.predict(obs)[0], m.predict(obs)[0])


def test_a_head_file_rebuilds_its_frozen_encoder_and_refuses_another(tmp_path, rng):
    from agents.cilrs.model import save_cilrs_head

    m = tiny(freeze="all")
    obs = obs_batch(rng)
    full = save_cilrs(m, tmp_path / "agent.pt")
    head = save_cilrs_head(m, tmp_path / "head.pt", meta={"round": 1})
    assert head.stat().st_size < full.stat().st_size / 8  # f_E left out, the head in float16
    back = load_cilrs(head)
    assert back.config == m.config and back.meta == {"round": 1}
    for a, b in zip(back.encoder.state_dict().values(), m.encoder.state_dict().values()):
        assert torch.equal(a, b)  # the seeded random f_E, rebuilt exactly
    np.testing.assert_allclose(back.predict(obs)[0], m.predict(obs)[0], atol=5e-3)
    exact = load_cilrs(save_cilrs_head(m, tmp_path / "head32.pt", half=False))  # as trained: the same actions
    np.testing.assert_array_equal(exact.predict(obs)[0], m.predict(obs)[0])
    other = CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(32, 48), seed=1, freeze="all"))
    wrong = save_cilrs_head(other, tmp_path / "wrong.pt")
    obj = torch.load(wrong, weights_only=True)
    obj["config"] = m.config.to_json()  # claims seed 0, holds seed 1's digest
    torch.save(obj, wrong)
    with pytest.raises(ValueError, match="no encoder here matches"):
        load_cilrs(wrong)
    with pytest.raises(ValueError, match="needs a fixed f_E"):
        save_cilrs_head(tiny(), tmp_path / "x.pt")


def test_a_partly_frozen_encoder_runs_from_its_cached_stages_and_ships_its_trained_ones(tmp_path, rng):
    """freeze="4": stem..layer3 fixed (their map is what a feature cache holds), layer4 and the head train; the head
    file holds layer4 in float16, and its digest covers only the fixed stages."""
    from agents.cilrs.model import encoder_digest, frozen_prefixes, save_cilrs_head

    m = tiny(freeze="4", pool="spatial")
    assert m.frozen_stages == 4 and m.frozen_shape[0] == 256  # resnet18's layer3 map
    assert not any(p.requires_grad for p in m.encoder.layer3.parameters())
    assert all(p.requires_grad for p in m.encoder.layer4.parameters())
    obs = obs_batch(rng)
    cam = torch.as_tensor(obs["camera"])
    speed, command = torch.as_tensor(obs["speed"]).reshape(-1), torch.as_tensor(obs["command"])
    with torch.no_grad():
        whole = m(cam, speed, command)["action"]
        cached = m.from_frozen(m.encode_frozen(cam).flatten(1), speed, command)["action"]
    torch.testing.assert_close(whole, cached)
    with torch.no_grad():  # fine-tuned layer4: the file must carry it, since no rebuilt f_E has it
        for p in m.encoder.layer4.parameters():
            p.mul_(1.05)
    head = save_cilrs_head(m, tmp_path / "head.pt")
    keys = torch.load(head, weights_only=True)["state_dict"]
    assert any(k.startswith("encoder.layer4.") for k in keys) and not any(k.startswith("encoder.layer3.") for k in keys)
    back = load_cilrs(head)
    assert encoder_digest(back.encoder, frozen_prefixes(back.config)) == encoder_digest(m.encoder, frozen_prefixes(m.config))
    np.testing.assert_allclose(back.predict(obs)[0], m.predict(obs)[0], atol=5e-3)
    fixed = tiny(freeze="4", pool="spatial", fixed_bn=True).train()  # training keeps the pre-trained BN statistics,
    with torch.no_grad():  # so it starts from the frozen agent's own features
        torch.testing.assert_close(fixed.from_frozen(fixed.encode_frozen(cam), speed, command)["action"], whole)
    with pytest.raises(ValueError, match="fixes no stage"):
        tiny().encode_frozen(cam)
    with pytest.raises(ValueError, match="valid"):
        CILRSConfig(freeze="5")


def test_bad_agent_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no CILRS agent file"):
        load_cilrs(tmp_path / "missing.pt")
    good = save_cilrs(tiny(), tmp_path / "agent.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(ValueError, match="not a readable CILRS agent file"):
        load_cilrs(corrupt)
    plain = tmp_path / "plain.pt"
    torch.save(tiny().state_dict(), plain)
    with pytest.raises(ValueError, match="not a CILRS agent file"):
        load_cilrs(plain)
    obj = torch.load(good, weights_only=True)
    obj["config"] = obj["config"].replace('"arch": "resnet18"', '"arch": "resnet34"')
    mismatch = tmp_path / "mismatch.pt"
    torch.save(obj, mismatch)
    with pytest.raises(ValueError, match="weights do not match"):
        load_cilrs(mismatch)
    obj = torch.load(good, weights_only=True)
    obj["config"] = obj["config"].replace('"arch"', '"archh"')
    torch.save(obj, mismatch)
    with pytest.raises(ValueError, match="unknown CILRS config keys"):
        load_cilrs(mismatch)
    assert torch.load(good, weights_only=True)["format"] == AGENT_FORMAT


def test_frozen_batchnorm_keeps_its_statistics(rng):
    m = tiny(freeze="bn").train()
    bn = m.encoder.bn1
    before = bn.running_mean.clone()
    obs = obs_batch(rng, n=4)
    m(*(torch.as_tensor(obs[k]) for k in ("camera", "speed", "command")))
    assert not bn.training and torch.equal(bn.running_mean, before) and not bn.weight.requires_grad
    assert m.encoder.conv1.weight.requires_grad and m.join[0].weight.requires_grad


def test_config_validates():
    with pytest.raises(ValueError, match="arch"):
        CILRSConfig(method="random", arch="vgg16")
    with pytest.raises(ValueError, match="image_size"):
        CILRSConfig(method="random", image_size=(8, 8))
