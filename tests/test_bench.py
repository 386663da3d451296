"""`mindvla bench`: the whole chain at a (micro) scale writes its tables and README, and resumes."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import replace
from pathlib import Path

import pytest

from mindvla.errors import UsageError
from mindvla.experiments import bench

TASK = "drawer-close-v3"


def _summary(rates: dict[str, tuple[int, int]]) -> dict:
    """A summary.json as ``evaluation.tables.summarize`` writes it for metaworld_mt10."""
    from mindvla.evaluation.tables import summarize

    eps = []
    for task, (k, n) in rates.items():
        eps += [{"suite": "metaworld_mt10", "task": task, "episode": i, "success": i < k, "steps": 10}
                for i in range(n)]
    return summarize(eps)


def test_learning_table_puts_each_policy_on_a_row_with_its_counts():
    rows = [("replay", _summary({TASK: (1, 4), "reach-v3": (0, 4)})),
            ("A6", _summary({TASK: (4, 4), "reach-v3": (3, 4)}))]
    csv_text, md = bench.learning_table(rows)
    lines = md.splitlines()
    assert lines[0] == f"| policy | {TASK} | reach-v3 | all (Wilson 95%) |"
    assert lines[2].startswith("| replay | 1/4 (25%) | 0/4 (0%) | 1/8 (12%, ")
    assert lines[3].startswith("| A6 | 4/4 (100%) | 3/4 (75%) | 7/8 (88%, ")
    table = list(csv.DictReader(io.StringIO(csv_text)))
    assert [r["policy"] for r in table] == ["replay", "A6"]
    assert table[1][f"{TASK}_k"] == "4" and table[1]["all_n"] == "8"
    assert float(table[1]["all_lo"]) < 7 / 8 < float(table[1]["all_hi"])


def test_unknown_scale_and_paper_without_demos_are_usage_errors(tmp_path):
    with pytest.raises(UsageError, match="unknown scale"):
        bench.run_bench("huge", tmp_path / "o")
    with pytest.raises(UsageError, match="--demos-root"):
        bench.run_bench("paper", tmp_path / "o")


@pytest.mark.sim
def test_micro_scale_runs_the_chain_writes_readme_and_resumes(tmp_path):
    """One metaworld task, 2 demos, 2 training steps, 1 rollout: every stage runs and the README states it."""
    from mindvla.supervision.store import SupervisionStore  # noqa: F401 - the chain imports it too

    scale = replace(bench.SCALES["quick"], name="micro", metaworld_tasks=[TASK], demos_per_task=2, task_demos=[],
                    image_size=32, train_steps=2, batch_size=4, rollouts=1, max_steps=30, libero_suite=None,
                    chains=0, jobs=1, workers=1,
                    preset="test", overrides=["model.latent_shape=3,4,7,7", "model.align_layers=0,1,2,3",
                                              "model.teacher_layers=4,11,17,23", "model.teacher_dim=2048",
                                              "model.n_layer=4"])
    root, work_root = tmp_path / "out", tmp_path / "work"
    res = bench.run_seeds(scale, root, work_root, [0])
    out, work = root / "seed0", work_root / "seed0"
    seeds_md = (root / "seeds.md").read_text()
    assert "| A6 | 0/1 (0%) |" in seeds_md or "| A6 | 1/1 (100%) |" in seeds_md
    assert "--seeds 0 --out" in (root / "README.md").read_text()
    readme = (out / "README.md").read_text()
    assert "scale `micro`" in readme and "git SHA" in readme and "teachers:" in readme and "30-step cap" in readme
    assert "Target supervision per task" in readme and "not VGGT weights" in readme
    assert "no simulator labels" in (out / "supervision.md").read_text()  # the demonstration-only default
    stages = json.loads((out / "timings.json").read_text())
    assert {"demos (metaworld)", "supervision (metaworld)", "open-loop replay baseline"} <= set(stages)
    md = (out / "metaworld.md").read_text()
    assert "open-loop replay (blind)" in md and "A0 (test, 2 steps)" in md and "A6 (test, 2 steps)" in md
    for v in ("A0", "A6"):
        eps = [json.loads(x) for x in open(work / "grid" / "runs" / v / "eval" / "metaworld_mt10" / "episodes.jsonl")]
        assert [e["task"] for e in eps] == [TASK] and eps[0]["max_steps"] == 30
    # shipped episodes: the tables rebuild from them alone, byte for byte
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["policies"]) == {"replay", "A0", "A6"} and manifest["command"].startswith("mindvla bench")
    trained = [p for k, p in manifest["policies"].items() if k != "replay"]
    assert all(p["n_episodes"] == 1 and p["trained_at_git_sha"] for p in trained)
    assert all(json.loads((out / p["heldout"]).read_text())["overlaps"] == 0 for p in trained)
    for name, text in bench.quick_tables(out).items():
        assert (out / name).read_text() == text
    assert "Where the failed episodes stopped" in (out / "README.md").read_text()  # metaworld records progress
    assert "A6 (test, 2 steps) vs A0 (test, 2 steps)" in (out / "paired.md").read_text()
    assert res["out"] == str(root)
    # a second run resumes: the trained runs and the demos are not redone
    last = work / "grid" / "runs" / "A6" / "last"
    demo = work / "demos" / "metaworld_mt10" / f"{TASK}.hdf5"
    stamp = (last.stat().st_mtime_ns, demo.stat().st_mtime_ns)
    bench.run_seeds(scale, root, work_root, [0])
    assert (last.stat().st_mtime_ns, demo.stat().st_mtime_ns) == stamp
    # choosing a scale: the same chain on validation placements, never an episode of the benchmark plan
    val = replace(scale, eval_stream="validation")
    bench.run_seeds(val, tmp_path / "vout", tmp_path / "vwork", [0])
    vout = tmp_path / "vout" / "seed0"
    _, recs = bench.read_shipped(vout)
    assert {r["init_stream"] for rs in recs.values() for r in rs} == {"validation"}
    assert "validation placements, not the benchmark" in (vout / "README.md").read_text()
    assert "Evaluation runs on validation placements" in (tmp_path / "vout" / "README.md").read_text()


def test_stopwatch_totals_belong_to_the_work_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "timings.json").write_text(json.dumps({"demos": 500.0}))  # an earlier run's figures
    work = tmp_path / "work"
    work.mkdir()
    clock = bench.Stopwatch(work / "timings.json", out / "timings.json")
    clock.run("demos", lambda: None)
    assert json.loads((out / "timings.json").read_text())["demos"] < 5  # a fresh work folder starts at zero
    again = bench.Stopwatch(work / "timings.json", out / "timings.json")  # a resumed run adds to its own total
    assert again.stages == clock.stages


def test_stopwatch_keeps_stages_shipped_from_another_work_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "timings.json").write_text(json.dumps({"demos": 500.0, "chains": 180.0}))
    clock = bench.Stopwatch(tmp_path / "work" / "timings.json", out / "timings.json", keep=True)
    clock.run("chains", lambda: None)
    shipped = json.loads((out / "timings.json").read_text())
    assert shipped["demos"] == 500.0 and shipped["chains"] < 5  # kept; a stage run again replaces its time
    assert "demos" not in clock.stages


def test_stopwatch_resumed_stage_goes_on_from_its_shipped_time(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "timings.json").write_text(json.dumps({"demos": 500.0, "chains": 1680.0}))
    work = tmp_path / "work" / "timings.json"
    clock = bench.Stopwatch(work, out / "timings.json", keep=True)
    clock.resume("chains", lambda: None)  # restored runs, every episode already there: nothing left to do
    clock.run("demos", lambda: None)  # demos live in the work folder: recorded again from scratch
    shipped = json.loads((out / "timings.json").read_text())
    assert 1680.0 <= shipped["chains"] < 1685 and shipped["demos"] < 5
    again = bench.Stopwatch(work, out / "timings.json", keep=True)  # the same work folder: its own total counts
    again.resume("chains", lambda: None)
    assert 1680.0 <= json.loads((out / "timings.json").read_text())["chains"] < 1690


def test_two_invocations_on_one_work_folder_keep_each_others_stage_times(tmp_path):
    work, out = tmp_path / "work" / "timings.json", tmp_path / "out" / "timings.json"
    out.parent.mkdir()
    chains = bench.Stopwatch(work, out, keep=True)  # started first, still running when the probe ends
    probe = bench.Stopwatch(work, out, keep=True)
    probe.run("probe", lambda: None)
    chains.run("chains", lambda: None)
    assert set(json.loads(work.read_text())) == set(json.loads(out.read_text())) == {"probe", "chains"}


def test_ship_episodes_keeps_earlier_policies_of_the_same_scale_only(tmp_path):
    out, scale = tmp_path / "out", bench.SCALES["quick"]
    for key in ("A0", "A6"):
        d = tmp_path / key
        d.mkdir()
        (d / "episodes.jsonl").write_text(json.dumps({"success": True, "checkpoint_hash": key}) + "\n")
    bench.ship_episodes(out, {"A0": tmp_path / "A0"}, command="c", bench_sha="s1", labels={}, scale=scale)
    bench.ship_episodes(out, {"A6": tmp_path / "A6"}, command="c", bench_sha="s2", labels={}, scale=scale,
                        keep=True)
    pol = json.loads((out / bench.MANIFEST).read_text())["policies"]
    assert sorted(pol) == ["A0", "A6"] and pol["A0"]["shipped_at_git_sha"] == "s1"
    assert pol["A6"]["shipped_at_git_sha"] == "s2"
    bench.ship_episodes(out, {"A6": tmp_path / "A6"}, command="c", bench_sha="s3", labels={}, scale=scale)
    assert sorted(json.loads((out / bench.MANIFEST).read_text())["policies"]) == ["A6"]  # keep=False: only these
    other = bench.SCALES["libero-goal"]
    bench.ship_episodes(out, {"A0": tmp_path / "A0"}, command="c", bench_sha="s4", labels={}, scale=other, keep=True)
    assert sorted(json.loads((out / bench.MANIFEST).read_text())["policies"]) == ["A0"]  # another scale: not kept


def test_the_manifest_and_readme_name_the_code_each_policys_episodes_were_evaluated_at(tmp_path):
    out, d = tmp_path / "out", tmp_path / "A0"
    d.mkdir()
    recs = [{"success": True, "git_sha": "abc"}, {"success": False, "git_sha": "def"}, {"success": True}]
    (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    bench.ship_episodes(out, {"A0": d}, command="c", bench_sha="s", labels={})
    pol = json.loads((out / bench.MANIFEST).read_text())["policies"]["A0"]
    assert pol["evaluated_at_git_shas"] == ["abc", "def", "not recorded"]  # a resumed evaluation spans versions
    assert "- evaluated at: A0 `abc` + `def` + `not recorded`" in bench._trained_at(out)


def test_paper_plan_pretrains_each_variant_itself_and_estimates_from_step_times(tmp_path):
    from pathlib import Path

    scale = bench.SCALES["paper"]
    plan = bench.paper_plan(scale, Path("/d"), {"vggt": "/v", "clip": None})
    pre = [st for st in plan if st["stage"].startswith("pretrain")]
    assert [st["variant"] for st in pre] == scale.variants  # A0 never starts from an A6 run
    assert sum(st["stage"].startswith("finetune") for st in plan) == 4 * len(scale.variants)
    chains = [st for st in plan if st.get("suite") == "chains"]
    assert [st["variant"] for st in chains] == ["A0", "A6"] and chains[0]["episodes"] == 1000
    assert plan[0]["teachers"] == {"vggt": "/v"}
    rows = bench.estimate(plan, {"train_step_s": 0.5, "env_step_s": 0.01})
    by = {r["stage"]: r for r in rows}
    assert by["pretrain A0 (libero_90)"]["estimated_s"] == pytest.approx(100_000 * 0.5)
    assert by["pretrain A6 (libero_90)"]["estimated_s"] == pytest.approx(100_000 * 0.5)
    assert by["eval A6 (libero_goal)"]["estimated_s"] == pytest.approx(200 * 600 * 0.01)
    assert by["supervision (libero_90)"]["estimated_s"] is None
    with pytest.raises(UsageError, match="libero_90: no such folder"):
        bench.run_paper(scale, tmp_path / "o", tmp_path / "w", tmp_path)
    assert bench._paper_overrides(scale, {"clip": "/c"}, 3) == ["model.text_path=/c", "train.seed=3"]


@pytest.mark.sim
def test_paper_dry_run_prints_the_plan_and_runs_nothing(tmp_path, capsys):
    pytest.importorskip("libero.libero")
    scale = replace(bench.SCALES["paper"], preset="test", batch_size=2, image_size=32)
    res = bench.run_paper(scale, tmp_path / "o", tmp_path / "w", None, dry_run=True, device="cpu")
    text = capsys.readouterr().out
    assert "pretrain A0 (libero_90)" in text and "total (training, and simulation" in text
    assert res["estimated_s"] > 0 and not (tmp_path / "o").exists() and not (tmp_path / "w").exists()


def test_a_scale_gives_a_task_its_own_demo_count():
    s = bench.scale_with(bench.SCALES["quick"], ["task_demos=pick-place-v3=150,reach-v3=120"])
    counts = s.demo_counts()
    assert (counts["pick-place-v3"], counts["reach-v3"], counts["drawer-close-v3"]) == (150, 120, 50)
    assert bench.SCALES["quick"].demo_counts() == {"drawer-close-v3": 50, "button-press-topdown-v3": 50,
                                                   "window-close-v3": 50, "reach-v3": 175, "pick-place-v3": 175}
    for bad in ("task_demos=pick-place-v9=5", "task_demos=reach-v3=0", "task_demos=reach-v3"):
        with pytest.raises(UsageError, match="task_demos"):
            bench.scale_with(bench.SCALES["quick"], [bad]).demo_counts()
    with pytest.raises(UsageError, match="task_demos"):  # refused before the run makes a folder
        bench.run_bench("quick", "/nonexistent/out", scale_set=["task_demos=reach-v3=x"])


def test_scale_set_changes_fields_by_their_type_and_refuses_unknown_ones():
    s = bench.scale_with(bench.SCALES["libero-goal"], ["libero_demos=120", "seeds=0,1", "occlusion=none",
                                                      "candidates=sim"])
    assert (s.libero_demos, s.seeds, s.occlusion, s.candidates) == (120, [0, 1], None, "sim")
    assert bench.SCALES["libero-goal"].libero_demos == 80  # the named scale is untouched
    for bad in ("libero_demos=many", "no_such_field=1", "name=x", "libero_demos"):
        with pytest.raises(UsageError, match="--scale-set"):
            bench.scale_with(bench.SCALES["libero-goal"], [bad])


def test_scale_command_names_the_flags_that_give_a_scale():
    named = bench.SCALES["libero-goal"]
    assert bench.scale_command(named) == "mindvla bench --scale libero-goal"
    s = bench.scale_with(named, ["libero_demos=40", "libero_continuations=0", "seeds=0,1", "occlusion=none"])
    assert bench.scale_command(s) == ("mindvla bench --scale libero-goal --scale-set libero_demos=40 "
                                      "--scale-set seeds=0,1 --scale-set occlusion=none "
                                      "--scale-set libero_continuations=0")
    assert bench.scale_with(named, bench.scale_changes(s)) == s  # the flags give the scale back
    quick = bench.scale_with(bench.SCALES["quick"], ["task_demos=reach-v3=5"])
    assert bench._command(quick, Path("o"), Path("w"), 1) == ("mindvla bench --scale quick --scale-set "
                                                             "task_demos=reach-v3=5 --out o --work w --seed 1")


def test_stopwatch_keeps_the_time_of_a_stage_that_failed_or_is_still_running(tmp_path):
    import time

    clock = bench.Stopwatch(tmp_path / "timings.json", beat_s=0.05)
    seen = []

    def slow() -> None:  # runs until the beat has written at least 0.2 s of it (or 10 s: a beat that never came)
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 10:
            time.sleep(0.05)
            path = tmp_path / "timings.json"
            seen[:] = [json.loads(path.read_text()).get("train", 0.0) if path.exists() else 0.0]
            if seen[0] >= 0.2 and time.perf_counter() - t0 >= 0.3:
                break
        raise RuntimeError("worker died")

    with pytest.raises(RuntimeError):
        clock.run("train", slow)
    assert seen[0] >= 0.2  # the beat wrote the running stage's time while it ran (every 0.05 s)
    assert (tmp_path / "timings.json").exists() and "train" in json.loads((tmp_path / "timings.json").read_text())
    resumed = bench.Stopwatch(tmp_path / "timings.json", beat_s=0.05)
    resumed.run("train", lambda: time.sleep(0.2))
    assert resumed.stages["train"] >= 0.5  # the failed invocation's 0.3 s plus this one's 0.2 s
