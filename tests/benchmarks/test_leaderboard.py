"""benchmarks.leaderboard: run folders, resume after a stop (the same tables as one uninterrupted run), route
subsets spread over the towns, the CLI."""
import json

import pytest

from benchmarks.evaluation import comparable
from benchmarks.leaderboard import LeaderboardOptions, parse_options, run_leaderboard, stratified_routes
from carlalite_env.world.routes import all_routes


def options(out, **kw):
    # 2 routes x 2 seeds of one split, 30 steps each, in this process: a few seconds
    base = dict(agent="autopilot", splits=("test",), seeds=(0, 1), routes=2, max_episode_steps=30, workers=0,
                out=str(out), name="lb")
    return LeaderboardOptions(**(base | kw))


def table(md_path):
    return [ln for ln in md_path.read_text().splitlines() if ln.startswith("| test")]


def episode_rows(folder):
    lines = (folder / "lb.episodes.jsonl").read_text().splitlines()[1:]
    return sorted((comparable(json.loads(x)) for x in lines), key=lambda r: (r["route"], r["seed"]))


def test_a_stopped_run_resumes_to_the_tables_of_an_uninterrupted_one(tmp_path):
    whole = run_leaderboard(options(tmp_path / "whole"), log=lambda s: None)
    part = tmp_path / "part"
    assert run_leaderboard(options(part, max_episodes=1), log=lambda s: None) is None  # stopped: no tables yet
    log = part / "lb.episodes.jsonl"
    assert len(log.read_text().splitlines()) == 2  # header + the one episode, written as it finished
    assert not (part / "lb.json").exists()
    with open(log, "a") as f:
        f.write('{"split": "test", "route": "Town0')  # a kill in the middle of writing a row
    said = []
    resumed = run_leaderboard(options(part), log=said.append)
    assert any("1 of 4 episodes already done" in s for s in said)
    assert resumed["summary"] == whole["summary"] and resumed["routes"] == whole["routes"]
    assert table(part / "lb.md") == table(tmp_path / "whole" / "lb.md")
    assert episode_rows(part) == episode_rows(tmp_path / "whole")
    # rerunning a finished run runs nothing and writes the same summary
    again = run_leaderboard(options(part), log=said.append)
    assert again["summary"] == whole["summary"] and any("4 of 4" in s for s in said)


def test_a_run_folder_refuses_episodes_of_another_run(tmp_path):
    run_leaderboard(options(tmp_path, seeds=(0,), routes=1, max_episode_steps=5), log=lambda s: None)
    with pytest.raises(ValueError, match="another run"):
        run_leaderboard(options(tmp_path, seeds=(0,), routes=1, max_episode_steps=6), log=lambda s: None)


def test_route_subsets_spread_over_the_towns_in_proportion():
    for split, n, want in (("train", 4, {"Town01": 1, "Town03": 1, "Town04": 1, "Town06": 1}),
                           ("train", 10, {"Town01": 2, "Town03": 4, "Town04": 2, "Town06": 2}),
                           ("test", 3, {"Town02": 1, "Town04": 1, "Town05": 1}),
                           ("test", 13, {"Town02": 3, "Town04": 5, "Town05": 5})):
        ids = stratified_routes(split, n)
        towns = [all_routes()[r].town for r in ids]
        assert {t: towns.count(t) for t in set(towns)} == want, (split, n)
        assert stratified_routes(split, n) == ids  # deterministic
        assert set(ids) <= set(stratified_routes(split, n + 1))  # a larger subset keeps the smaller one
    assert len(stratified_routes("test", 1000)) == 26


def test_cli_options_and_bad_input():
    opts = parse_options(["--agent", "cilrs:x.pt", "--splits", "eval", "test", "--seeds", "3", "4", "--routes", "6",
                          "--episodes-per-worker", "4"])
    assert opts.splits == ("eval", "test") and opts.seeds == (3, 4) and opts.routes == 6
    assert opts.episodes_per_worker == 4 and str(opts.out_dir) == "runs/leaderboard/leaderboard_cilrs"
    assert LeaderboardOptions(agent="coach").out_dir.name == "results"  # the documented commands' folder
    with pytest.raises(ValueError, match="valid"):
        LeaderboardOptions(splits=("val",))
    with pytest.raises(ValueError, match="busy"):
        LeaderboardOptions(traffic="heavy")


def test_a_routes_file_is_scored_in_a_row_of_its_own_beside_the_benchmark(tmp_path):
    from pathlib import Path

    example = Path(__file__).resolve().parents[2] / "examples" / "routes" / "my_routes.json"
    payload = run_leaderboard(options(tmp_path, seeds=(0,), routes=1, routes_file=str(example)), log=lambda s: None)
    assert list(payload["summary"]) == ["test", "my_routes.json"]
    assert payload["summary"]["test"]["routes"]["mean"] == 1 and payload["summary"]["my_routes.json"]["routes"]["mean"] == 4
    rows = {r["route"]: r for r in episode_rows(tmp_path)}
    assert rows["Town02-held-out"]["weather"] == "WetSunset" and rows["Town01-left-right"]["split"] == "train"
    md = (tmp_path / "lb.md").read_text()
    assert "| my_routes.json (routes file" in md and "4 routes of" in md
    with pytest.raises(ValueError, match="holds episodes of another run"):  # a resumed run drives the same file
        run_leaderboard(options(tmp_path, seeds=(0,), routes=1), log=lambda s: None)
