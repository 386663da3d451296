"""Action and state normalisation: per-dimension min/max to [-1, 1], saved as ``stats.json``.

Min/max (not mean/std) is used, as in DreamVLA and diffusion_policy: the diffusion head samples in a
bounded range, and a gripper command of -1/+1 stays exactly -1/+1. A dimension that never varies in the
training demos (max == min) maps to 0 and unnormalises back to its constant value.

Actions can also be scaled per instruction (``train.action_norm=instruction``), as Octo and OpenVLA scale
per dataset: in a multi-task run each task's actions then span [-1, 1], instead of a task with small moves
(reach-v3) using half the range that other tasks' saturating experts set. An instruction the run never saw
falls back to the range over all demos. States are always normalised over all demos.

``stats.json``::

    {"method": "minmax", "action": {"min": [...], "max": [...]}, "state": {"min": [...], "max": [...]},
     "action_by_instruction": {"<instruction>": {"min": [...], "max": [...]}, ...},  # only when per instruction
     "action_dim": A, "state_dim": S, "n_steps": N}
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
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
    """The action and state normalisers of a run (``by_instruction``: per-instruction action normalisers)."""

    def __init__(self, action: Normalizer, state: Normalizer, n_steps: int = 0,
                 by_instruction: dict[str, Normalizer] | None = None):
        self.action = action
        self.state = state
        self.n_steps = n_steps
        self.by_instruction = dict(by_instruction or {})

    def action_for(self, instruction: str) -> Normalizer:
        """The action normaliser of ``instruction``: its own if the run has one, else the global one."""
        return self.by_instruction.get(instruction, self.action)

    @property
    def action_dim(self) -> int:
        return self.action.dim

    @property
    def state_dim(self) -> int:
        return self.state.dim

    def to_dict(self) -> dict[str, Any]:
        d = {"method": "minmax", "action": self.action.to_dict(), "state": self.state.to_dict(),
             "action_dim": self.action_dim, "state_dim": self.state_dim, "n_steps": self.n_steps}
        if self.by_instruction:
            d["action_by_instruction"] = {k: n.to_dict() for k, n in self.by_instruction.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "stats") -> Stats:
        try:
            if d.get("method", "minmax") != "minmax":
                raise ValueError(f"unknown method {d.get('method')!r}")
            a = _normalizer(d["action"])
            s = _normalizer(d["state"])
            by = {str(k): _normalizer(v) for k, v in d.get("action_by_instruction", {}).items()}
            if any(n.dim != a.dim for n in by.values()):
                raise ValueError("an instruction's action range has another length than 'action'")
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise RunError(f"{source}: corrupt normalisation statistics ({e})") from None
        return cls(a, s, int(d.get("n_steps", 0)), by)


def _normalizer(d: dict[str, Any]) -> Normalizer:
    lo, hi = np.array(d["min"], float), np.array(d["max"], float)
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ValueError("min and max must be lists of the same length")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError("non-finite values")
    return Normalizer(lo, hi)


def compute_stats(actions: Iterable[np.ndarray], states: Iterable[np.ndarray],
                  instructions: Sequence[str] | None = None) -> Stats:
    """Per-dimension min/max over every step of the given ``[T, A]`` actions and ``[T, S]`` states.

    With ``instructions`` (one per demo), also the action min/max of each instruction's demos.
    """
    acts = [np.asarray(a, np.float64) for a in actions]
    sts = [np.asarray(s, np.float64) for s in states]
    if not acts:
        raise ValueError("compute_stats needs at least one demo")
    a = np.concatenate(acts, 0)
    s = np.concatenate(sts, 0)
    by: dict[str, Normalizer] = {}
    if instructions is not None:
        if len(instructions) != len(acts):
            raise ValueError(f"{len(instructions)} instructions for {len(acts)} demos")
        for key in dict.fromkeys(instructions):
            g = np.concatenate([x for x, k in zip(acts, instructions) if k == key], 0)
            by[key] = Normalizer(g.min(0), g.max(0))
    return Stats(Normalizer(a.min(0), a.max(0)), Normalizer(s.min(0), s.max(0)), n_steps=int(a.shape[0]),
                 by_instruction=by)


def save_stats(stats: Stats, path: str | Path) -> None:
    atomic_write_json(path, stats.to_dict())


def load_stats(path: str | Path) -> Stats:
    """Read ``stats.json``; a missing or corrupt file is a RunError (never silently skipped)."""
    path = Path(path)
    if not path.exists():
        raise RunError(f"{path}: missing normalisation statistics (stats.json); the run cannot be used")
    return Stats.from_dict(read_json(path, "normalisation statistics"), source=str(path))
