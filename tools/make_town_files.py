"""Writes carlalite_env/data/towns/*.json: the six town layouts (the data the one builder reads).

Kept as the record of how the layouts were drawn; the JSON files are the source of truth the package ships.
Run: python tools/make_town_files.py
"""
import json
import math
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "carlalite_env" / "data" / "towns"


def arc(cx, cy, r, a0, a1, n=6):
    """Interior points of a circular arc from angle a0 to a1 [deg] (exclusive of the ends)."""
    return [[round(cx + r * math.cos(math.radians(a0 + (a1 - a0) * k / n)), 2),
             round(cy + r * math.sin(math.radians(a0 + (a1 - a0) * k / n)), 2)] for k in range(1, n)]


def road(a, b, lanes, **kw):
    return {"from": a, "to": b, "lanes": lanes, **kw}


towns = {}

# Town01: small town, one lane each way, T-junctions only (CARLA Town01's character).
towns["Town01"] = {
    "description": "Small town, one lane each way, T-junctions, traffic lights and stop signs.",
    "speed_limit": 8.33,
    "carla_busy": {"lane_km_estimate": 6.0, "vehicles": 120, "walkers": 120},
    "nodes": {
        "E": {"xy": [130, 0], "control": "signal"}, "F": {"xy": [270, 0], "control": "stop"},
        "G": {"xy": [130, 320], "control": "signal"}, "H": {"xy": [270, 320], "control": "signal"},
        "I": {"xy": [0, 160], "control": "none"}, "J": {"xy": [400, 160], "control": "stop"},
        "K": {"xy": [130, 160], "control": "signal"}, "L": {"xy": [270, 160], "control": "signal"},
    },
    "roads": [
        road("I", "E", [1, 1], via=[[0, 0]]), road("E", "F", [1, 1]), road("F", "J", [1, 1], via=[[400, 0]]),
        road("J", "H", [1, 1], via=[[400, 320]]), road("H", "G", [1, 1]), road("G", "I", [1, 1], via=[[0, 320]]),
        road("E", "K", [1, 1]), road("K", "G", [1, 1]), road("F", "L", [1, 1]), road("L", "H", [1, 1]),
        road("I", "K", [1, 1]), road("L", "J", [1, 1]),
    ],
    "scenery": {"seed": 1, "building_colors": [[168, 120, 96], [190, 170, 140], [150, 150, 160], [200, 190, 170]],
                "building_height": [5, 14], "building_density": 0.85, "tree_spacing": 16},
}

# Town02: a smaller sibling with a different layout (one lane each way, a 4-way crossing and T-junctions).
towns["Town02"] = {
    "description": "Smaller town, one lane each way, one 4-way crossing and T-junctions.",
    "speed_limit": 8.33,
    "carla_busy": {"lane_km_estimate": 3.5, "vehicles": 70, "walkers": 70},
    "nodes": {
        "P": {"xy": [110, 0], "control": "signal"}, "Q": {"xy": [110, 210], "control": "stop"},
        "R": {"xy": [0, 110], "control": "signal"}, "S": {"xy": [110, 110], "control": "signal"},
        "V": {"xy": [200, 0], "control": "none"}, "W": {"xy": [200, 210], "control": "signal"},
        "X": {"xy": [200, 110], "control": "stop"},
    },
    "roads": [
        road("R", "P", [1, 1], via=[[0, 0]]), road("P", "V", [1, 1]), road("V", "X", [1, 1]),
        road("X", "W", [1, 1]), road("W", "Q", [1, 1]), road("Q", "R", [1, 1], via=[[0, 210]]),
        road("P", "S", [1, 1]), road("S", "Q", [1, 1]), road("R", "S", [1, 1]), road("S", "X", [1, 1]),
        road("V", "W", [1, 1], via=[[290, 0], [290, 210]], bend_radius=30),
    ],
    "scenery": {"seed": 2, "building_colors": [[200, 200, 200], [160, 90, 70], [110, 100, 90], [220, 210, 180]],
                "building_height": [6, 12], "building_density": 0.9, "tree_spacing": 14},
}

# Town03: larger, two lanes each way, a roundabout, curved roads.
R = 30
towns["Town03"] = {
    "description": "Larger multi-lane town with a roundabout and curved roads.",
    "speed_limit": 8.33,
    "carla_busy": {"lane_km_estimate": 20.0, "vehicles": 70, "walkers": 70},
    "nodes": {
        "R0": {"xy": [R, 0], "control": "none", "crosswalks": False},
        "R1": {"xy": [0, R], "control": "none", "crosswalks": False},
        "R2": {"xy": [-R, 0], "control": "none", "crosswalks": False},
        "R3": {"xy": [0, -R], "control": "none", "crosswalks": False},
        "N": {"xy": [0, 150], "control": "signal"}, "E": {"xy": [150, 0], "control": "signal"},
        "S": {"xy": [0, -150], "control": "signal"}, "W": {"xy": [-150, 0], "control": "signal"},
        "E2": {"xy": [320, 0], "control": "signal"},
    },
    "roads": [
        road("R0", "R1", [1, 0], via=arc(0, 0, R, 0, 90), bend_radius=5, sidewalks=False),
        road("R1", "R2", [1, 0], via=arc(0, 0, R, 90, 180), bend_radius=5, sidewalks=False),
        road("R2", "R3", [1, 0], via=arc(0, 0, R, 180, 270), bend_radius=5, sidewalks=False),
        road("R3", "R0", [1, 0], via=arc(0, 0, R, 270, 360), bend_radius=5, sidewalks=False),
        road("R0", "E", [2, 2]), road("R1", "N", [2, 2]), road("R2", "W", [2, 2]), road("R3", "S", [2, 2]),
        road("N", "E", [2, 2], via=[[150, 150]], bend_radius=70), road("E", "S", [2, 2], via=[[150, -150]], bend_radius=70),
        road("S", "W", [2, 2], via=[[-150, -150]], bend_radius=70), road("W", "N", [2, 2], via=[[-150, 150]], bend_radius=70),
        road("E", "E2", [2, 2]),
        road("N", "E2", [2, 2], via=[[0, 270], [320, 270]], bend_radius=40),
        road("S", "E2", [2, 2], via=[[0, -270], [320, -270]], bend_radius=40),
    ],
    "scenery": {"seed": 3, "building_colors": [[120, 130, 150], [180, 180, 185], [90, 100, 120], [200, 160, 120]],
                "building_height": [10, 40], "building_density": 0.8, "tree_spacing": 20},
}

# Town04: a one-way three-lane highway loop (clockwise, exits on the right) around a small town, with ramps.
towns["Town04"] = {
    "description": "Three-lane highway loop with exit and entry ramps around a small town.",
    "speed_limit": 8.33,
    "carla_busy": {"lane_km_estimate": 30.0, "vehicles": 150, "walkers": 80},
    "nodes": {
        "D1": {"xy": [-160, 220], "control": "none", "crosswalks": False},
        "M1": {"xy": [160, 220], "control": "none", "crosswalks": False},
        "D2": {"xy": [160, -220], "control": "none", "crosswalks": False},
        "M2": {"xy": [-160, -220], "control": "none", "crosswalks": False},
        "T1": {"xy": [-110, 100], "control": "signal"}, "T5": {"xy": [0, 100], "control": "stop"},
        "T2": {"xy": [110, 100], "control": "signal"}, "T3": {"xy": [110, -100], "control": "signal"},
        "T6": {"xy": [0, -100], "control": "stop"}, "T4": {"xy": [-110, -100], "control": "signal"},
    },
    "roads": [
        road("D1", "M1", [3, 0], speed_limit=16.7, sidewalks=False),
        road("M1", "D2", [3, 0], via=[[360, 220], [360, -220]], bend_radius=110, speed_limit=16.7, sidewalks=False),
        road("D2", "M2", [3, 0], speed_limit=16.7, sidewalks=False),
        road("M2", "D1", [3, 0], via=[[-360, -220], [-360, 220]], bend_radius=110, speed_limit=16.7, sidewalks=False),
        road("D1", "T1", [1, 0], via=[[-125, 200], [-110, 175]], bend_radius=25, sidewalks=False),
        road("T2", "M1", [1, 0], via=[[110, 175], [125, 200]], bend_radius=25, sidewalks=False),
        road("D2", "T3", [1, 0], via=[[125, -200], [110, -175]], bend_radius=25, sidewalks=False),
        road("T4", "M2", [1, 0], via=[[-110, -175], [-125, -200]], bend_radius=25, sidewalks=False),
        road("T1", "T5", [1, 1]), road("T5", "T2", [1, 1]), road("T2", "T3", [1, 1]),
        road("T3", "T6", [1, 1]), road("T6", "T4", [1, 1]), road("T4", "T1", [1, 1]), road("T5", "T6", [1, 1]),
    ],
    "scenery": {"seed": 4, "building_colors": [[210, 200, 180], [170, 150, 130], [140, 160, 140]],
                "building_height": [4, 10], "building_density": 0.6, "tree_spacing": 10},
}

# Town05: a 3x3 multi-lane grid (two lanes each way) with a three-lane expressway along its north side.
g = {f"G{i}{j}": {"xy": [160 * i, 160 * j], "control": "signal" if (i + j) % 2 == 0 else "stop"}
     for i in range(3) for j in range(3)}
g["G11"]["control"] = "signal"
roads5 = []
for i in range(3):
    for j in range(3):
        if i < 2:
            roads5.append(road(f"G{i}{j}", f"G{i+1}{j}", [2, 2]))
        if j < 2:
            roads5.append(road(f"G{i}{j}", f"G{i}{j+1}", [2, 2]))
g["X0"] = {"xy": [-60, 420], "control": "none", "crosswalks": False}
g["X1"] = {"xy": [380, 420], "control": "none", "crosswalks": False}
roads5 += [road("X0", "X1", [3, 3], speed_limit=16.7, sidewalks=False),
           road("G02", "X0", [2, 2], via=[[-60, 320]], bend_radius=50),
           road("G22", "X1", [2, 2], via=[[380, 320]], bend_radius=50)]
towns["Town05"] = {
    "description": "Multi-lane grid (two lanes each way) with a three-lane expressway on its north side.",
    "speed_limit": 8.33, "carla_busy": {"lane_km_estimate": 22.0, "vehicles": 120, "walkers": 120},
    "nodes": g, "roads": roads5,
    "scenery": {"seed": 5, "building_colors": [[100, 110, 130], [190, 190, 195], [150, 130, 120], [80, 90, 95]],
                "building_height": [12, 45], "building_density": 0.9, "tree_spacing": 22},
}

# Town06: long four-lane one-way highway loop (clockwise) with exits and entries to a local two-way road.
towns["Town06"] = {
    "description": "Long four-lane highway loop with entries and exits to a local road.",
    "speed_limit": 8.33, "carla_busy": {"lane_km_estimate": 30.0, "vehicles": 120, "walkers": 80},
    "nodes": {
        "D1": {"xy": [-420, 110], "control": "none", "crosswalks": False},
        "M1": {"xy": [-60, 110], "control": "none", "crosswalks": False},
        "D2": {"xy": [60, 110], "control": "none", "crosswalks": False},
        "M2": {"xy": [420, 110], "control": "none", "crosswalks": False},
        "D3": {"xy": [420, -110], "control": "none", "crosswalks": False},
        "M3": {"xy": [-420, -110], "control": "none", "crosswalks": False},
        "A": {"xy": [-360, 0], "control": "signal"}, "B": {"xy": [-60, 0], "control": "stop"},
        "C": {"xy": [60, 0], "control": "signal"}, "Dn": {"xy": [360, 0], "control": "signal"},
    },
    "roads": [
        road("D1", "M1", [4, 0], speed_limit=16.7, sidewalks=False),
        road("M1", "D2", [4, 0], speed_limit=16.7, sidewalks=False),
        road("D2", "M2", [4, 0], speed_limit=16.7, sidewalks=False),
        road("M2", "D3", [4, 0], via=[[640, 110], [640, -110]], bend_radius=100, speed_limit=16.7, sidewalks=False),
        road("D3", "M3", [4, 0], speed_limit=16.7, sidewalks=False),
        road("M3", "D1", [4, 0], via=[[-640, -110], [-640, 110]], bend_radius=100, speed_limit=16.7, sidewalks=False),
        road("D1", "A", [1, 0], via=[[-390, 90], [-360, 60]], bend_radius=20, sidewalks=False),
        road("B", "M1", [1, 0], via=[[-60, 60], [-80, 90]], bend_radius=20, sidewalks=False),
        road("D2", "C", [1, 0], via=[[80, 90], [60, 60]], bend_radius=20, sidewalks=False),
        road("Dn", "M2", [1, 0], via=[[360, 60], [390, 90]], bend_radius=20, sidewalks=False),
        road("D3", "Dn", [1, 0], via=[[390, -90], [360, -60]], bend_radius=20, sidewalks=False),
        road("A", "M3", [1, 0], via=[[-360, -60], [-390, -90]], bend_radius=20, sidewalks=False),
        road("A", "B", [1, 1]), road("B", "C", [1, 1]), road("C", "Dn", [1, 1]),
    ],
    "scenery": {"seed": 6, "building_colors": [[200, 190, 160], [150, 170, 190], [120, 120, 120]],
                "building_height": [5, 16], "building_density": 0.5, "tree_spacing": 12},
}

# carla_busy: the offline Leaderboard's busy vehicle/walker counts on the CARLA map (docs/reference.md §2) and an
# estimate of that map's total driving-lane length [km] (from its extent and lane counts, not measured); busy
# traffic here keeps CARLA's vehicles per lane-km.
OUT.mkdir(parents=True, exist_ok=True)
for name, t in towns.items():
    t = {"name": name, "lane_width": 3.5, "sidewalk_width": 3.0, **t}
    (OUT / f"{name}.json").write_text(json.dumps(t, indent=1) + "\n")
    print("wrote", OUT / f"{name}.json")
