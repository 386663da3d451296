"""Dynamic-region masks per frame (the L_dyn target): pixels that move between step t and t+1.

A pixel is dynamic at step t when any of
* its grey level changes by more than ``diff_thresh`` (0-255) from t to t+1 (frame differencing),
* its metric depth changes by more than ``depth_thresh`` metres (when depth was recorded),
* a point tracked there (OpenCV Lucas-Kanade on a regular grid, ``teachers.tracking.track_points``)
  moves more than ``track_px`` pixels from t to t+1 and lies within ``2 * grid`` pixels of a changed
  pixel (this fills the textureless inside of a moving object, which differencing misses, while LK
  drift on static texture far from any change is ignored),
then the union is dilated by ``dilate`` pixels (at the output resolution) and resized to ``out_size``².
The last step repeats the previous one's mask.
"""

from __future__ import annotations

import numpy as np


def _resize_mask(m: np.ndarray, size: int) -> np.ndarray:
    import cv2

    return cv2.resize(m.astype(np.uint8), (size, size), interpolation=cv2.INTER_AREA) > 0


def dynamic_masks(rgb: np.ndarray, depth: np.ndarray | None = None, out_size: int = 32, diff_thresh: float = 12.0,
                  depth_thresh: float = 0.01, track: bool = True, grid: int = 4, track_px: float = 0.75,
                  dilate: int = 1) -> np.ndarray:
    """rgb [T, H, W, 3] uint8 (depth [T, H, W]) → dyn [T, out_size, out_size] uint8 in {0, 1}."""
    import cv2

    rgb = np.asarray(rgb)
    T, H, W = rgb.shape[:3]
    out = np.zeros((T, out_size, out_size), np.uint8)
    if T < 2:
        return out
    grey = rgb.astype(np.float32).mean(-1)
    moving = np.abs(np.diff(grey, axis=0)) > diff_thresh  # [T-1, H, W]
    if depth is not None:
        d = np.asarray(depth, np.float32)
        valid = (d[1:] > 0) & (d[:-1] > 0)
        moving |= (np.abs(np.diff(d, axis=0)) > depth_thresh) & valid
    if track:
        from mindvla.teachers.tracking import track_points

        ring = np.ones((4 * grid + 1, 4 * grid + 1), np.uint8)
        near_change = [cv2.dilate(moving[t].astype(np.uint8), ring) > 0 for t in range(T - 1)]

        ys, xs = np.mgrid[grid // 2:H:grid, grid // 2:W:grid]
        pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
        tracks, vis = track_points(rgb, pts)
        step = np.linalg.norm(np.diff(tracks, axis=0), axis=-1)  # [T-1, N]
        hit = (step > track_px) & vis[1:] & vis[:-1]
        for t in np.nonzero(hit.any(1))[0]:
            p = tracks[t][hit[t]].round().astype(int)
            p[:, 0] = p[:, 0].clip(0, W - 1)
            p[:, 1] = p[:, 1].clip(0, H - 1)
            m = np.zeros((H, W), np.uint8)
            m[p[:, 1], p[:, 0]] = 1
            moving[t] |= (cv2.dilate(m, np.ones((grid, grid), np.uint8)) > 0) & near_change[t]
    kernel = np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8)
    for t in range(T - 1):
        small = _resize_mask(moving[t], out_size)
        out[t] = cv2.dilate(small.astype(np.uint8), kernel) if dilate > 0 else small
    out[-1] = out[-2]
    return out
