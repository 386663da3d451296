"""The one evaluation entry point: a policy on a plan into an evaluation folder, then its tables.

    from mindvla.evaluation.runner import evaluate
    from mindvla.evaluation.protocols import build_plan
    plan = build_plan("libero_goal")
    records = evaluate(policy, "libero_goal", plan, "runs/a6/eval/libero_goal", workers=4)

``mindvla eval``, the ablation grid and the bench all evaluate through it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from mindvla.evaluation.protocols import plan_hash, protocol_for, shard
from mindvla.evaluation.rollout import read_episodes, run_plan
from mindvla.evaluation.tables import write_tables


def evaluate(policy: Any, suite: str, plan: list[dict[str, Any]], out_dir: str | Path, *,
             part: tuple[int, int] = (0, 1), protocol: str | None = None, label: str = "run", workers: int = 1,
             videos: int = 0, rrd: bool = False, image_size: int | None = None, progress: bool | None = None,
             allow_train_init_states: bool = False) -> list[dict[str, Any]]:
    """Run shard ``part`` = (i, n) of ``plan`` with ``policy`` into ``out_dir`` (finished episodes are kept),
    then write ``summary.json`` and the tables; returns every finished record of the folder.

    Each episode records ``label`` (what the policy is: "run", "expert", "replay", a server URL), the protocol's
    name when ``protocol`` is given, and a policy server's metadata. Under torchrun only rank 0 writes tables."""
    out_dir = Path(out_dir)
    extra: dict[str, Any] = {"policy": label}
    if protocol is not None:
        extra["protocol"] = protocol_for(suite, protocol).name
    if hasattr(policy, "metadata"):
        extra["server_metadata"] = policy.metadata
    run_plan(policy, suite, shard(plan, *part), out_dir, plan_hash=plan_hash(plan), full_plan=plan, shard=part,
             workers=workers, videos=videos, rrd=rrd, image_size=image_size, progress=progress, extra=extra,
             allow_train_init_states=allow_train_init_states)
    if int(os.environ.get("RANK", "0")) != 0:
        return []
    records = read_episodes(out_dir)
    write_tables(out_dir, records)
    return records
