"""Every table committed under results/ rebuilds, byte for byte, from the episodes shipped beside it."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest

from mindvla.evaluation.protocols import build_plan, entry_key
from mindvla.evaluation.tables import mcnemar_exact
from mindvla.experiments import bench

RESULTS = Path(__file__).resolve().parents[1] / "results"
SHIPPED = sorted(p.parent for p in RESULTS.rglob(bench.MANIFEST))


@pytest.mark.parametrize("folder", SHIPPED, ids=[str(p.relative_to(RESULTS)) for p in SHIPPED])
def test_committed_tables_rebuild_from_their_episodes(folder: Path) -> None:
    manifest = json.loads((folder / bench.MANIFEST).read_text())
    assert manifest["command"] and manifest["bench_git_sha"]
    for key, p in manifest["policies"].items():
        assert (folder / p["episodes"]).exists() and p["checkpoint_hashes"], key
        if p.get("trained_at_git_sha"):  # a trained policy: its held-out check shipped, no overlap
            held = json.loads((folder / p["heldout"]).read_text())
            assert held["overlaps"] == 0 and not held["allowed"] and held["demos_checked"] > 0, key
    for name, text in bench.results_tables(folder).items():
        assert (folder / name).read_text() == text, f"{folder / name} differs from its episodes"


RUNS = sorted(p.parent for p in RESULTS.glob("*/runs/*/last"))


@pytest.mark.parametrize("run", RUNS, ids=[str(p.relative_to(RESULTS)) for p in RUNS])
def test_shipped_runs_are_the_weights_their_episodes_ran(run: Path) -> None:
    """A run shipped beside a table (`<folder>/runs/<V>_seed<k>`) is evaluable and its weights hash to the
    checkpoint hash of every shipped episode file of that policy."""
    from mindvla.runs import file_sha256, latest_checkpoint

    ckpt = latest_checkpoint(run)
    assert (run / "config.json").exists() and (run / "stats.json").exists() and (run / "demo_starts.json.gz").exists()
    assert not (ckpt / "optim.safetensors").exists()
    digest = file_sha256(ckpt / "model.safetensors")
    folder = run.parent.parent
    if (folder / bench.MANIFEST).exists():
        manifest = json.loads((folder / bench.MANIFEST).read_text())
        mine = [p for k, p in manifest["policies"].items() if k == run.name or k.startswith(run.name + "_")]
        for p in mine:
            assert p["checkpoint_hashes"] == [digest], p["episodes"]


def test_committed_seed_tables_rebuild() -> None:
    for table in RESULTS.rglob("seeds.md"):
        if (table.parent / bench.MANIFEST).exists():  # a folder's own seeds table: rebuilt with its other tables
            continue
        csv_text, md = bench.seeds_table(bench.seed_dirs(table.parent))
        assert table.read_text() == md and (table.parent / "seeds.csv").read_text() == csv_text


def _ship(folder: Path, outcomes: dict[str, list[bool]]) -> None:
    plan = build_plan("metaworld_mt10", tasks=["reach-v3"], rollouts_per_task=len(next(iter(outcomes.values()))))
    (folder / "episodes").mkdir(parents=True)
    policies = {}
    for key, succ in outcomes.items():
        lines = "".join(json.dumps({**e, "key": entry_key(e), "success": s, "checkpoint_hash": key}) + "\n"
                        for e, s in zip(plan, succ))
        (folder / "episodes" / f"{key}.jsonl.gz").write_bytes(gzip.compress(lines.encode(), mtime=0))
        policies[key] = {"label": key, "episodes": f"episodes/{key}.jsonl.gz", "checkpoint_hashes": [key]}
    (folder / bench.MANIFEST).write_text(json.dumps({"command": "x", "bench_git_sha": "y", "policies": policies}))


def test_seeds_table_pools_discordant_pairs(tmp_path: Path) -> None:
    _ship(tmp_path / "seed0", {"A0": [True, False, False, True], "A6": [True, True, True, True]})
    _ship(tmp_path / "seed1", {"A0": [False, False, True, True], "A6": [False, True, True, False]})
    csv_text, md = bench.seeds_table([tmp_path / "seed0", tmp_path / "seed1"])
    rows = {line.split(",")[0]: line.split(",") for line in csv_text.splitlines()[1:]}
    # seed 0: A6 alone succeeds twice; seed 1: A6 alone once, A0 alone once -> pooled 3 vs 1
    assert rows["A6"][1:4] == ["1.0000", "0.5000", "0.7500"]
    assert rows["A6"][4:6] == ["3", "1"] and float(rows["A6"][6]) == pytest.approx(mcnemar_exact(3, 1), rel=1e-3)
    assert "| A6 | 4/4 (100%) | 2/4 (50%) | 75.0% | 3 vs 1, p = 0.625 | +25.0 ± 25.0 (+50.0, +0.0) |" in md
    assert rows["A6"][7:9] == ["25.00", "25.00"]  # the seed as the unit: mean and s.e.m. of the differences
    assert rows["A6"][9] == "0.5" and md.splitlines()[3].endswith("(+50.0, +0.0) | p = 0.5 |")  # t on 1 df
    assert "(reference)" in md.splitlines()[2]


def test_paired_table_compares_with_a0_per_task_and_overall(tmp_path: Path) -> None:
    _ship(tmp_path, {"replay": [False] * 4, "A0": [True, False, False, True], "A6": [True, True, True, True]})
    _, md = bench.paired_table(bench.read_shipped(tmp_path)[1], {"A0": "A0", "A6": "A6", "replay": "replay"})
    assert "| A6 vs A0 | reach-v3 | 4 | 4 vs 2 | 2 | 0 | 0.5 |" in md and "| replay vs A0 | **all** |" in md


def test_paired_table_against_the_blind_floor(tmp_path: Path) -> None:
    _ship(tmp_path, {"replay": [True, False, False, False], "A0": [True, False, False, True], "A6": [True] * 4})
    csv_text, md = bench.paired_table(bench.read_shipped(tmp_path)[1], {}, floor="replay")
    assert "| A6 vs replay | **all** | 4 | 4 vs 1 | 3 | 0 | 0.25 |" in md and "| A0 vs replay |" in md
    assert "| A6 vs A0 |" in md and "replay vs A0" not in md  # the floor is a reference, never compared to A0


def test_libero_goal_arm_noise_diagnosis_rederives() -> None:
    """The paired counts of results/libero_goal_one_arm_pose/diagnosis/README.md from its two episode files."""
    d = RESULTS / "libero_goal_one_arm_pose"
    noise = {r["key"]: r for r in _jsonl_gz(d / "diagnosis" / "A0_validation_armnoise.jsonl.gz")}
    plain = {r["key"]: r for r in _jsonl_gz(d / "episodes" / "A0_seed0_validation.jsonl.gz")}
    pairs = [(plain[k], r) for k, r in noise.items()]
    assert all(a["seed"] == b["seed"] and a["init_state"] == b["init_state"] for a, b in pairs) and len(pairs) == 50
    assert all(b["arm_init_noise"] == 0.02 and "arm_init_noise" not in a for a, b in pairs)
    counts = (sum(a["success"] for a, _ in pairs), sum(b["success"] for _, b in pairs),
              sum(a["success"] and not b["success"] for a, b in pairs),
              sum(b["success"] and not a["success"] for a, b in pairs))
    assert counts == (33, 23, 13, 3)
    assert "| one arm pose (as the demos) | 33 | 13 |" in (d / "diagnosis" / "README.md").read_text()


def _jsonl_gz(path: Path) -> list[dict]:
    return [json.loads(x) for x in gzip.open(path, "rt") if x.strip()]


def test_libero_goal_table2_ceiling_ran_the_policies_chains() -> None:
    """results/libero_goal_d6cd8aa: Table II's ceiling (the scripted expert, ``expert_chains``) ran the policies'
    chain entries, and the second-subtask counts the README compares."""
    d = RESULTS / "libero_goal_d6cd8aa"
    expert = _jsonl_gz(d / "episodes" / "expert_chains.jsonl.gz")
    fields = ("chain", "init_state", "seed", "subtasks", "max_steps", "wait_steps")
    second = {}
    for v in ("A0", "A6"):
        rows = _jsonl_gz(d / "episodes" / f"{v}_seed0_chains.jsonl.gz")
        by_chain = {r["chain"]: r for r in rows}
        assert all({k: r[k] for k in fields} == {k: by_chain[r["chain"]][k] for k in fields} for r in expert)
        second[v] = (sum(r["completed"] >= 2 for r in rows), sum(r["completed"] >= 1 for r in rows))
    second["expert"] = (sum(r["completed"] >= 2 for r in expert), sum(r["completed"] >= 1 for r in expert))
    assert second == {"A0": (2, 65), "A6": (0, 73), "expert": (63, 87)}
    assert "| scripted expert (ceiling) |" in (d / "table2.md").read_text()
