"""The camera's painter (carlalite_env/sensors/raster.py) against cv2's fills, and its painter's order."""
import cv2
import numpy as np
import pytest

from carlalite_env.sensors.raster import DrawList

SH = 4  # fixed-point bits, as the camera's SHIFT
H, W = 144, 256


def _quads(rng, n, size):
    c = rng.uniform(0, [W, H], (n, 2))
    a, b = rng.uniform(0.5, size, (2, n, 1))
    th, skew = rng.uniform(0, np.pi, (n, 1)), rng.uniform(-0.6, 0.6, (n, 1))
    u = np.concatenate([np.cos(th), np.sin(th)], 1) * a
    v = np.concatenate([-np.sin(th + skew), np.cos(th + skew)], 1) * b
    return np.round(np.stack([c - u - v, c + u - v, c + u + v, c - u + v], 1) * (1 << SH)).astype(np.int64)


def _paint(add):
    out = np.full((H, W, 4), 7, np.uint8)
    dl = DrawList(SH)
    add(dl)
    dl.draw(out)
    return out


@pytest.mark.parametrize("size", [2.0, 6.0, 30.0])
def test_a_polygon_covers_what_cv2_fills_up_to_its_edge_pixels(size):
    rng = np.random.default_rng(int(size))
    for q in _quads(rng, 60, size):
        ref = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(ref, q.astype(np.int32), 1, cv2.LINE_8, SH)
        out = _paint(lambda dl: dl.polys(np.zeros(1, np.int64), q, 4, np.array([[200, 100, 50]])))
        mine = np.all(out == [200, 100, 50, 0], -1)
        ref = ref.astype(bool)
        # same pixels inside; differences only on cv2's outline, one pixel either way
        inner = cv2.erode(ref.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        outer = cv2.dilate(ref.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert mine[inner].all()
        assert not (mine & ~outer).any()
        ring = int((outer & ~inner).sum())  # the pixels where the two may differ
        assert abs(int(mine.sum()) - int(ref.sum())) <= 0.5 * ring
        assert (out[~mine] == 7).all()  # nothing else touched


def test_a_disc_covers_what_cv2_circle_fills_up_to_its_edge_pixels():
    rng = np.random.default_rng(3)
    for _ in range(40):
        c = np.round(rng.uniform(0, [W, H]) * (1 << SH)).astype(np.int64)
        r = int(rng.uniform(0.5, 25) * (1 << SH))
        ref = np.zeros((H, W), np.uint8)
        cv2.circle(ref, tuple(int(v) for v in c), r, 1, -1, cv2.LINE_8, SH)
        out = _paint(lambda dl: dl.discs(np.zeros(1, np.int64), c[None], np.array([r]), np.array([[9, 9, 9]])))
        mine, ref = np.all(out == [9, 9, 9, 0], -1), ref.astype(bool)
        inner = cv2.erode(ref.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        outer = cv2.dilate(ref.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert mine[inner].all() and not (mine & ~outer).any()


def test_shapes_paint_in_key_order_and_equal_keys_in_the_order_added():
    big = np.array([[10, 10], [100, 10], [100, 100], [10, 100]]) << SH

    def add(keys):
        def f(dl):
            dl.polys(np.array([keys[0]]), big, 4, np.array([[255, 0, 0]]))
            dl.polys(np.array([keys[1]]), big + (20 << SH), 4, np.array([[0, 255, 0]]))
        return f

    assert (_paint(add((0, 1)))[60, 60, :3] == [0, 255, 0]).all()  # the second is nearer: drawn last
    assert (_paint(add((1, 0)))[60, 60, :3] == [255, 0, 0]).all()
    assert (_paint(add((5, 5)))[60, 60, :3] == [0, 255, 0]).all()  # a tie keeps the order of the calls


def test_shapes_beside_or_far_outside_the_image_paint_nothing():
    far_left = np.array([[-9000, 50], [-8000, 50], [-8000, 60], [-9000, 60]]) << SH
    huge = np.array([[-10**7, -10**7], [-10**7 + 5, -10**7], [-10**7 + 5, -10**7 + 5]]) << SH
    out = _paint(lambda dl: (dl.polys(np.zeros(1, np.int64), far_left, 4, np.array([[1, 2, 3]])),
                             dl.polys(np.zeros(1, np.int64), huge, 3, np.array([[1, 2, 3]]))))
    assert (out == 7).all()


def test_a_polygon_larger_than_the_image_fills_it_and_outlines_stay_thin():
    cover = np.array([[-10**6, -10**6], [10**6, -10**6], [10**6, 10**6], [-10**6, 10**6]]) << SH
    out = _paint(lambda dl: dl.polys(np.zeros(1, np.int64), cover, 4, np.array([[5, 6, 7]])))
    assert (out == [5, 6, 7, 0]).all()
    square = np.array([[20, 20], [60, 20], [60, 60], [20, 60]]) << SH
    out = _paint(lambda dl: dl.outlines(np.zeros(1, np.int64), square, 4, np.array([[1, 1, 1]])))
    drawn = np.all(out == [1, 1, 1, 0], -1)
    assert drawn[20, 20:61].all() and drawn[20:61, 60].all() and not drawn[21:60, 21:60].any()
