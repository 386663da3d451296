"""The LIBERO expert: the BDDL goal in execution order, as a plan of primitives, one action per step."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from mindvla.sims.experts.articulated import Articulated
from mindvla.sims.experts.common import OPEN, SETTLE_STEPS, ExpertConfig
from mindvla.sims.experts.grasp import Grasping
from mindvla.sims.experts.motion import Motion
from mindvla.sims.experts.scene import Scene


class LiberoExpert(Motion, Grasping, Articulated):
    """BDDL-goal-driven scripted expert: ``reset(obs)`` then ``act(obs) -> [7]`` each step."""

    def __init__(self, env: Any, seed: int = 0, config: ExpertConfig | None = None):
        self.env = env
        self.cfg = config or ExpertConfig()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.done = False
        self.failed = False
        self.stage = ""
        self._gen: Iterator[np.ndarray] | None = None
        self.push_plates = True  # plates to table regions are pushed (picking by the low rim slips)

    # -- episode -----------------------------------------------------------------------------
    def reset(self, obs: dict[str, Any] | None = None, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = seed
        self.rng = np.random.default_rng(self.seed)
        self.seed += 1  # the next episode differs unless reseeded
        self.s = Scene(self.env)
        self.R0 = self.s.eef_R()  # top-down gripper orientation at the start
        self.c0 = self.R0.T @ self.s.finger_axis()  # closing axis in the gripper frame
        self.grip = OPEN
        self.done = self.failed = False
        self._idle = 0
        self._gen = self._plan()

    def act(self, obs: dict[str, Any] | None = None) -> np.ndarray:
        if self._gen is None:
            self.reset(obs)
        try:
            return next(self._gen)
        except StopIteration:
            self.done = True  # plan finished: hold still; give up if the goal does not hold after SETTLE
            self._idle += 1
            if self._idle > SETTLE_STEPS and not self.env.success():
                self.failed = True
            return self._hold()

    def _hold(self) -> np.ndarray:
        a = np.zeros(7)
        a[6] = self.grip
        return a

    # -- planning ----------------------------------------------------------------------------
    def _plan(self) -> Iterator[np.ndarray]:
        for _ in range(5):  # let objects settle
            yield self._hold()
        for pred in self._ordered_goal():
            kind, args = pred[0].lower(), pred[1:]
            self.stage = " ".join(pred)
            if kind in ("on", "in"):
                obj, target = args
                if self.s.pred(kind, obj, target):
                    continue
                if self._is_drawer(target) and not self.s.pred("open", target):
                    if self._under_drawer(obj, target):  # the open drawer would cover obj: move it aside first
                        yield from self.stash(obj, target)
                    yield from self.open_(target)
                if self._is_door(target) and not self.s.pred("open", self._door_of(target)):
                    yield from self.open_(self._door_of(target))
                if self.push_plates and "plate" in obj and self.s.is_site(target) and "table" in target:
                    yield from self.push(obj, target)
                elif self._is_door(target):  # into a microwave: through its front opening, hand kept outside
                    ok = yield from self.insert(obj, target)
                    if not ok and not self.s.pred(kind, obj, target):
                        yield from self.insert(obj, target)  # one retry
                else:
                    ok = yield from self.pick(obj)
                    if not ok:
                        ok = yield from self.pick(obj)  # one retry
                    yield from self.place(obj, target)
            elif kind == "open":
                if not self.s.pred("open", args[0]):
                    yield from self.open_(args[0])
            elif kind == "close":
                if not self.s.pred("close", args[0]):
                    yield from self.close_(args[0])
            elif kind == "turnon":
                if not self.s.pred("turnon", args[0]):
                    yield from self.turn(args[0], on=True)
            elif kind == "turnoff":
                if not self.s.pred("turnoff", args[0]):
                    yield from self.turn(args[0], on=False)
            else:
                self.failed = True
                return
        self.stage = "done"

    def _ordered_goal(self) -> list[list[str]]:
        """Goal predicates in execution order: a drawer / door is closed after putting things into it."""
        goal = [list(p) for p in self.env.goal]

        def into(p: list[str], c: list[str]) -> bool:
            return len(p) == 3 and p[0].lower() in ("in", "on") and p[2].startswith(c[1])

        late = [c for c in goal if c[0].lower() == "close" and any(into(p, c) for p in goal)]
        out = [p for p in goal if p not in late]
        for c in late:
            last = max(i for i, p in enumerate(out) if into(p, c))
            out.insert(last + 1, c)
        return out
