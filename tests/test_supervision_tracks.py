"""Point tracks: a textured box slid across a textured table is tracked in 3D; one at rest is not moved by
the robot passing in front of it."""

from __future__ import annotations

import numpy as np

from mindvla.supervision.tracks import lift, seed_points, track_steps

H = W = 64
F = 60.0  # focal length (px)
Z = 1.0  # table depth (m), camera looking straight down: world = camera frame


def _camera() -> tuple[np.ndarray, np.ndarray]:
    return np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]]), np.eye(4)


def _scene(T: int, box_x: np.ndarray, hand_x: np.ndarray | None = None):
    """[T] box left edge (px) -> rgb [T, H, W, 3], depth, robot mask, box masks."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    table = 100 + 40 * np.sin(0.45 * u + 0.3 * v) * np.cos(0.35 * v - 0.2 * u)
    rgb = np.zeros((T, H, W, 3), np.uint8)
    depth = np.full((T, H, W), Z, np.float32)
    robot = np.zeros((T, H, W), bool)
    masks = np.zeros((T, H, W), bool)
    for t in range(T):
        x0 = box_x[t]
        on = (v >= 24) & (v < 40) & (u >= x0) & (u < x0 + 16)
        img = np.where(on, 170 + 60 * np.sin(0.8 * (u - x0)) * np.cos(0.6 * v), table)  # the texture moves with it
        depth[t][on] = Z - 0.05
        masks[t] = on
        if hand_x is not None:
            hx = int(hand_x[t])
            img[20:44, max(0, hx):hx + 8] = 250
            robot[t, 20:44, max(0, hx):hx + 8] = True
            depth[t, 20:44, max(0, hx):hx + 8] = Z - 0.3
        rgb[t] = np.repeat(img[..., None], 3, -1).clip(0, 255).astype(np.uint8)
    return rgb, depth, robot, masks


def test_seed_points_lie_inside_the_mask_and_are_capped() -> None:
    m = np.zeros((H, W), bool)
    m[10:30, 10:30] = True
    p = seed_points(m, max_points=20)
    assert len(p) == 20 and m[p[:, 1].astype(int), p[:, 0].astype(int)].all()


def test_lift_inverts_the_pinhole_projection_at_sub_pixel_positions() -> None:
    K, Tw = _camera()
    depth = np.full((H, W), 2.0, np.float32)
    pts = np.array([[10.25, 20.5], [40.0, 3.75]], np.float32)
    w = lift(pts, depth, K, Tw)
    assert np.allclose(w[:, 2], 2.0)
    assert np.allclose(w[:, 0], (pts[:, 0] + 0.5 - W / 2) / F * 2.0)  # not rounded to the pixel
    assert np.isnan(lift(np.array([[70.0, 5.0]], np.float32), depth, K, Tw)).all()


def test_a_slid_box_is_tracked_and_a_resting_box_stays_put_behind_the_hand() -> None:
    T = 40
    K, Tw = _camera()
    frames = np.arange(0, T, 8)
    x = np.r_[np.full(10, 10.0), np.linspace(10, 34, 20), np.full(10, 34.0)]  # 24 px in 20 steps
    rgb, depth, robot, masks = _scene(T, x)
    steps = track_steps(rgb, depth, K, Tw, frames, masks[frames], robot)
    went = np.nansum(steps[:, 0])
    assert abs(went - 24 * (Z - 0.05) / F) < 0.1 * 24 * (Z - 0.05) / F  # metres, within 10% (the 9 px window
    # straddles the 16 px box and the resting table: Lucas-Kanade reads ~5% short)
    speed = np.linalg.norm(steps, axis=1)
    assert np.nanmax(speed[:9]) < 1e-3 and np.nanmax(speed[31:]) < 1e-3

    hand = np.linspace(0, 56, T)
    rgb, depth, robot, masks = _scene(T, np.full(T, 24.0), hand)
    steps = track_steps(rgb, depth, K, Tw, frames, masks[frames], robot)
    assert np.nanmax(np.linalg.norm(steps, axis=1)) < 2e-3  # the hand's motion is not the box's
    rgb, depth, _, masks = _scene(T, np.full(T, 24.0), hand)
    unmasked = track_steps(rgb, depth, K, Tw, frames, masks[frames], None)
    assert np.nanmax(np.linalg.norm(unmasked, axis=1)) > np.nanmax(np.linalg.norm(steps, axis=1))
