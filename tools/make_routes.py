"""Writes carlalite_env/data/routes/routes.json: the offline-Leaderboard-lite route list (stable ids).

Counts as the offline Leaderboard (docs/reference.md §2): train T01 10, T03 20, T04 10, T06 10; test T02 6,
T04 10 (routes distinct from Town04's train routes), T05 10. Run: python tools/make_routes.py
"""
import json
from pathlib import Path

import numpy as np

from carlalite_env.world.routes import generate_routes
from carlalite_env.world.town import load_town

PLAN = [("Town01", "train", 10), ("Town03", "train", 20), ("Town04", "train", 10), ("Town06", "train", 10),
        ("Town02", "test", 6), ("Town04", "test", 10), ("Town05", "test", 10)]
OUT = Path(__file__).resolve().parents[1] / "carlalite_env" / "data" / "routes" / "routes.json"

routes, used = {}, {}
for town_name, split, n in PLAN:
    town = load_town(town_name)
    rng = np.random.default_rng(sum(map(ord, town_name + split)))  # a fixed seed per (town, split)
    got = generate_routes(town, n, rng, min_turns=2 if town_name not in ("Town06",) else 1,
                          exclude=used.get(town_name, ()))
    for k, (path, s0, s1, length) in enumerate(got):
        rid = f"{town_name}-{split}-{k:02d}"
        routes[rid] = {"town": town_name, "split": split, "lanes": [town.lanes[i].id for i in path],
                       "start_s": round(s0, 2), "goal_s": round(s1, 2), "length_m": round(length, 1)}
        used.setdefault(town_name, set()).add((path[0], path[-1]))
    print(town_name, split, n, "lengths", [round(g[3]) for g in got])
OUT.write_text(json.dumps({"version": 1, "routes": routes}, indent=1) + "\n")
print("wrote", OUT, len(routes), "routes")
