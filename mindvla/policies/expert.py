"""The suite's scripted expert through the policy API: its actions come from the simulator workers.

It needs privileged simulator state, so each worker runs the expert and puts ``expert_action`` into the
observation; ``ExpertPolicy.act`` returns those, through the same batching path as a network.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class ExpertPolicy:
    """The suite's scripted expert through the policy API (actions computed in the workers)."""

    needs_expert = True
    needs_images = False
    action_dim = None
    state_dim = None
    checkpoint_hash = "expert"
    config: dict[str, Any] = {"policy": "expert"}

    def reset(self, batch_size: int) -> None:
        pass

    def reset_env(self, i: int, seed: int | None = None) -> None:
        pass

    def act(self, obs_batch: list[dict[str, Any]]) -> np.ndarray:
        return np.stack([np.asarray(o["expert_action"], np.float32) for o in obs_batch])
