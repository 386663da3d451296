"""Seeded evaluation: plans (protocols.py), the one entry point (runner.py: ``evaluate``), the parallel resumable
harness (rollout.py), tables (tables.py)."""

from mindvla.evaluation.protocols import (
    PROTOCOLS,
    SUITES,
    build_plan,
    entry_key,
    parse_shard,
    plan_hash,
    protocol_for,
    shard,
)
from mindvla.evaluation.rollout import read_episodes, run_plan
from mindvla.evaluation.runner import evaluate
from mindvla.evaluation.tables import build_tables, compare, mcnemar_exact, summarize, wilson, write_tables

__all__ = [
    "PROTOCOLS", "SUITES", "build_plan", "entry_key", "parse_shard",
    "plan_hash", "protocol_for", "shard",
    "read_episodes", "run_plan", "evaluate", "build_tables", "compare", "mcnemar_exact", "summarize", "wilson",
    "write_tables",
]
