"""Tables from episodes.jsonl: Wilson intervals, McNemar, layouts, CSV/Markdown, the table CLI."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from mindvla.evaluation import protocols as P
from mindvla.evaluation import tables as T

# Wilson 95% intervals to 4 decimals (scipy.stats.binomtest(k, n).proportion_ci(method="wilson")).
WILSON = {(0, 10): (0.0, 0.2775), (5, 10): (0.2366, 0.7634), (10, 10): (0.7225, 1.0), (18, 20): (0.6990, 0.9721)}


@pytest.mark.parametrize("k,n", list(WILSON))
def test_wilson_known_values(k: int, n: int) -> None:
    lo, hi = T.wilson(k, n)
    assert (round(lo, 4), round(hi, 4)) == WILSON[(k, n)]


def test_mcnemar_exact_hand_cases() -> None:
    assert T.mcnemar_exact(1, 6) == pytest.approx(2 * (1 + 7) / 2**7)  # 0.125
    assert T.mcnemar_exact(0, 5) == pytest.approx(0.0625)
    assert T.mcnemar_exact(3, 9) == pytest.approx(0.14599609375)
    assert T.mcnemar_exact(4, 4) == 1.0 and T.mcnemar_exact(0, 0) == 1.0


def test_one_sample_t_p_hand_cases() -> None:
    # two seeds +50 and 0: mean 25, s.e.m. 25, t = 1 on 1 df -> p = 0.5 (Cauchy: 2 * (1/2 - atan(1)/pi))
    assert T.one_sample_t_p([50.0, 0.0]) == pytest.approx(0.5)
    # three seeds +10, +4.5, -2: t = 4.17 / 3.47 on 2 df
    assert T.one_sample_t_p([10.0, 4.5, -2.0]) == pytest.approx(0.3526, abs=1e-4)
    assert T.one_sample_t_p([-3.0, 3.0]) == pytest.approx(1.0)
    assert T.one_sample_t_p([2.0, 2.0]) == 0.0 and T.one_sample_t_p([0.0, 0.0]) == 1.0
    assert T.one_sample_t_p([7.0]) != T.one_sample_t_p([7.0])  # nan: one seed has no spread to test against


def _libero_records(suite: str, successes: dict[str, list[bool]], ckpt: str = "c") -> list[dict]:
    out = []
    for task, flags in successes.items():
        plan = P.build_plan(suite, rollouts_per_task=len(flags), tasks=[task]) if suite.startswith("metaworld") else [
            {"suite": suite, "task": task, "episode": i, "init_state": i, "seed": P.stable_seed(suite, task, i, 0),
             "max_steps": 600, "wait_steps": 5, "occlusion": None} for i in range(len(flags))]
        for e, ok in zip(plan, flags):
            out.append({**e, "key": P.entry_key(e), "success": ok, "steps": 10, "checkpoint_hash": ckpt,
                        "plan_hash": "p"})
    return out


def _write(dir_: Path, records: list[dict]) -> Path:
    dir_.mkdir(parents=True, exist_ok=True)
    (dir_ / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return dir_


def test_libero_layout(tmp_path: Path) -> None:
    run = tmp_path / "runA"
    _write(run / "eval" / "libero_spatial", _libero_records("libero_spatial", {"t1": [True] * 9 + [False]}))
    _write(run / "eval" / "libero_goal", _libero_records("libero_goal", {"t1": [True] * 5 + [False] * 5,
                                                                         "t2": [True] * 10}))
    csv_text, md, summ = T.build_tables([run], "libero")
    row = next(csv.DictReader(io.StringIO(csv_text)))
    assert row["run"] == "runA"
    assert float(row["spatial"]) == pytest.approx(0.9) and row["spatial_n"] == "10"
    assert float(row["goal"]) == pytest.approx(0.75) and row["goal_n"] == "20"
    assert float(row["avg"]) == pytest.approx((0.9 + 0.75) / 2)  # mean of suite rates, as Table I
    assert row["object"] == "" and row["avg_suites"] == "2"
    assert "| Run | Spatial | Object | Goal | Long | Avg |" in md
    assert "90.0 [59.6, 98.2] (n=10)" in md
    s = summ[0]["suites"]["libero_goal"]
    assert s["tasks"]["t1"]["k"] == 5 and s["tasks"]["t2"]["rate"] == 1.0


def _chain_records(completed: list[int]) -> list[dict]:
    out = []
    for e, c in zip(P.build_plan("chains", chains=len(completed)), completed):
        out.append({**e, "key": P.entry_key(e), "success": c == 5, "completed": c, "steps": 100,
                    "checkpoint_hash": "c", "plan_hash": "p"})
    return out


def test_chains_layout(tmp_path: Path) -> None:
    d = _write(tmp_path / "r" / "eval" / "chains", _chain_records([5, 3, 0, 1]))
    csv_text, md, summ = T.build_tables([d], "chains")
    row = next(csv.DictReader(io.StringIO(csv_text)))
    assert [float(row[f"task{k}"]) for k in range(1, 6)] == [0.75, 0.5, 0.5, 0.25, 0.25]
    assert float(row["avg_len"]) == pytest.approx(9 / 4)
    assert "Avg. Len." in md and "| 2.25 |" in md
    sub = summ[0]["suites"]["chains"]["subtasks"]
    # per-subtask counts: attempted = reached, succeeded = completed
    assert sum(v["attempted"] for v in sub.values()) == 6 + 4 + 1 + 2 - 1
    assert sum(v["succeeded"] for v in sub.values()) == 9


def test_occlusion_layout(tmp_path: Path) -> None:
    normal = _libero_records("metaworld_mt10", {"reach-v3": [True, True, True, False]})
    occl = [{**r, "occlusion": 0.5, "success": i == 0, "contact": i == 1, "occluded_fraction": 0.5}
            for i, r in enumerate(normal)]
    a = _write(tmp_path / "r" / "eval" / "metaworld_mt10", normal)
    b = _write(tmp_path / "r" / "eval" / "metaworld_mt10-occ0.5", occl)
    csv_text, md, summ = T.build_tables([tmp_path / "r"], "occlusion")
    row = next(csv.DictReader(io.StringIO(csv_text)))
    assert float(row["normal"]) == 0.75 and float(row["occluded_0.5"]) == 0.25
    assert "Drop 0.5 (pts)" in md and "| 50.0 |" in md
    assert summ[0]["suites"]["metaworld_mt10@occlusion=0.5"]["occluder_passes"] == 1
    assert a.exists() and b.exists()


def test_compare_pairs_identical_entries(tmp_path: Path) -> None:
    a = _libero_records("metaworld_mt10", {"reach-v3": [True] * 7 + [False] * 3})
    b = _libero_records("metaworld_mt10", {"reach-v3": [False] + [True] * 2 + [False] * 4 + [True] * 3}, ckpt="d")
    b.append({**b[0], "key": "metaworld_mt10/reach-v3/99", "episode": 99})  # not in A: ignored
    res = T.compare(a, b)
    assert res["pairs"] == 10 and (res["a_only"], res["b_only"]) == (5, 3)
    assert res["p_value"] == pytest.approx(T.mcnemar_exact(5, 3))
    changed = [{**r, "seed": r["seed"] + 1} for r in b]
    with pytest.raises(T.TableError):
        T.compare(a, changed)


def test_table_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mindvla_cli.__main__ import main

    a = _write(tmp_path / "A" / "eval" / "metaworld_mt10",
               _libero_records("metaworld_mt10", {"reach-v3": [True] * 4}))
    b = _write(tmp_path / "B" / "eval" / "metaworld_mt10",
               _libero_records("metaworld_mt10", {"reach-v3": [False] * 4}, ckpt="d"))
    assert main(["eval", "table", str(tmp_path / "A"), str(tmp_path / "B"), "--out", str(tmp_path / "t")]) == 0
    md = capsys.readouterr().out
    assert "| A | metaworld_mt10 |  | reach-v3 | 100.0" in md and "| B |" in md
    assert (tmp_path / "t" / "table.csv").exists()
    assert main(["eval", "table", "--compare", str(a), str(b)]) == 0
    assert "McNemar p = 0.125" in capsys.readouterr().out
    assert main(["eval", "table", str(tmp_path / "missing")]) == 1
    assert main(["eval", "table", str(a), "--layout", "weird"]) == 2


def test_write_tables_and_truncated_last_line(tmp_path: Path) -> None:
    from mindvla.evaluation.rollout import read_episodes

    recs = _libero_records("metaworld_mt10", {"reach-v3": [True, False, True]})
    d = _write(tmp_path / "e", recs)
    with open(d / "episodes.jsonl", "a") as f:
        f.write('{"suite": "metaworld_mt10", "task": "reach')  # killed mid-write
    got = read_episodes(d)
    assert len(got) == 3
    summ = T.write_tables(d, got)
    assert summ["suites"]["metaworld_mt10"]["k"] == 2
    assert json.loads((d / "summary.json").read_text())["episodes"] == 3
    (d / "episodes.jsonl").write_text("not json\n")
    with pytest.raises(Exception, match="episodes.jsonl:1: corrupt"):
        read_episodes(d)


def test_eval_info_has_lerobots_shape(tmp_path: Path) -> None:
    recs = _libero_records("metaworld_mt10", {"reach-v3": [True, False, True], "push-v3": [False, False]})
    d = _write(tmp_path / "e", recs)
    (d / "eval_time.json").write_text(json.dumps({"eval_s": 10.0}))
    (d / "heldout.json").write_text(json.dumps({"overlaps": 0, "allowed": False}))
    T.write_tables(d, recs)
    info = json.loads((d / "eval_info.json").read_text())
    assert set(info) == {"per_episode", "per_task", "per_group", "overall"}
    assert [e["episode_ix"] for e in info["per_episode"]] == [0, 1, 2, 3, 4]
    assert info["per_episode"][0] == {"episode_ix": 0, "sum_reward": 1.0, "max_reward": 1.0, "success": True,
                                      "seed": recs[0]["seed"], "key": recs[0]["key"]}
    tasks = {t["task"]: t for t in info["per_task"]}
    names = P.task_names("metaworld_mt10")
    assert tasks["reach-v3"]["task_group"] == "metaworld_mt10"
    assert tasks["reach-v3"]["task_id"] == names.index("reach-v3")
    assert tasks["reach-v3"]["metrics"]["successes"] == [True, False, True]
    overall = info["overall"]
    assert overall["n_episodes"] == 5 and overall["pc_success"] == pytest.approx(40.0)
    lo, hi = T.wilson(2, 5)
    assert overall["pc_success_ci95"] == pytest.approx([100 * lo, 100 * hi])
    assert overall["eval_s"] == 10.0 and overall["eval_ep_s"] == pytest.approx(2.0)
    assert info["per_group"]["metaworld_mt10"]["pc_success"] == pytest.approx(40.0)
    assert json.loads((d / "summary.json").read_text())["held_out"] == {"overlaps": 0, "allowed": False}


def test_failure_table_counts_only_failed_episodes_with_progress() -> None:
    recs = _libero_records("metaworld_mt10", {"pick-place-v3": [False, False, False, True]})
    progress = [(1.0, 0.10, 0.12), (0.0, 0.30, 0.30), (0.0, 0.20, 0.40), (1.0, 0.01, 0.01)]
    for r, (grasp, near, final) in zip(recs, progress):
        r["progress"] = {"max_grasp_success": grasp, "min_obj_to_target": near, "final_obj_to_target": final}
    csv_rows, md, _ = T.failure_table([("A6", recs)])
    assert csv_rows == [{"run": "A6", "task": "pick-place-v3", "failed": 3, "grasped": 1,
                         "median_min_obj_to_target_cm": "20.0", "median_final_obj_to_target_cm": "30.0"}]
    assert md == [["A6", "pick-place-v3", "3", "1/3", "20.0", "30.0"]]
    assert T.failure_table([("A0", [{k: v for k, v in r.items() if k != "progress"} for r in recs])]) is None
