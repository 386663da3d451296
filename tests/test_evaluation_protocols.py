"""Evaluation plans: fixed across runs and machines, shards, the 1000 LIBERO-Goal chains, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from mindvla.errors import UsageError
from mindvla.evaluation import protocols as P
from mindvla.seeding import stable_seed

# Golden plan hashes (SHA-256 of the canonical plan); a change here changes every published number.
GOLDEN = {
    ("chains", "dreamvla", 0): "5ebc2a4739a5ee93",
    ("libero_goal", "dreamvla", 0): "74b5f6264e913ed3",
    ("libero_spatial", "openvla", 0): "5a91621ca9df07d2",
    ("metaworld_mt10", "dreamvla", 0): "6e05ddbe02532fff",
    ("metaworld_mt10", "dreamvla", 3): "8c0d461dfb2247e9",
}


@pytest.mark.parametrize("suite,protocol,seed", list(GOLDEN))
def test_plan_matches_golden_hash(suite: str, protocol: str, seed: int) -> None:
    plan = P.build_plan(suite, protocol=protocol, seed=seed)
    assert P.plan_hash(plan) == GOLDEN[(suite, protocol, seed)]


def test_plan_same_in_a_fresh_process_with_other_hash_seed() -> None:
    code = ("from mindvla.evaluation import protocols as P;"
            "print(P.plan_hash(P.build_plan('metaworld_mt10', seed=7)), P.plan_hash(P.chain_plan(50)))")
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    here = f"{P.plan_hash(P.build_plan('metaworld_mt10', seed=7))} {P.plan_hash(P.chain_plan(50))}"
    assert out.stdout.split() == here.split()


def test_libero_protocols() -> None:
    goal = P.build_plan("libero_goal")
    assert len(goal) == 200
    first = [e for e in goal if e["task"] == goal[0]["task"]]
    assert [e["init_state"] for e in first] == list(range(20))
    assert {(e["wait_steps"], e["max_steps"]) for e in goal} == {(5, 600)}
    caps = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
    for suite, cap in caps.items():
        p = P.protocol_for(suite, "openvla")
        assert (p.rollouts_per_task, p.wait_steps, p.max_steps) == (50, 10, cap)
    assert P.protocol_for("libero_90", "openvla").max_steps == 400
    short = P.build_plan("libero_goal", rollouts_per_task=3, tasks=["turn_on_the_stove"])
    assert [(e["task"], e["episode"]) for e in short] == [("turn_on_the_stove", i) for i in range(3)]
    # the same episode keeps its seed whatever the filter or rollout count
    full = {P.entry_key(e): e["seed"] for e in goal}
    assert all(full[P.entry_key(e)] == e["seed"] for e in short)


def test_metaworld_protocol_and_seeds() -> None:
    plan = P.build_plan("metaworld_mt10")
    assert len(plan) == 200 and {e["max_steps"] for e in plan} == {500}
    seeds = [e["seed"] for e in plan]
    assert len(set(seeds)) == len(seeds)
    assert seeds != [e["seed"] for e in P.build_plan("metaworld_mt10", seed=1)]
    assert stable_seed("a", 1) == stable_seed("a", 1) != stable_seed("a", 2)


def test_max_steps_overrides_the_cap_and_nothing_else() -> None:
    capped = P.build_plan("metaworld_mt10", max_steps=300)
    assert {e["max_steps"] for e in capped} == {300}
    full = P.build_plan("metaworld_mt10")
    assert [{**e, "max_steps": 500} for e in capped] == full  # same episodes, same seeds
    assert P.plan_hash(capped) != P.plan_hash(full)  # a capped run never resumes an uncapped one
    chains = P.build_plan("chains", chains=3, max_steps=100)
    assert {(e["max_steps"], e["wait_steps"]) for e in chains} == {(100, 5)}
    assert P.protocol_for("libero_object", "openvla", max_steps=150) == P.Protocol("openvla", 50, 10, 150)
    with pytest.raises(P.PlanError, match="max-steps"):
        P.build_plan("metaworld_mt10", max_steps=0)


@pytest.mark.parametrize("n", [1, 2, 3, 7])
def test_shards_disjoint_and_complete(n: int) -> None:
    plan = P.build_plan("chains", chains=101)
    parts = [P.shard(plan, i, n) for i in range(n)]
    keys = [P.entry_key(e) for part in parts for e in part]
    assert len(keys) == len(set(keys)) == len(plan)
    assert set(keys) == {P.entry_key(e) for e in plan}


def test_parse_shard() -> None:
    assert P.parse_shard("2/4") == (2, 4) and P.parse_shard(None) == (0, 1)
    for bad in ("4/4", "x", "1/0", "-1/3"):
        with pytest.raises(UsageError):
            P.parse_shard(bad)


# ---------------------------------------------------------------- chains


def test_chain_plan_lines() -> None:
    plan = P.build_plan("chains", chains=3)
    assert [e["chain"] for e in plan] == [0, 1, 2]
    for line in P.plan_lines(plan):
        rec = json.loads(line)
        assert {"chain", "init_state", "seed", "subtasks"} <= set(rec) and len(rec["subtasks"]) == 5
    assert P.build_plan("chains", chains=3) == P.build_plan("chains")[:3]


def test_validation_chain_entries() -> None:
    from mindvla.sims.chains import validation_chains
    from mindvla.sims.libero import ARM_INIT_NOISE

    val, ev = P.build_plan("chains", chains=3, init_stream="validation"), P.build_plan("chains", chains=3)
    assert [(e["chain"], e["init_state"], tuple(e["subtasks"])) for e in val] == [
        (c, k, seq) for c, (k, seq) in enumerate(validation_chains()[:3])]
    assert {e["init_stream"] for e in val} == {"validation"} and {e["arm_init_noise"] for e in val} == {ARM_INIT_NOISE}
    assert all(a["seed"] != b["seed"] and P.entry_signature(a) != P.entry_signature(b) for a, b in zip(val, ev))
    assert all("init_stream" not in e for e in ev)


def test_bad_suite_and_protocol() -> None:
    with pytest.raises(UsageError, match="valid: .*libero_goal.*chains"):
        P.build_plan("libero_100")
    with pytest.raises(UsageError, match="valid: dreamvla, openvla"):
        P.build_plan("libero_goal", protocol="octo")
    with pytest.raises(UsageError, match="unknown task"):
        P.build_plan("metaworld_mt10", tasks=["fly-v3"])
    with pytest.raises(UsageError):
        P.build_plan("chains", chains=1001)


def test_cli_plan_and_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    from mindvla_cli.__main__ import main

    assert main(["eval", "--suite", "libero_goal", "--plan", "--rollouts-per-task", "2", "--shard", "1/3"]) == 0
    out = capsys.readouterr()
    lines = [json.loads(x) for x in out.out.splitlines()]
    plan = P.build_plan("libero_goal", rollouts_per_task=2)
    assert lines == P.shard(plan, 1, 3)
    assert {"task", "episode", "init_state", "seed"} <= set(lines[0])
    assert P.plan_hash(plan) in out.err
    assert main(["eval", "--suite", "nope", "--plan"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "metaworld_mt10" in err
    assert main(["eval", "--suite", "libero_goal", "--protocol", "bad", "--plan"]) == 2
    assert "dreamvla" in capsys.readouterr().err
    assert main(["eval", "--suite", "libero_goal"]) == 2  # no policy given
    assert "--run" in capsys.readouterr().err
    assert main(["eval", "--suite", "metaworld_mt10", "--run", "/nonexistent/run"]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "/nonexistent/run" in err


def test_libero_validation_entries_pin_the_arm_noise_of_fresh_placements():
    """A LIBERO validation start is a fresh placement with the arm perturbed (sims/libero.py); its entries say
    so, so that episodes of the earlier stream (one arm pose) are refused on resume instead of mixed."""
    from mindvla.sims.libero import ARM_INIT_NOISE

    val = P.build_plan("libero_goal", rollouts_per_task=2, init_stream="validation")
    assert {e["arm_init_noise"] for e in val} == {ARM_INIT_NOISE} and "arm_init_noise" in P.ENTRY_FIELDS
    old = {k: v for k, v in val[0].items() if k != "arm_init_noise"}
    assert P.entry_signature(old) != P.entry_signature(val[0])
    assert all("arm_init_noise" not in e for e in P.build_plan("libero_goal"))  # the benchmark's official states
    assert all("arm_init_noise" not in e for e in P.build_plan("metaworld_mt10", init_stream="validation"))
