"""Point tracks: how far a chosen object moves at every step, from the demo's video and depth alone.

The seed tracks points with CoTracker; the embedded stand-in is OpenCV's pyramidal Lucas–Kanade
(``teachers.tracking.track_points``). On each key frame the object's own pixels (its candidate mask, eroded,
at most ``MAX_POINTS`` of them) are seeded and followed frame by frame through the full-rate agentview video
up to the next key frame. A point is dropped when it fails the forward-backward check, leaves the image, or
comes so near the robot's own body (its kinematic mask) that its window sees the robot: the hand passing in
front of a resting object does not move it. Each surviving point is lifted to the world by that frame's
depth; the object's step from t-1 to t is the median of its points' 3D steps (the median: a point on the
silhouette that slides onto the background jumps in depth, most do not). Steps with fewer than
``MIN_POINTS`` points are NaN (unknown): temporal assignment then falls back to the key-frame positions. At
64² the window near the gripper leaves a pushed object mostly unknown while the hand is on it.
"""

from __future__ import annotations

import numpy as np

from mindvla.supervision.objects3d import unproject

MAX_POINTS = 48  # seeded per object and key frame (a grid over the eroded mask)
MIN_POINTS = 3  # fewer surviving points: speed unknown at that step
FB_MAX = 0.01  # forward-backward error allowed, in image heights (0.64 px at 64²)
WIN = 0.14  # Lucas–Kanade window, in image heights (9 px at 64², odd, >= 5)
LEVELS = 2  # pyramid levels (a 64² frame has few more)


def _win(h: int) -> int:
    return max(5, int(round(WIN * h)) | 1)


def seed_points(mask: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """[N, 2] float32 (x, y) pixel centres on a regular subset of the mask's interior (eroded once; the whole
    mask when erosion leaves nothing)."""
    import cv2

    m = np.asarray(mask, bool)
    inner = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    v, u = np.nonzero(inner if inner.sum() >= MIN_POINTS else m)
    if len(u) > max_points:
        keep = np.linspace(0, len(u) - 1, max_points).round().astype(int)
        v, u = v[keep], u[keep]
    return np.stack([u, v], 1).astype(np.float32)


def lift(points: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world: np.ndarray) -> np.ndarray:
    """[N, 2] (x, y) sub-pixel points (OpenCV: pixel i's centre at i) -> [N, 3] world points, z from the nearest
    pixel's depth (NaN off the image or where depth is 0), by ``objects3d.unproject``. The
    ray goes through the sub-pixel position: rounding it would make every pixel crossed a step of one pixel's
    width (13 mm at 64² and a metre)."""
    H, W = depth.shape
    u = np.round(points[:, 0]).astype(int)
    v = np.round(points[:, 1]).astype(int)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    z = np.zeros(len(points))
    z[inside] = depth[v[inside], u[inside]]
    return unproject(points[:, 0] + 0.5, points[:, 1] + 0.5, z, K, T_world)  # z = 0 off the image: NaN


def _on(mask: np.ndarray | None, points: np.ndarray) -> np.ndarray:
    """Which (x, y) points fall on ``mask`` (False where there is no mask)."""
    if mask is None:
        return np.zeros(len(points), bool)
    H, W = mask.shape
    u = np.clip(np.round(points[:, 0]).astype(int), 0, W - 1)
    v = np.clip(np.round(points[:, 1]).astype(int), 0, H - 1)
    return np.asarray(mask, bool)[v, u]


def track_steps(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world: np.ndarray, frames: np.ndarray,
                masks: np.ndarray, robot: np.ndarray | None = None) -> np.ndarray:
    """[T, 3] one object's world step (m) from step t-1 to t, the per-axis median over its tracked points; NaN
    where unknown. Its norm is the speed (m/step); a sum over a run is how far the object went.

    rgb [T, H, W, 3] uint8 and depth [T, H, W] (metric z) at full rate; frames [F] key-frame steps; masks
    [F, H, W] the object's masks on them; robot [T, H, W] bool the robot's own pixels (None: none masked).
    """
    import cv2

    from mindvla.teachers.tracking import track_points

    T, H, W = depth.shape
    w = _win(H)
    if robot is not None:  # a point whose window sees the robot is dragged along with it
        robot = np.stack([cv2.dilate(r.astype(np.uint8), np.ones((w, w), np.uint8)) > 0 for r in robot])
    steps = np.full((T, 3), np.nan)
    frames = np.asarray(frames, int)
    for k, t0 in enumerate(frames):
        t1 = int(frames[k + 1]) if k + 1 < len(frames) else T - 1
        pts = seed_points(masks[k])
        if robot is not None:
            pts = pts[~_on(robot[t0], pts)]
        if len(pts) < MIN_POINTS or t1 <= t0:
            continue
        tr, vis = track_points(rgb[t0:t1 + 1], pts, win=w, levels=LEVELS, fb_threshold=max(0.5, FB_MAX * H))
        if robot is not None:
            vis &= ~np.stack([_on(robot[t0 + i], tr[i]) for i in range(len(tr))])
        alive = np.logical_and.accumulate(vis, axis=0)  # a point lost once stays lost until the next key frame
        world = np.stack([lift(tr[i], depth[t0 + i], K, T_world) for i in range(len(tr))])
        for i in range(1, len(tr)):
            d = world[i] - world[i - 1]
            good = alive[i] & np.isfinite(d).all(1)
            if good.sum() >= MIN_POINTS:
                steps[t0 + i] = np.median(d[good], axis=0)
    return steps
