"""benchmarks.cilrs_recipe: the staged recipe runs end to end on the real env and coach at tiny size, resumes
without redoing a stage, and its agent file loads and acts."""
import json

import numpy as np
import pytest

from agents.cilrs import load_cilrs
from agents.cilrs.data import list_shards, round_dir, round_summary
from benchmarks.cilrs_recipe import LADDER, Recipe, RecipeRun, _parse_sets

TINY = dict(method="random", image_size=24, demo_episodes=2, demo_max_steps=12, rounds=1, dagger_episodes=2,
            dagger_max_steps=10, epochs=1, batch_size=8, lr_step_epoch=1, n_envs=2, workers=1)


def test_tiny_recipe_runs_resumes_and_its_agent_acts(tmp_path):
    lines = []
    run = RecipeRun(Recipe().with_overrides(**TINY), tmp_path, log=lines.append)
    head = run.run()
    assert head.name == "agent_head.pt" and head.is_file()
    assert round_summary(tmp_path / "data", 0)["frames_kept"] == 24  # 2 whole-kept coach episodes of 12 steps
    assert round_summary(tmp_path / "data", 1)["episodes"] == 2
    assert len(list_shards(round_dir(tmp_path / "data", 1))) == 2
    agent = load_cilrs(head)
    assert agent.config.pool == "spatial" and agent.config.freeze == "all"
    obs = {"camera": np.zeros((144, 256, 3), np.uint8), "speed": np.array([3.0], np.float32), "command": 3}
    action, _ = agent.predict(obs)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    mtime = head.stat().st_mtime_ns
    again = []
    RecipeRun(Recipe().with_overrides(**TINY), tmp_path, log=again.append).run()
    assert head.stat().st_mtime_ns == mtime  # every stage was done: nothing collected, extracted or fitted
    assert not any("steps/s" in s for s in again)
    assert json.loads((tmp_path / "recipe.json").read_text())["demo_episodes"] == 2


def test_settings_are_checked_and_parsed():
    with pytest.raises(ValueError, match="unknown Recipe settings"):
        Recipe().with_overrides(epoch=3)
    with pytest.raises(ValueError, match="unknown Recipe setting"):
        _parse_sets(["epoch=3"])
    assert _parse_sets(["epochs=3", "demo_max_steps=none", "noise=false", "lr=0.001"]) == \
        {"epochs": 3, "demo_max_steps": None, "noise": False, "lr": 0.001}
    rounds = {r.name: r.round for r in LADDER}
    assert rounds["dagger-1"] == 1 and rounds["spatial"] == 0
    assert all(r.on in {x.name for x in LADDER} | {""} for r in LADDER)  # every rung changes a rung that exists


def test_a_pooled_rung_reads_the_mean_of_the_spatial_cache(tmp_path):
    import torch

    from agents.cilrs.model import CILRS

    spatial = RecipeRun(Recipe().with_overrides(**{**TINY, "rounds": 0}), tmp_path, log=lambda s: None)
    spatial.run()
    pooled = RecipeRun(Recipe().with_overrides(**{**TINY, "rounds": 0, "pool": "avg"}), tmp_path / "avg",
                       demos=tmp_path / "data", log=lambda s: None)
    shard = spatial.shards(0)[0]
    assert pooled.cache().cache_dir == spatial.cache().cache_dir  # one extraction serves both
    feats = pooled.cache().features(shard)
    camera = torch.as_tensor(np.load(shard / "camera.npy"))
    with torch.no_grad():
        want = CILRS(pooled.model_config()).eval().encode(camera).numpy()
    np.testing.assert_allclose(feats, want, rtol=0.01, atol=0.01)  # the map is cached in float16
    head = pooled.run()
    assert load_cilrs(head).config.pool == "avg"
    with pytest.raises(ValueError, match="another recipe"):
        RecipeRun(Recipe().with_overrides(**{**TINY, "rounds": 0, "epochs": 2}), tmp_path, log=lambda s: None).run()


def test_rungs_sharing_demonstrations_share_their_features_but_not_their_dagger_rounds(tmp_path):
    from agents.cilrs.model import CILRS, CILRSConfig
    from agents.cilrs.frozen import FeatureCache

    model = CILRS(CILRSConfig(method="random", arch="resnet18", image_size=(32, 56), seed=0, pool="spatial",
                              freeze="all"))
    demos = tmp_path / "base" / "data"
    caches = [FeatureCache(model=model, cache_dir=tmp_path / "base" / "features" / "tag",
                              own_dir=tmp_path / rung / "features" / "tag", shared_data=demos, log=lambda s: None)
              for rung in ("a", "b")]
    demo_shard = demos / "round_00" / "ep_00003"
    own = [tmp_path / rung / "data" / "round_01" / "ep_00000" for rung in ("a", "b")]
    assert caches[0].path_of(demo_shard) == caches[1].path_of(demo_shard)  # one extraction of the demonstrations
    assert caches[0].path_of(own[0]) != caches[1].path_of(own[1])  # same shard names, other frames
    assert caches[0].path_of(own[0]) == tmp_path / "a" / "features" / "tag" / "round_01" / "ep_00000.npy"


def test_a_layer4_rung_starts_from_a_frozen_agent_and_fine_tunes_layer4_on_cached_layer3_maps(tmp_path):
    import torch

    base = RecipeRun(Recipe().with_overrides(**{**TINY, "rounds": 0}), tmp_path, log=lambda s: None)
    start = base.run()
    over = {**TINY, "rounds": 0, "freeze": "4", "init_from": str(start), "train_precision": "fp32"}
    run = RecipeRun(Recipe().with_overrides(**over), tmp_path / "layer4", demos=tmp_path / "data", log=lambda s: None)
    assert run.cache().cache_dir.name.endswith("-stages4-24")  # layer3's map, apart from the layer4 map's cache
    agent, before = load_cilrs(run.run()), load_cilrs(start)
    assert agent.config.freeze == "4"
    assert all(torch.equal(a, b) for k, (a, b) in
               ((k, (v, before.state_dict()[k])) for k, v in agent.state_dict().items()) if k.startswith("encoder.layer3."))
    assert not torch.equal(agent.encoder.layer4[0].conv1.weight, before.encoder.layer4[0].conv1.weight)
    with pytest.raises(ValueError, match="train_precision"):
        Recipe().with_overrides(train_precision="fp16")


def test_the_ladder_keeps_the_committed_rows_of_rungs_it_did_not_run(tmp_path):
    from benchmarks.cilrs_recipe import merged_rows

    committed = tmp_path / "cilrs_ladder.json"
    old = [{"rung": n, "split": s, "success_rate": 1.0} for n in ("spatial", "dilated") for s in ("eval", "test")]
    committed.write_text(json.dumps({"command": "python -m old", "routes": 12, "seeds": [0], "base": {}, "rows": old}))
    new = [{"rung": "dilated", "split": s, "success_rate": 2.0} for s in ("eval", "test")]
    rows = merged_rows([dict(r) for r in new], committed, routes=12, seeds=[0], base={})
    assert [(r["rung"], r["success_rate"]) for r in rows] == [("spatial", 1.0)] * 2 + [("dilated", 2.0)] * 2
    assert rows[0]["command"] == "python -m old" and rows[2]["command"] != "python -m old"
    other = merged_rows([dict(r) for r in new], committed, routes=6, seeds=[0], base={})  # other routes: not mixed
    assert {r["rung"] for r in other} == {"dilated"}
