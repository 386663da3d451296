"""Embedded teachers: deterministic stand-ins used when no weights are given (the quick job needs none).

They have the real teachers' output shapes and still carry the target's geometry; every run records
which one produced its supervision (``TeacherSet.names`` -> ``meta.json``).

``GeometryDescriptors`` (VGGT slot, ``default:geom-descriptors-v1``), canonical mode: from each of the
three views take the silhouette ``m`` (as 2m-1), the depth normalised inside the silhouette (minus the
view's median, divided by the standard deviation over all three views) and the unit normals of that
normalised depth surface (``n ~ (-dz/du, -dz/dv, 1)``, pixel grid in units of S/4, zero outside the
eroded silhouette). Level ``j`` (one per aligned VGGT layer) area-pools these five maps to an
``r_j x r_j`` grid, ``r_j = 2^(j+1)`` (2, 4, 8, 16), and appends per view the silhouette fill and an
8-bin histogram of normalised depth; the level vector is L2-normalised and mapped to 2048 dims by a fixed
Gaussian random projection (numpy PCG64, seed ``1000 * mode + 17 * j + input_dim``, entries N(0, 1/in)).
It depends on the views only, so whatever the canonical-view construction normalises (object pose,
scale, position) cannot change it; it is also invariant to any affine change of the depth values.

Frame mode (scene / target crop): the same family from RGB (2x-1 per channel, gray-level gradient
magnitude, an 8-bin gray histogram) plus the mask (2m-1) when given and normalised depth + normals when
given, pooled over the whole frame.

``AreaPoolLatents`` (VAE slot, ``default:area-pool-v1``): each view area-pooled to the latent grid, four
channels: RGB mapped to [-1, 1] and the silhouette as 2m-1 (+1 everywhere when no mask is given).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

VGGT_DEFAULT_NAME = "default:geom-descriptors-v1"
VAE_DEFAULT_NAME = "default:area-pool-v1"

_HIST_EDGES = np.linspace(-3.0, 3.0, 9)


def _one_thread(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run ``fn`` on one torch thread: the stand-ins' ops take microseconds, and torch's intra-op threads cost
    milliseconds each once other processes share the cores (an area pool: 0.05 ms alone, 8 ms on two busy cores).
    It also makes their output independent of the machine's core count (the projection's matmul was not)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        n = torch.get_num_threads()
        if n == 1:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(n)

    return wrapper


def _pool(maps: np.ndarray, r: int) -> np.ndarray:
    # maps [V, C, H, W] -> area-pooled [V, C, r, r] (exact area mean when H, W divide by r)
    t = torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32))
    return F.adaptive_avg_pool2d(t, (r, r)).numpy()


def _erode(mask: np.ndarray) -> np.ndarray:
    m = np.pad(mask, 1, constant_values=False)
    out = np.ones_like(mask)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            out &= m[dy:dy + mask.shape[0], dx:dx + mask.shape[1]]
    return out


def normalise_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[V, H, W] depth -> per-view median removed inside the mask, divided by the joint std; 0 outside."""
    d = np.zeros(depth.shape, np.float64)
    for v in range(len(depth)):
        if mask[v].any():
            d[v] = np.where(mask[v], depth[v] - np.median(depth[v][mask[v]]), 0.0)
    inside = d[mask]
    scale = inside.std() if inside.size > 1 else 0.0
    return (d / scale if scale > 1e-12 else d).astype(np.float32)


def normals(dnorm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Normalised depth [V, H, W] -> unit normals [V, 3, H, W] of that surface, zero off the eroded mask."""
    V, H, W = dnorm.shape
    out = np.zeros((V, 3, H, W), np.float32)
    unit = max(H, W) / 4.0  # pixel grid in units of a quarter of the view
    for v in range(V):
        gy, gx = np.gradient(dnorm[v].astype(np.float64))
        n = np.stack([-gx * unit, -gy * unit, np.ones_like(gx)])
        n /= np.linalg.norm(n, axis=0, keepdims=True)
        out[v] = np.where(_erode(mask[v])[None], n, 0.0)
    return out


def _hist(values: np.ndarray) -> np.ndarray:
    if values.size == 0:
        return np.zeros(len(_HIST_EDGES) - 1, np.float32)
    h, _ = np.histogram(np.clip(values, -2.999, 2.999), bins=_HIST_EDGES)
    return (h / values.size).astype(np.float32)


class _Projector:
    """Fixed seeded Gaussian projections, one per (mode, level, input width), cached."""

    def __init__(self, dim: int):
        self.dim = dim
        self._cache: dict[tuple[int, int, int], torch.Tensor] = {}

    def __call__(self, x: np.ndarray, mode: int, level: int) -> np.ndarray:
        # x [N, in] -> rows L2-normalised, projected -> [N, dim]
        n_in = x.shape[1]
        key = (mode, level, n_in)
        if key not in self._cache:
            rng = np.random.Generator(np.random.PCG64(1000 * mode + 17 * level + n_in))
            P = (rng.standard_normal((n_in, self.dim)) / np.sqrt(n_in)).astype(np.float32)
            self._cache[key] = torch.from_numpy(P)
        x = x.astype(np.float32)
        x = x / (np.linalg.norm(x, axis=1, keepdims=True) + 1e-12)
        return (torch.from_numpy(x) @ self._cache[key]).numpy()


class GeometryDescriptors:
    """VGGT-slot default: multi-level silhouette / depth / normal descriptors, [J, dim] per target."""

    name = VGGT_DEFAULT_NAME

    def __init__(self, n_levels: int = 4, dim: int = 2048):
        self.n_levels = n_levels
        self.dim = dim
        self._project = _Projector(dim)

    def _levels(self, maps: list[np.ndarray], stats: np.ndarray, mode: int) -> np.ndarray:
        # N items of maps [V, C, H, W] (same V, C), stats [N, k] -> [N, J, dim], one projection per level
        out = []
        for j in range(self.n_levels):
            vecs = [_pool(m, 2 ** (j + 1)).ravel() for m in maps]  # (crops smaller than the grid replicate)
            out.append(self._project(np.concatenate([np.stack(vecs), stats], axis=1), mode, j))
        return np.stack(out, axis=1).astype(np.float32)

    @_one_thread
    def canonical(self, rgb: np.ndarray | None, depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Three views: depth [3, S, S] float, mask [3, S, S] bool (rgb unused) -> [J, dim] float32."""
        mask = np.asarray(mask, bool)
        d = normalise_depth(np.nan_to_num(np.asarray(depth, np.float64), posinf=0.0, neginf=0.0), mask)
        maps = np.concatenate([(2.0 * mask - 1.0)[:, None], d[:, None], normals(d, mask)], axis=1)
        stats = np.concatenate([np.concatenate([[mask[v].mean()], _hist(d[v][mask[v]])]) for v in range(len(mask))])
        return self._levels([maps], stats[None], mode=0)[0]

    @_one_thread
    def frames(self, frames: np.ndarray | list[np.ndarray], depth: np.ndarray | None = None,
               mask: np.ndarray | None = None) -> np.ndarray:
        """[N, H, W, 3] uint8 or a list of crops (+ depth [N, H, W], mask [N, H, W]) -> [N, J, dim] float32,
        each frame alone."""
        maps, stats = [], []
        for i, img in enumerate(frames):
            x = np.asarray(img).astype(np.float32) / 255.0
            gray = x.mean(axis=-1)
            gy, gx = np.gradient(gray) if min(gray.shape) > 1 else (np.zeros_like(gray),) * 2
            chans = [2 * x.transpose(2, 0, 1) - 1, (np.hypot(gx, gy) * 4)[None]]
            st = [_hist(4 * (gray.ravel() - 0.5))]
            if mask is not None:
                m = np.asarray(mask[i], bool)
                chans.append((2.0 * m - 1.0)[None])
                st.append(np.array([m.mean()], np.float32))
            if depth is not None:
                m = np.asarray(mask[i], bool) if mask is not None else np.isfinite(depth[i])
                d = normalise_depth(np.nan_to_num(np.asarray(depth[i], np.float64))[None], m[None])
                chans += [d, normals(d, m[None])[0]]
                st.append(_hist(d[0][m]))
            maps.append(np.concatenate(chans, axis=0)[None])
            stats.append(np.concatenate(st))
        if not maps:
            return np.zeros((0, self.n_levels, self.dim), np.float32)
        return self._levels(maps, np.stack(stats), mode=1 + maps[0].shape[1])


class AreaPoolLatents:
    """VAE-slot default: views area-pooled to the latent grid, RGB in [-1, 1] + silhouette -> [3, 4, g, g]."""

    name = VAE_DEFAULT_NAME

    def __init__(self, latent_grid: int = 28):
        self.latent_grid = latent_grid

    @_one_thread
    def encode_views(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        x = np.asarray(rgb, np.float32).transpose(0, 3, 1, 2) / 127.5 - 1.0  # [3, 3, S, S]
        m = np.ones(x[:, :1].shape, np.float32) if mask is None else 2.0 * np.asarray(mask, bool)[:, None] - 1.0
        return _pool(np.concatenate([x, m], axis=1), self.latent_grid).astype(np.float32)
