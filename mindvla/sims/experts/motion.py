"""Waypoint motion of the LIBERO expert on OSC_POSE deltas: frames, moves, gripper, jitter."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from mindvla.sims.experts.common import POS_SCALE, ROT_SCALE, rotvec, rz


class Motion:
    """Moves the end effector to a pose; a mixin of ``LiberoExpert`` (reads ``self.s``, ``self.cfg``, ``self.rng``)."""

    # -- low-level control ---------------------------------------------------------------------
    def _R_yaw(self, yaw: float) -> np.ndarray:
        return rz(yaw) @ self.R0

    def _frame_with(self, closing: np.ndarray, approach: np.ndarray) -> np.ndarray:
        """Gripper orientation whose closing axis is ``closing`` and approach (fingers) ``approach``."""
        a0 = self.R0.T @ np.array([0, 0, -1.0])  # approach axis in the gripper frame (points down at start)
        c0 = self.c0 - a0 * (self.c0 @ a0)
        c0 /= np.linalg.norm(c0)
        b0 = np.cross(a0, c0)
        cw = closing / np.linalg.norm(closing)
        aw = approach - cw * (approach @ cw)
        aw /= np.linalg.norm(aw)
        bw = np.cross(aw, cw)
        return np.stack([cw, aw, bw], 1) @ np.stack([c0, a0, b0], 1).T

    def yaw_for_axis(self, axis: np.ndarray) -> float:
        """Yaw (about world z) that aligns the closing axis with horizontal ``axis`` (mod pi, smallest)."""
        c = self.R0 @ self.c0
        a0 = np.arctan2(c[1], c[0])
        a1 = np.arctan2(axis[1], axis[0])
        y = (a1 - a0 + np.pi / 2) % np.pi - np.pi / 2
        return float(y)

    def _action(self, target: np.ndarray, R_des: np.ndarray, grip: float, speed: float | None = None) -> np.ndarray:
        s = self.s
        dp = (target - s.eef()) / POS_SCALE
        vmax = self.cfg.max_speed if speed is None else speed
        n = np.linalg.norm(dp)
        if n > vmax:
            dp = dp / n * vmax
        dr = rotvec(R_des @ s.eef_R().T) / ROT_SCALE
        dr = np.clip(dr, -0.6, 0.6)
        a = np.concatenate([dp, dr, [grip]])
        a[:6] += self.rng.normal(0, self.cfg.act_noise, 6) * (n > 0.3)
        return np.clip(a, -1, 1)

    def move(self, target: np.ndarray, yaw: float | np.ndarray, tol: float = 0.008, max_steps: int = 80,
             speed: float | None = None, until: Any = None) -> Iterator[np.ndarray]:
        """Go to ``target`` with gripper yaw ``yaw`` (top-down) or orientation matrix ``yaw`` [3, 3]."""
        R = yaw if isinstance(yaw, np.ndarray) else self._R_yaw(yaw)
        for _ in range(max_steps):
            if until is not None and until():
                return
            err = np.linalg.norm(target - self.s.eef())
            ang = np.linalg.norm(rotvec(R @ self.s.eef_R().T))
            if err < tol and ang < 0.08:
                return
            yield self._action(target, R, self.grip, speed)

    def gripper(self, value: float, steps: int = 12) -> Iterator[np.ndarray]:
        self.grip = value
        hold = self.s.eef().copy()
        R = self.s.eef_R()
        for _ in range(steps):
            a = self._action(hold, R, value)
            a[3:6] = 0
            yield a

    def jitter(self, scale: float = 1.0) -> np.ndarray:
        return self.rng.normal(0, self.cfg.pos_noise * scale, 3)
