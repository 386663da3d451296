"""Open-loop replay of demonstrations through the policy API: the blind floor of the quick benchmark."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from mindvla.errors import UserError
from mindvla.formats.hdf5 import DemoFile
from mindvla.runs import file_sha256


class ReplayError(UserError):
    """A demo file or folder that cannot be replayed."""


class ReplayPolicy:
    """Open-loop replay of a demonstration's actions (blind).

    An episode on init state s replays a demo recorded on another init state (demo attr ``init_state``;
    demos without it count as other): the k-th of those, k = episode mod their number. Replaying the demo
    of the very same init state would reproduce it step for step in a deterministic simulator, which says
    nothing about how much of the task can be done without looking.
    """

    needs_expert = False
    needs_images = False
    state_dim = None

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise ReplayError(f"{self.path}: no such demo file or folder")
        files = sorted(self.path.glob("*.hdf5")) if self.path.is_dir() else [self.path]
        if not files:
            raise ReplayError(f"{self.path}: folder holds no .hdf5 demo files")
        self.actions: dict[str, list[np.ndarray]] = {}
        self.init_states: dict[str, list[int | None]] = {}
        h = []
        for f in files:
            with DemoFile(f) as d:
                names = d.demo_names()
                self.actions[f.stem] = [np.asarray(d.require(n, "actions")[()], np.float32) for n in names]
                self.init_states[f.stem] = [_int_or_none(d.data[n].attrs.get("init_state")) for n in names]
            if not self.actions[f.stem]:
                raise ReplayError(f"{f}: holds no demos")
            h.append(file_sha256(f))
        self.action_dim = int(next(iter(self.actions.values()))[0].shape[-1])
        self.checkpoint_hash = "replay-" + hashlib.sha256("".join(h).encode()).hexdigest()[:12]
        self.config = {"policy": f"replay:{self.path}"}
        self._t: list[int] = []

    def _demos_for(self, task: str) -> str:
        if task in self.actions:
            return task
        if len(self.actions) == 1:
            return next(iter(self.actions))
        raise ReplayError(f"{self.path}: no demo file for task {task!r} (expected {task}.hdf5)")

    def demo_for(self, task: str, episode: int, init_state: int | None) -> np.ndarray:
        """The actions replayed in ``episode`` of ``task`` started from ``init_state``."""
        key = self._demos_for(task)
        demos, states = self.actions[key], self.init_states[key]
        other = [a for a, s in zip(demos, states) if s is None or init_state is None or s != init_state] or demos
        return other[int(episode) % len(other)]

    def reset(self, batch_size: int) -> None:
        self._t = [0] * batch_size

    def reset_env(self, i: int, seed: int | None = None) -> None:
        self._t[i] = 0

    def act(self, obs_batch: list[dict[str, Any]]) -> np.ndarray:
        out = np.zeros((len(obs_batch), self.action_dim), np.float32)
        for i, o in enumerate(obs_batch):
            acts = self.demo_for(o["eval_task"], o["eval_episode"], _int_or_none(o.get("eval_init_state")))
            out[i] = acts[min(self._t[i], len(acts) - 1)]  # hold the last action past the demo's end
            self._t[i] += 1
        return out


def _int_or_none(v: Any) -> int | None:
    try:
        return None if v is None else int(v)
    except (TypeError, ValueError):
        return None
