"""Class-agnostic RGB-D objects: table plane, clusters above it, tracks, occlusion-robust positions."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("sklearn")

from mindvla.supervision import objects3d as O  # noqa: E402

H = W = 64
K = np.array([[64.0, 0, 32], [0, 64.0, 32], [0, 0, 1]])
T_WORLD = np.eye(4)  # world -> camera: a camera 1 m above the table looking straight down (OpenCV axes)
T_WORLD[:3, :3] = np.diag([1.0, -1.0, -1.0])
T_WORLD[:3, 3] = -T_WORLD[:3, :3] @ np.array([0.0, 0.0, 1.0])


def _pix(x: float, y: float) -> tuple[int, int]:
    """Pixel (row, col) of world (x, y) on the table."""
    return int(round(-y * 64 + 32 - 0.5)), int(round(x * 64 + 32 - 0.5))


def _scene(F: int = 6, shift: float = 0.12) -> tuple[np.ndarray, np.ndarray]:
    """Depth [F, H, W] of a table (z = 0) with a static box and a box that slides by ``shift`` m in x, and the
    robot's mask [F, H, W]: an arm above the table that covers half the static box from frame 3 on."""
    depth = np.ones((F, H, W), np.float32)
    robot = np.zeros((F, H, W), bool)
    for k in range(F):
        r, c = _pix(-0.2, 0.1)  # static box, 8 x 8 px, 6 cm tall
        depth[k, r:r + 8, c:c + 8] = 0.94
        x = 0.1 + shift * k / (F - 1)  # moving box, 6 x 6 px, 5 cm tall
        r, c = _pix(x, -0.15)
        depth[k, r:r + 6, c:c + 6] = 0.95
        if k >= 3:  # the arm hides the static box's left half
            r, c = _pix(-0.2, 0.1)
            robot[k, r - 2:r + 10, c - 2:c + 4] = True
            depth[k, r - 2:r + 10, c - 2:c + 4] = 0.6
    return depth, robot


def test_back_projection_and_table_plane():
    depth, robot = _scene()
    pts = O.back_project(depth[0], K, T_WORLD)
    assert np.isfinite(pts).all()
    assert abs(np.median(pts[..., 2])) < 1e-6  # the table at z = 0
    plane = O.fit_table(pts.reshape(-1, 3))
    assert abs(plane.c) < 1e-3 and abs(plane.a) < 1e-3 and abs(plane.b) < 1e-3
    assert plane.inliers > 0.9 * H * W


def test_centroid_is_the_per_axis_median_of_the_finite_points():
    rng = np.random.default_rng(0)
    for n in (1, 7, 300, 900):
        pts = rng.normal(size=(4, n, 3))
        pts[rng.random((4, n)) < 0.2] = np.nan  # invalid depth: the whole point
        pts[rng.random((4, n, 3)) < 0.05] = np.nan  # one coordinate alone
        mask = rng.random((4, n)) < 0.7
        np.testing.assert_array_equal(O._centroid(pts, mask), np.nanmedian(pts[mask], axis=0))
    np.testing.assert_array_equal(O._centroid(np.ones((2, 2, 3)), np.ones((2, 2), bool)), [1.0, 1.0, 1.0])


def test_eps_components_are_dbscan_with_two_samples():
    from sklearn.cluster import DBSCAN

    rng = np.random.default_rng(0)
    for n, dims in ((1, 3), (2, 3), (60, 3), (400, 3), (300, 6)):
        centres = rng.uniform(0, 0.5, (4, dims))
        pts = centres[rng.integers(0, 4, n)] + rng.normal(0, 0.02, (n, dims))
        np.testing.assert_array_equal(O.eps_components(pts, O.EPS), DBSCAN(eps=O.EPS, min_samples=2).fit_predict(pts))
    assert O.eps_components(np.zeros((0, 3)), O.EPS).shape == (0,)


def test_tracks_find_the_two_boxes_and_not_the_robot():
    depth, robot = _scene()
    tracks, _ = O.track_objects(depth, robot, K, T_WORLD)
    seen = [t for t in tracks if t.reshape(len(t), -1).sum(1).min() >= O.MIN_POINTS]
    assert len(seen) == 2  # each box followed through every frame; the arm is no object
    for t in tracks:
        assert not (t & robot).any()


def test_positions_follow_motion_not_occlusion():
    depth, robot = _scene(shift=0.12)
    tracks, _ = O.track_objects(depth, robot, K, T_WORLD)
    travel = []
    for masks in tracks:
        pos, ok = O.track_positions(depth, masks, K, T_WORLD)
        if ok.all():
            travel.append(float(np.linalg.norm(pos[ok] - pos[ok][0], axis=1).max()))
    assert len(travel) == 2
    slow, fast = sorted(travel)
    assert slow < 0.01  # half hidden by the arm, it did not move
    assert 0.08 < fast < 0.16  # slid 12 cm


def test_a_carried_object_stays_one_track_when_it_moves_farther_than_linking_allows():
    depth, robot = _scene(F=4, shift=0.3)  # 10 cm per key frame: no mask overlap, two LINK_M away
    ee = np.array([[0.15 + 0.1 * k, -0.2, 0.09] for k in range(4)])  # the hand just above the box's centre
    closed = np.ones(4, bool)
    def full(tracks):
        return [t for t in tracks if t.reshape(len(t), -1).sum(1).min() >= O.MIN_POINTS]
    assert len(full(O.track_objects(depth, robot, K, T_WORLD)[0])) == 1  # only the static box
    tracks = full(O.track_objects(depth, robot, K, T_WORLD, ee=ee, closed=closed)[0])
    assert len(tracks) == 2  # the held box moved with the hand
    assert len(full(O.track_objects(depth, robot, K, T_WORLD, ee=ee, closed=~closed)[0])) == 1  # open: not held


def test_colour_aware_clustering_separates_touching_boxes_of_different_colours():
    depth = np.ones((H, W), np.float32)
    rgb = np.full((H, W, 3), 128, np.uint8)
    r, c = _pix(-0.1, 0.1)
    depth[r:r + 8, c:c + 16] = 0.94  # two 8 x 8 px boxes side by side, touching: one blob in depth
    rgb[r:r + 8, c:c + 8] = (200, 160, 100)  # light wood
    rgb[r:r + 8, c + 8:c + 16] = (20, 40, 20)  # dark green bottle
    pts = O.back_project(depth, K, T_WORLD)
    plane = O.fit_table(pts.reshape(-1, 3))
    robot = np.zeros((H, W), bool)
    assert len(O.frame_clusters(pts, robot, plane)) == 1
    assert len(O.frame_clusters(pts, robot, plane, rgb, colour_m=0.1)) == 2
    assert sorted(m.sum() for m in O.frame_clusters(pts, robot, plane, rgb, colour_m=0.1)) == [64, 64]


def _full(tracks: list[np.ndarray]) -> list[np.ndarray]:
    return [t for t in tracks if t.reshape(len(t), -1).sum(1).min() >= O.MIN_POINTS]


def test_what_the_closed_gripper_touches_stays_one_track_however_the_hand_moved():
    # the box slides 10 cm a key frame while the hand, touching it, holds its left or its right edge: the
    # hand's displacement (1 or 19 cm) does not predict the box's, so only the touch links the box
    depth, robot = _scene(F=4, shift=0.3)
    side = [0.0, 0.09, 0.0, 0.09]
    ee = np.array([[0.1 + 0.1 * k + side[k], -0.17, 0.07] for k in range(4)])
    closed = np.array([True, True, True, False])  # let go in the last key frame
    assert O.GRIP_M > 0.04  # the hand 2 cm above a box corner touches it
    tracks = O.track_objects(depth, robot, K, T_WORLD, ee=ee, closed=closed)[0]
    assert len(_full(tracks)) == 2  # the static box and the moved one, each one track over all key frames
    far = ee + np.array([0.0, 0.3, 0.0])  # a hand 30 cm away touches nothing: the box breaks into pieces
    assert len(_full(O.track_objects(depth, robot, K, T_WORLD, ee=far, closed=closed)[0])) == 1


def test_an_object_seen_again_where_it_was_lost_behind_the_arm_continues_its_track():
    F = 5
    depth, robot = _scene(F=F, shift=0.0)
    r, c = _pix(0.1, -0.15)
    depth[:, r:r + 6, c:c + 6] = 1.0  # no second box: the 8 x 8 px box below is the one object of interest
    r, c = _pix(0.2, -0.2)
    for k in range(F):
        depth[k, r:r + 8, c:c + 8] = 0.94
    depth[2, r:r + 8, c:c + 8], robot[2, r:r + 8, c:c + 8] = 0.6, True  # hidden by the arm in key frame 2
    depth[3, r:r + 8, c:c + 6], robot[3, r:r + 8, c:c + 6] = 0.6, True  # then only a 2 px strip shows
    tracks = O.track_objects(depth, robot, K, T_WORLD)[0]
    box = [t for t in tracks if t[0].any() and t[0, r + 4, c + 4]]
    assert len(box) == 1 and all(box[0][k].any() for k in (0, 1, 3, 4)) and not box[0][2].any()


def test_a_part_cut_off_by_a_gap_in_depth_is_joined_to_its_rigid_body_not_to_a_neighbour_that_moves():
    """A knob one pixel (3 cm at this camera, more than DBSCAN's reach) off its stove stays at that offset in
    every frame: rigidly joined. A box as close to the stove at first that then slides away is not."""
    F = 6
    depth = np.ones((F, H, W), np.float32)
    robot = np.zeros((F, H, W), bool)
    r, c = _pix(-0.2, 0.1)
    for k in range(F):
        depth[k, r:r + 8, c:c + 8] = 0.94  # the stove's body
        depth[k, r + 3:r + 5, c + 9:c + 11] = 0.95  # its knob, one empty pixel to the right
        s = int(round(12 * k / (F - 1)))  # a box below the stove, one pixel off at first, then moved 12 px away
        depth[k, r + 9 + s:r + 13 + s, c:c + 4] = 0.95
    tracks, _ = O.track_objects(depth, robot, K, T_WORLD)
    tracks = [t for t in tracks if t.reshape(F, -1).sum(1).min() >= O.MIN_POINTS]
    size = [int(t[0].sum()) for t in tracks]
    assert sorted(size) == [4, 16, 64]  # three clusters: the gap cut the knob off
    knob, body, box = (tracks[size.index(n)] for n in (4, 64, 16))
    assert O.rigid_parts(depth, K, T_WORLD, knob, [box, body]) == [1]
    assert O.rigid_parts(depth, K, T_WORLD, box, [knob, body]) == []


def test_an_object_grasped_under_the_fingers_and_seen_again_lifted_continues_its_track():
    # frames 0-1: a box on the table, the open hand 7 cm above it (not touching); frame 2: the hand closes on it
    # and hides it; frame 3: the box is 12 cm up and 10 cm over, in the closed hand: no overlap, no touch before
    depth = np.ones((4, H, W), np.float32)
    robot = np.zeros((4, H, W), bool)
    r, c = _pix(0.1, -0.15)
    depth[:2, r:r + 6, c:c + 6] = 0.95
    depth[2, r - 2:r + 8, c - 2:c + 8], robot[2, r - 2:r + 8, c - 2:c + 8] = 0.7, True
    r2, c2 = _pix(0.2, -0.15)
    depth[3, r2:r2 + 6, c2:c2 + 6] = 0.83
    ee = np.array([[0.14, -0.12, 0.12], [0.14, -0.12, 0.12], [0.14, -0.12, 0.06], [0.24, -0.12, 0.17]])
    closed = np.array([False, False, True, True])
    tracks = O.track_objects(depth, robot, K, T_WORLD, ee=ee, closed=closed)[0]
    seen = [tuple(int(t[k].any()) for k in range(4)) for t in tracks]
    assert seen == [(1, 1, 0, 1)]  # one object: lost under the fingers, then lifted
    assert sorted(tuple(int(t[k].any()) for k in range(4)) for t in O.track_objects(
        depth, robot, K, T_WORLD, ee=ee, closed=np.zeros(4, bool))[0]) == [(0, 0, 0, 1), (1, 1, 0, 0)]  # open: two


def test_an_object_set_against_a_larger_one_stays_its_own_track_and_leaves_the_other_whole():
    # a 6 x 6 px mug picked up, carried and set down touching an 8 x 8 px microwave: one cluster in depth
    depth = np.ones((3, H, W), np.float32)
    robot = np.zeros((3, H, W), bool)
    r, c = _pix(0.0, 0.1)
    depth[:, r:r + 8, c:c + 8] = 0.94  # the microwave, 6 cm tall, never moves
    rm, cm = _pix(0.3, -0.1)
    depth[0, rm:rm + 6, cm:cm + 6] = 0.95  # the mug on the table
    depth[1, r + 1:r + 7, c + 12:c + 18] = 0.85  # lifted 10 cm beside the microwave
    depth[2, r + 1:r + 7, c + 8:c + 14] = 0.95  # set down against it
    ee = np.array([[0.35, -0.14, 0.07], [0.24, 0.06, 0.17], [0.17, 0.06, 0.07]])
    closed = np.array([True, True, True])
    tracks = O.track_objects(depth, robot, K, T_WORLD, ee=ee, closed=closed)[0]
    oven = [t for t in tracks if t[0, r + 4, c + 4]]
    assert len(oven) == 1 and oven[0][2].sum() == 64 and not oven[0][2, r + 4, c + 11]  # whole, without the mug
    mug = [t for t in tracks if t[0, rm + 3, cm + 3]]
    assert len(mug) == 1 and mug[0][2, r + 4, c + 11] and mug[0][2].sum() == 36


def test_an_object_set_down_on_another_stays_its_own_track_after_the_hand_lets_go():
    # a 6 x 6 px pot picked up, carried and set down half over an 8 x 8 px stove; the hand opens and leaves:
    # pot and stove are one cluster in depth in every key frame after, and stay two tracks
    F = 5
    depth = np.ones((F, H, W), np.float32)
    robot = np.zeros((F, H, W), bool)
    r, c = _pix(0.0, 0.1)
    depth[:, r:r + 8, c:c + 8] = 0.98  # the stove, 2 cm tall, never moves
    rp, cp = _pix(0.3, -0.1)
    depth[0, rp:rp + 6, cp:cp + 6] = 0.95  # the pot on the table
    depth[1, r + 1:r + 7, c + 12:c + 18] = 0.85  # lifted 10 cm beside the stove
    depth[2:, r + 1:r + 7, c + 5:c + 11] = 0.96  # set down over the stove's right edge
    ee = np.array([[0.35, -0.14, 0.07], [0.24, 0.06, 0.17], [0.17, 0.06, 0.06], [0.17, 0.06, 0.2],
                   [0.17, 0.3, 0.3]])
    closed = np.array([True, True, True, False, False])
    tracks = O.track_objects(depth, robot, K, T_WORLD, ee=ee, closed=closed)[0]
    pot = [t for t in tracks if t[0, rp + 3, cp + 3]]
    assert len(pot) == 1 and all(pot[0][k].sum() == 36 and pot[0][k, r + 4, c + 8] for k in (2, 3, 4))
    stove = [t for t in tracks if t[0, r + 4, c + 2]]
    assert len(stove) == 1 and all(stove[0][k].sum() == 64 - 18 and not stove[0][k, r + 4, c + 8]
                                   for k in (2, 3, 4))


def test_the_second_object_picked_up_and_set_down_stays_its_own_track_too():
    # a box picked up and put back first (an earlier track, lifted), then the pot of the test above
    F = 8
    depth = np.ones((F, H, W), np.float32)
    robot = np.zeros((F, H, W), bool)
    r, c = _pix(0.0, 0.1)
    depth[:, r:r + 8, c:c + 8] = 0.98  # the stove
    rb, cb = _pix(-0.3, 0.35)
    depth[:, rb:rb + 5, cb:cb + 5] = 0.95  # the box, first in the image, on the table ...
    depth[1, rb:rb + 5, cb:cb + 5] = 0.85  # ... lifted 10 cm in key frame 1, put back
    rp, cp = _pix(0.3, -0.1)
    depth[:4, rp:rp + 6, cp:cp + 6] = 0.95  # the pot on the table, grasped in key frame 3
    depth[4, r + 1:r + 7, c + 12:c + 18] = 0.85  # lifted beside the stove
    depth[5:, r + 1:r + 7, c + 5:c + 11] = 0.96  # set down over the stove's right edge
    box, pot = [-0.27, 0.32], [0.35, -0.14]
    ee = np.array([[*box, 0.07], [*box, 0.17], [*box, 0.07], [*pot, 0.07], [0.24, 0.06, 0.17], [0.17, 0.06, 0.06],
                   [0.17, 0.06, 0.2], [0.17, 0.3, 0.3]])
    closed = np.array([True, True, False, True, True, True, False, False])
    tracks = O.track_objects(depth, robot, K, T_WORLD, ee=ee, closed=closed)[0]
    pot_track = [t for t in tracks if t[0, rp + 3, cp + 3]]
    assert len(pot_track) == 1 and all(pot_track[0][k].sum() == 36 and pot_track[0][k, r + 4, c + 8]
                                       for k in (5, 6, 7))
