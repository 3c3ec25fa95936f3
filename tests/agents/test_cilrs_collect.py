"""Lockstep collection (agents/cilrs/collect.py): the same shards as driving each episode alone, resume after a
kill, the disagreement filter, beta; speed dropout and the spatial pool of the CILRS model."""
import numpy as np
import pytest
import torch

from agents.cilrs.collect import CollectJob, collect, collect_parallel, iter_jobs, plan_jobs
from agents.cilrs.data import FrameDataset, list_shards, round_dir
from agents.cilrs.model import CILRS, CILRSConfig
from agents.cilrs.train import TrainOptions, batch_loss, train_cilrs
from tests.agents.test_dagger import FakeEnv


class Expert:
    """Labels (t / 100, -t / 100) from the camera's pixel, so a frame's label says its step; counts batched calls."""

    name, obs_keys = "fake", ("bev",)

    def __init__(self):
        self.batches = []

    def label(self, env, obs):
        t = float(obs["camera"][0, 0, 0])
        return np.array([t / 100.0, -t / 100.0], np.float32)

    def label_batch(self, envs, obs_list):
        self.batches.append(len(obs_list))
        return np.stack([self.label(e, o) for e, o in zip(envs, obs_list)])


class Agent:
    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def act_batch(self, obs_list):
        return np.tile(self.action, (len(obs_list), 1))


def jobs(n=5, max_steps=None):
    return [CollectJob(index=i, route=f"r{i}", reset_seed=100 + i, max_steps=max_steps) for i in range(n)]


def test_plan_jobs_is_a_pure_function_and_covers_every_route():
    routes = [f"R{i}" for i in range(4)]
    a = plan_jobs(routes, 8, seed=3, round_index=0)
    assert a == plan_jobs(routes, 8, seed=3, round_index=0)
    assert [j.route for j in a] == routes * 2  # cover: each route equally often
    assert a != plan_jobs(routes, 8, seed=4, round_index=0)
    drawn = plan_jobs(routes, 8, seed=3, round_index=1, cover=False)
    assert {j.route for j in drawn} <= set(routes)
    with pytest.raises(ValueError, match="at least one route"):
        plan_jobs([], 3, seed=0, round_index=0)


def test_a_random_share_drives_fresh_routes_and_covers_the_benchmark_routes_with_the_rest():
    routes = [f"R{i}" for i in range(4)]
    plain = plan_jobs(routes, 200, seed=3, round_index=0)
    assert plan_jobs(routes, 200, seed=3, round_index=0, random_share=0.0) == plain  # earlier runs' jobs
    mixed = plan_jobs(routes, 200, seed=3, round_index=0, random_share=0.5)
    fresh = [j for j in mixed if j.route == "random"]
    assert 60 <= len(fresh) <= 140  # binomial(200, 0.5): far inside
    rest = [j.route for j in mixed if j.route != "random"]
    assert rest == (routes * 200)[:len(rest)]  # the benchmark routes still in turn
    assert [j.reset_seed for j in mixed] == [j.reset_seed for j in plain]
    with pytest.raises(ValueError, match=r"valid: a share in \[0, 1\]"):
        plan_jobs(routes, 3, seed=0, round_index=0, random_share=1.5)


def test_lockstep_gives_the_shards_of_one_episode_at_a_time(tmp_path):
    expert = Expert()
    together = collect(jobs(), data_dir=tmp_path / "a", round_index=0, expert=expert, env_fn=lambda: FakeEnv(30),
                       n_envs=4, log=lambda s: None)
    assert max(expert.batches) == 4  # one expert call for the 4 lockstep episodes
    alone = collect(jobs(), data_dir=tmp_path / "b", round_index=0, expert=Expert(), env_fn=lambda: FakeEnv(30),
                    n_envs=1, log=lambda s: None)
    for m1, m2 in zip(together, alone):
        assert {k: v for k, v in m1.items() if k != "steps_per_s"} == {k: v for k, v in m2.items() if k != "steps_per_s"}
    a = FrameDataset(list_shards(round_dir(tmp_path / "a", 0)))
    b = FrameDataset(list_shards(round_dir(tmp_path / "b", 0)))
    ga, gb = a.gather(np.arange(len(a))), b.gather(np.arange(len(b)))
    assert len(a) == 5 * 30
    for k in ga:
        np.testing.assert_array_equal(ga[k], gb[k])
    np.testing.assert_allclose(ga["action"][:, 0], ga["camera"][:, 0, 0, 0] / 100.0, atol=1e-6)  # clean labels


def test_a_killed_collection_resumes_without_redriving(tmp_path):
    collect(jobs(3), data_dir=tmp_path, round_index=0, expert=Expert(), env_fn=lambda: FakeEnv(10), n_envs=2,
            log=lambda s: None)
    made = []

    def env_fn():
        made.append(1)
        return FakeEnv(10)

    metas = collect(jobs(5), data_dir=tmp_path, round_index=0, expert=Expert(), env_fn=env_fn, n_envs=4,
                    log=lambda s: None)
    assert [m["episode"] for m in metas] == [0, 1, 2, 3, 4]
    assert len(made) == 2  # only the two missing episodes were driven
    assert len(list_shards(round_dir(tmp_path, 0))) == 5


def test_disagreement_filter_and_step_cap(tmp_path):
    # the agent always says (0.5, -0.5): it disagrees with label (t/100, -t/100) except at t in 30..70
    metas = collect(jobs(2, max_steps=25), data_dir=tmp_path, round_index=1, expert=Expert(),
                    env_fn=lambda: FakeEnv(100), agent=Agent([0.5, -0.5]), keep="disagree", n_envs=2,
                    acc_threshold=0.2, steer_threshold=None, log=lambda s: None)
    assert all(m["visited_steps"] == 25 and m["termination"] == "step_budget" for m in metas)
    assert all(m["frames"] == 25 for m in metas)  # t = 0..24: |0.5 - t/100| > 0.2 everywhere
    data = FrameDataset(list_shards(round_dir(tmp_path, 1)))
    g = data.gather(np.arange(len(data)))
    np.testing.assert_allclose(g["agent_action"], np.tile([0.5, -0.5], (50, 1)))
    kept = collect([CollectJob(index=9, route="r", reset_seed=1, max_steps=60)], data_dir=tmp_path, round_index=1,
                   expert=Expert(), env_fn=lambda: FakeEnv(100), agent=Agent([0.5, -0.5]), keep="disagree",
                   steer_threshold=None, log=lambda s: None)
    assert kept[0]["frames"] == 30  # t = 30..59 agree within 0.2 (not more than it): t = 0..29 kept
    with pytest.raises(ValueError, match="keep="):
        collect(jobs(1), data_dir=tmp_path, round_index=1, expert=Expert(), env_fn=FakeEnv, agent=Agent([0, 0]),
                keep="some")


def test_beta_one_lets_the_expert_drive_every_step(tmp_path):
    env = FakeEnv(20)
    metas = collect(jobs(1), data_dir=tmp_path, round_index=1, expert=Expert(), env_fn=lambda: env,
                    agent=Agent([0.9, 0.9]), beta=1.0, log=lambda s: None)
    assert metas[0]["expert_steps"] == 20
    np.testing.assert_allclose(np.stack(env.executed)[:, 0], np.arange(20) / 100.0, atol=1e-6)


def test_a_step_budget_ends_the_round_and_an_int_store_size_is_the_cameras_shorter_side(tmp_path):
    class Distilling(Expert):
        def distill_targets(self, obs):
            return {"coach_alpha": np.ones(2), "coach_beta": np.full(2, 2.0), "coach_value": np.float32(0.5)}

    metas = collect(iter_jobs(["r"], seed=0, round_index=0, max_steps=10), data_dir=tmp_path, round_index=0,
                    expert=Distilling(), env_fn=lambda: FakeEnv(30), n_envs=1, store_size=8, step_budget=25,
                    distill=True, log=lambda s: None)
    assert [m["visited_steps"] for m in metas] == [10, 10, 5] and metas[-1]["termination"] == "step_budget"
    data = FrameDataset(list_shards(round_dir(tmp_path, 0)))
    assert data.camera_shape == (8, 13, 3) and "coach_alpha" in data.keys  # FakeEnv's camera is 12 x 20
    again = collect(iter_jobs(["r"], seed=0, round_index=0, max_steps=10), data_dir=tmp_path, round_index=0,
                    expert=Expert(), env_fn=lambda: FakeEnv(30), store_size=8, step_budget=25, log=lambda s: None)
    assert again == metas  # a finished budget drives nothing more
    with pytest.raises(ValueError, match="step budget"):
        collect_parallel(jobs(2), make=dict, workers=2, step_budget=5)


def tiny_config(**kw):
    return CILRSConfig(method="random", arch="resnet18", image_size=(32, 56), seed=0, join_dims=(32, 16),
                       measurement_dims=(8,), branch_dims=(8,), speed_dims=(8,), **kw)


def test_spatial_pool_head_on_the_cached_map_equals_the_forward():
    torch.manual_seed(0)
    model = CILRS(tiny_config(pool="spatial", freeze="all", neck_channels=4, neck_dim=16)).eval()
    assert model.map_shape == (512, 1, 2)
    cam = torch.randint(0, 255, (3, 32, 56, 3), dtype=torch.uint8)
    speed, cmd = torch.tensor([0.0, 3.0, 9.0]), torch.tensor([0, 3, 5])
    with torch.no_grad():
        full = model(cam, speed, cmd)
        cached = model.head(model.encode(cam).flatten(1), speed, cmd)
    torch.testing.assert_close(full["action"], cached["action"])
    torch.testing.assert_close(full["speed"], cached["speed"])
    with pytest.raises(ValueError, match="pool="):
        tiny_config(pool="max")


def test_scripted_spatial_encoder_matches_the_eager_one():
    from benchmarks.evaluation import CILRSPolicy

    model = CILRS(tiny_config(pool="spatial", freeze="all", neck_channels=4, neck_dim=16)).eval()
    obs = [{"camera": np.random.default_rng(i).integers(0, 255, (32, 56, 3), dtype=np.uint8),
            "speed": np.array([2.0 * i], np.float32), "command": i % 6} for i in range(4)]
    want = model.act_batch(obs)
    np.testing.assert_allclose(CILRSPolicy(model=model).act_batch(obs), want, atol=1e-5)
    np.testing.assert_allclose(CILRSPolicy(model=model, precision="bf16").act_batch(obs), want, atol=0.05)


class Frames:
    inputs = "camera"  # a LabelledFrames of camera frames (agents/cilrs/data.py)

    def __init__(self, n=64):
        rng = np.random.default_rng(0)
        self.data = {"camera": rng.integers(0, 255, (n, 32, 56, 3), dtype=np.uint8),
                     "speed": rng.uniform(0, 10, n).astype(np.float32), "command": rng.integers(0, 6, n),
                     "action": rng.uniform(-1, 1, (n, 2)).astype(np.float32)}
        self.seen = []

    def __len__(self):
        return len(self.data["speed"])

    def gather(self, idx):
        return {k: v[idx] for k, v in self.data.items()}


def test_speed_dropout_zeroes_the_speed_input_but_not_the_target(monkeypatch, tmp_path):
    import agents.cilrs.train as train

    seen = []
    real = train.batch_loss

    def spy(model, batch, lam, speed_input=None, **kw):
        seen.append((batch["speed"].copy(), None if speed_input is None else speed_input.numpy().copy()))
        return real(model, batch, lam, speed_input, **kw)

    monkeypatch.setattr(train, "batch_loss", spy)
    model = CILRS(tiny_config())
    train_cilrs(model=model, dataset=Frames(), options=TrainOptions(epochs=1, batch_size=64, speed_dropout=0.5),
                out_dir=tmp_path, log=lambda s: None)
    measured, given = seen[0]
    zeroed = given == 0.0
    assert 0.3 < zeroed.mean() < 0.7  # about half of 64 frames
    np.testing.assert_array_equal(given[~zeroed], measured[~zeroed])
    # the speed head's target is the measured speed whatever f_M read
    batch = Frames().gather(np.arange(8))
    loss_a = batch_loss(model, batch, 1.0, torch.zeros(8))["speed_l1"]
    loss_b = batch_loss(model, batch, 1.0)["speed_l1"]
    torch.testing.assert_close(loss_a, loss_b)  # the speed head reads f_E only: same prediction, same target
    with pytest.raises(ValueError, match="speed_dropout"):
        TrainOptions(speed_dropout=1.5)


def test_building_a_spatial_agent_leaves_its_encoder_untouched():
    from agents.cilrs.model import encoder_digest
    from agents.encoders import make_encoder

    model = CILRS(tiny_config(pool="spatial", freeze="all", neck_channels=4, neck_dim=16))
    assert encoder_digest(model.encoder) == encoder_digest(make_encoder("random", "resnet18", seed=0))


def test_the_standstill_rule_lifts_acc_only_when_slow_and_the_image_says_go():
    model = CILRS(tiny_config(standstill_rule=True)).eval()
    out = {"action": torch.tensor([[-0.5, 0.1], [-0.5, 0.1], [-0.5, 0.1], [0.7, 0.0]]),
           "speed": torch.tensor([5.0, 1.0, 5.0, 5.0]) / model.config.speed_scale}  # predicted [m/s] / scale
    act = model._act(out, np.array([0.5, 0.5, 3.0, 0.5], np.float32))  # measured speed [m/s]
    np.testing.assert_allclose(act[:, 0], [0.4, -0.5, -0.5, 0.7])  # slow + predicted fast only; never lowered
    np.testing.assert_allclose(act[:, 1], [0.1, 0.1, 0.1, 0.0])
    plain = CILRS(tiny_config()).eval()
    np.testing.assert_allclose(plain._act(out, np.array([0.5] * 4, np.float32))[:, 0], [-0.5, -0.5, -0.5, 0.7])


def test_the_overspeed_rule_caps_acc_only_when_faster_than_the_speed_head_reads_plus_the_margin():
    model = CILRS(tiny_config(overspeed_margin=2.0)).eval()
    out = {"action": torch.tensor([[0.3, 0.1], [0.3, 0.1], [-0.9, 0.1]]),
           "speed": torch.tensor([5.0, 5.0, 5.0]) / model.config.speed_scale}  # predicted [m/s] / scale
    act = model._act(out, np.array([8.0, 6.5, 8.0], np.float32))  # measured speed [m/s]
    np.testing.assert_allclose(act[:, 0], [-0.5, 0.3, -0.9])  # over 5 + 2 only; a harder brake stays
    np.testing.assert_allclose(act[:, 1], [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="overspeed_margin"):
        tiny_config(overspeed_margin=-1.0)


def test_the_speed_limit_brakes_above_max_speed_whatever_the_network_reads():
    model = CILRS(tiny_config(max_speed=6.0)).eval()
    out = {"action": torch.tensor([[0.3, 0.1], [0.3, 0.1], [-0.9, 0.1]]),
           "speed": torch.tensor([12.0, 12.0, 12.0]) / model.config.speed_scale}  # the speed head says go on
    act = model._act(out, np.array([6.5, 5.5, 7.0], np.float32))
    np.testing.assert_allclose(act[:, 0], [-0.5, 0.3, -0.9])  # over 6 m/s only; a harder brake stays
    np.testing.assert_allclose(act[:, 1], [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="max_speed"):
        tiny_config(max_speed=0.0)


def test_the_restart_rule_goes_after_standing_its_time_and_keeps_going_until_moving():
    model = CILRS(tiny_config(restart_after_s=0.3)).eval()  # 3 control steps at 10 Hz
    out = {"action": torch.tensor([[-0.8, 0.2], [-0.8, 0.2]]), "speed": torch.zeros(2)}
    memory = [{}, {}]
    accs = []
    for v in (0.0, 0.0, 0.0, 1.0, 2.5, 0.0):  # episode 0 stands 3 steps, creeps, moves off, stops again
        accs.append(model._act(out, np.array([v, 0.0], np.float32), memory)[:, 0].tolist())
    assert [a[0] for a in accs] == pytest.approx([-0.8, -0.8, 0.4, 0.4, -0.8, -0.8])  # held at 1 m/s, reset at 2.5
    assert [a[1] for a in accs] == pytest.approx([-0.8, -0.8, 0.4, 0.4, 0.4, 0.4])  # episode 1 stands on
    np.testing.assert_allclose(model._act(out, np.zeros(2, np.float32), memory)[:, 1], [0.2, 0.2])  # steer kept
    with pytest.raises(ValueError, match="memory"):
        model._act(out, np.zeros(2, np.float32))  # the rule's clock has nowhere to live
    with pytest.raises(ValueError, match="restart_after_s"):
        tiny_config(restart_after_s=0.0)


def test_a_copy_with_other_acting_rules_keeps_the_weights_bit_for_bit_and_the_file_kind(tmp_path):
    from agents.cilrs.model import load_cilrs, read_cilrs_file, save_cilrs, save_cilrs_head
    from agents.cilrs.rules import with_acting_rules

    model = CILRS(tiny_config(pool="spatial", freeze="all", neck_channels=4, neck_dim=16)).eval()
    files = {"full": save_cilrs(model, tmp_path / "full.pt"),
             "head32": save_cilrs_head(model, tmp_path / "head32.pt", half=False),
             "head16": save_cilrs_head(model, tmp_path / "head16.pt")}
    for name, f in files.items():
        copy = with_acting_rules(f, tmp_path / "rules", overspeed_margin=2.0, restart_after_s=20.0)
        a, b = read_cilrs_file(f), read_cilrs_file(copy)
        assert (a["encoder_sha256"] is None) == (b["encoder_sha256"] is None), name  # a head file stays one
        assert a["state_dict"].keys() == b["state_dict"].keys()
        assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"]), name
        cfg = load_cilrs(copy).config
        assert (cfg.overspeed_margin, cfg.restart_after_s) == (2.0, 20.0)
    with pytest.raises(ValueError, match="valid"):
        with_acting_rules(files["full"], tmp_path, overspeed=2.0)


def test_rules_on_keeps_the_rules_that_are_on_and_names_the_valid_ones():
    from agents.cilrs.rules import rules_on

    assert rules_on(standstill_rule=False, overspeed_margin=None, restart_after_s=20.0) == {"restart_after_s": 20.0}
    assert rules_on(standstill_rule=True, overspeed_margin=0.0) == {"standstill_rule": True, "overspeed_margin": 0.0}
    with pytest.raises(ValueError, match="valid: .*restart_after_s"):
        rules_on(restart=20.0)


def test_the_restart_rule_through_predict_keeps_its_count_in_the_sb3_state():
    model = CILRS(tiny_config(restart_after_s=0.2)).eval()
    obs = {"camera": np.zeros((32, 48, 3), np.uint8), "speed": np.zeros(1, np.float32), "command": 0}
    _, state = model.predict(obs)
    _, state = model.predict(obs, state=state)
    assert state.tolist() == [2]
    _, state = model.predict(obs, state=state, episode_start=np.array([True]))
    assert state.tolist() == [1]  # a new episode counts from its first step
    assert CILRS(tiny_config()).eval().predict(obs)[1] is None  # no rule, no state


def test_command_balanced_epochs_draw_rare_commands_more_often():
    from agents.cilrs.train import epoch_order

    class Commands:
        def __init__(self):
            self.c = np.array([3] * 900 + [4] * 100)  # LANEFOLLOW 90 %, CHANGELANELEFT 10 %

        def __len__(self):
            return len(self.c)

        def labels(self, key):
            return self.c

    data = Commands()
    plain = epoch_order(data, TrainOptions(), 0)
    assert sorted(plain) == list(range(1000))  # off: every frame once
    half = epoch_order(data, TrainOptions(balance_commands=0.5), 0)
    full = epoch_order(data, TrainOptions(balance_commands=1.0), 0)
    share = lambda idx: float(np.mean(data.c[idx] == 4))  # noqa: E731
    assert 0.2 < share(half) < 0.32  # sqrt(100) / (sqrt(100) + sqrt(900)) = 0.25
    assert 0.44 < share(full) < 0.56  # an equal share per command
    np.testing.assert_array_equal(half, epoch_order(data, TrainOptions(balance_commands=0.5), 0))  # (seed, epoch)
    with pytest.raises(ValueError, match="balance_commands"):
        TrainOptions(balance_commands=2.0)


def test_restart_share_draws_a_stops_go_frames_that_often_and_leaves_moving_frames_alone():
    from agents.cilrs.data import FrameSubset
    from agents.cilrs.train import epoch_order

    class Labels:  # 600 moving frames; 400 standing, 80 of them labelled go (20 %)
        inputs = "feature"
        arrays = {"speed": np.r_[np.full(600, 8.0), np.zeros(400)].astype(np.float32),
                  "action": np.c_[np.r_[np.full(600, 0.3), np.full(80, 0.6), np.full(320, -1.0)], np.zeros(1000)]}

        def __len__(self):
            return 1000

        def labels(self, key):
            return self.arrays[key]

    data = Labels()
    idx = epoch_order(data, TrainOptions(restart_share=0.5), 0)
    standing = data.arrays["speed"][idx] < 0.5
    go = data.arrays["action"][idx, 0] > 0
    assert 0.34 < standing.mean() < 0.46  # the standing frames keep their share of the epoch (0.4)
    assert 0.42 < go[standing].mean() < 0.58  # and half of them now say go
    sub = FrameSubset(data, np.arange(600, 1000))  # a subset serves its frames' labels
    assert np.all(sub.labels("speed") == 0.0) and len(epoch_order(sub, TrainOptions(restart_share=0.5), 1)) == 400
    with pytest.raises(ValueError, match="restart_share"):
        TrainOptions(restart_share=1.0)


def test_a_dilated_map_has_twice_the_rows_and_columns_from_the_same_weights(tmp_path):
    from agents.cilrs.model import encoder_digest, load_cilrs, save_cilrs_head
    from agents.encoders import dilate_last_stage, make_encoder

    plain = make_encoder("random", "resnet18", seed=0).eval()
    dilated = dilate_last_stage(make_encoder("random", "resnet18", seed=0)).eval()
    assert encoder_digest(dilated) == encoder_digest(plain)  # same state dict: any pre-trained file loads
    x = torch.randn(2, 3, 64, 114)
    with torch.no_grad():
        a, b = plain.forward_map(x), dilated.forward_map(x)
    assert a.shape[1:] == (512, 2, 4) and b.shape[1:] == (512, 4, 8)
    model = CILRS(tiny_config(pool="spatial", freeze="all", neck_channels=4, neck_dim=16, map_stride=16)).eval()
    assert model.map_shape == (512, 2, 4)  # 32 x 56 px: 1 x 2 at stride 32
    obs = [{"camera": np.random.default_rng(i).integers(0, 255, (32, 56, 3), dtype=np.uint8),
            "speed": np.array([2.0 * i], np.float32), "command": i % 6} for i in range(3)]
    head = save_cilrs_head(model, tmp_path / "head.pt")
    again = load_cilrs(head).eval()
    assert again.config.map_stride == 16 and again.map_shape == (512, 2, 4)
    np.testing.assert_allclose(again.act_batch(obs), model.act_batch(obs), atol=0.02)  # the head is kept in float16
    with pytest.raises(ValueError, match=r"map_stride=8; valid: \[32, 16\]"):
        tiny_config(pool="spatial", map_stride=8)
    with pytest.raises(ValueError, match="needs pool='spatial'"):
        tiny_config(map_stride=16)


def test_a_frozen_encoder_is_in_eval_mode_from_construction():
    model = CILRS(tiny_config(pool="spatial", freeze="all", neck_channels=4, neck_dim=16))
    bns = [m for m in model.encoder.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and not any(m.training for m in bns)
    assert model.neck.training  # the head still trains
