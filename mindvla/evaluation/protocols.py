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
        the chains come from the task graph below and are the same for every ``--seed``.
    ``--rollouts-per-task`` and ``--max-steps`` override a protocol's episode count and step cap; the
    entries carry both, so a plan line still reproduces its episode.

Per-episode seeds come from a SHA-256 of (suite, task, episode, global seed) - never Python's
``hash()`` - so plans are identical across runs, processes and machines.

The LIBERO-Goal task graph (``CHAIN_TASKS``)
    All ten LIBERO-Goal tasks share one scene (their BDDL files differ only in goal, language and
    objects of interest). Each subtask has a precondition (BDDL literals that must hold before it
    starts) and an effect (its BDDL goal, read from the libero package, plus explicit extra
    facts). Placing an object ("On"/"In" of a movable object) removes the object's previous
    placement. The symbolic start state is the BDDL ``:init`` (drawers closed, stove off). Its
    placement facts name 2 cm sampling regions that LIBERO's init states only approximately meet, so
    they are never tested: every predicate a precondition tests is false in all 50 init states
    (checked in tests/test_evaluation_rollout.py), as it is symbolically.

    subtask                                       precondition (all must hold)                 effect
    open_the_middle_drawer_of_the_cabinet         not Open(middle)                             goal
    put_the_bowl_on_the_stove                     not On(bowl, stove), bowl free               goal
    put_the_wine_bottle_on_top_of_the_cabinet     not On(wine, top side), top side empty       goal
    open_the_top_drawer_and_put_the_bowl_inside   not Open(top), bowl free                     goal + Open(top)
    put_the_bowl_on_top_of_the_cabinet            not On(bowl, top side), bowl free,
                                                  top side empty                               goal
    push_the_plate_to_the_front_of_the_stove      not On(plate, stove front), not On(bowl, plate)  goal
    put_the_cream_cheese_in_the_bowl              not On(cheese, bowl), bowl not In(top drawer),
                                                  bowl not On(top side)                        goal
    turn_on_the_stove                             not Turnon(stove)                            goal
    put_the_bowl_on_the_plate                     not On(bowl, plate), bowl free               goal
    put_the_wine_bottle_on_the_rack               not On(wine, rack)                           goal

    "bowl free" = the bowl is not in the top drawer and the cream cheese is not on it (carrying a
    loaded bowl or digging it out of a drawer is none of the ten tasks); "top side empty" = neither
    the bowl nor the wine bottle stands on the cabinet's top side (it holds one object).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from mindvla.errors import UsageError

LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
SUITES = (*LIBERO_SUITES, "metaworld_mt10", "chains")
PROTOCOLS = ("dreamvla", "openvla")

# Table I's column names.
SUITE_LABELS = {"libero_spatial": "Spatial", "libero_object": "Object", "libero_goal": "Goal",
                "libero_10": "Long", "libero_90": "LIBERO-90", "metaworld_mt10": "MT10", "chains": "Chains"}

N_CHAINS = 1000  # CALVIN's number of evaluation sequences
CHAIN_LENGTH = 5  # subtasks per chain
CHAIN_STEPS = 360  # step budget per subtask (CALVIN's EP_LEN)
CHAIN_SEED = 0  # the fixed seed the 1000 chains are drawn with (independent of --seed)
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


OPENVLA_CAPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
                "libero_90": 400}


def protocol_for(suite: str, protocol: str = "dreamvla", rollouts_per_task: int | None = None,
                 max_steps: int | None = None) -> Protocol:
    """The protocol parameters for ``suite`` (``protocol`` applies to LIBERO suites); ``rollouts_per_task``
    and ``max_steps`` (the step cap, per subtask for chains) override the protocol's."""
    check_suite(suite)
    if protocol not in PROTOCOLS:
        raise PlanError(f"unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}")
    if suite == "metaworld_mt10":
        p = Protocol("metaworld", 20, 0, 500)
    elif suite == "chains":
        p = Protocol("calvin", 1, 5, CHAIN_STEPS)
    elif protocol == "openvla":
        p = Protocol("openvla", 50, 10, OPENVLA_CAPS[suite])
    else:
        p = Protocol("dreamvla", 20, 5, 600)
    if rollouts_per_task is not None:
        if rollouts_per_task < 1:
            raise PlanError(f"--rollouts-per-task must be >= 1, got {rollouts_per_task}")
        p = Protocol(p.name, rollouts_per_task, p.wait_steps, p.max_steps)
    if max_steps is not None:
        if max_steps < 1:
            raise PlanError(f"--max-steps must be >= 1, got {max_steps}")
        p = Protocol(p.name, p.rollouts_per_task, p.wait_steps, max_steps)
    return p


def check_suite(suite: str) -> None:
    if suite not in SUITES:
        raise PlanError(f"unknown suite {suite!r}; valid: {', '.join(SUITES)}")


def stable_seed(*parts: Any) -> int:
    """A 31-bit seed from a SHA-256 of ``parts`` (same on every run, process and machine)."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def entry_key(entry: dict[str, Any]) -> str:
    """The identity of a plan entry: ``suite/task/episode`` or ``chains/<chain>``."""
    if entry["suite"] == "chains":
        return f"chains/{entry['chain']}"
    return f"{entry['suite']}/{entry['task']}/{entry['episode']}"


# Fields whose values decide an episode; a finished line is reused only when all of them match.
ENTRY_FIELDS = ("suite", "task", "episode", "chain", "init_state", "init_stream", "seed", "subtasks", "max_steps",
                "wait_steps", "occlusion")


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
    check_suite(suite)
    if suite == "chains":
        return list(CHAIN_TASKS)
    from mindvla.sims import list_tasks

    return list(list_tasks(suite))


def _select_tasks(suite: str, tasks: list[str] | None) -> list[str]:
    names = task_names(suite)
    if not tasks:
        return names
    unknown = [t for t in tasks if t not in names]
    if unknown:
        raise PlanError(f"unknown task(s) for {suite}: {', '.join(unknown)}; valid: {', '.join(names)}")
    return [t for t in names if t in set(tasks)]  # benchmark order, no duplicates


# ---------------------------------------------------------------- plans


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
    if suite == "chains":
        if init_stream != "benchmark":
            raise PlanError("chains start from the benchmark's init states only")
        return chain_plan(chains, occlusion=occlusion, seed=seed, tasks=tasks, max_steps=max_steps)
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
                e["init_stream"] = "validation"
            entries.append(e)
    return entries


def chain_plan(n: int | None = None, *, occlusion: float | None = None, seed: int = 0,
               tasks: list[str] | None = None, max_steps: int | None = None) -> list[dict[str, Any]]:
    """The first ``n`` (default all 1000) of the fixed chains; ``tasks`` keeps chains starting with one."""
    if n is not None and not 1 <= n <= N_CHAINS:
        raise PlanError(f"--chains must be in 1..{N_CHAINS}, got {n}")
    p = protocol_for("chains", max_steps=max_steps)
    entries = []
    for c, (init_state, subtasks) in enumerate(fixed_chains()[: n or N_CHAINS]):
        if tasks and subtasks[0] not in tasks:
            continue
        entries.append({"suite": "chains", "chain": c, "init_state": init_state,
                        "seed": stable_seed("chains", c, seed), "subtasks": list(subtasks),
                        "max_steps": p.max_steps, "wait_steps": p.wait_steps, "occlusion": occlusion})
    if tasks:
        _select_tasks("chains", tasks)
    return entries


# ---------------------------------------------------------------- LIBERO-Goal task graph

BOWL, WINE, PLATE, CHEESE = "akita_black_bowl_1", "wine_bottle_1", "plate_1", "cream_cheese_1"
STOVE, CAB_TOP_SIDE = "flat_stove_1", "wooden_cabinet_1_top_side"
TOP_DRAWER, MID_DRAWER = "wooden_cabinet_1_top_region", "wooden_cabinet_1_middle_region"
MOVABLE = (BOWL, WINE, PLATE, CHEESE)
Literal = tuple[bool, tuple[str, ...]]  # (holds?, predicate), predicates lower-case as BDDL parses them


def _not(*pred: str) -> Literal:
    return (False, tuple(pred))


@dataclass(frozen=True)
class ChainTask:
    goal: tuple[tuple[str, ...], ...]  # the BDDL goal (checked against the libero package)
    pre: tuple[Literal, ...]  # precondition literals
    extra: tuple[tuple[str, ...], ...] = ()  # effect facts beyond the goal


_BOWL_FREE = (_not("in", BOWL, TOP_DRAWER), _not("on", CHEESE, BOWL))
_TOP_SIDE_EMPTY = (_not("on", BOWL, CAB_TOP_SIDE), _not("on", WINE, CAB_TOP_SIDE))

# The ten LIBERO-Goal tasks in benchmark order; see the module docstring for the same table in words.
CHAIN_TASKS: dict[str, ChainTask] = {
    "open_the_middle_drawer_of_the_cabinet": ChainTask(
        (("open", MID_DRAWER),), (_not("open", MID_DRAWER),)),
    "put_the_bowl_on_the_stove": ChainTask(
        (("on", BOWL, "flat_stove_1_cook_region"),), (_not("on", BOWL, "flat_stove_1_cook_region"), *_BOWL_FREE)),
    "put_the_wine_bottle_on_top_of_the_cabinet": ChainTask(
        (("on", WINE, CAB_TOP_SIDE),), _TOP_SIDE_EMPTY),
    "open_the_top_drawer_and_put_the_bowl_inside": ChainTask(
        (("in", BOWL, TOP_DRAWER),), (_not("open", TOP_DRAWER), *_BOWL_FREE), extra=(("open", TOP_DRAWER),)),
    "put_the_bowl_on_top_of_the_cabinet": ChainTask(
        (("on", BOWL, CAB_TOP_SIDE),), (*_BOWL_FREE, *_TOP_SIDE_EMPTY)),
    "push_the_plate_to_the_front_of_the_stove": ChainTask(
        (("on", PLATE, "main_table_stove_front_region"),),
        (_not("on", PLATE, "main_table_stove_front_region"), _not("on", BOWL, PLATE))),
    "put_the_cream_cheese_in_the_bowl": ChainTask(
        (("on", CHEESE, BOWL),), (_not("on", CHEESE, BOWL), _not("in", BOWL, TOP_DRAWER),
                                  _not("on", BOWL, CAB_TOP_SIDE))),
    "turn_on_the_stove": ChainTask(
        (("turnon", STOVE),), (_not("turnon", STOVE),)),
    "put_the_bowl_on_the_plate": ChainTask(
        (("on", BOWL, PLATE),), (_not("on", BOWL, PLATE), *_BOWL_FREE)),
    "put_the_wine_bottle_on_the_rack": ChainTask(
        (("on", WINE, "wine_rack_1_top_region"),), (_not("on", WINE, "wine_rack_1_top_region"),)),
}

# The symbolic start state: LIBERO-Goal's shared BDDL :init (drawers closed, stove off).
CHAIN_INIT = frozenset({
    ("on", WINE, "main_table_wine_bottle_region"), ("on", BOWL, "main_table_akita_black_bowl_region"),
    ("on", PLATE, "main_table_plate_region"), ("on", CHEESE, "main_table_cream_cheese_region"),
    ("on", "wooden_cabinet_1", "main_table_cabinet_region"), ("on", STOVE, "main_table_stove_region"),
    ("on", "wine_rack_1", "main_table_wine_rack_region"),
})


def preconditions_hold(task: str, state: frozenset) -> bool:
    return all((pred in state) == holds for holds, pred in CHAIN_TASKS[task].pre)


def apply_effect(task: str, state: frozenset) -> frozenset:
    """The symbolic state after ``task`` succeeds: placing a movable object drops its old place."""
    new = set(state)
    for fact in (*CHAIN_TASKS[task].goal, *CHAIN_TASKS[task].extra):
        if fact[0] in ("on", "in") and fact[1] in MOVABLE:
            new = {f for f in new if not (f[0] in ("on", "in") and f[1] == fact[1])}
        new.add(fact)
    return frozenset(new)


def _libero_env() -> None:
    os.environ.setdefault("LIBERO_CONFIG_PATH", os.path.join(tempfile.gettempdir(), "mindvla-libero"))


@functools.lru_cache(maxsize=1)
def libero_goal_bddl() -> dict[str, dict[str, Any]]:
    """Each LIBERO-Goal task's parsed BDDL (``goal_state``, ``initial_state``, language), via libero."""
    _libero_env()
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    bench = benchmark.get_benchmark_dict()["libero_goal"](task_order_index=0)
    out = {}
    for i in range(bench.n_tasks):
        t = bench.get_task(i)
        path = os.path.join(get_libero_path("bddl_files"), t.problem_folder, t.bddl_file)
        out[t.name] = robosuite_parse_problem(path)
    return out


def check_task_graph() -> None:
    """Raise if the table's goals or start state differ from the libero package's BDDL files."""
    bddl = libero_goal_bddl()
    if list(bddl) != list(CHAIN_TASKS):
        raise AssertionError(f"LIBERO-Goal tasks {list(bddl)} differ from CHAIN_TASKS")
    for name, task in CHAIN_TASKS.items():
        goal = tuple(tuple(p) for p in bddl[name]["goal_state"])
        if goal != task.goal:
            raise AssertionError(f"{name}: BDDL goal {goal} differs from the table's {task.goal}")
        if frozenset(tuple(p) for p in bddl[name]["initial_state"]) != CHAIN_INIT:
            raise AssertionError(f"{name}: BDDL :init differs from CHAIN_INIT")


def chain_is_valid(subtasks: list[str] | tuple[str, ...], state: frozenset = CHAIN_INIT) -> bool:
    """Five distinct subtasks, each one's precondition true in the state the previous ones produce."""
    if len(subtasks) != CHAIN_LENGTH or len(set(subtasks)) != CHAIN_LENGTH:
        return False
    for t in subtasks:
        if not preconditions_hold(t, state):
            return False
        state = apply_effect(t, state)
    return True


@functools.lru_cache(maxsize=1)
def fixed_chains() -> tuple[tuple[int, tuple[str, ...]], ...]:
    """The 1000 evaluation chains as (init_state, subtasks), drawn once with ``CHAIN_SEED``.

    Each chain is a random walk over the task graph: at every step one subtask is drawn uniformly
    from the unused ones whose precondition holds; a walk that gets stuck, or repeats an earlier
    chain, is redrawn (the graph has 9529 valid chains, so the 1000 are distinct). Draws come from
    SHA-256 (``stable_seed``), so the chains are the same on every machine.
    """
    names = list(CHAIN_TASKS)
    chains, seen = [], set()
    for c in range(N_CHAINS):
        attempt = 0
        while True:
            state, seq = CHAIN_INIT, []
            for k in range(CHAIN_LENGTH):
                options = [t for t in names if t not in seq and preconditions_hold(t, state)]
                if not options:
                    break
                t = options[stable_seed("chain", CHAIN_SEED, c, attempt, k) % len(options)]
                seq.append(t)
                state = apply_effect(t, state)
            if len(seq) == CHAIN_LENGTH and tuple(seq) not in seen:
                break
            attempt += 1
        seen.add(tuple(seq))
        chains.append((stable_seed("chain-init", CHAIN_SEED, c) % N_INIT_STATES, tuple(seq)))
    return tuple(chains)


def goal_of(task: str) -> list[list[str]]:
    """A LIBERO-Goal subtask's BDDL goal predicates (lists, as the libero parser gives them)."""
    return [list(p) for p in CHAIN_TASKS[task].goal]


def plan_lines(entries: list[dict[str, Any]]) -> list[str]:
    """``--plan`` output: one JSON line per entry."""
    return [json.dumps(e, separators=(", ", ": ")) for e in entries]
