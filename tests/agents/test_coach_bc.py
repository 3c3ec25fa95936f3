"""Tests of the coach's behaviour-cloning warm start, PPO's --init-from and the shipped coach file."""
import csv
import dataclasses
import json
import zipfile

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from agents.coach import bc
from agents.coach import DEFAULT_COACH_PATH, Coach, CoachPolicy, load_coach
from agents.coach.bc import LABEL_CLIP, FitOptions, discounted_returns, fit, new_bc_policy
from agents.coach.demos import DemoDataset, Demonstration, write_shard
from agents.coach.report import comparison_table
from agents.coach.train import CoachTrainOptions, load_policy_weights, train
from test_coach_fakeenv import FAKE_ENV_ID, FakeDrivingEnv




def synthetic_demos(rng, n_episodes=4, length=64, size=16):
    """Labels a deterministic function of the measurements, so a policy can fit them."""
    demos = []
    for _ in range(n_episodes):
        meas = rng.normal(size=(length, 8)).astype(np.float32)
        actions = np.stack([0.9 * np.tanh(meas[:, 0]), 0.5 * np.tanh(meas[:, 1])], axis=1).astype(np.float32)
        bev = rng.integers(0, 256, (length, 15, size, size), dtype=np.uint8)
        demos.append(Demonstration(bev=bev, measurements=meas, actions=actions,
                                   returns=discounted_returns(np.ones(length), 0.99)))
    return demos


def test_discounted_returns_match_the_definition():
    r = np.array([1.0, 0.0, 2.0])
    np.testing.assert_allclose(discounted_returns(r, 0.5), [1.0 + 0.25 * 2.0, 0.5 * 2.0, 2.0])


def test_demonstration_rejects_bad_shapes(rng):
    good = synthetic_demos(rng, n_episodes=1, length=5)[0]
    with pytest.raises(ValueError, match="bev"):
        Demonstration(bev=good.bev.astype(np.float32), measurements=good.measurements, actions=good.actions,
                      returns=good.returns)
    with pytest.raises(ValueError, match="rows"):
        Demonstration(bev=good.bev, measurements=good.measurements[:3], actions=good.actions, returns=good.returns)


def test_shards_round_trip_through_the_memory_mapped_dataset(rng, tmp_path):
    demos = synthetic_demos(rng, n_episodes=3, length=10)
    for i, demo in enumerate(demos):
        write_shard(demo, tmp_path / f"ep{i}")
    assert not list(tmp_path.glob("*.tmp"))  # the temporary folders were renamed
    data = DemoDataset.from_folder(tmp_path)
    assert len(data) == 30 and isinstance(data.arrays[0]["bev"], np.memmap)
    batch = data.gather(np.array([12, 3, 25]))  # rows come back sorted by global index
    np.testing.assert_array_equal(batch["actions"], np.stack([demos[0].actions[3], demos[1].actions[2], demos[2].actions[5]]))
    np.testing.assert_array_equal(batch["bev"][1], demos[1].bev[2])


def test_batches_cover_each_frame_once_in_a_seeded_order_and_skip_resumes_it(rng, tmp_path):
    demos = synthetic_demos(rng, n_episodes=3, length=50)
    for i, demo in enumerate(demos):
        write_shard(demo, tmp_path / f"ep{i}")
    data = DemoDataset.from_folder(tmp_path)
    idx = np.setdiff1d(np.arange(len(data)), [7, 60, 61])  # held-out frames break the runs
    key = lambda b: (b["measurements"][:, 0] * 1e4).round().astype(np.int64)  # noqa: E731  a frame's identity
    everything = key(data.gather(np.arange(len(data))))

    def run(seed, skip=0):
        return [key(b) for b in data.batches(idx, 16, np.random.default_rng(seed), block=8, buffer_frames=40, skip=skip)]

    full = run(3)
    seen = np.concatenate(full)
    assert all(len(b) == 16 for b in full) and len(full) == len(idx) // 16  # full batches, the ragged rest dropped
    assert len(np.unique(seen)) == len(seen) and np.isin(seen, everything[idx]).all()  # each frame at most once
    assert not np.isin(everything[[7, 60, 61]], seen).any()
    assert [b.tolist() for b in run(3)] == [b.tolist() for b in full]  # a pure function of the seed
    assert [b.tolist() for b in run(4)] != [b.tolist() for b in full]
    assert [b.tolist() for b in run(3, skip=5)] == [b.tolist() for b in full[5:]]


@pytest.mark.parametrize("mirror,mix", [(0.0, 0.0), (0.5, 0.5)])
def test_a_killed_fit_resumes_to_the_weights_of_an_uninterrupted_one(rng, tmp_path, monkeypatch, mirror, mix):
    from agents.coach.bc import fitting

    demos = synthetic_demos(rng, n_episodes=3, length=48)
    for run in ("whole", "killed"):
        for i, demo in enumerate(demos):
            write_shard(demo, tmp_path / run / "data" / f"ep{i}")
    # with the layout augmentations on too: their overlays replay after a resume
    opts = dict(epochs=2, batch_size=16, val_fraction=0.0, threads=1, checkpoint_minutes=1e-9,
                layout_mirror=mirror, layout_mix=mix)
    whole = fit(FitOptions(out=str(tmp_path / "whole"), **opts), log_every=10**9)
    real, calls = fitting.bc_losses, []

    def dies_at_the_fifth_update(policy, batch, **kw):
        if policy.training:
            calls.append(1)
            if len(calls) == 5:  # in epoch 2 (3 batches per epoch), after the state of batch 4 was written
                raise KeyboardInterrupt
        return real(policy, batch, **kw)

    monkeypatch.setattr(fitting, "bc_losses", dies_at_the_fifth_update)
    with pytest.raises(KeyboardInterrupt):
        fit(FitOptions(out=str(tmp_path / "killed"), **opts), log_every=10**9)
    monkeypatch.setattr(fitting, "bc_losses", real)
    resumed = fit(FitOptions(out=str(tmp_path / "killed"), **opts), log_every=10**9)
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values()):
        assert th.equal(a, b), name
    with pytest.raises(ValueError, match="other options"):
        fit(FitOptions(out=str(tmp_path / "killed"), **{**opts, "learning_rate": 1e-3}), log_every=10**9)


def test_bc_lowers_the_nll_and_the_mode_approaches_the_labels(rng, tmp_path):
    demos = synthetic_demos(rng)
    for i, demo in enumerate(demos):
        # Returns a function of the measurements, so the critic can fit them: synthetic_demos' returns depend on
        # the frame's time index alone, which the random observation does not show, and their MSE hovers at ~180.
        demo = dataclasses.replace(demo, returns=(20.0 + 5.0 * demo.measurements[:, 0]).astype(np.float32))
        write_shard(demo, tmp_path / "data" / f"ep{i}")
    data = DemoDataset.from_folder(tmp_path / "data")
    options = FitOptions(out=str(tmp_path), epochs=20, batch_size=64, learning_rate=2e-3, val_fraction=0.0, threads=1)
    policy = fit(options, data=data, log_every=10**9)
    with open(tmp_path / "bc_log.csv", newline="") as f:
        log = list(csv.DictReader(f))
    first, last = log[0], log[-1]
    assert float(last["nll"]) < float(first["nll"]) - 0.5
    # the critic starts at the returns' mean (MSE ~25, their variance); the mean of the last 5 logged rows, not
    # one noisy row, fell to 0.07-0.34 of that over 10 seeds of this data
    assert np.mean([float(r["value_mse"]) for r in log[-5:]]) < 0.5 * float(first["value_mse"])
    batch = data.gather(np.arange(len(data)))
    obs, _ = policy.obs_to_tensor({"bev": batch["bev"], "measurements": batch["measurements"]})
    with th.no_grad():
        mode = policy.get_distribution(obs).mode().numpy()
    target = np.clip(batch["actions"], -LABEL_CLIP, LABEL_CLIP)
    assert np.mean((mode - target) ** 2) < 0.25 * np.mean((target - target.mean(0)) ** 2)
    shipped = load_coach(tmp_path / "bc_coach.zip")  # the safe coach file written after each epoch
    np.testing.assert_allclose(shipped.predict({"bev": batch["bev"][:4], "measurements": batch["measurements"][:4]})[0],
                               mode[:4], rtol=1e-5, atol=1e-6)


def _fake_space():
    full = FakeDrivingEnv().observation_space
    return spaces.Dict({k: full[k] for k in ("bev", "measurements")})


def test_init_from_loads_the_weights_into_ppo(rng, tmp_path):
    source = new_bc_policy(_fake_space(), seed=123)
    path = Coach(policy=source).save(tmp_path / "bc_coach.zip")
    # learning_rate 0: PPO's update leaves the weights as loaded, so the trained model must act as the source.
    options = CoachTrainOptions(out=str(tmp_path / "run"), env_id=FAKE_ENV_ID, vec_env="dummy", n_envs=1, n_steps=64,
                           batch_size=64, n_epochs=1, total_steps=64, progress=False, learning_rate=0.0,
                           init_from=str(path))
    model = train(options)
    obs = {k: v for k, v in FakeDrivingEnv().reset(seed=0)[0].items()}
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], Coach(policy=source).predict(obs)[0])
    th.save(source.state_dict(), tmp_path / "weights.pth")  # a plain state dict works too (weights only:
    fresh = CoachPolicy(FakeDrivingEnv().observation_space, spaces.Box(-1.0, 1.0, (2,), np.float32), lambda _: 1e-4,
                        features_extractor_kwargs=dict(ignored_measurements=(3, 4)))  # the architecture is the caller's)
    load_policy_weights(fresh, str(tmp_path / "weights.pth"))
    np.testing.assert_array_equal(fresh.predict(obs, deterministic=True)[0], Coach(policy=source).predict(obs)[0])
    gaussian = CoachPolicy(FakeDrivingEnv().observation_space, spaces.Box(-1.0, 1.0, (2,), np.float32), lambda _: 1e-4,
                           dist_type="gaussian")
    with pytest.raises(ValueError, match="beta coach"):
        load_policy_weights(gaussian, str(path))


def _leaderboard_result(rc):
    """A benchmarks.leaderboard payload with every table metric at ``rc``, train split, seed 0."""
    metric = {"mean": rc, "std": 0.0}
    summary = {k: dict(metric) for k in ("success_rate", "route_completion", "driving_score", "infraction_penalty",
                                          "collisions_vehicle_per_km", "collisions_pedestrian_per_km",
                                          "collisions_layout_per_km", "red_light_per_km", "stop_infraction_per_km",
                                          "route_dev_per_km", "blocked_episodes")}
    return {"traffic": "busy", "command": "cmd", "summary": {"train": dict(summary, seeds=[0])}}


def test_comparison_table_reads_the_numbers_from_the_results():
    result = _leaderboard_result
    md = comparison_table({"coach": result(96.25), "autopilot": result(50.0)}, {"coach": "c.json", "autopilot": "a.json"})
    rows = [line for line in md.splitlines() if line.startswith("| train")]
    assert "96.2" in rows[0] and rows[0].endswith("| yes |") and rows[1].endswith("| no |")

    # the Sources line reads back as the table's rows, in order
    from agents.coach.report import read_sources

    md = comparison_table({"coach": result(96.25), "fit5_seed0": result(90.0), "autopilot": result(50.0)},
                          {"coach": "c.json", "fit5_seed0": "results/f5.json", "autopilot": "a.json"})
    assert list(read_sources(md).items()) == [("coach", "c.json"), ("fit5_seed0", "results/f5.json"),
                                              ("autopilot", "a.json")]


def test_table_keeps_earlier_rows_whose_results_json_sits_in_an_archive(tmp_path, monkeypatch, capsys):
    import io
    import tarfile

    from agents.coach.report import load_result, main

    monkeypatch.chdir(tmp_path)  # the Sources paths are relative, as the repository's are
    for name, rc in (("coach", 96.0), ("auto", 99.0)):
        (tmp_path / f"{name}.json").write_text(json.dumps(_leaderboard_result(rc)))
    with tarfile.open(tmp_path / "runs.tar.gz", "w:gz") as tar:
        data = json.dumps(_leaderboard_result(42.5)).encode()
        info = tarfile.TarInfo("old_seed0.json")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    assert load_result("runs.tar.gz/old_seed0.json")["summary"]["train"]["success_rate"]["mean"] == 42.5
    with pytest.raises(FileNotFoundError, match="no member"):
        load_result("runs.tar.gz/gone.json")
    with pytest.raises(FileNotFoundError, match="coach_runs"):
        load_result("results/gone.json")
    earlier = comparison_table({"coach": _leaderboard_result(90.0), "old_fit": _leaderboard_result(42.5),
                                "autopilot": _leaderboard_result(99.0)},
                               {"coach": "coach.json", "old_fit": "runs.tar.gz/old_seed0.json", "autopilot": "auto.json"})
    (tmp_path / "table.md").write_text(earlier)
    main(["table", "--coach", "coach.json", "--autopilot", "auto.json", "--extra-from", "table.md", "--out", "new.md"])
    rows = [line.split(" | ")[1] for line in (tmp_path / "new.md").read_text().splitlines() if line.startswith("| train")]
    assert rows == ["coach", "old_fit", "autopilot"]
    assert "| old_fit | busy | 1 | 42.5 +- 0.0" in capsys.readouterr().out


@pytest.mark.skipif(not DEFAULT_COACH_PATH.is_file(), reason="no shipped coach file yet")
def test_the_shipped_coach_loads_and_acts():
    with zipfile.ZipFile(DEFAULT_COACH_PATH) as archive:
        config = json.loads(archive.read("config.json"))
    assert config["policy_kwargs"]["dist_type"] == "beta"
    coach = load_coach()
    obs = FakeDrivingEnv().reset(seed=0)[0]
    action = coach.predict(obs)[0]
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
    assert np.isfinite(coach.value(obs))
    assert DEFAULT_COACH_PATH.stat().st_size < 20e6  # a few MB in the repository


def test_hidden_measurements_do_not_move_the_action_and_survive_the_coach_file(rng, tmp_path):
    policy = new_bc_policy(_fake_space(), seed=0, ignored_measurements=(3, 4))
    obs = {"bev": rng.integers(0, 256, (4, 15, 96, 96), dtype=np.uint8), "measurements": rng.normal(size=(4, 8)).astype(np.float32)}
    moved = {"bev": obs["bev"], "measurements": obs["measurements"].copy()}
    moved["measurements"][:, 3:5] += 5.0  # last_acc, last_steer
    loaded = load_coach(Coach(policy=policy).save(tmp_path / "c.zip"))
    np.testing.assert_array_equal(loaded.predict(obs)[0], loaded.predict(moved)[0])
    moved["measurements"][:, 0] += 5.0  # speed is seen
    assert not np.array_equal(loaded.predict(obs)[0], loaded.predict(moved)[0])
    with pytest.raises(ValueError, match="out of range"):
        new_bc_policy(_fake_space(), seed=0, ignored_measurements=(8,))


def test_fit_continues_from_a_coach_file(rng, tmp_path):
    demos = synthetic_demos(rng, n_episodes=2, length=32, size=96)
    for i, demo in enumerate(demos):
        write_shard(demo, tmp_path / "data" / f"ep{i}")
    start = new_bc_policy(_fake_space(), seed=7, ignored_measurements=(3,))
    start_file = Coach(policy=start).save(tmp_path / "start.zip")
    options = FitOptions(out=str(tmp_path), epochs=1, batch_size=32, val_fraction=0.0, threads=1, init_from=str(start_file))
    policy = fit(options, log_every=10**9)
    assert policy.features_extractor_kwargs["ignored_measurements"] == [3]  # the file's architecture
    first = (tmp_path / "bc_log.csv").read_text().splitlines()[1].split(",")
    header = (tmp_path / "bc_log.csv").read_text().splitlines()[0].split(",")
    from agents.coach.bc import bc_losses
    data = DemoDataset.from_folder(tmp_path / "data")
    idx = np.arange(len(data))
    with th.no_grad():
        start.set_training_mode(False)
        sums = [bc_losses(start, b, mode_coef=1.0, value_coef=0.5)[1]["nll"]
                for b in data.batches(idx, 32, np.random.default_rng(0))]
    assert float(dict(zip(header, first))["nll"]) == pytest.approx(np.mean(sums), abs=1e-4)  # starts where the file is


def test_brake_weight_counts_moving_brake_frames_more_and_keeps_the_reported_terms(rng):
    demo = synthetic_demos(rng, n_episodes=1, length=40, size=96)[0]
    batch = {"bev": demo.bev, "measurements": demo.measurements.copy(), "actions": demo.actions.copy(), "returns": demo.returns}
    batch["actions"][:10, 0] = -0.8  # a quarter of the frames brake, moving
    batch["measurements"][:10, 0] = 5.0
    batch["actions"][10:14, 0], batch["measurements"][10:14, 0] = 0.6, 0.0  # four drive off from standing (weight 1)
    batch["actions"][14:20, 0], batch["measurements"][14:20, 0] = -0.8, 0.0  # six wait: braking, but standing (weight 1)
    batch["measurements"][20:, 0], batch["actions"][20:, 0] = 3.0, 0.05
    (plain, t1), (heavy, t3), per = _plain_weighted_and_per_frame(batch, brake_weight=3.0)
    w = np.r_[np.full(10, 3.0), np.ones(30)]
    assert t1["nll"] == pytest.approx(t3["nll"]) and t1["mode_mse"] == pytest.approx(t3["mode_mse"])
    assert plain.item() == pytest.approx(float(per.mean()), rel=1e-5)
    assert heavy.item() == pytest.approx(float(np.sum(w / w.mean() * per) / len(w)), rel=1e-5)
    with pytest.raises(ValueError, match="brake_weight must be > 0"):
        FitOptions(brake_weight=0.0)


def _plain_weighted_and_per_frame(batch, **weights):
    """bc_losses of one fresh policy without and with ``weights``, and its unweighted per-frame actor loss."""
    from agents.coach.bc import bc_losses

    policy = new_bc_policy(_fake_space(), seed=0)
    policy.set_training_mode(False)
    with th.no_grad():
        plain = bc_losses(policy, batch, mode_coef=1.0, value_coef=0.0)
        heavy = bc_losses(policy, batch, mode_coef=1.0, value_coef=0.0, **weights)
    return plain, heavy, _per_frame_actor_loss(policy, batch)


def _per_frame_actor_loss(policy, batch) -> np.ndarray:
    """Beta NLL + mode MSE of each frame, unweighted: what bc_losses weights and averages."""
    with th.no_grad():
        obs, _ = policy.obs_to_tensor({"bev": batch["bev"], "measurements": batch["measurements"]})
        dist = policy._get_action_dist_from_latent(policy.mlp_extractor.forward_actor(policy.extract_features(obs)))
        target = th.as_tensor(np.clip(batch["actions"], -LABEL_CLIP, LABEL_CLIP))
        return (-dist.log_prob(target) + ((dist.mode() - target) ** 2).sum(1)).numpy()


def test_hazard_frames_are_moving_frames_with_an_actor_on_the_route_close_ahead(rng):
    from agents.coach.bc import HAZARD_AHEAD_M, hazard_frames

    # BEV 96 px, 2.5 px/m, ego row 76: 15 m ahead are rows 38..75
    bev = np.zeros((6, 15, 96, 96), np.uint8)
    bev[:, 1, :, 46:50] = 255  # the route straight ahead
    bev[0, 7, 60:62, 47:49] = 255  # a walker on the route 6 m ahead: hazard
    bev[1, 3, 40:45, 46:49] = 255  # a vehicle on the route 14 m ahead: hazard
    bev[2, 7, 60:62, 60:62] = 255  # a walker off the route: none
    bev[3, 3, 20:25, 46:49] = 255  # a vehicle on the route 22 m ahead: beyond the reach
    bev[4, 3, 80:85, 46:49] = 255  # a vehicle behind: none
    bev[5, 7, 60:62, 47:49] = 255  # the walker of frame 0, but the ego stands
    speed = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 0.0])
    assert HAZARD_AHEAD_M == 15.0
    np.testing.assert_array_equal(hazard_frames(bev, speed), [True, True, False, False, False, False])


def test_provenance_chains_an_earlier_record_and_reads_what_each_fit_saw(rng, tmp_path):
    from agents.coach.report import provenance

    run = tmp_path / "run"
    write_shard(synthetic_demos(rng, n_episodes=1, length=8)[0], run / "data" / "ep0")
    fit(FitOptions(out=str(run), epochs=1, batch_size=4, val_fraction=0.0, threads=1), log_every=10**9)
    (tmp_path / "fit.log").write_text("...\nBC on 8 train frames, 0 val frames (1 shards)\n...")
    (run / "collect_options_seed7.json").write_text(json.dumps({"seed": 7}))
    (run / "collect_summary_seed7.json").write_text(json.dumps({"frames": 8, "episodes": [{"shard": "ep0"}]}))
    (tmp_path / "old.json").write_text(json.dumps({"behaviour_cloning": {"gradient_steps": 705},
                                                   "demonstrations": {"passes": [{"options": {"seed": 0}}]}}))
    coach_file = run / "bc_coach.zip"
    info = provenance(coach_file=coach_file, bc_run=run, ppo_run=None, commands=["c"], shipped="s",
                      fit_stdouts=[tmp_path / "fit.log"], previous=tmp_path / "old.json")
    first, last = info["behaviour_cloning"]
    assert first == {"gradient_steps": 705} and last["gradient_steps"] == 2 and info["demonstrations"]["frames"] == 8
    assert last["data"]["train_frames"] == 8 and last["data"]["shards"] == 1
    # the earlier record's passes come first, then this run's (without the per-episode rows)
    assert info["demonstrations"]["passes"] == [{"options": {"seed": 0}},
                                                {"options": {"seed": 7}, "summary": {"frames": 8}}]


def test_learning_curve_without_a_ppo_log_draws_one_panel_from_the_bc_log_and_stdout(tmp_path):
    from PIL import Image

    from agents.coach.report import learning_curve

    log = tmp_path / "bc_log.csv"
    log.write_text("epoch,step,frames,wall_s,split,loss,nll,mode_mse,value_mse\n"
                   "0,0,0,1.0,train,5.0,-1.0,0.1,2.0\n0,0,0,2.0,val,5.0,-0.9,0.1,2.0\n"
                   "1,100,25600,9.0,train,4.0,-2.0,0.05,1.0\n1,100,25600,10.0,val,4.5,-1.5,0.08,1.0\n")
    stdout = tmp_path / "fit.log"
    stdout.write_text("epoch 1 step 50 nll=-1.5 mode_mse=0.07 value_mse=1.5 loss=4.5 (5 s)\n")
    one = learning_curve(bc_logs=[log], ppo_tensorboard=None, out=tmp_path / "one.png", bc_stdouts=[stdout])
    two = learning_curve(bc_logs=[log, log], ppo_tensorboard=tmp_path / "no_tb", out=tmp_path / "two.png")
    assert not list(tmp_path.glob("*.tmp.png"))  # written under a temp name, then renamed
    w1, w2 = Image.open(one).size[0], Image.open(two).size[0]
    assert w1 < 0.7 * w2  # the PPO panel is left out when there is no PPO log


def test_mirror_layout_adds_the_missing_arm_of_a_t_junction_and_nothing_else():
    S, lane = 96, bc.LANE_PX
    bev = np.zeros((200, 15, S, S), np.uint8)
    bev[:, 0, :, 35:53] = 255  # a one-lane-each-way road (2 x 8.75 px) straight up, the ego in its right lane
    bev[:, 0, 20:30, 48:] = 255  # a T-junction's arm to the right only
    bev[:, 2, 20, 60:] = 120  # a broken marking on that arm
    bev[:, 1, :, 44:52] = 255  # the route straight ahead
    bev[:, 3:15, 50, 50] = 200  # agents and stop lines
    out = bc.mirror_layout(bev, 0.5, np.random.default_rng(0))
    np.testing.assert_array_equal(out[:, [1] + list(range(3, 15))], bev[:, [1] + list(range(3, 15))])
    changed = (out != bev).any(axis=(1, 2, 3))
    assert 70 < changed.sum() < 130  # about half of the frames
    assert (out >= bev).all()  # an overlay: nothing of the real layout is lost
    for i in np.flatnonzero(changed):
        axis = S / 2 - lane / 2
        # the arm reappears on the left, mirrored about the road's centre line, rows unchanged
        left = np.flatnonzero(out[i, 0, 25] == 255)
        assert left.min() == 0 and left.max() == S - 1
        assert out[i, 0, 25, : int(2 * axis - 48)].all() and not out[i, 0, 40, :33].any()  # the road itself barely widens
        assert out[i, 2, 20, : int(2 * axis - 60)].all() and not out[i, 2, 21].any()
    assert (out[~changed] == bev[~changed]).all()
    np.testing.assert_array_equal(bc.mirror_layout(bev, 0.0, np.random.default_rng(0)), bev)
    with pytest.raises(ValueError, match="layout_mirror"):
        FitOptions(layout_mirror=1.5)


def test_mix_layout_adds_another_frames_roads_only_where_the_frame_has_none():
    S = 32
    bev = np.zeros((200, 15, S, S), np.uint8)
    bev[:100, 0, :, 12:20] = 255  # half the frames: a road straight up
    bev[:100, 2, :, 16] = 120  # its centre marking
    bev[100:, 0, 4:10, :] = 255  # the other half: a road across the view
    bev[100:, 2, 7, :] = 120
    bev[:, 1, :, 14:18] = 255  # the route
    bev[:, 3:15, 20, 20] = 200  # agents and stop lines
    out = bc.mix_layout(bev, 0.5, np.random.default_rng(0))
    np.testing.assert_array_equal(out[:, [1] + list(range(3, 15))], bev[:, [1] + list(range(3, 15))])
    own = bev[:, 0] > 0
    np.testing.assert_array_equal(out[:, 2][own], bev[:, 2][own])  # the frame's own road and markings stay
    assert (out >= bev).all()
    changed = (out != bev).any(axis=(1, 2, 3))
    assert 25 < changed.sum() < 80  # half chosen, half of those paired with the other layout
    up, across = np.flatnonzero(changed[:100]), 100 + np.flatnonzero(changed[100:])
    # a vertical-road frame gained the crossing road (the only layout it can gain), off its own road only
    assert len(up) and (out[up, 0, 4:10] == 255).all() and (out[up][:, 2, 7, :12] == 120).all()
    assert (out[up][:, 2, 7, 12:16] == 0).all()  # the crossing's marking stops at the frame's own road
    assert len(across) and (out[across][:, 0, 12:, 12:20] == 255).all()
    np.testing.assert_array_equal(bc.mix_layout(bev, 0.0, np.random.default_rng(0)), bev)
    with pytest.raises(ValueError, match="layout_mix"):
        FitOptions(layout_mix=-0.1)


def test_standing_mask_keeps_the_ends_of_each_standing_run(rng, tmp_path):
    demo = synthetic_demos(rng, n_episodes=1, length=20)[0]
    speed = np.r_[np.full(3, 5.0), np.zeros(10), np.full(2, 4.0), np.zeros(3), np.full(2, 6.0)].astype(np.float32)
    demo.measurements[:, 0] = speed
    demo.actions[:, 0] = -0.8  # every standing frame brakes
    demo.actions[6:9, 0] = 0.7  # but three in the middle of the long run would drive off (a stuck learner)
    write_shard(demo, tmp_path / "ep0")
    data = DemoDataset.from_folder(tmp_path)
    expected = np.ones(20, bool)
    expected[5:11] = False  # the standing run 3..12 keeps 3, 4 and 11, 12; the 3-frame run stays whole
    np.testing.assert_array_equal(data.standing_mask(2), expected)
    expected[[6, 8]] = True  # go_keep=2: two of the three drive-off frames, the first and the last
    np.testing.assert_array_equal(data.standing_mask(2, go_keep=2), expected)
    expected[7] = True
    np.testing.assert_array_equal(data.standing_mask(2, go_keep=10), expected)


def test_cli_help_lists_every_fit_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        bc.main(["fit", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for field in dataclasses.fields(FitOptions):
        assert "--" + field.name.replace("_", "-") in text
    # the package runs as a module, as the recorded commands call it
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "agents.coach.bc", "collect", "--help"], capture_output=True, text=True)
    assert run.returncode == 0 and "--expert-share" in run.stdout


def test_every_fit_of_the_shipped_coach_is_a_fit_options_of_today():
    """FitOptions keeps the knobs the shipped coach was fitted with; the removed ones were neutral in every fit."""
    from agents.coach.coach import DEFAULT_COACH_PATH as path

    fits = json.loads((path.parent / "coach_provenance.json").read_text())["behaviour_cloning"]
    kept = {f.name for f in dataclasses.fields(FitOptions)}
    removed_at = {"start_weight": 1.0, "hazard_weight": 1.0, "hazard_actors": "vehicles,walkers", "layout_shift_px": 0}
    assert len(fits) == 9
    for recorded in (f["options"] for f in fits):
        assert {k: v for k, v in recorded.items() if k not in kept}.items() <= removed_at.items()
        options = FitOptions(**{k: v for k, v in recorded.items() if k in kept})
        assert {k: getattr(options, k) for k in recorded if k in kept} == {k: v for k, v in recorded.items() if k in kept}
    assert fits[-1]["options"]["brake_weight"] == 1.5 and fits[-1]["options"]["layout_mix"] == 0.25


def test_fit_reports_what_the_standing_frames_it_trains_on_say(rng, tmp_path, capsys):
    demo = synthetic_demos(rng, n_episodes=1, length=32, size=96)[0]
    demo.measurements[:, 0] = np.r_[np.zeros(12), np.full(20, 5.0)]  # 12 standing frames, then moving
    demo.actions[:, 0] = np.r_[np.full(8, -0.8), np.full(4, 0.6), np.full(5, -0.5), np.full(15, 0.2)]
    write_shard(demo, tmp_path / "data" / "ep0")
    fit(FitOptions(out=str(tmp_path), epochs=1, batch_size=32, val_fraction=0.0, threads=1), log_every=10**9)
    assert "train frames: 12 standing (4 labelled drive off, 8 brake), 5 moving and labelled brake" in capsys.readouterr().out


def test_ppo_with_bc_steps_clones_the_demonstrations_between_updates_and_resumes(rng, tmp_path):
    data = tmp_path / "demos"
    for i, d in enumerate(synthetic_demos(rng, n_episodes=2, length=128, size=96)):
        write_shard(d, data / f"shard_{i:03d}")
    demos = DemoDataset.from_folder(data)
    batch = demos.gather(np.arange(len(demos)))
    source = new_bc_policy(_fake_space(), seed=5)
    path = Coach(policy=source).save(tmp_path / "init.zip")
    nll0 = bc.bc_losses(source, batch, mode_coef=1.0, value_coef=0.0)[1]["nll"]
    opts = dict(out=str(tmp_path / "run"), env_id=FAKE_ENV_ID, vec_env="dummy", n_envs=1, n_steps=64, batch_size=64,
                n_epochs=1, checkpoint_every=64, progress=False, learning_rate=1e-3, init_from=str(path),
                bc_data=str(data), bc_steps=15, bc_standing="0,0")
    model = train(CoachTrainOptions(**dict(opts, total_steps=128)))
    nll1 = bc.bc_losses(model.policy, batch, mode_coef=1.0, value_coef=0.0)[1]["nll"]
    assert nll1 < nll0 - 0.1  # 2 updates x 15 cloning steps moved the policy towards the labels
    with zipfile.ZipFile(tmp_path / "run" / "checkpoints" / "step_000000128.zip") as z:
        saved = json.loads(z.read("data"))
    assert "num_timesteps" in saved and not {"bc_data", "bc_idx", "bc_rng"} & set(saved)  # demos stay out
    resumed = train(CoachTrainOptions(**dict(opts, total_steps=192, resume=True)))
    assert resumed.num_timesteps == 192 and resumed.bc_data is not None and len(resumed.bc_idx) == len(demos)
    # without demonstrations the same run clones nothing
    plain = train(CoachTrainOptions(**dict(opts, out=str(tmp_path / "plain"), total_steps=128, bc_data="")))
    assert plain.bc_data is None
    # the cloned frames can carry bc fit's layout mirror: its overlay reaches the batches
    mirrored = train(CoachTrainOptions(**dict(opts, out=str(tmp_path / "mirror"), total_steps=64, bc_layout_mirror=1.0)))
    layout = mirrored._bc_batch()["bev"][:, [0, 2], :, :87]  # columns 0..86 mirror onto 86..0 (S 96, lane 8.75 px)
    np.testing.assert_array_equal(layout, layout[..., ::-1])  # overlaid with its mirror: symmetric
    assert not np.array_equal(batch["bev"][:, [0, 2], :, :87], batch["bev"][:, [0, 2], :, :87][..., ::-1])
    # and its layout mix: every cloned frame gains road off its own (the synthetic frames' roads differ)
    mixed = train(CoachTrainOptions(**dict(opts, out=str(tmp_path / "mix"), total_steps=64, bc_layout_mix=1.0)))
    mixed.bc_rng = np.random.default_rng(0)
    out = mixed._bc_batch()
    mixed.bc_rng = np.random.default_rng(0)
    mixed.bc_layout_mix = 0.0
    plain_batch = mixed._bc_batch()
    assert (out["bev"] >= plain_batch["bev"]).all() and (out["bev"][:, 0] > plain_batch["bev"][:, 0]).any()
    np.testing.assert_array_equal(out["bev"][:, 1], plain_batch["bev"][:, 1])  # the route stays
    with pytest.raises(ValueError, match="bc_layout_mix"):
        CoachTrainOptions(bc_layout_mix=2.0)
