"""CALVIN-style chains in the LIBERO-Goal scene: the task graph the chains are drawn from, and the chains.

The task graph (``CHAIN_TASKS``)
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
import os
from dataclasses import dataclass
from typing import Any

from mindvla.seeding import stable_seed
from mindvla.sims.libero import CHAIN_SCENE_TASK, libero_config_dir

N_CHAINS = 1000  # CALVIN's number of evaluation sequences
CHAIN_LENGTH = 5  # subtasks per chain
CHAIN_STEPS = 360  # step budget per subtask (CALVIN's EP_LEN)
CHAIN_SEED = 0  # the fixed seed the 1000 chains are drawn with (independent of --seed)
VALIDATION_CHAIN_SEED = 1  # the seed the 1000 validation chains are drawn with (disjoint from the 1000)
N_INIT_STATES = 50  # LIBERO ships 50 init states per task
SCENE_SUITE, SCENE_TASK = "libero_goal", CHAIN_SCENE_TASK  # the suite and task whose scene every chain runs in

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


@functools.lru_cache(maxsize=1)
def libero_goal_bddl() -> dict[str, dict[str, Any]]:
    """Each LIBERO-Goal task's parsed BDDL (``goal_state``, ``initial_state``, language), via libero."""
    libero_config_dir()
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


def _draw_chains(seed: int, exclude: frozenset = frozenset()) -> list[tuple[str, ...]]:
    """``N_CHAINS`` distinct valid chains drawn with ``seed``, none of them in ``exclude``.

    Each chain is a random walk over the task graph: at every step one subtask is drawn uniformly
    from the unused ones whose precondition holds; a walk that gets stuck, or repeats an earlier
    chain or an excluded one, is redrawn (the graph has 9529 valid chains). Draws come from SHA-256
    (``stable_seed``), so the chains are the same on every machine.
    """
    names = list(CHAIN_TASKS)
    chains: list[tuple[str, ...]] = []
    seen = set(exclude)
    for c in range(N_CHAINS):
        attempt = 0
        while True:
            state, seq = CHAIN_INIT, []
            for k in range(CHAIN_LENGTH):
                options = [t for t in names if t not in seq and preconditions_hold(t, state)]
                if not options:
                    break
                t = options[stable_seed("chain", seed, c, attempt, k) % len(options)]
                seq.append(t)
                state = apply_effect(t, state)
            if len(seq) == CHAIN_LENGTH and tuple(seq) not in seen:
                break
            attempt += 1
        seen.add(tuple(seq))
        chains.append(tuple(seq))
    return chains


@functools.lru_cache(maxsize=1)
def fixed_chains() -> tuple[tuple[int, tuple[str, ...]], ...]:
    """The 1000 evaluation chains as (init_state, subtasks), drawn once with ``CHAIN_SEED`` (``_draw_chains``);
    each starts from one of the 50 official init states, drawn by hash."""
    return tuple((stable_seed("chain-init", CHAIN_SEED, c) % N_INIT_STATES, seq)
                 for c, seq in enumerate(_draw_chains(CHAIN_SEED)))


@functools.lru_cache(maxsize=1)
def validation_chains() -> tuple[tuple[int, tuple[str, ...]], ...]:
    """1000 validation chains as (placement index, subtasks): drawn with ``VALIDATION_CHAIN_SEED`` and none of
    them an evaluation chain; chain c starts from fresh validation placement c (never an official init state),
    so chain settings can be chosen without reading the evaluation chains."""
    exclude = frozenset(seq for _, seq in fixed_chains())
    return tuple(enumerate(_draw_chains(VALIDATION_CHAIN_SEED, exclude)))


def predecessors(task: str, state: frozenset = CHAIN_INIT) -> list[str]:
    """The other subtasks that can run from ``state`` and leave ``task`` possible: what a chain may do just
    before it (the prelude of a continuation demo, ``mindvla.demos``)."""
    return [t for t in CHAIN_TASKS if t != task and preconditions_hold(t, state)
            and preconditions_hold(task, apply_effect(t, state))]


def goal_of(task: str) -> list[list[str]]:
    """A LIBERO-Goal subtask's BDDL goal predicates (lists, as the libero parser gives them)."""
    return [list(p) for p in CHAIN_TASKS[task].goal]


class GoalView:
    """An env seen with another BDDL goal: the LIBERO expert plans from ``env.goal`` (a chain's subtask)."""

    def __init__(self, env: Any, goal: list[list[str]]):
        self._env, self.goal = env, goal

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)
