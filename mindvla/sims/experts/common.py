"""Constants, settings and rotation helpers shared by the LIBERO expert's parts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

POS_SCALE = 0.05  # metres per unit OSC position action (controller output_max)
ROT_SCALE = 0.5  # radians per unit OSC rotation action
OPEN, CLOSE = -1.0, 1.0
SETTLE_STEPS = 30  # steps to wait after the plan for the goal to hold (objects settling) before giving up


@dataclass
class ExpertConfig:
    pos_noise: float = 0.004  # std (m) of waypoint jitter
    act_noise: float = 0.03  # std of action noise (action units)
    max_speed: float = 0.8  # cap of the position action per step (x 5 cm)
    hover: float = 0.10  # approach height above the grasp point (m)
    carry_clear: float = 0.06  # clearance of the held object above obstacles while carrying (m)


def rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of rotation matrix R."""
    return Rotation.from_matrix(R).as_rotvec()


def proj_max(lo: np.ndarray, hi: np.ndarray, u: np.ndarray) -> float:
    """Largest projection on direction u of a point of the box [lo, hi]."""
    return float(np.sum(np.maximum(lo * u, hi * u)))
