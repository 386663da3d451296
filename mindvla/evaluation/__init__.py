"""Seeded evaluation: plans (protocols.py), the parallel resumable harness (rollout.py), tables (tables.py)."""

from mindvla.evaluation.protocols import (
    PROTOCOLS,
    SUITES,
    build_plan,
    chain_is_valid,
    entry_key,
    fixed_chains,
    parse_shard,
    plan_hash,
    protocol_for,
    shard,
    stable_seed,
)
from mindvla.evaluation.rollout import ExpertPolicy, ReplayPolicy, make_policy, read_episodes, run_plan
from mindvla.evaluation.tables import build_tables, compare, mcnemar_exact, summarize, wilson, write_tables

__all__ = [
    "PROTOCOLS", "SUITES", "build_plan", "chain_is_valid", "entry_key", "fixed_chains", "parse_shard",
    "plan_hash", "protocol_for", "shard", "stable_seed", "ExpertPolicy", "ReplayPolicy", "make_policy",
    "read_episodes", "run_plan", "build_tables", "compare", "mcnemar_exact", "summarize", "wilson",
    "write_tables",
]
