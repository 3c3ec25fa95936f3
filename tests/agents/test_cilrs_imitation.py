"""The study's data as imitation types (DictObs Trajectory / Transitions) and round 0 through imitation's BC with the
paper's loss; the log-likelihood baseline; the evidence that imitation's DAgger cannot take Dict observations."""
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.cilrs import CILRSConfig
from agents.cilrs.data import list_shards, round_dir
from agents.cilrs.imitation_data import (CILRSLossCalculator, CILRSBCPolicy, make_bc, shard_trajectory,
                                         to_transitions, transitions_nbytes)
from agents.cilrs.model import CILRS
from agents.cilrs.train import batch_loss
from test_cilrs_study_parts import RouteEnv, trainer  # noqa: E402  (tests/agents is on sys.path)


@pytest.fixture(scope="module")
def rounds(tmp_path_factory):
    out = tmp_path_factory.mktemp("imit")
    torch.manual_seed(0)
    t = trainer(out, env=RouteEnv(), rounds=1)
    t.run()
    return [list_shards(round_dir(t.data_dir, r)) for r in (0, 1)]


def test_round0_shards_are_dictobs_trajectories(rounds):
    from imitation.data.types import DictObs, Trajectory

    traj = shard_trajectory(rounds[0][0])
    assert isinstance(traj, Trajectory) and isinstance(traj.obs, DictObs)
    n = len(np.load(rounds[0][0] / "action.npy"))
    assert len(traj.obs) == n and len(traj.acts) == n - 1
    assert traj.obs.get("camera").shape[1:] == (12, 20, 3) and traj.obs.get("speed").shape == (n, 1)
    np.testing.assert_array_equal(traj.acts, np.load(rounds[0][0] / "action.npy")[:-1])
    with pytest.raises(ValueError, match="to_transitions"):
        shard_trajectory(rounds[1][0])


def test_demos_and_dagger_frames_load_as_transitions(rounds):
    from imitation.data.types import Transitions

    tr = to_transitions(rounds[0] + rounds[1])
    n0 = sum(len(np.load(s / "action.npy")) for s in rounds[0])
    n1 = sum(len(np.load(s / "action.npy")) for s in rounds[1])
    assert isinstance(tr, Transitions) and len(tr) == n0 + n1
    assert set(tr.obs.keys()) == {"camera", "speed", "command"}
    # round 0: next_obs is the next frame of the episode; DAgger frames are one-step transitions (done)
    np.testing.assert_array_equal(tr.next_obs.get("camera")[0], tr.obs.get("camera")[1])
    assert not tr.dones[0] and tr.dones[n0:].all()
    assert [i["round"] for i in tr.infos[n0 - 1:n0 + 1]] == [0, 1]
    assert transitions_nbytes(n0, (12, 20, 3)) == 2 * n0 * 12 * 20 * 3


def test_bc_trains_cilrs_with_the_papers_loss(rounds):
    tr = to_transitions(rounds[0])
    torch.manual_seed(0)
    model = CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), seed=0))
    bc = make_bc(transitions=tr, rng=np.random.default_rng(0), model=model, batch_size=16, lr=1e-3)
    assert isinstance(bc.loss_calculator, CILRSLossCalculator)
    # the calculator's loss is agents.cilrs.train's L1 action + lambda_S L1 speed on the same batch (oracle)
    batch = {"camera": tr.obs.get("camera")[:8], "speed": tr.obs.get("speed")[:8].reshape(-1),
             "command": tr.obs.get("command")[:8], "action": tr.acts[:8]}
    model.train()
    ours = batch_loss(model, batch, 0.05)["loss"].item()
    obs = {"camera": torch.as_tensor(batch["camera"]), "speed": torch.as_tensor(tr.obs.get("speed")[:8]),
           "command": torch.as_tensor(batch["command"])}
    theirs = bc.loss_calculator(bc.policy, obs, torch.as_tensor(batch["action"])).loss.item()
    assert abs(ours - theirs) < 1e-5
    before = {k: v.clone() for k, v in model.branches.state_dict().items()}
    bc.train(n_epochs=2)
    assert any(not torch.equal(before[k], v) for k, v in model.branches.state_dict().items())
    assert isinstance(bc.policy, CILRSBCPolicy)


def test_log_likelihood_baseline_and_the_dagger_limit(rounds):
    tr = to_transitions(rounds[0])
    bc = make_bc(transitions=tr, rng=np.random.default_rng(0), loss="log_likelihood", batch_size=16,
                 encoder_kwargs={"image_size": 16})
    bc.train(n_batches=2)
    with pytest.raises(ValueError, match="valid"):
        make_bc(transitions=tr, rng=np.random.default_rng(0), loss="mse")
    import imitation.algorithms.dagger as idagger

    line = Path(idagger.__file__).read_text().splitlines()[223]  # dagger.py:224, why the DAgger loop stays ours
    assert "assert isinstance(obs, np.ndarray)" in line


def test_bc_log_likelihood_on_cilrs_is_a_gaussian_around_its_action(rounds):
    from agents.cilrs.imitation_data import CILRSGaussianBCPolicy

    tr = to_transitions(rounds[0])
    torch.manual_seed(0)
    model = CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), freeze="all", seed=0))
    bc = make_bc(transitions=tr, rng=np.random.default_rng(0), loss="log_likelihood", model=model, batch_size=16)
    assert isinstance(bc.policy, CILRSGaussianBCPolicy) and bc.policy.model is model
    obs = {"camera": torch.as_tensor(tr.obs.get("camera")[:8]), "speed": torch.as_tensor(tr.obs.get("speed")[:8]),
           "command": torch.as_tensor(tr.obs.get("command")[:8])}
    acts = torch.as_tensor(tr.acts[:8])
    with torch.no_grad():
        bc.policy.log_std.fill_(np.log(0.5))
        _, logp, ent = bc.policy.evaluate_actions(obs, acts)
        mean = model(obs["camera"], obs["speed"].reshape(-1), obs["command"])["action"]
    # oracle: the diagonal Gaussian's log density, written out
    z = (acts - mean) / 0.5
    expect = (-0.5 * z ** 2 - np.log(0.5) - 0.5 * np.log(2 * np.pi)).sum(-1)
    assert torch.allclose(logp, expect, atol=1e-5)
    assert torch.allclose(ent, torch.full((8,), 2 * (0.5 + 0.5 * np.log(2 * np.pi) + np.log(0.5))), atol=1e-5)
    m = bc.loss_calculator(bc.policy, obs, acts)  # BC's own loss calculator runs on it
    assert abs(float(m.neglogp) + float(logp.mean())) < 1e-4


def test_bc_baseline_trains_and_resumes_at_its_last_epoch(rounds, tmp_path):
    from agents.cilrs.imitation_data import train_bc_baseline

    def net():
        torch.manual_seed(0)
        return CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), freeze="all", seed=0))

    model = net()
    before = {k: v.clone() for k, v in model.branches.state_dict().items()}
    logs = []
    res = train_bc_baseline(shards=rounds[0], model=model, out_dir=tmp_path, epochs=1, batch_size=16, lr=1e-3,
                            log=logs.append)
    assert len(res["epochs"]) == 1 and res["frames"] == len(to_transitions(rounds[0]))
    assert any(not torch.equal(before[k], v) for k, v in model.branches.state_dict().items())
    assert not model.training
    # a second call with more epochs starts after the saved one (its state file), not from scratch
    again = net()
    res2 = train_bc_baseline(shards=rounds[0], model=again, out_dir=tmp_path, epochs=2, batch_size=16, lr=1e-3,
                             log=logs.append)
    assert any("resumed after epoch 1/2" in m for m in logs)
    assert res2["epochs"][0] == res["epochs"][0] and len(res2["epochs"]) == 2


def test_bc_log_likelihood_in_bf16_autocast_keeps_a_float32_density(rounds):
    from agents.cilrs.imitation_data import CILRSGaussianBCPolicy

    tr = to_transitions(rounds[0])
    torch.manual_seed(0)
    model = CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(16, 24), freeze="bn", seed=0))
    obs = {"camera": torch.as_tensor(tr.obs.get("camera")[:8]), "speed": torch.as_tensor(tr.obs.get("speed")[:8]),
           "command": torch.as_tensor(tr.obs.get("command")[:8])}
    acts = torch.as_tensor(tr.acts[:8])
    fp32 = CILRSGaussianBCPolicy(model=model, camera_shape=tr.obs.get("camera").shape[1:])
    bf16 = CILRSGaussianBCPolicy(model=model, camera_shape=tr.obs.get("camera").shape[1:], amp=True)
    _, a, _ = fp32.evaluate_actions(obs, acts)
    _, b, _ = bf16.evaluate_actions(obs, acts)
    assert b.dtype == torch.float32 and b.requires_grad
    assert torch.allclose(a, b, atol=0.1)  # bf16 keeps ~3 significant digits of the action mean
