"""The compiled per-step contact test of the ego (collision.ego_contacts) against the numpy SAT reference."""
import numpy as np

from carlalite_env.world.collision import ego_contacts, obb_overlap, points_in_box
from carlalite_env.world.town import box_corners

L, W, R = 4.8, 2.0, 0.35  # ego size, walker radius [m]


def test_ego_contacts_match_the_numpy_box_and_disc_tests():
    rng = np.random.default_rng(0)
    raster = (rng.random((40, 50)) < 0.1).astype(np.uint8)  # static obstacles on a 0.5 m grid
    ox, oy = -12.0, 8.0
    n_hits = n_walk = n_static = 0
    for _ in range(400):
        px, py, yaw = rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-np.pi, np.pi)
        veh = rng.uniform(-8, 8, (12, 2))
        hd, vl, vw = rng.uniform(-np.pi, np.pi, 12), rng.uniform(3.5, 6.0, 12), rng.uniform(1.6, 2.3, 12)
        walk = rng.uniform(-6, 6, (12, 2))
        corners = box_corners(px, py, yaw, L, W)
        hv, hw, hs = ego_contacts(corners, px, py, yaw, L, W, veh, hd, vl, vw, walk, R, raster, ox, oy, 2.0)
        near = np.flatnonzero(np.sum((veh - [px, py]) ** 2, 1) < 36.0)
        ref_v = near[obb_overlap(np.broadcast_to(corners, (len(near), 4, 2)),
                                 box_corners(veh[near, 0], veh[near, 1], hd[near], vl[near], vw[near]))]
        near_w = np.flatnonzero(np.sum((walk - [px, py]) ** 2, 1) < 16.0)
        ref_w = near_w[points_in_box(walk[near_w], px, py, yaw, L, W, R)]
        probe = np.concatenate([corners, 0.5 * (corners + corners[[3, 0, 1, 2]])])
        c = np.clip(((probe[:, 0] - ox) * 2.0 + 0.5).astype(np.int64), 0, 49)
        r = np.clip(((oy - probe[:, 1]) * 2.0 + 0.5).astype(np.int64), 0, 39)
        assert hv.tolist() == ref_v.tolist() and hw.tolist() == ref_w.tolist()
        assert hs == bool(raster[r, c].any())
        n_hits, n_walk, n_static = n_hits + len(hv), n_walk + len(hw), n_static + hs
    assert n_hits > 50 and n_walk > 50 and 20 < n_static < 400  # the cases above were exercised


def test_no_agents_no_contacts():
    corners = box_corners(0.0, 0.0, 0.3, L, W)
    hv, hw, hs = ego_contacts(corners, 0.0, 0.0, 0.3, L, W, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0),
                              np.zeros((0, 2)), R, np.zeros((4, 4), np.uint8), -1.0, 1.0, 2.0)
    assert len(hv) == 0 and len(hw) == 0 and not hs


def test_npc_junction_contacts_match_the_numpy_pairs():
    from carlalite_env.world.collision import npc_junction_contacts

    rng = np.random.default_rng(1)
    found = 0
    for _ in range(200):
        n = 14
        xy, hd = rng.uniform(-7, 7, (n, 2)), rng.uniform(-np.pi, np.pi, n)
        ln, wd = rng.uniform(3.9, 5.2, n), rng.uniform(1.75, 2.05, n)
        on_conn, near_end = rng.random(n) < 0.4, rng.random(n) < 0.5
        near_end |= on_conn
        got = {tuple(p) for p in npc_junction_contacts(xy, hd, ln, wd, on_conn, near_end).tolist()}
        a_idx, b_idx = np.flatnonzero(on_conn), np.flatnonzero(near_end)
        d2 = np.sum((xy[a_idx, None] - xy[None, b_idx]) ** 2, -1)
        a, b = np.nonzero(d2 < 36.0)
        a, b = a_idx[a], b_idx[b]
        a, b = a[a != b], b[a != b]
        hit = obb_overlap(box_corners(xy[a, 0], xy[a, 1], hd[a], ln[a], wd[a]),
                          box_corners(xy[b, 0], xy[b, 1], hd[b], ln[b], wd[b])) if len(a) else np.zeros(0, bool)
        ref = {(int(min(i, j)), int(max(i, j))) for i, j in zip(a[hit], b[hit])}
        assert got == ref
        found += len(ref)
    assert found > 100
