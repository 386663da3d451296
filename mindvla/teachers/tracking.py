"""Point tracking with OpenCV pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``).

Points sampled inside a target's mask are tracked frame to frame through a demonstration; supervision
building uses the tracks for push-phase detection and dynamic-region masks. Each step is checked
forward-backward: a point whose backward track misses its start by more than ``fb_threshold`` pixels,
that leaves the image, or that LK reports lost, becomes invisible and stays at its last position.
"""

from __future__ import annotations

import numpy as np

from mindvla.errors import UserError


def sample_points_in_mask(mask: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` pixel centres (x, y) float32 drawn from a boolean mask [H, W] (seeded; with replacement only
    when the mask has fewer than ``n`` pixels); an empty mask gives a [0, 2] array."""
    ys, xs = np.nonzero(np.asarray(mask, bool))
    if len(xs) == 0 or n <= 0:
        return np.zeros((0, 2), np.float32)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(xs), size=n, replace=len(xs) < n)
    return np.stack([xs[idx], ys[idx]], axis=1).astype(np.float32)


def _gray(frame: np.ndarray) -> np.ndarray:
    import cv2

    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)


def track_points(frames: np.ndarray, points: np.ndarray, win: int = 15, levels: int = 3,
                 fb_threshold: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Track ``points`` [N, 2] (x, y) given in frame 0 through ``frames`` [T, H, W, 3] uint8.

    Returns ``tracks`` [T, N, 2] float32 and ``visible`` [T, N] bool (frame 0: points inside the image).
    ``fb_threshold`` <= 0 disables the forward-backward check.
    """
    import cv2

    frames = np.asarray(frames)
    if frames.ndim not in (3, 4) or frames.dtype != np.uint8:
        raise UserError(f"track_points: frames must be [T, H, W(, 3)] uint8, got {frames.shape} {frames.dtype}")
    pts = np.asarray(points, np.float32).reshape(-1, 2)
    T, H, W = frames.shape[:3]
    tracks = np.zeros((T, len(pts), 2), np.float32)
    visible = np.zeros((T, len(pts)), bool)
    if T == 0 or len(pts) == 0:
        return tracks, visible
    inside = lambda p: (p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)  # noqa: E731
    tracks[0], visible[0] = pts, inside(pts)
    lk = dict(winSize=(win, win), maxLevel=levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    prev = _gray(frames[0])
    for t in range(1, T):
        cur = _gray(frames[t])
        p0 = tracks[t - 1].reshape(-1, 1, 2).copy()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **lk)
        ok = st.reshape(-1).astype(bool) & visible[t - 1]
        p1 = p1.reshape(-1, 2)
        if fb_threshold > 0:
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1.reshape(-1, 1, 2).copy(), None, **lk)
            fb = np.linalg.norm(pb.reshape(-1, 2) - tracks[t - 1], axis=1)
            ok &= stb.reshape(-1).astype(bool) & (fb < fb_threshold)
        ok &= inside(p1) & np.isfinite(p1).all(axis=1)
        tracks[t] = np.where(ok[:, None], p1, tracks[t - 1])
        visible[t] = ok
        prev = cur
    return tracks, visible
