"""The one interface every simulated suite implements (LIBERO, metaworld).

Observation dict returned by ``reset`` and ``step`` (images upright, uint8)::

    agentview_rgb    [H, W, 3] uint8      third-person camera
    eye_in_hand_rgb  [H, W, 3] uint8      wrist camera
    ee_states        [6] (LIBERO: pos + axis-angle) / suite-specific
    gripper_states   [G]
    joint_states     [J]                  where the suite has them
    state            [S] float32          = concat(ee_states, gripper_states), the model's proprio input
    language         str                  the task instruction
  with depth_seg=True also
    agentview_depth  [H, W] float32       metric depth (metres)
    agentview_seg    [H, W] int32         instance ids; names in ``env.instance_names`` (id -> name)
    object_poses     dict name -> [7]     world position + quaternion (w, x, y, z)

Two init-state streams, disjoint by construction:
    evaluation   ``reset(init_state=i)``: the benchmark's fixed init states (LIBERO's init-state files,
                 metaworld ``MT1(task, seed=0).train_tasks``); evaluation plans use only these.
    demos        ``reset_fresh(index, stream_seed)``: fresh placements from a separate seeded stream
                 (LIBERO: the BDDL placement sampler; metaworld: other ``MT1`` seeds); ``mindvla demos``
                 records only from these, so a policy is never evaluated on a start it trained on.
``fingerprint()`` is the first simulator state an episode starts from, as a flat vector: two episodes
whose fingerprints agree within 1e-6 start from the same scene (``mindvla eval`` compares them).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from mindvla.errors import UsageError


class SimError(UsageError):
    """Unknown suite/task or an unusable simulator setting; one line for the user."""


class SimEnv(ABC):
    suite: str  # suite name, e.g. "libero_object", "metaworld_mt10"
    task: str  # task name within the suite
    language: str  # instruction
    action_dim: int  # 7 (LIBERO OSC_POSE + gripper) / 4 (metaworld)
    max_steps: int  # the suite's hard cap for one episode
    instance_names: dict[int, str]  # segmentation id -> instance name (depth_seg=True)
    # step-info keys an episode record folds into its ``progress`` ("min", "max", "final" over the steps); none here
    progress_info: dict[str, tuple[str, ...]] = {}

    @abstractmethod
    def reset(self, init_state: int = 0, seed: int = 0) -> dict[str, Any]:
        """Start an episode from the suite's init state ``init_state`` with ``seed``; returns obs."""

    @abstractmethod
    def reset_fresh(self, index: int, stream_seed: int = 0, seed: int = 0) -> dict[str, Any]:
        """Start an episode from fresh placement ``index`` of the demo stream ``stream_seed``; returns obs."""

    @abstractmethod
    def fingerprint(self) -> np.ndarray:
        """The current scene as a flat float64 vector (object, goal and robot placement)."""

    @abstractmethod
    def render_settings(self) -> dict[str, Any]:
        """What decides the rendered pixels: image size, camera names, field of view."""

    @abstractmethod
    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        """Apply one action; returns (obs, reward, success, info)."""

    @abstractmethod
    def observe(self) -> dict[str, Any]:
        """The observation of the current state (rendered when ``self.cameras``)."""

    @abstractmethod
    def success(self) -> bool:
        """The suite's own success check in the current state (LIBERO: BDDL goal predicates)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the simulator and renderer."""

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
