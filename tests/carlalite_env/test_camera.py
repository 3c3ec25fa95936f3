"""Front camera: pinhole geometry, occlusion, what it shows, and its place in the env."""
import numpy as np
import pytest

from carlalite_env.config import DEFAULT_CONFIG
from carlalite_env.sensors.camera import CameraSensor
from carlalite_env.world.routes import build_route, routes_of_split
from carlalite_env.world.town import load_town
from carlalite_env.world.world import World

CFG = DEFAULT_CONFIG["camera"]
H, W = CFG["height"], CFG["width"]


@pytest.fixture(scope="module")
def world():
    w = World(load_town("Town01"))
    w.reset(build_route(routes_of_split("train", "Town01")[0]), np.random.default_rng(0), n_vehicles=0, n_walkers=0)
    return w


@pytest.fixture
def cam():
    return CameraSensor(CFG)


def set_vehicles(w, poses, colors):
    """Put NPC vehicles at (x, y, heading) poses: the fields the sensors read."""
    tr = w.traffic
    n = len(poses)
    tr.n = n
    tr.xy = np.array([p[:2] for p in poses], float).reshape(n, 2)
    tr.heading = np.array([p[2] for p in poses], float)
    tr.length, tr.width = np.full(n, 4.6), np.full(n, 1.9)
    tr.paint = np.array(colors, np.int64)
    tr.accel = np.zeros(n)


def ahead(w, metres, lateral=0.0):
    """World (x, y) that far ahead of the ego along its heading and to its right."""
    p, h = w.ego.position, w.ego.heading
    return p + metres * np.array([np.cos(h), np.sin(h)]) + lateral * np.array([np.sin(h), -np.cos(h)])


def pinhole(w, pts):
    """Expected pixels of world points, written out independently of the sensor: camera cfg x ahead of the car's
    centre at height cfg z, pitched by cfg pitch_deg, f = (W/2) / tan(fov/2), principal point (W/2, H/2)."""
    h = w.ego.heading
    fwd, right = np.array([np.cos(h), np.sin(h)]), np.array([np.sin(h), -np.cos(h)])
    cam_xy = w.ego.position + CFG["x"] * fwd
    p = np.radians(CFG["pitch_deg"])
    f = (W / 2) / np.tan(np.radians(CFG["fov_deg"]) / 2)
    out = []
    for x, y, z in pts:
        d = np.array([x, y]) - cam_xy
        a, b, up = d @ fwd, d @ right, z - CFG["z"]
        depth = a * np.cos(p) + up * np.sin(p)  # along the pitched optical axis
        up_c = -a * np.sin(p) + up * np.cos(p)
        out.append((W / 2 + f * b / depth, H / 2 - f * up_c / depth))
    return np.array(out)


def test_frame_shape_dtype_and_observe(world, cam):
    cam.reset(world, seed=3, weather="ClearNoon")  # a sensor resets from the world alone, no env
    obs = cam.observe(world)
    assert obs.shape == (H, W, 3) and obs.dtype == np.uint8
    assert obs.flags["C_CONTIGUOUS"]
    clean = cam.render(world)
    assert np.array_equal(obs, clean)  # ClearNoon is the clean render
    surface = cam.render_labelled(world)[..., 3]
    sky = clean[surface == 255].mean(0)
    assert (surface == 255).sum() > 200 and sky[2] > sky[0] + 30  # blue sky above the horizon
    bottom = clean[-10:, W // 3:2 * W // 3].mean((0, 1))
    assert abs(bottom[0] - bottom[2]) < 25  # grey road ahead, below


def test_project_matches_the_pinhole_model(world, cam):
    pts = np.array([[*ahead(world, 20.0, -2.0), 1.0], [*ahead(world, 8.0, 3.0), 0.0], [*ahead(world, 40.0, 0.0), 5.0]])
    uv, depth = cam.project(pts, world)
    assert np.allclose(uv, pinhole(world, pts), atol=1e-6)
    assert np.all(depth > 0)
    # the principal point: a point on the optical axis lands on (W/2, H/2)
    c, R = cam.pose(world)
    uv0, _ = cam.project((c + 30.0 * R[2])[None], world)
    assert np.allclose(uv0, [[W / 2, H / 2]], atol=1e-9)


def test_box_ahead_covers_the_predicted_pixels(world, cam):
    set_vehicles(world, [], [])
    empty = cam.render(world).astype(int)
    xy = ahead(world, 14.0)
    h = world.ego.heading
    set_vehicles(world, [(*xy, h)], [1])
    frame = cam.render(world).astype(int)
    changed = np.abs(frame - empty).sum(-1) > 30
    # the rear face of the body (z 0.3..0.95 m, width 1.9 m) as the pinhole model predicts it
    rear = xy - 2.3 * np.array([np.cos(h), np.sin(h)])
    side = 0.95 * np.array([np.sin(h), -np.cos(h)])
    corners = np.array([[*(rear - side), 0.3], [*(rear + side), 0.3], [*(rear + side), 0.95], [*(rear - side), 0.95]])
    uv = pinhole(world, corners)
    u0, u1 = uv[:, 0].min(), uv[:, 0].max()
    v0, v1 = uv[:, 1].min(), uv[:, 1].max()
    inner = changed[int(np.ceil(v0)) + 1:int(v1) - 1, int(np.ceil(u0)) + 1:int(u1) - 1]
    assert inner.size > 20 and inner.mean() > 0.95
    # columns left and right of the body stay as they were at the rear face's height
    row = int((v0 + v1) / 2)
    assert not changed[row, :int(u0) - 2].any() and not changed[row, int(u1) + 3:].any()
    # the change has the car's colour (blue) there
    r, g, b = frame[row, int((u0 + u1) / 2)]
    assert b > r + 40
    set_vehicles(world, [], [])


@pytest.mark.parametrize("near_first", [True, False])
def test_nearer_object_occludes_farther(world, cam, near_first):
    h = world.ego.heading
    near, far = (*ahead(world, 10.0), h), (*ahead(world, 22.0), h)
    poses, colors = [near, far], [1, 0]  # near blue, far red
    if not near_first:
        poses, colors = poses[::-1], colors[::-1]
    set_vehicles(world, poses, colors)
    both = cam.render(world).astype(int)
    set_vehicles(world, [near], [1])
    near_only = cam.render(world).astype(int)
    set_vehicles(world, [far], [0])
    far_only = cam.render(world).astype(int)
    set_vehicles(world, [], [])
    # the far car's rear face centre lies behind the near car in the image: there the pair looks like the
    # near car alone, though the far car alone would have changed that pixel
    rear_far = np.array(far[:2]) - 2.3 * np.array([np.cos(h), np.sin(h)])
    u, v = pinhole(world, [[*rear_far, 0.6]])[0]
    u, v = int(u), int(v)
    assert np.abs(far_only[v, u] - near_only[v, u]).sum() > 30
    assert np.array_equal(both[v, u], near_only[v, u]), "the near car must hide the far one"
    # and where the far car shows past the near one's roof, it is there
    assert np.abs(both - near_only).sum() > 0


def test_vehicles_and_walkers_change_the_image(world, cam):
    set_vehicles(world, [], [])
    empty = cam.render(world).astype(int)
    h = world.ego.heading
    set_vehicles(world, [(*ahead(world, 12.0), h), (*ahead(world, 25.0, -3.5), h + np.pi)], [0, 5])
    with_cars = cam.render(world).astype(int)
    assert np.abs(with_cars - empty).mean() > 1.0
    set_vehicles(world, [], [])
    wk = world.walkers
    wk.n, wk.xy, wk.heading = 1, ahead(world, 9.0, 3.0)[None], np.array([h])
    with_walker = cam.render(world).astype(int)
    u, v = pinhole(world, [[*ahead(world, 9.0, 3.0), 1.2]])[0]
    assert np.abs(with_walker - empty)[int(v), int(u)].sum() > 30
    wk.n, wk.xy, wk.heading = 0, np.zeros((0, 2)), np.zeros(0)


def test_object_crossing_the_camera_plane_is_clipped(world, cam):
    h = world.ego.heading
    set_vehicles(world, [(*ahead(world, 3.0, -3.0), h)], [7])  # beside the camera, its rear behind it
    frame = cam.render(world)
    assert frame.shape == (H, W, 3)
    set_vehicles(world, [], [])
    empty = cam.render(world)
    diff = np.abs(frame.astype(int) - empty).sum(-1) > 30
    assert diff[:, :W // 3].mean() > 0.05  # the car fills part of the left of the frame
    assert not diff[:, 2 * W // 3:].any()


def test_traffic_light_shows_its_state():
    t = load_town("Town01")
    w = World(t)
    w.reset(build_route(routes_of_split("train", "Town01")[0]), np.random.default_rng(0), 0, 0)
    j = next(j for j in range(len(t.stopline_lane)) if not t.stopline_is_stop[j]
             and t.lanes[t.stopline_lane[j]].right == -1)
    h = t.stopline_heading[j]
    w.ego.position = t.stopline_xy[j] - 18.0 * np.array([np.cos(h), np.sin(h)])
    w.ego.heading = float(h)
    cam = CameraSensor(CFG)
    frames = {}
    for state in (0, 2):
        w.lights.state = np.full(len(t.light_lanes), state)
        frames[state] = cam.render(w).astype(int)
    r, g, b = np.moveaxis(frames[2], -1, 0)
    red_lamps = np.sum((r > 200) & (g < 90) & (b < 90))
    r, g, b = np.moveaxis(frames[0], -1, 0)
    green_lamps = np.sum((g > 200) & (r < 120) & (b < 160))
    assert red_lamps > 0 and green_lamps > 0
    assert np.abs(frames[2] - frames[0]).sum() > 0


def test_env_returns_camera_frames():
    import gymnasium as gym

    import carlalite_env  # noqa: F401 (registers the id)

    env = gym.make("LeaderboardLite-v0", obs_keys=["camera"], route="Town01-train-00", traffic="regular",
                   weather="WetNoon")
    obs, _ = env.reset(seed=0)
    assert obs["camera"].shape == (H, W, 3) and obs["camera"].dtype == np.uint8
    obs2, *_ = env.step(np.array([0.5, 0.0], np.float32))
    assert env.observation_space["camera"].contains(obs2["camera"])
    env.close()


def test_reused_static_cull_draws_what_a_fresh_cull_draws(world, monkeypatch):
    """The static set is culled with a margin and kept while the camera moves little: frames must not change."""
    from carlalite_env.sensors.camera import sensor as camera_module  # the module that reads CULL_REUSE_*

    set_vehicles(world, [], [])
    start, heading = world.ego.position.copy(), float(world.ego.heading)
    reused = CameraSensor(CFG)
    try:
        for k in range(12):  # 0.6 m and 0.8 deg a frame: several frames on one cull, then re-culls
            world.ego.position = start + 0.6 * k * np.array([np.cos(heading), np.sin(heading)])
            world.ego.heading = heading + np.radians(0.8) * k
            frame = reused.render(world)
            with monkeypatch.context() as m:
                m.setattr(camera_module, "CULL_REUSE_M", 0.0)
                m.setattr(camera_module, "CULL_REUSE_RAD", 0.0)
                assert np.array_equal(frame, CameraSensor(CFG).render(world)), f"frame {k}"
    finally:
        world.ego.position, world.ego.heading = start, heading


def test_ground_kept_while_the_ego_stands_matches_a_fresh_render(world):
    """The ground rows are reused while the camera has not moved: a frame after standing, moving and coming
    back equals a fresh camera's frame, and agents that move meanwhile still show."""
    start, heading = world.ego.position.copy(), float(world.ego.heading)
    kept = CameraSensor(CFG)
    try:
        first = kept.render(world)
        assert np.array_equal(kept.render(world), first)  # standing: the kept ground
        set_vehicles(world, [(*ahead(world, 12.0), heading)], [0])
        standing = kept.render(world)
        assert np.array_equal(standing, CameraSensor(CFG).render(world))
        assert not np.array_equal(standing, first)  # the vehicle that came shows on the kept ground
        world.ego.position = start + 2.0 * np.array([np.cos(heading), np.sin(heading)])
        kept.render(world)
        world.ego.position = start.copy()
        assert np.array_equal(kept.render(world), CameraSensor(CFG).render(world))
    finally:
        world.ego.position, world.ego.heading = start, heading
        set_vehicles(world, [], [])


@pytest.mark.parametrize("weather", ["ClearSunset", "HardRainNoon", "SoftRainSunset"])
def test_weather_light_folded_into_the_render_matches_grading_the_frame(world, weather):
    """observe draws in the weather's light and sky (graded texture, panorama and colours) and skips those passes:
    the frame must match grading the clean frame to within rounding, and alternating with clean renders must
    not leak one look into the other."""
    import cv2

    set_vehicles(world, [(*ahead(world, 12.0), float(world.ego.heading))], [2])
    try:
        cam = CameraSensor(CFG)
        cam.reset(world, seed=3, weather=weather)
        for _ in range(7):
            cam.after_step(world)
        assert cam.step == 7  # the rain's step: the camera counts the world steps since its reset
        lit = cam.observe(world)
        clean = cam.render_labelled(world)
        assert np.array_equal(clean, CameraSensor(CFG).render_labelled(world))
        graded = cam.weather(np.ascontiguousarray(cv2.cvtColor(clean, cv2.COLOR_RGBA2RGB)), cam.step,
                             surface=clean[..., 3], yaw=float(world.ego.heading))
        diff = np.abs(lit.astype(int) - graded).max(-1)
        assert diff.mean() < 1.0 and (diff > 8).mean() < 0.001
        assert np.array_equal(cam.observe(world), lit)
    finally:
        set_vehicles(world, [], [])


def test_ground_texture_paints_the_town_markings_with_the_cameras_parameters(world):
    """The camera paints world.markings with its named parameters: a yellow double centre line at
    -+CENTRE_OFFSET_M and white edge lines EDGE_INSET_M inside the road's edges."""
    from carlalite_env.sensors.camera import ground_texture
    from carlalite_env.sensors.camera.scene import CENTRE_OFFSET_M, EDGE_INSET_M
    from carlalite_env.world.markings import CENTRE, EDGE, road_markings

    tex, _, cv = ground_texture(world.town)
    yellow, white = [], []
    for m in road_markings(world.town, centre_offset_m=CENTRE_OFFSET_M, edge_inset_m=EDGE_INSET_M):
        u, v = np.round(cv.px(m.xy[len(m.xy) // 2])).astype(int)
        r, g, b = np.moveaxis(tex[v - 1:v + 2, u - 1:u + 2, :3].astype(int), -1, 0)
        if m.kind == CENTRE:
            yellow.append(((r > b + 80) & (g > b + 50)).any())
        elif m.kind == EDGE:
            white.append(((r > 190) & (g > 190) & (b > 190)).any())
    assert len(yellow) > 10 and np.mean(yellow) > 0.9
    assert len(white) > 10 and np.mean(white) > 0.9


def test_each_traffic_paint_id_has_its_own_camera_colour():
    # the traffic draws paint ids, the camera owns the colours
    from carlalite_env.sensors.camera.scene import VEHICLE_COLORS, agent_colors
    from carlalite_env.world.traffic import N_PAINTS

    assert len(np.unique(VEHICLE_COLORS, axis=0)) == len(VEHICLE_COLORS) == N_PAINTS
    col = agent_colors(np.arange(N_PAINTS), 0)
    assert np.array_equal(col[:, 1], VEHICLE_COLORS) and np.array_equal(col[:, 2], VEHICLE_COLORS)  # body, cabin
