"""Policies behind one API (``reset(batch_size)``, ``reset_env(i, seed)``, ``act(obs_batch) -> [B, A]``):

    learned.py   a trained run directory (``load_policy``)
    expert.py    the suite's scripted expert (actions computed in the simulator workers)
    replay.py    open-loop replay of another init state's demo (blind floor)
    remote.py    an openpi-compatible websocket policy server (client), and ``mindvla serve`` (server)
"""

from __future__ import annotations

from typing import Any

from mindvla.errors import UsageError
from mindvla.policies.expert import ExpertPolicy
from mindvla.policies.learned import load_policy
from mindvla.policies.replay import ReplayPolicy

__all__ = ["ExpertPolicy", "ReplayPolicy", "load_policy", "make_policy"]


def make_policy(run: str | None = None, policy: str | None = None, device: str = "cpu",
                checkpoint: str | None = None, seed: int = 0) -> Any:
    """The policy named on the command line: ``--run RUN_DIR [--checkpoint C]``, ``expert``, ``replay:FILE`` or
    ``ws://HOST:PORT`` (a policy server, ``mindvla.policies.remote``)."""
    if (run is None) == (policy is None):
        raise UsageError("give exactly one of --run RUN_DIR or --policy expert|replay:FILE|ws://HOST:PORT")
    if policy == "expert":
        return ExpertPolicy()
    if policy is not None and policy.startswith(("ws://", "wss://")):
        from mindvla.policies.remote import RemotePolicy  # optional: needs websockets and msgpack

        return RemotePolicy(policy)
    if policy is not None:
        if not policy.startswith("replay:") or len(policy) == len("replay:"):
            raise UsageError(f"unknown --policy {policy!r}; valid: expert, replay:DEMO_HDF5, ws://HOST:PORT")
        return ReplayPolicy(policy[len("replay:"):])
    return load_policy(run, device=device, checkpoint=checkpoint, seed=seed)
