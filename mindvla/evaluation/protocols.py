"""Evaluation plans: which episodes to run, from which init state, with which seed.

A plan is a list of plain dicts, one per episode, in a fixed order. Every field that decides
what happens in the simulator is in the entry, so a plan line alone reproduces its episode:

    LIBERO / metaworld   {"suite", "task", "episode", "init_state", "seed", "max_steps",
                          "wait_steps", "occlusion"}
    chains               {"suite": "chains", "chain", "init_state", "seed", "subtasks" (5 task
                          names), "max_steps" (per subtask), "wait_steps", "occlusion"}

Protocols
    LIBERO ``dreamvla`` (default, the seed's protocol): 20 episodes per task on init states 0..19,
        5 no-op steps first, 600-step cap.
    LIBERO ``openvla``: 50 trials on init states 0..49, 10 no-op steps, caps spatial 220 /
        object 280 / goal 300 / libero_10 520 / libero_90 400.
    ``metaworld_mt10``: 20 seeded episodes per task (init state = the MT1 train task index), 500-step cap.
    ``chains``: 1000 CALVIN-style chains of five distinct LIBERO-Goal subtasks, 360 steps each;
        the chains come from the task graph below and are the same for every ``--seed``;
        ``--init-stream validation``: 1000 other chains, each from a fresh validation placement.
    ``--rollouts-per-task`` and ``--max-steps`` override a protocol's episode count and step cap; the
    entries carry both, so a plan line still reproduces its episode.

Per-episode seeds come from a SHA-256 of (suite, task, episode, global seed) - never Python's
``hash()`` - so plans are identical across runs, processes and machines.

The chains' task graph (LIBERO-Goal subtasks, preconditions, effects) is ``mindvla.sims.chains``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from mindvla.errors import UsageError
from mindvla.seeding import stable_seed
from mindvla.sims.chains import N_CHAINS, fixed_chains, validation_chains
from mindvla.sims.suites import Suite, eval_suites, get_suite

SUITES = tuple(eval_suites())  # the suites with an evaluation protocol (mindvla.sims.suites)
PROTOCOLS = ("dreamvla", "openvla")

N_INIT_STATES = 50  # LIBERO ships 50 init states per task; metaworld MT1 has 50 train tasks
INIT_STREAMS = ("benchmark", "validation")  # where episodes start: the benchmark's init states, or fresh placements
VALIDATION_STREAM = -1  # the reset_fresh stream of validation placements (demo streams are --seed >= 0)


class PlanError(UsageError):
    """A plan that cannot be built (unknown suite, protocol, task, bad shard)."""


@dataclass(frozen=True)
class Protocol:
    name: str  # protocol name as given on the command line
    rollouts_per_task: int  # episodes per task
    wait_steps: int  # no-op steps before the policy acts
    max_steps: int  # policy steps per episode (per subtask for chains)


def protocol_for(suite: str, protocol: str = "dreamvla", rollouts_per_task: int | None = None,
                 max_steps: int | None = None) -> Protocol:
    """The protocol parameters for ``suite`` (``protocol`` applies to LIBERO suites); ``rollouts_per_task``
    and ``max_steps`` (the step cap, per subtask for chains) override the protocol's."""
    s = suite_of(suite)
    if protocol not in PROTOCOLS:
        raise PlanError(f"unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}")
    assert s.rollouts_per_task is not None
    if protocol == "openvla" and s.openvla_max_steps is not None:
        p = Protocol("openvla", 50, 10, s.openvla_max_steps)
    else:
        p = Protocol(s.protocol, s.rollouts_per_task, s.wait_steps, s.max_steps)
    if rollouts_per_task is not None:
        if rollouts_per_task < 1:
            raise PlanError(f"--rollouts-per-task must be >= 1, got {rollouts_per_task}")
        p = Protocol(p.name, rollouts_per_task, p.wait_steps, p.max_steps)
    if max_steps is not None:
        if max_steps < 1:
            raise PlanError(f"--max-steps must be >= 1, got {max_steps}")
        p = Protocol(p.name, p.rollouts_per_task, p.wait_steps, max_steps)
    return p


def suite_of(suite: str) -> Suite:
    """The registered suite ``suite`` if it has an evaluation protocol; PlanError listing those otherwise."""
    if suite not in SUITES:
        raise PlanError(f"unknown suite {suite!r}; valid: {', '.join(SUITES)}")
    return get_suite(suite)


def check_suite(suite: str) -> None:
    suite_of(suite)


def entry_key(entry: dict[str, Any]) -> str:
    """The identity of a plan entry: ``suite/task/episode`` or ``chains/<chain>``."""
    if get_suite(entry["suite"]).chained:
        return f"{entry['suite']}/{entry['chain']}"
    return f"{entry['suite']}/{entry['task']}/{entry['episode']}"


# Fields whose values decide an episode; a finished line is reused only when all of them match.
ENTRY_FIELDS = ("suite", "task", "episode", "chain", "init_state", "init_stream", "seed", "subtasks", "max_steps",
                "wait_steps", "occlusion", "arm_init_noise")


def entry_signature(entry: dict[str, Any]) -> dict[str, Any]:
    return {k: entry[k] for k in ENTRY_FIELDS if k in entry}


def plan_hash(entries: Iterable[dict[str, Any]]) -> str:
    """SHA-256 (first 16 hex digits) over the canonical JSON of every entry, in order."""
    h = hashlib.sha256()
    for e in entries:
        h.update(json.dumps(entry_signature(e), sort_keys=True, separators=(",", ":")).encode() + b"\n")
    return h.hexdigest()[:16]


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"i/n"`` -> (i, n) with 0 <= i < n; None -> (0, 1)."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise PlanError(f"--shard must look like i/n (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise PlanError(f"--shard {text}: need 0 <= i < n")
    return i, n


def shard(entries: list[dict[str, Any]], i: int, n: int) -> list[dict[str, Any]]:
    """Entries ``i, i+n, i+2n, ...``: the n shards are disjoint and together are the plan."""
    return entries[i::n]


# ---------------------------------------------------------------- task lists


def task_names(suite: str) -> list[str]:
    """The suite's task names in benchmark order (from ``mindvla.sims``)."""
    return suite_of(suite).tasks()


def _select_tasks(suite: str, tasks: list[str] | None) -> list[str]:
    names = task_names(suite)
    if not tasks:
        return names
    unknown = [t for t in tasks if t not in names]
    if unknown:
        raise PlanError(f"unknown task(s) for {suite}: {', '.join(unknown)}; valid: {', '.join(names)}")
    return [t for t in names if t in set(tasks)]  # benchmark order, no duplicates


# ---------------------------------------------------------------- plans


def _mark_validation(entry: dict[str, Any], libero: bool) -> None:
    """Mark ``entry`` as starting from the validation stream (and, in LIBERO, with a fresh placement's arm noise)."""
    entry["init_stream"] = "validation"
    if libero:  # what a fresh LIBERO placement does to the arm (sims/libero.py)
        from mindvla.sims.libero import ARM_INIT_NOISE

        entry["arm_init_noise"] = ARM_INIT_NOISE


def build_plan(suite: str, *, tasks: list[str] | None = None, protocol: str = "dreamvla",
               rollouts_per_task: int | None = None, chains: int | None = None,
               occlusion: float | None = None, seed: int = 0, max_steps: int | None = None,
               init_stream: str = "benchmark") -> list[dict[str, Any]]:
    """The full plan for ``suite`` (before sharding), as a list of entry dicts in fixed order.

    ``init_stream="validation"``: episodes start from fresh placements of the validation stream
    (``SimEnv.reset_fresh(k, VALIDATION_STREAM)``), disjoint from the benchmark's init states and from every
    demo stream, for choosing a scale or setting without looking at the evaluation plan; entries carry
    ``"init_stream": "validation"`` and ``init_state`` = the placement index."""
    if init_stream not in INIT_STREAMS:
        raise PlanError(f"unknown init stream {init_stream!r}; valid: {', '.join(INIT_STREAMS)}")
    p = protocol_for(suite, protocol, rollouts_per_task, max_steps)
    if suite_of(suite).chained:
        return chain_plan(chains, occlusion=occlusion, seed=seed, tasks=tasks, max_steps=max_steps,
                          init_stream=init_stream)
    if chains is not None:
        raise PlanError("--chains applies to --suite chains only")
    entries = []
    validation = init_stream == "validation"
    for task in _select_tasks(suite, tasks):
        for ep in range(p.rollouts_per_task):
            e = {"suite": suite, "task": task, "episode": ep, "init_state": ep if validation else ep % N_INIT_STATES,
                 "seed": stable_seed(suite, task, ep, seed, *(["validation"] if validation else [])),
                 "max_steps": p.max_steps, "wait_steps": p.wait_steps, "occlusion": occlusion}
            if validation:
                _mark_validation(e, suite_of(suite).is_libero)
            entries.append(e)
    return entries


def chain_plan(n: int | None = None, *, occlusion: float | None = None, seed: int = 0,
               tasks: list[str] | None = None, max_steps: int | None = None,
               init_stream: str = "benchmark") -> list[dict[str, Any]]:
    """The first ``n`` (default all 1000) of the fixed chains; ``tasks`` keeps chains starting with one.

    ``init_stream="validation"``: the first ``n`` validation chains instead (``chains.validation_chains``: other
    subtask sequences, each from a fresh validation placement), for choosing chain settings."""
    if n is not None and not 1 <= n <= N_CHAINS:
        raise PlanError(f"--chains must be in 1..{N_CHAINS}, got {n}")
    p = protocol_for("chains", max_steps=max_steps)
    entries = []
    validation = init_stream == "validation"
    drawn = validation_chains() if validation else fixed_chains()
    for c, (init_state, subtasks) in enumerate(drawn[: n or N_CHAINS]):
        if tasks and subtasks[0] not in tasks:
            continue
        e = {"suite": "chains", "chain": c, "init_state": init_state,
             "seed": stable_seed("chains", c, seed, *(["validation"] if validation else [])),
             "subtasks": list(subtasks), "max_steps": p.max_steps, "wait_steps": p.wait_steps, "occlusion": occlusion}
        if validation:
            _mark_validation(e, libero=True)  # the chains run in LIBERO-Goal's scene
        entries.append(e)
    if tasks:
        _select_tasks("chains", tasks)
    return entries


def plan_lines(entries: list[dict[str, Any]]) -> list[str]:
    """``--plan`` output: one JSON line per entry."""
    return [json.dumps(e, separators=(", ", ": ")) for e in entries]
