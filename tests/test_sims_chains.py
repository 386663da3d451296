"""The chains' task graph (LIBERO-Goal scene): 1000 valid distinct chains, bad ones rejected, BDDL agreement."""

from __future__ import annotations

from mindvla.sims import chains as G
from mindvla.sims.suites import get_suite


def _simulate(chain: tuple[str, ...]) -> bool:
    """Independent symbolic check: precondition literals hold, then add goal + extra, drop old places."""
    state = set(G.CHAIN_INIT)
    for t in chain:
        spec = G.CHAIN_TASKS[t]
        for holds, pred in spec.pre:
            if (pred in state) != holds:
                return False
        for fact in spec.goal + spec.extra:
            if fact[0] in ("on", "in") and fact[1] in G.MOVABLE:
                state = {f for f in state if not (f[0] in ("on", "in") and f[1] == fact[1])}
            state.add(fact)
    return True


def test_thousand_valid_chains() -> None:
    chains = G.fixed_chains()
    assert len(chains) == 1000
    assert len({c for _, c in chains}) == 1000  # distinct chains
    for init_state, c in chains:
        assert len(c) == 5 and len(set(c)) == 5
        assert 0 <= init_state < 50
        assert _simulate(c) and G.chain_is_valid(c)
    # every subtask occurs, and in first position
    assert {c[0] for _, c in chains} == set(G.CHAIN_TASKS)


def test_invalid_chains_are_rejected() -> None:
    assert not _simulate(("put_the_bowl_on_the_plate", "put_the_bowl_on_the_plate"))
    bad = ("open_the_top_drawer_and_put_the_bowl_inside", "put_the_bowl_on_the_plate", "turn_on_the_stove",
           "put_the_wine_bottle_on_the_rack", "open_the_middle_drawer_of_the_cabinet")
    assert not G.chain_is_valid(bad)  # the bowl is in the drawer: not free
    cheese = ("put_the_cream_cheese_in_the_bowl", "put_the_bowl_on_the_stove", "turn_on_the_stove",
              "put_the_wine_bottle_on_the_rack", "open_the_middle_drawer_of_the_cabinet")
    assert not G.chain_is_valid(cheese)  # a loaded bowl is not carried


def test_task_graph_matches_libero_bddl() -> None:
    G.check_task_graph()  # goals and start state come from the libero package's BDDL files
    bddl = G.libero_goal_bddl()
    assert list(bddl) == get_suite("libero_goal").tasks()


def test_predecessors_are_the_second_positions_a_chain_allows() -> None:
    for task in G.CHAIN_TASKS:
        pre = G.predecessors(task)
        assert task not in pre
        for other in G.CHAIN_TASKS:  # exactly the first subtasks after which this one may run
            ok = other != task and G.preconditions_hold(other, G.CHAIN_INIT) and G.preconditions_hold(
                task, G.apply_effect(other, G.CHAIN_INIT))
            assert (other in pre) == ok
    # the bowl in the top drawer is not free: nothing that needs it may follow
    assert "open_the_top_drawer_and_put_the_bowl_inside" not in G.predecessors("put_the_bowl_on_the_plate")
    assert "put_the_bowl_on_the_stove" in G.predecessors("turn_on_the_stove")


def test_validation_chains_are_other_valid_chains_from_fresh_placements() -> None:
    val, fixed = G.validation_chains(), G.fixed_chains()
    assert len(val) == 1000 and len({c for _, c in val}) == 1000
    assert not {c for _, c in val} & {c for _, c in fixed}  # no evaluation chain is a validation chain
    assert [k for k, _ in val] == list(range(1000))  # chain c starts from validation placement c
    assert all(_simulate(c) and G.chain_is_valid(c) for _, c in val)
    assert {c[0] for _, c in val} == set(G.CHAIN_TASKS)
