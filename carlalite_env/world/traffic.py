"""NPC vehicles, vectorised over all of them: IDM car following on lane polylines, random routes, junction
reservation (conflicting connectors, traffic lights, stop signs, room on the exit), yielding to walkers.

Every NPC lives at (lane, s) on a lane polyline; one compiled (numba) pass per step finds leaders (a sort by lane
and arc length), applies IDM (Treiber et al. 2000) against the leader or the nearest virtual obstacle (stop
line, occupied crossing), and integrates; a second one runs the junction gate. Only vehicles that reach a lane
end or are respawned go through Python.
The ego can be inserted as a pseudo-vehicle so that NPCs follow and yield to it.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .town import Town, box_corners

IDM_A = 2.0  # [m/s2] maximum acceleration
IDM_B = 3.0  # [m/s2] comfortable deceleration
IDM_T = 1.2  # [s] desired time headway
IDM_S0 = 2.5  # [m] jam distance
IDM_DELTA = 4.0
MAX_DECEL = 9.0  # [m/s2] emergency braking limit
GATE_EXTRA = 12.0  # [m] a vehicle asks for its junction slot this far beyond its braking distance
LOOKAHEAD = 60.0  # [m] no leader beyond this
SIBLING_M = 8.0  # [m] a vehicle this far into a connector blocks the entries of its sibling connectors
STUCK_RESPAWN_S = 60.0  # [s] a vehicle stopped this long, away from the ego, is moved elsewhere
RESPAWN_MIN_DIST = 80.0  # [m] respawns and initial spawns stay this far from the ego (no pop-in in view)
N_PAINTS = 10  # each NPC draws a paint id in [0, N_PAINTS); the renderers own the colours (camera scene.py)


@njit(cache=True, nogil=True)
def _idm_step(lane, s, v, length, free, next_lane, granted, e_lane, e_s, e_v, e_len, lane_len, n_lanes,
              conn_exit, succ_mat, enters_junction, stop_s, blocked_lane, blocked_s, dt):
    """Leaders, virtual obstacles and the IDM update of every NPC in one compiled pass (numpy needed ~40 small
    array ops for it). The ego (e_lane >= 0) is a pseudo-vehicle that NPCs follow. free: IDM's free-road term.

    Per NPC returns: acceleration, new speed, new arc length, distance driven, whether it has a same-lane leader,
    distance of its front to its lane's stop line; the leader index of every vehicle (NPCs, then the ego), and the
    NPCs that touch a same-lane NPC leader (rear-end contacts)."""
    n = len(lane)
    N = n + 1 if e_lane >= 0 else n
    lanes, ss, vv, ll = np.empty(N, np.int64), np.empty(N), np.empty(N), np.empty(N)
    lanes[:n], ss[:n], vv[:n], ll[:n] = lane, s, v, length
    if N > n:
        lanes[n], ss[n], vv[n], ll[n] = e_lane, e_s, e_v, e_len
    # sort everyone by lane, then arc length (two stable passes: np.lexsort((ss, lanes)))
    o1 = np.argsort(ss, kind="mergesort")
    order = o1[np.argsort(lanes[o1], kind="mergesort")]
    leader = np.full(N, -1, np.int64)
    first_on = np.full(n_lanes, -1, np.int64)
    for k in range(N):
        if k + 1 < N and lanes[order[k + 1]] == lanes[order[k]]:
            leader[order[k]] = order[k + 1]
        if k == 0 or lanes[order[k]] != lanes[order[k - 1]]:
            first_on[lanes[order[k]]] = order[k]
    acc, v_new, s_new, ds = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    has, dist_line = np.empty(n, np.bool_), np.empty(n)
    touch = []
    for i in range(n):
        li = lane[i]
        gap, dv = np.inf, 0.0
        has[i] = leader[i] >= 0
        if has[i]:
            j = leader[i]
            gap = ss[j] - s[i] - 0.5 * (ll[j] + length[i])
            dv = v[i] - vv[j]
            if gap < 0.0 and j < n:
                touch.append(i)
        else:
            # leader on the next lane (and, through a connector, on the lane after it)
            nl = next_lane[i]
            j = first_on[nl]
            rem = lane_len[li] - s[i]
            g1, d1 = np.inf, 0.0
            if j >= 0:
                g1 = rem + ss[j] - 0.5 * (ll[j] + length[i])
                d1 = v[i] - vv[j]
            nn = conn_exit[nl]
            j2 = first_on[nn] if (j < 0 and nn >= 0) else -1
            g2, d2 = np.inf, 0.0
            if j2 >= 0:
                g2 = rem + lane_len[nl] + ss[j2] - 0.5 * (ll[j2] + length[i])
                d2 = v[i] - vv[j2]
            gap = min(g1, g2)
            dv = d1 if g1 <= g2 else d2
            # vehicles in the first metres of a sibling connector
            fsk, jk = np.inf, -1
            for c in range(succ_mat.shape[1]):
                sib = succ_mat[li, c]
                if sib >= 0 and first_on[sib] >= 0:
                    f = ss[first_on[sib]]
                    if f < SIBLING_M and f < fsk:
                        fsk, jk = f, first_on[sib]
            if jk >= 0:
                g3 = rem + fsk - 0.5 * (ll[jk] + length[i])
                if g3 < gap:
                    gap, dv = g3, v[i] - vv[jk]
        if gap > LOOKAHEAD:
            gap, dv = np.inf, 0.0
        # virtual obstacles: the stop line of a junction not yet granted
        dist_line[i] = stop_s[li] - s[i] - 0.5 * length[i]
        if enters_junction[li] and not granted[i]:
            g_stop = lane_len[li] - s[i] - 0.5 * length[i] if dist_line[i] < -1.0 else dist_line[i]
            if g_stop < gap:
                gap, dv = g_stop, v[i]
        # occupied crossings (walkers): an obstacle 1.5 m before the crossing on this or the next lane
        g = np.inf
        for b in range(len(blocked_lane)):
            if blocked_lane[b] == li:
                g_same = blocked_s[b] - 1.5 - s[i] - 0.5 * length[i]
                if g_same > -1.0:
                    g = min(g, g_same)
            if blocked_lane[b] == next_lane[i]:
                g = min(g, (lane_len[li] - s[i]) + blocked_s[b] - 1.5 - 0.5 * length[i])
        if g < gap:
            gap, dv = g, v[i]
        # IDM (Treiber et al. 2000); free: 1 - (v / v0) ** delta, per NPC
        s_star = IDM_S0 + max(v[i] * IDM_T + v[i] * dv / (2 * np.sqrt(IDM_A * IDM_B)), 0.0)
        inter = (s_star / max(gap, 0.1)) ** 2 if np.isfinite(gap) else 0.0
        acc[i] = min(max(IDM_A * (free[i] - inter), -MAX_DECEL), IDM_A)
        v_new[i] = max(v[i] + acc[i] * dt, 0.0)
        ds[i] = 0.5 * (v[i] + v_new[i]) * dt
        s_new[i] = s[i] + ds[i]
    return acc, v_new, s_new, ds, has, dist_line, leader, np.array(touch, np.int64)


@njit(cache=True, nogil=True)
def _gate_pass(lane, s, v, length, next_lane, granted, stopped_at_line, occ, has_leader, dist_line, light_state, ego_c,
               ego_s, enters_junction, is_connector, light_of_lane, is_stop, connector_of_lane, conflict, conn_exit,
               pred_start, pred_lanes):
    """Junction reservation, in place on granted, stopped_at_line and occ: the front vehicle of each approach
    asks for its connector once within braking distance + GATE_EXTRA of the line, and gets it when its light
    allows (or it has stopped at a stop sign), no conflicting connector is occupied (nor the ego's), and its exit
    lane has room beyond what is queued for it. Grants are revoked at a light that turns while the vehicle can
    still stop comfortably. ego_c: the ego's connector (-1: none), ego_s its arc length on it."""
    n = len(lane)
    cand = []
    for i in range(n):
        # stop signs: remember a full stop at the line
        if dist_line[i] < 3.0 and dist_line[i] > -1.0 and v[i] < 0.1:
            stopped_at_line[i] = True
        if (enters_junction[lane[i]] and not granted[i] and not has_leader[i]
                and dist_line[i] < v[i] * v[i] / (2 * IDM_B) + GATE_EXTRA):
            cand.append(i)
    for i in range(n):
        if granted[i] and not is_connector[lane[i]]:
            k = light_of_lane[lane[i]]
            if k >= 0 and light_state[k] != 0 and dist_line[i] > v[i] * v[i] / (2 * IDM_B) + 2.0:
                granted[i] = False
                occ[connector_of_lane[next_lane[i]]] -= 1
    for i in cand:
        li = lane[i]
        k = light_of_lane[li]
        if k >= 0:
            st = light_state[k]
            if st == 2 or (st == 1 and dist_line[i] > v[i] * v[i] / (2 * MAX_DECEL * 0.5) + 1.0):
                continue
        elif is_stop[li] and not stopped_at_line[i]:
            continue
        nxt = next_lane[i]
        c = connector_of_lane[nxt]
        blocked = ego_c >= 0 and conflict[c, ego_c]
        for o in range(len(occ)):
            if conflict[c, o] and occ[o] > 0:
                blocked = True
        if blocked or (ego_c >= 0 and ego_c == c and ego_s < 3.0):
            continue
        ex = conn_exit[nxt]
        room = np.inf
        for j in range(n):
            if lane[j] == ex:
                room = min(room, s[j] - 0.5 * length[j])
        queued = 0
        for q in range(pred_start[ex], pred_start[ex + 1]):
            queued += occ[connector_of_lane[pred_lanes[q]]]
        if room - queued * 7.0 < length[i] + 3.0:
            continue
        granted[i] = True
        occ[c] += 1


class Traffic:
    def __init__(self, town: Town):
        self.town = town
        t = town
        L = t.n_lanes
        self.conn_exit = np.full(L, -1, np.int64)  # connector -> its single exit lane
        for ln in t.lanes:
            if ln.kind == "connector":
                self.conn_exit[ln.index] = ln.successors[0]
        # siblings: connectors that leave the same lane share their first metres, so a vehicle just inside one of
        # them is in the way of a vehicle entering any other
        width = max(len(x) for x in t.successors)
        self.succ_mat = np.full((L, width), -1, np.int64)
        for li, succ in enumerate(t.successors):
            self.succ_mat[li, :len(succ)] = succ
        self.lane_is_stop = np.array([ln.control == "stop" for ln in t.lanes], bool)
        # each lane's predecessors, packed: pred_lanes[pred_start[l]:pred_start[l + 1]]
        self.pred_start = np.cumsum([0] + [len(ln.predecessors) for ln in t.lanes]).astype(np.int64)
        self.pred_lanes = np.array([p for ln in t.lanes for p in ln.predecessors], np.int64)
        self.n = 0

    # ------------------------------------------------------------------ spawn
    def reset(self, rng: np.random.Generator, n: int, ego_xy=None):
        t = self.town
        self.rng = rng
        road = np.flatnonzero(~t.lane_is_connector)
        w = t.lane_length[road]
        lane, s = [], []
        spacing = 12.0
        taken: dict[int, list] = {}
        tries = 0
        while len(lane) < n and tries < 50 * max(n, 1):
            tries += 1
            li = int(rng.choice(road, p=w / w.sum()))
            si = float(rng.uniform(3.0, max(t.lane_length[li] - 8.0, 3.5)))
            if any(abs(si - o) < spacing for o in taken.get(li, [])):
                continue
            if ego_xy is not None:
                p, _ = t.polylines.interpolate(np.array([li]), np.array([si]))
                if np.linalg.norm(p[0] - ego_xy) < 25.0:
                    continue
            taken.setdefault(li, []).append(si)
            lane.append(li), s.append(si)
        self.n = len(lane)
        self.lane = np.array(lane, np.int64)
        self.s = np.array(s, float)
        self.v0 = t.lane_speed_limit[self.lane] * rng.uniform(0.75, 1.0, self.n)  # desired speed per driver
        self.speed_factor = self.v0 / t.lane_speed_limit[self.lane]
        self.v = self.v0 * rng.uniform(0.3, 0.8, self.n)
        self.length = rng.uniform(3.9, 5.2, self.n)
        self.width = rng.uniform(1.75, 2.05, self.n)
        self.paint = rng.integers(0, N_PAINTS, self.n)  # per vehicle: which of the renderers' paints
        self.next_lane = np.array([self._pick_next(li) for li in self.lane], np.int64)
        self.granted = np.zeros(self.n, bool)
        self.stopped_at_line = np.zeros(self.n, bool)
        self.stuck_time = np.zeros(self.n)
        self.occ = np.zeros(len(t.connector_ids), np.int64)  # vehicles on or cleared for each connector
        self.accel = np.zeros(self.n)
        self.distance_m = 0.0  # [m] driven by all NPCs this episode (collision rates per NPC-km)
        self.rear_end_pairs: set = set()
        self.update_pose()

    def add_vehicle(self, lane: int, s: float, v: float = 0.0, v0: float | None = None, length: float = 4.5,
                    width: float = 1.9) -> int:
        """Place one more NPC (scenario set-up and tests); v0 = 0 keeps it parked. Returns its index."""
        t = self.town
        limit = t.lane_speed_limit[lane]
        v0 = limit if v0 is None else v0
        self.lane = np.append(self.lane, lane)
        self.s = np.append(self.s, s)
        self.v = np.append(self.v, v)
        self.v0 = np.append(self.v0, v0)
        self.speed_factor = np.append(self.speed_factor, v0 / limit)
        self.length = np.append(self.length, length)
        self.width = np.append(self.width, width)
        self.paint = np.append(self.paint, 0)
        self.next_lane = np.append(self.next_lane, self._pick_next(lane))
        self.granted = np.append(self.granted, False)
        self.stopped_at_line = np.append(self.stopped_at_line, False)
        self.stuck_time = np.append(self.stuck_time, 0.0)
        self.accel = np.append(self.accel, 0.0)
        self.n += 1
        self.update_pose()
        return self.n - 1

    def connectors_taken(self) -> np.ndarray:
        """(number of junction connectors,) bool: an NPC is on the connector or has been cleared to enter it (the
        junction gate's reservations; a privileged driver yields to them)."""
        return self.occ > 0

    def _pick_next(self, li):
        succ = self.town.successors[li]
        return int(succ[0] if len(succ) == 1 else succ[self.rng.integers(len(succ))])

    def update_pose(self):
        if self.n:
            self.xy, self.heading = self.town.polylines.interpolate(self.lane, self.s)
        else:
            self.xy, self.heading = np.zeros((0, 2)), np.zeros(0)

    # ------------------------------------------------------------------- step
    def step(self, dt: float, light_state: np.ndarray, blocked_lane: np.ndarray, blocked_s: np.ndarray,
             ego=None):
        """Advance all NPCs by dt.

        light_state: per town light (0 green, 1 yellow, 2 red). blocked_lane/blocked_s: crossing points that
        walkers occupy. ego: None or dict(lane, s, v, length, connector) for the ego as a pseudo-vehicle.
        """
        t = self.town
        n = self.n
        if n == 0:
            self.rear_end_pairs = set()
            return
        lane_len = t.lane_length
        e_lane, e_s, e_v, e_len = (-1, 0.0, 0.0, 0.0) if ego is None else (ego["lane"], ego["s"], ego["v"], ego["length"])
        if len(blocked_lane) == 0:
            blocked_lane, blocked_s = np.zeros(0, np.int64), np.zeros(0)
        # IDM's free-road term stays in numpy: its ** 4 (SVML's pow) and libm's differ in the last bit
        free = 1.0 - (self.v / np.maximum(t.lane_speed_limit[self.lane] * self.speed_factor, 0.1)) ** IDM_DELTA
        acc, v_new, s_new, ds, has, dist_line, leader, touch = _idm_step(
            self.lane, self.s, self.v, self.length, free, self.next_lane, self.granted,
            int(e_lane), float(e_s), float(e_v), float(e_len), lane_len, t.n_lanes, self.conn_exit, self.succ_mat,
            t.lane_enters_junction, t.lane_stop_s, np.asarray(blocked_lane, np.int64),
            np.asarray(blocked_s, np.float64), dt)
        # touching the same-lane leader already: a rear-end contact (reported by the world as NPC-NPC)
        self.rear_end_pairs = {(int(min(i, leader[i])), int(max(i, leader[i]))) for i in touch.tolist()}
        self.accel = acc
        self.v = v_new
        self.s = s_new
        self.distance_m += float(ds.sum())

        # ---- junction gate: the front vehicle of each approach asks for its connector
        self._gate(light_state, ego, has, dist_line)

        # ---- lane ends
        over = np.flatnonzero(self.s >= lane_len[self.lane])
        for i in over:
            self._advance(i)

        # ---- stuck vehicles far from the ego are moved (CARLA's traffic manager respawns them too)
        stopped = self.v < 0.1
        self.stuck_time = np.where(stopped, self.stuck_time + dt, 0.0)
        self.update_pose()
        if ego is not None and np.any(self.stuck_time > STUCK_RESPAWN_S):
            for i in np.flatnonzero(self.stuck_time > STUCK_RESPAWN_S):
                if np.linalg.norm(self.xy[i] - ego["xy"]) > RESPAWN_MIN_DIST:
                    self._respawn(i, ego["xy"])
            self.update_pose()

    def _gate(self, light_state, ego, has_same_lane_leader, dist_line):
        t = self.town
        ego_c = ego["connector"] if ego is not None else -1
        _gate_pass(self.lane, self.s, self.v, self.length, self.next_lane, self.granted, self.stopped_at_line, self.occ,
              has_same_lane_leader, dist_line, np.asarray(light_state, np.int64), int(ego_c),
              float(ego["s"]) if ego is not None else np.inf, t.lane_enters_junction, t.lane_is_connector,
              t.light_of_lane, self.lane_is_stop, t.connector_of_lane, t.conflict, self.conn_exit, self.pred_start,
              self.pred_lanes)

    def _advance(self, i):
        t = self.town
        while self.s[i] >= t.lane_length[self.lane[i]]:
            old = self.lane[i]
            self.s[i] -= t.lane_length[old]
            new = self.next_lane[i]
            if t.lane_is_connector[old]:
                c = t.connector_of_lane[old]
                self.occ[c] = max(self.occ[c] - 1, 0)
                self.granted[i] = False
            elif t.lane_is_connector[new] and not self.granted[i]:
                self.occ[t.connector_of_lane[new]] += 1  # forced through (e.g. pushed over the line)
            self.lane[i] = new
            self.next_lane[i] = self._pick_next(new)
            self.stopped_at_line[i] = False

    def _respawn(self, i, ego_xy):
        t = self.town
        if t.lane_is_connector[self.lane[i]] or self.granted[i]:
            c = t.connector_of_lane[self.lane[i]] if t.lane_is_connector[self.lane[i]] else t.connector_of_lane[self.next_lane[i]]
            self.occ[c] = max(self.occ[c] - 1, 0)
        road = np.flatnonzero(~t.lane_is_connector)
        for _ in range(50):
            li = int(self.rng.choice(road))
            si = float(self.rng.uniform(3.0, max(t.lane_length[li] - 8.0, 3.5)))
            p, _ = t.polylines.interpolate(np.array([li]), np.array([si]))
            if np.linalg.norm(p[0] - ego_xy) < RESPAWN_MIN_DIST:
                continue
            on = self.lane == li
            if np.any(np.abs(self.s[on] - si) < 12.0):
                continue
            self.lane[i], self.s[i], self.v[i] = li, si, 0.0
            self.next_lane[i] = self._pick_next(li)
            self.granted[i] = self.stopped_at_line[i] = False
            self.stuck_time[i] = 0.0
            return

    # -------------------------------------------------------------- geometry
    def boxes(self) -> np.ndarray:
        """(N, 5): x, y, yaw, length, width."""
        return np.column_stack([self.xy, self.heading, self.length, self.width])

    def corners(self, idx=None) -> np.ndarray:
        """(N, 4, 2) box corners of the vehicles idx (all by default)."""
        idx = np.arange(self.n) if idx is None else np.asarray(idx)
        return box_corners(self.xy[idx, 0], self.xy[idx, 1], self.heading[idx], self.length[idx], self.width[idx])
