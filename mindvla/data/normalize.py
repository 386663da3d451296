"""Action and state normalisation: per-dimension min/max to [-1, 1], saved as ``stats.json``.

Min/max (not mean/std) is used, as in DreamVLA and diffusion_policy: the diffusion head samples in a
bounded range, and a gripper command of -1/+1 stays exactly -1/+1. A dimension that never varies in the
training demos (max == min) maps to 0 and unnormalises back to its constant value.

``stats.json``::

    {"method": "minmax", "action": {"min": [...], "max": [...]}, "state": {"min": [...], "max": [...]},
     "action_dim": A, "state_dim": S, "n_steps": N}
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mindvla.runs import RunError, atomic_write_json, read_json

EPS = 1e-8


class Normalizer:
    """Maps one quantity (actions or states) between raw units and [-1, 1] per dimension."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        self.lo = np.asarray(lo, np.float64)
        self.hi = np.asarray(hi, np.float64)
        span = self.hi - self.lo
        self.const = span < EPS
        self.half = np.where(self.const, 1.0, span / 2.0)
        self.mid = (self.hi + self.lo) / 2.0

    @property
    def dim(self) -> int:
        return int(self.lo.shape[0])

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Raw ``[..., D]`` -> ``[..., D]`` float32 in [-1, 1] on the training range."""
        y = (np.asarray(x, np.float64) - self.mid) / self.half
        return np.where(self.const, 0.0, y).astype(np.float32)

    def unnormalize(self, y: np.ndarray | torch.Tensor) -> np.ndarray:
        """Inverse of ``normalize`` (float32 numpy)."""
        if isinstance(y, torch.Tensor):
            y = y.detach().float().cpu().numpy()
        x = np.asarray(y, np.float64) * self.half + self.mid
        return np.where(self.const, self.mid, x).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"min": self.lo.tolist(), "max": self.hi.tolist()}


class Stats:
    """The action and state normalisers of a run."""

    def __init__(self, action: Normalizer, state: Normalizer, n_steps: int = 0):
        self.action = action
        self.state = state
        self.n_steps = n_steps

    @property
    def action_dim(self) -> int:
        return self.action.dim

    @property
    def state_dim(self) -> int:
        return self.state.dim

    def to_dict(self) -> dict[str, Any]:
        return {"method": "minmax", "action": self.action.to_dict(), "state": self.state.to_dict(),
                "action_dim": self.action_dim, "state_dim": self.state_dim, "n_steps": self.n_steps}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "stats") -> Stats:
        try:
            if d.get("method", "minmax") != "minmax":
                raise ValueError(f"unknown method {d.get('method')!r}")
            a = Normalizer(np.array(d["action"]["min"], float), np.array(d["action"]["max"], float))
            s = Normalizer(np.array(d["state"]["min"], float), np.array(d["state"]["max"], float))
            if a.lo.shape != a.hi.shape or s.lo.shape != s.hi.shape or a.lo.ndim != 1 or s.lo.ndim != 1:
                raise ValueError("min and max must be lists of the same length")
            if not (np.isfinite(a.lo).all() and np.isfinite(a.hi).all() and np.isfinite(s.lo).all()
                    and np.isfinite(s.hi).all()):
                raise ValueError("non-finite values")
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise RunError(f"{source}: corrupt normalisation statistics ({e})") from None
        return cls(a, s, int(d.get("n_steps", 0)))


def compute_stats(actions: Iterable[np.ndarray], states: Iterable[np.ndarray]) -> Stats:
    """Per-dimension min/max over every step of the given ``[T, A]`` actions and ``[T, S]`` states."""
    acts = [np.asarray(a, np.float64) for a in actions]
    sts = [np.asarray(s, np.float64) for s in states]
    if not acts:
        raise ValueError("compute_stats needs at least one demo")
    a = np.concatenate(acts, 0)
    s = np.concatenate(sts, 0)
    return Stats(Normalizer(a.min(0), a.max(0)), Normalizer(s.min(0), s.max(0)), n_steps=int(a.shape[0]))


def save_stats(stats: Stats, path: str | Path) -> None:
    atomic_write_json(path, stats.to_dict())


def load_stats(path: str | Path) -> Stats:
    """Read ``stats.json``; a missing or corrupt file is a RunError (never silently skipped)."""
    path = Path(path)
    if not path.exists():
        raise RunError(f"{path}: missing normalisation statistics (stats.json); the run cannot be used")
    return Stats.from_dict(read_json(path, "normalisation statistics"), source=str(path))
