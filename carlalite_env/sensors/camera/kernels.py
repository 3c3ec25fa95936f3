"""The camera's compiled per-frame work (numba) and every layout and constant it compiles in.

numba reads a module-level int or array as a compile-time constant, and its on-disk cache (cache=True) is
invalidated only by a change of the file that defines the function, not of a module it imports (numba's
"Notes on Caching"; numba PRs #8396/#9563 would extend it and are not merged). So what a kernel here compiles in
is defined here, and the other camera modules import it from here:
- the view: NEAR, HAZE_START, MAX_DISTANCE, WINDOW_MAX_M, SHIFT;
- object kinds K_*, the box corner order (CORNER_X/Y/Z) and its faces (FACES);
- the dynamic objects' point templates (OWNER_PTS points per owner, three boxes each) and the agent table built
  from them (agent_table, columns A_*);
- the box rows F the painter reads (columns F_*).
"""
from __future__ import annotations

import numpy as np
from numba import njit

MAX_DISTANCE = 90.0  # [m] objects beyond this are not drawn (fully hazed there)
HAZE_START = 25.0  # [m] haze begins here and is complete at MAX_DISTANCE
NEAR = 0.2  # [m] near clipping plane
WINDOW_MAX_M = 50.0  # [m] building windows drawn up to this distance
SHIFT = 4  # sub-pixel bits for cv2 drawing

# object kinds
K_BUILDING, K_TREE, K_POLE, K_VEHICLE, K_CABIN, K_WHEELS, K_WALKER, K_LIGHT_POLE, K_LIGHT_HEAD, K_SIGN_POLE = range(10)

# box corners: bottom 0..3 then top 4..7, each counter-clockwise from front-left (+x,+y) as town.box_corners
CORNER_X = np.array([0.5, -0.5, -0.5, 0.5] * 2)
CORNER_Y = np.array([0.5, 0.5, -0.5, -0.5] * 2)
CORNER_Z = np.array([0, 0, 0, 0, 1, 1, 1, 1], float)
BOX_PTS = 8
FACES = np.array([[0, 3, 7, 4], [1, 5, 6, 2], [0, 4, 5, 1], [3, 2, 6, 7], [4, 7, 6, 5]])  # front back left right top
SHADE_BINS = 1024  # moving boxes are shaded by their yaw's bin of a table (scene.SHADE_LUT)

# a box's row F (static boxes: CameraSensor._static_view; agents' boxes: _agents_in_view): half length, half
# width, top [m], the shade of its 5 faces (FACES order), their colours (5 x RGB, shaded and graded)
F_HALF_L, F_HALF_W, F_TOP, F_SHADE, F_COL = 0, 1, 2, 3, 8
F_COLS = F_COL + 15


# dynamic objects as point templates in their owner's frame, x = ax * length + bx, y = ay * width + by, z; one
# row per owner type (0 a vehicle: wheels, body, cabin and its two rear lights; 1 a walker: legs, torso, head)
def _owner_templates():
    def boxes(spec):  # [(length a, b, centre x a), (width a, b), (z0, z1)] per box -> columns of its 8 corners
        cols = [[], [], [], [], []]
        for (la, lb, cxa), (wa, wb), (z0, z1) in spec:
            for col, v in zip(cols, (CORNER_X * la + cxa, CORNER_X * lb, CORNER_Y * wa, CORNER_Y * wb,
                                     z0 + CORNER_Z * (z1 - z0))):
                col.extend(v)
        return cols
    veh = boxes([((1.0, -0.5, 0.0), (1.0, -0.15), (0.0, 0.35)),  # wheels
                 ((1.0, 0.0, 0.0), (1.0, 0.0), (0.3, 0.95)),  # body
                 ((0.52, 0.0, -0.08), (0.9, 0.0), (0.95, 1.5))])  # cabin, a little back
    off = [0.08, 0.45, 0.45, 0.08]
    for sgn in (1, -1):  # rear lights 0.02 m behind the back face, inset from the sides
        for col, v in zip(veh, ([-0.5] * 4, [-0.02] * 4, [0.5 * sgn] * 4, [-sgn * o for o in off],
                                [0.72, 0.72, 0.86, 0.86])):
            col.extend(v)
    wlk = boxes([((0.0, 0.26, 0.0), (0.0, 0.40), (0.0, 0.85)), ((0.0, 0.28, 0.0), (0.0, 0.48), (0.85, 1.5)),
                 ((0.0, 0.22, 0.0), (0.0, 0.20), (1.52, 1.75))])
    for col in wlk:  # padded to the vehicle's 32 points
        col.extend([col[-1]] * 8)
    return np.array([veh, wlk]).transpose(1, 0, 2)  # (5: ax bx ay by z, 2 types, 32)


OWNER_PTS = 32  # per owner: 3 boxes' corners (BOX_PTS each), then a vehicle's two rear-light quads
OWNER_BOXES = 3
REAR_LIGHT_PTS = OWNER_BOXES * BOX_PTS  # the first rear-light point of a vehicle
TPL = _owner_templates()
TPL_CX = np.array([[0.0, 0.0, -0.08], [0.0, 0.0, 0.0]])  # box centres along the owner [x length]
TPL_HL = np.array([[[0.5, 0.5, 0.26], [-0.25, 0.0, 0.0]], [[0.0] * 3, [0.13, 0.14, 0.11]]])  # a * length + b
TPL_HW = np.array([[[0.5, 0.5, 0.45], [-0.075, 0.0, 0.0]], [[0.0] * 3, [0.20, 0.24, 0.10]]])  # a * width + b
TPL_TOP = np.array([[0.35, 0.95, 1.5], [0.85, 1.5, 1.75]])
TPL_KIND = np.array([[K_WHEELS, K_VEHICLE, K_CABIN], [K_WALKER] * 3])
# per-face base colour of an owner's boxes: a * the box's colour + b (a car's cabin sides are glass)
TPL_COL_A = np.ones((2, 3, 5, 1))
TPL_COL_A[0, 2, :4] = 0.2
TPL_COL_B = np.zeros((2, 3, 5, 3))
TPL_COL_B[0, 2, :4] = 0.8 * np.array([52.0, 66.0, 80.0])

# the agent table's columns (agent_table builds it, _agents_in_view reads it): template points as complex x + iy
# interleaved (2 x 32), their z (32), per box half length, half width, top (3 x 3), box centre along the owner
# (3), base face colours (3 x 15), kinds (3), owner type; the in-view test terms
A_XY = 0
A_Z = A_XY + 2 * OWNER_PTS
A_BOX = A_Z + OWNER_PTS
A_CX = A_BOX + 3 * OWNER_BOXES
A_FCOL = A_CX + OWNER_BOXES
A_KIND = A_FCOL + 15 * OWNER_BOXES
A_TYPE = A_KIND + OWNER_BOXES
A_NEG_RADIUS = A_TYPE + 1  # -radius: ahead of the camera by more than this
A_REACH2 = A_NEG_RADIUS + 1  # (max distance + radius)^2
A_FOV_PAD = A_REACH2 + 1  # radius * sec(half fov): lateral room past the field of view
A_COLS = A_FOV_PAD + 1


def agent_table(length, width, base_col, n_vehicles: int, lin, sec_h: float) -> np.ndarray:
    """(n, A_COLS) per agent (vehicles, then walkers) what does not change in an episode, one row each so that
    the agents in view are gathered in one call. length, width (n,) [m] (walkers: 1); base_col (n, 3, 3) per
    box its colour; lin: the look's linear colour map (..., 3) -> (..., 3); sec_h = sec(half fov)."""
    n = len(length)
    if not n:
        return np.zeros((0, A_COLS))
    typ = np.repeat([0, 1], [n_vehicles, n - n_vehicles])
    L, Wd = np.asarray(length, float)[:, None], np.asarray(width, float)[:, None]
    ax, bx, ay, by, z = TPL[:, typ]
    hl, hw = TPL_HL[typ], TPL_HW[typ]
    rad = np.where(typ == 0, 3.5, 1.0)
    max_d = np.where(typ == 0, MAX_DISTANCE, 0.7 * MAX_DISTANCE)
    tab = np.empty((n, A_COLS))
    tab[:, A_XY:A_Z] = ((L * ax + bx) + 1j * (Wd * ay + by)).view(np.float64)
    tab[:, A_Z:A_BOX] = z
    tab[:, A_BOX:A_CX] = np.stack([L * hl[:, 0] + hl[:, 1], Wd * hw[:, 0] + hw[:, 1], TPL_TOP[typ]], -1).reshape(n, 9)
    tab[:, A_CX:A_FCOL] = -TPL_CX[typ] * L
    tab[:, A_FCOL:A_KIND] = lin(base_col[:, :, None] * TPL_COL_A[typ] + TPL_COL_B[typ]).reshape(n, 45)
    tab[:, A_KIND:A_TYPE] = TPL_KIND[typ]
    tab[:, A_TYPE] = typ
    tab[:, A_NEG_RADIUS] = -rad
    tab[:, A_REACH2] = (max_d + rad) ** 2
    tab[:, A_FOV_PAD] = rad * sec_h
    return tab


@njit(cache=True, nogil=True)
def agents_in_view(tab, xy, hd, cam_xy, cam_fwd, tan_h, c, shade_lut, b15):
    """CameraSensor._dynamic's work on the agent table (columns A_*) in one compiled pass: the agents in view
    (within their max distance and the horizontal field of view, by their radius), their template points placed
    in the world, per box its F row (F_*: half sizes, top, face shades, shaded face colours plus the grade's
    offset b15), the camera in each box's frame, box kinds; per owner its type and agent index. None if no agent
    is in view."""
    f0, f1 = cam_fwd[0], cam_fwd[1]
    iv = []
    for a in range(len(tab)):
        dx, dy = xy[a, 0] - cam_xy[0], xy[a, 1] - cam_xy[1]
        fwd, lat = dx * f0 + dy * f1, dx * f1 - dy * f0
        if fwd > tab[a, A_NEG_RADIUS] and fwd * fwd + lat * lat < tab[a, A_REACH2] \
                and abs(lat) < fwd * tan_h + tab[a, A_FOV_PAD]:
            iv.append(a)
    n = len(iv)
    if n == 0:
        return None
    pts = np.empty((n * OWNER_PTS, 3))
    F = np.empty((OWNER_BOXES * n, F_COLS))
    loc = np.empty((OWNER_BOXES * n, 2))
    kinds = np.empty(OWNER_BOXES * n, np.int64)
    typ = np.empty(n, np.int64)
    for o in range(n):
        a = iv[o]
        cs, sn = np.cos(hd[a]), np.sin(hd[a])
        X, Y = xy[a, 0], xy[a, 1]
        for q in range(OWNER_PTS):  # template x + iy rotated by the heading, then placed
            tx, ty = tab[a, A_XY + 2 * q], tab[a, A_XY + 2 * q + 1]
            pts[o * OWNER_PTS + q, 0] = tx * cs - ty * sn + X
            pts[o * OWNER_PTS + q, 1] = tx * sn + ty * cs + Y
            pts[o * OWNER_PTS + q, 2] = tab[a, A_Z + q]
        ux, uy = c[0] - X, c[1] - Y  # the camera in the owner's frame: (c - xy) e^{-i heading}
        u_re, u_im = ux * cs - uy * -sn, ux * -sn + uy * cs
        shade = shade_lut[np.int64(hd[a] * (SHADE_BINS / (2 * np.pi))) % SHADE_BINS]
        for bx in range(OWNER_BOXES):
            r = OWNER_BOXES * o + bx
            loc[r, 0], loc[r, 1] = u_re + tab[a, A_CX + bx], u_im
            for j in range(3):
                F[r, F_HALF_L + j] = tab[a, A_BOX + 3 * bx + j]
            for f in range(5):
                F[r, F_SHADE + f] = shade[f]
                for ch in range(3):
                    F[r, F_COL + 3 * f + ch] = tab[a, A_FCOL + 15 * bx + 3 * f + ch] * shade[f] + b15[3 * f + ch]
            kinds[r] = np.int64(tab[a, A_KIND + bx])
        typ[o] = np.int64(tab[a, A_TYPE])
    return pts, F, loc, kinds, typ, np.array(iv, np.int64)


@njit(cache=True, nogil=True)
def project_and_cull(pts, c, R, fs, off, loc, F, kind, gid, gstart, cb, haze_col):
    """The projection and painter's bookkeeping of CameraSensor._draw_objects in one pass (numpy's ~25 small array
    ops cost more than their arithmetic). pts (N, 3) world points; fs = f 2^SHIFT; off: pixel offset (fixed point);
    per box (M): the camera in its frame (loc), F rows (F_*), kind, group, first point (cb); gstart: first box of
    each group (boxes of a group are consecutive).

    Returns camera-frame points pc (N, 3), pixels px (N, 2) int64 fixed point, and per face that shows: box bb,
    face ff, point rows fidx (n, 4), wholly in front of the near plane (inside), colour (n, 3) int64, sort key;
    per group its key and distance gmin; per box its group's distance gk and haze share hz."""
    N, M, G = len(pts), len(F), len(gstart)
    pc = np.empty((N, 3))
    px = np.empty((N, 2), np.int64)
    for i in range(N):
        d0, d1, d2 = pts[i, 0] - c[0], pts[i, 1] - c[1], pts[i, 2] - c[2]
        for j in range(3):
            pc[i, j] = R[j, 0] * d0 + R[j, 1] * d1 + R[j, 2] * d2
        s = fs / max(pc[i, 2], NEAR)  # points nearer than NEAR: nonsense pixels, drawn only through _clipped_px
        px[i, 0] = np.int64(pc[i, 0] * s + off[0])
        px[i, 1] = np.int64(pc[i, 1] * s + off[1])
    # the camera's distance to each box's footprint; a group's distance is its nearest box's
    gmin = np.full(G, np.inf)
    for b in range(M):
        dx = max(abs(loc[b, 0]) - F[b, F_HALF_L], 0.0)
        dy = max(abs(loc[b, 1]) - F[b, F_HALF_W], 0.0)
        gmin[gid[b]] = min(gmin[gid[b]], np.sqrt(dx * dx + dy * dy))
    rank = np.empty(G, np.int64)
    rank[np.argsort(-gmin, kind="mergesort")] = np.arange(G)  # far to near, ties in group order
    span = 5 * M + 1
    gkey = 4 * (rank * span + 5 * M)
    gk = np.empty(M)
    hz = np.empty(M)
    for b in range(M):
        gk[b] = gmin[gid[b]]
        t = min(max((gk[b] - HAZE_START) * (1.0 / (MAX_DISTANCE - HAZE_START)), 0.0), 1.0)
        hz[b] = t * t * (3 - 2 * t)
    n_max = 5 * M
    bb = np.empty(n_max, np.int64)
    ff = np.empty(n_max, np.int64)
    fidx = np.empty((n_max, 4), np.int64)
    inside = np.empty(n_max, np.bool_)
    colors = np.empty((n_max, 3), np.int64)
    fkey = np.empty(n_max, np.int64)
    min_cross = 0.5 * (1 << 2 * SHIFT)  # faces under a quarter pixel are not worth drawing
    n = 0
    for b in range(M):
        g = gk[b]
        if g >= MAX_DISTANCE or (kind[b] == K_WHEELS and g > 30.0):  # no far wheels
            continue
        lx, ly, hl, hw = loc[b, 0], loc[b, 1], F[b, F_HALF_L], F[b, F_HALF_W]
        for f in range(5):  # back-face culling: the camera on the outer side of the face's plane
            if not ((f == 0 and lx > hl) or (f == 1 and lx < -hl) or (f == 2 and ly > hw) or (f == 3 and ly < -hw)
                    or (f == 4 and F[b, F_TOP] < c[2])):
                continue
            zmin, zmax = np.inf, -np.inf
            for q in range(4):
                r = cb[b] + FACES[f, q]
                fidx[n, q] = r
                zmin = min(zmin, pc[r, 2])
                zmax = max(zmax, pc[r, 2])
            if zmax < NEAR:
                continue
            ins = zmin >= NEAR
            if ins:  # area of a quad: half its diagonals' cross
                p0, p1, p2, p3 = fidx[n, 0], fidx[n, 1], fidx[n, 2], fidx[n, 3]
                cross = (float(px[p2, 0] - px[p0, 0]) * float(px[p3, 1] - px[p1, 1])
                         - float(px[p2, 1] - px[p0, 1]) * float(px[p3, 0] - px[p1, 0]))
                if abs(cross) <= min_cross:
                    continue
            h = hz[b]
            for k in range(3):  # the sun-lit face colour, hazed by the group's distance
                colors[n, k] = np.int64(min(max(F[b, F_COL + 3 * f + k] * (1 - h) + haze_col[k] * h, 0.0), 255.0))
            bb[n], ff[n], inside[n] = b, f, ins
            fkey[n] = 4 * (rank[gid[b]] * span + b * 5 + f)
            n += 1
    return pc, px, bb[:n], ff[:n], fidx[:n], inside[:n], colors[:n], fkey[:n], gkey, gmin, gk, hz


@njit(cache=True, nogil=True)
def windows(keys, bb, ff, inside, kind, gk, hz, F, win, glass, grade_b, haze_col, z, px):
    """The window quads of the building faces that show (within WINDOW_MAX_M): per quad its key (its face's),
    its 4 pixels, and the glass colour, shaded as its face, graded (grade_b: the grade's offset; glass holds the
    linear part) and hazed. A face crossing the near plane keeps only the windows wholly in front."""
    n = 0
    for k in range(len(bb)):
        b, f = bb[k], ff[k]
        if kind[b] == K_BUILDING and f < 4 and gk[b] < WINDOW_MAX_M:
            n += (win[b * 4 + f, 1] - win[b * 4 + f, 0]) // 4
    wk = np.empty(n, np.int64)
    wp = np.empty((4 * n, 2), np.int64)
    wc = np.empty((n, 3), np.int64)
    m = 0
    for k in range(len(bb)):
        b, f = bb[k], ff[k]
        if not (kind[b] == K_BUILDING and f < 4 and gk[b] < WINDOW_MAX_M):
            continue
        p0, p1 = win[b * 4 + f, 0], win[b * 4 + f, 1]
        if p1 <= p0:
            continue
        h, shade = hz[b], 0.6 + 0.4 * F[b, F_SHADE + f]
        c0 = min(max((glass[b, 0] * shade + grade_b[0]) * (1 - h) + haze_col[0] * h, 0.0), 255.0)
        c1 = min(max((glass[b, 1] * shade + grade_b[1]) * (1 - h) + haze_col[1] * h, 0.0), 255.0)
        c2 = min(max((glass[b, 2] * shade + grade_b[2]) * (1 - h) + haze_col[2] * h, 0.0), 255.0)
        for q in range(p0, p1, 4):
            if not inside[k] and min(min(z[q], z[q + 1]), min(z[q + 2], z[q + 3])) < NEAR:
                continue
            wk[m] = keys[k]
            for j in range(4):
                wp[4 * m + j, 0] = px[q + j, 0]
                wp[4 * m + j, 1] = px[q + j, 1]
            wc[m, 0], wc[m, 1], wc[m, 2] = np.int64(c0), np.int64(c1), np.int64(c2)
            m += 1
    return wk[:m], wp[:4 * m], wc[:m]


@njit(cache=True, nogil=True)
def crowns(keys, near, crown, crown_col, tree_gid, a0, pc, px, fs, haze_col):
    """Tree crowns as discs (DrawList.discs arguments): per tree in a near group, in front of the camera, its
    crown (a sphere seen as a disc of radius f r / z) and a lit cap on its upper left, hazed by its distance."""
    n = len(crown)
    dk = np.empty(2 * n, np.int64)
    dc = np.empty((2 * n, 2), np.int64)
    dr = np.empty(2 * n, np.int64)
    col = np.empty((2 * n, 3), np.int64)
    m = 0
    for t in range(n):
        i = a0 + t
        zc = pc[i, 2]
        r = np.int64(fs * crown[t, 3] / max(zc, NEAR))
        g = tree_gid[t]
        if not (near[g] and zc > 0.5 * crown[t, 3] and r > 0):
            continue
        d = np.sqrt(pc[i, 0] ** 2 + pc[i, 1] ** 2 + pc[i, 2] ** 2)
        h = min(max((d - HAZE_START) * (1.0 / (MAX_DISTANCE - HAZE_START)), 0.0), 1.0)
        h = h * h * (3 - 2 * h)
        for j in range(2):  # the crown (dark), then its lit cap
            dk[m] = keys[g]
            for k in range(3):
                col[m, k] = np.int64(min(max(crown_col[t, 3 * j + k] * (1 - h) + haze_col[k] * h, 0.0), 255.0))
            if j == 0:
                dc[m, 0], dc[m, 1], dr[m] = px[i, 0], px[i, 1], r
            else:
                dc[m, 0], dc[m, 1], dr[m] = px[i, 0] - r // 6, px[i, 1] - r // 5, max(np.int64(r * 0.68), 1)
            m += 1
    return dk[:m], dc[:m], dr[:m], col[:m]
