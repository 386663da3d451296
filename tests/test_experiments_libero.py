"""`mindvla bench --scale libero-goal` (experiments/libero.py): its stages at a micro scale, Table IV's pairing."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from mindvla.errors import UsageError
from mindvla.experiments import bench, libero


def test_occlusion_table_pairs_normal_and_occluded_episodes_of_the_same_plan_entries():
    normal = [{"task": "t", "episode": i, "success": i < 8} for i in range(10)]
    occluded = [{"task": "t", "episode": i, "success": i < 5 or i == 9, "occlusion": 0.25,
                 "occluded_fraction": 0.2 + 0.01 * i, "contact": i == 2} for i in range(10)]
    csv_text, md = libero.occlusion_table([("A6", normal, occluded[:9])])  # episode 9 unpaired: left out
    row = dict(zip(csv_text.splitlines()[0].split(","), csv_text.splitlines()[1].split(",")))
    assert (row["n"], row["normal_k"], row["occluded_k"], row["only_normal"], row["only_occluded"]) == \
        ("9", "8", "5", "3", "0")
    assert row["measured_occluded_fraction"] == "0.2400"
    assert "| A6 | 9 | 8/9 (88.9%" in md and "0.25 (measured 0.240)" in md and "3 vs 0, p = 0.25 | 1/9 |" in md
    assert row["arm_through_occluder"] == "1"


def test_occlusion_table_tests_each_policy_occluded_against_a0_occluded():
    normal = [{"task": "t", "episode": i, "success": True} for i in range(10)]
    a0 = [{"suite": "libero_goal", "task": "t", "episode": i, "success": i < 2, "occlusion": 0.25} for i in range(10)]
    a6 = [{"suite": "libero_goal", "task": "t", "episode": i, "success": 1 <= i < 8, "occlusion": 0.25}
          for i in range(10)]
    csv_text, md = libero.occlusion_table([("A0_seed0", normal, a0), ("A6_seed0", normal, a6)], ref="A0_seed0")
    lines = csv_text.splitlines()
    rows = [dict(zip(lines[0].split(","), line.split(","))) for line in lines[1:]]
    assert rows[0]["occluded_p_vs_ref"] == "" and rows[0]["occluded_only_ref"] == ""
    # A6 alone on episodes 2-7 (6), A0 alone on episode 0 (1)
    assert (rows[1]["occluded_only_this_vs_ref"], rows[1]["occluded_only_ref"]) == ("6", "1")
    assert "| (reference) |" in md and "6 vs 1, p = 0.125 |" in md and "occluded vs A0_seed0 occluded" in md
    # a stage stopped early: no occluded entry in common with A0's yet, nothing paired
    _, md = libero.occlusion_table([("A0_seed0", normal, a0[:5]), ("A6_seed0", normal, a6[5:])], ref="A0_seed0")
    assert "0 vs 0, p = nan |" in md


def test_probe_summary_pairs_the_aligned_layers_per_held_out_object(tmp_path):
    rows = ["run,condition,layer,aligned,decodability"]
    rows += [f"A6,instruction,{k},{int(k in (3, 6))},0" for k in range(8)]
    rows += [f"A0,instruction,{k},0,0" for k in range(8)]
    (tmp_path / "layerwise.csv").write_text("\n".join(rows) + "\n")
    folds = ["run,condition,layer,held_out,decodability,retrieval,alpha,ceiling"]
    for o, (a6, a0) in enumerate([(0.5, 0.3), (0.4, 0.3), (0.2, 0.3)]):  # A6 higher on two of three objects
        for cond in ("instruction", "control"):
            for k in range(8):
                bump = 0.0 if k in (3, 6) else 1.0  # unaligned layers must not count
                folds += [f"A6,{cond},{k},obj{o},{a6 + bump},0,1,1", f"A0,{cond},{k},obj{o},{a0},0,1,1"]
    (tmp_path / "layerwise_folds.csv").write_text("\n".join(folds) + "\n")
    text = libero.probe_summary(tmp_path)
    assert "Aligned layers 3, 6" in text
    assert "instruction: A6 0.367 vs A0 0.300, difference +0.067 ± 0.088 s.e.m. over 3 held-out objects (A6 higher " \
           "on 2)" in text
    assert "no clear direction" in text  # +0.067 ± 0.088
    assert libero.probe_summary(tmp_path / "absent") == ""


def test_chains_paired_table_pairs_the_same_chains():
    ref = [{"key": f"chains/{i}", "completed": c} for i, c in enumerate([0, 1, 2, 0, 3, 1])]
    a6 = [{"key": f"chains/{i}", "completed": c} for i, c in enumerate([1, 1, 3, 0, 3, 2, 5])]  # chain 6 unpaired
    csv_text, md = libero.chains_paired_table([("A6", a6)], "A0", ref)
    row = dict(zip(*(line.split(",") for line in csv_text.splitlines())))
    assert (row["n"], row["avg_len"], row["ref_avg_len"], row["mean_diff"]) == ("6", "1.6667", "1.1667", "0.5000")
    assert (row["only_policy_ge1"], row["only_ref_ge1"]) == ("1", "0")  # chain 0: 1 vs 0
    assert (row["only_policy_ge2"], row["only_ref_ge2"], row["only_policy_ge3"]) == ("1", "0", "1")
    assert "| A6 vs A0 | 6 | 1.67 ± 0.49 vs 1.17 ± 0.48 | +0.50 ± 0.22 | 0.25 | 1 vs 0, p = 1 |" in md


def test_chain_task_table_counts_a_subtask_after_its_predecessors_succeeded():
    chains = [{"subtasks": ["a", "b", "c", "d", "e"], "completed": 0},  # a tried first, failed
              {"subtasks": ["b", "a", "c", "d", "e"], "completed": 2},  # b first ok, a later ok, c later failed
              {"subtasks": ["a", "b", "c", "d", "e"], "completed": 5}]  # all done: nothing tried beyond e
    csv_text, md = libero.chain_task_table([("A0", chains)])
    rows = {r.split(",")[1]: r.split(",")[2:] for r in csv_text.splitlines()[1:]}
    assert rows == {"a": ["1", "2", "1", "1"], "b": ["1", "1", "1", "1"], "c": ["0", "0", "1", "2"],
                    "d": ["0", "0", "1", "1"], "e": ["0", "0", "1", "1"]}
    assert "| c | – | 1/2 |" in md and "| **all** | 2/3 | 5/6 |" in md


def test_stages_parse_in_run_order():
    assert libero.parse_stages(None) == ["demos", "supervision", "main"]
    assert libero.parse_stages("probe,main,validation") == ["main", "validation", "probe"]
    assert libero.parse_stages("occlusion,chains") == ["chains", "occlusion"]
    with pytest.raises(UsageError, match="unknown stage"):
        libero.parse_stages("main,bogus")


def test_an_evaluation_beside_others_takes_its_share_of_the_cores(monkeypatch):
    import os

    import torch

    seen = []
    monkeypatch.setattr(libero, "evaluate", lambda *a, **k: seen.append(torch.get_num_threads()))
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    before = torch.get_num_threads()
    try:
        libero._eval_one("expert", "", "libero_goal", [], "out", 1, 64, 2)
        libero._eval_one("expert", "", "libero_goal", [], "out", 1, 64, 8)
    finally:
        torch.set_num_threads(before)
    assert seen == [2, 1]


def test_grid_variants_must_be_the_scales_and_go_with_the_grid_stage(tmp_path):
    scale = bench.SCALES["libero-goal"]
    for wrong, stages, match in ((["A1", "A9"], ["grid"], "distinct names among A1,A2"),
                                 (["A1", "A1"], ["grid"], "distinct"), (["A1"], ["main"], "applies to --only grid")):
        with pytest.raises(UsageError, match=match):
            libero.run_libero(scale, tmp_path / "out", tmp_path / "work", stages=stages, grid_variants=wrong)
    assert not (tmp_path / "out").exists()  # refused before anything ran
    with pytest.raises(UsageError, match="libero scales"):
        bench.run_bench("quick", tmp_path / "q", grid_variants=["A1"])



def test_a_results_folder_of_another_scale_is_refused_with_the_command_that_wrote_it(tmp_path):
    old = bench.scale_with(bench.SCALES["libero-goal"], ["libero_demos=40", "libero_train_steps=20000"])
    out = tmp_path / "out"
    out.mkdir()
    bench.ship_episodes(out, {}, command="c", bench_sha="s", labels={}, scale=old)
    before = (out / bench.MANIFEST).read_bytes()
    with pytest.raises(UsageError, match=r"manifest.json: written at another scale \(`mindvla bench --scale "
                                         r"libero-goal --scale-set libero_demos=40 --scale-set libero_train_steps"):
        libero.run_libero(bench.SCALES["libero-goal"], out, tmp_path / "work", stages=["chains"])
    assert (out / bench.MANIFEST).read_bytes() == before and not (tmp_path / "work").exists()


def test_tables_list_variants_in_the_grids_order_not_the_order_they_ran():
    scale = replace(bench.SCALES["libero-goal"], variants=["A0", "A6"], grid_variants=["A5", "TC", "A2"])
    assert libero._grid_order(scale) == ["A0", "A2", "A5", "A6", "TC"]
    unknown = replace(scale, grid_variants=["A9", "A2"])
    assert libero._grid_order(unknown) == ["A0", "A2", "A6", "A9"]  # one the grid does not name goes last

@pytest.mark.sim
@pytest.mark.slow
def test_micro_libero_scale_runs_its_stages_ships_episodes_and_resumes(tmp_path):
    """One LIBERO-Goal task, 1 demo, 2 training steps, 1 rollout of 8 steps, 1 chain: main, validation (with a
    validation chain) and occlusion run, every table rebuilds from the shipped episodes, a rerun retrains nothing."""
    pytest.importorskip("libero.libero")
    scale = replace(bench.SCALES["libero-goal"], name="micro-libero", libero_tasks=["put_the_bowl_on_the_plate"],
                    libero_demos=1, image_size=32, libero_train_steps=2, batch_size=4, libero_rollouts=1,
                    libero_max_steps=8, chains=1, chain_max_steps=4, seeds=[0], grid_variants=[], jobs=1,
                    validation_rollouts=1,
                    workers=1, record_workers=1, preset="test",
                    overrides=["model.latent_shape=3,4,7,7", "model.align_layers=0,1,2,3",
                               "model.teacher_layers=4,11,17,23", "model.teacher_dim=2048", "model.n_layer=4"])
    out, work = tmp_path / "out", tmp_path / "work"
    with pytest.raises(UsageError, match="no supervision yet"):
        libero.run_libero(scale, out, work, stages=["main"])
    libero.run_libero(scale, out, work, stages=["demos", "supervision", "validation"])  # trains, no benchmark run
    runs = work / "seed0" / "grid" / "runs"
    assert (runs / "A6" / "last").exists() and not (runs / "A6" / "eval" / "libero_goal").exists()
    trained = (runs / "A6" / "last").stat().st_mtime_ns
    libero.run_libero(scale, out, work, stages=["main", "occlusion"])
    assert (runs / "A6" / "last").stat().st_mtime_ns == trained  # the validation stage's runs are the main ones
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["policies"]) == {"expert", "replay", "A0_seed0", "A6_seed0", "A0_seed0_chains",
                                         "A6_seed0_chains", "A0_seed0_occluded", "A6_seed0_occluded",
                                         "A0_seed0_validation", "A6_seed0_validation", "replay_validation",
                                         "expert_chains", "A0_seed0_chains_validation",
                                         "A6_seed0_chains_validation"}
    assert manifest["scale"]["name"] == "micro-libero"
    table1 = (out / "table1.md").read_text()
    assert "scripted expert (ceiling)" in table1 and "A6 (seed 0, test, 2 steps)" in table1
    assert "| A6 vs A0 |" in (out / "paired.md").read_text() and "| A6 vs replay |" in (out / "paired.md").read_text()
    val = bench.read_shipped(out)[1]["replay_validation"]
    assert [r["init_stream"] for r in val] == ["validation"]
    assert "open-loop replay" in (out / "validation.md").read_text()
    assert "| A6 vs replay |" in (out / "validation_paired.md").read_text() and "Validation placements" in \
        (out / "README.md").read_text()
    vch = bench.read_shipped(out)[1]["A6_seed0_chains_validation"]  # the validation chains, not the benchmark's
    assert [(r["init_stream"], r["key"]) for r in vch] == [("validation", "chains/0")]
    assert "Avg. Len." in (out / "validation_chains.md").read_text()
    assert "| A6" in (out / "validation_chains_paired.md").read_text() and "Validation chains" in \
        (out / "README.md").read_text()
    table2 = (out / "table2.md").read_text()
    assert "Avg. Len." in table2 and table2.strip().splitlines()[-1].startswith("| scripted expert (ceiling) |")
    assert "| scripted expert (ceiling) vs" in (out / "table2_paired.md").read_text()
    assert "Occluded 0.25" in (out / "table4_tasks.md").read_text()
    assert "0.25 (measured" in (out / "table4.md").read_text()
    assert "| A6 |" in (out / "table3.md").read_text() and "seed0" in (out / "seeds.md").read_text()
    readme = (out / "README.md").read_text()
    assert "candidates `rgbd`" in readme and "8-step cap" in readme and "Table II" in readme
    assert "Supervision audit" in (out / "supervision.md").read_text() and (out / "demos.md").exists()
    for name, text in bench.results_tables(out).items():  # re-derivable from the shipped episodes alone
        assert (out / name).read_text() == text, name
    recs = [json.loads(x) for x in open(work / "seed0" / "grid" / "runs" / "A6" / "eval" / "libero_goal-occluded"
                                        / "episodes.jsonl")]
    assert recs and all(r["occlusion"] == 0.25 for r in recs)
    last = work / "seed0" / "grid" / "runs" / "A6" / "last"
    stamp = last.stat().st_mtime_ns
    libero.run_libero(scale, out, work, stages=["main"])
    assert last.stat().st_mtime_ns == stamp

    # every finished run is shipped without optimizer state; an empty work folder restores it and runs the
    # chains alone, the demos gone, with the same outcomes
    shipped = out / libero.RUNS / "A6_seed0"
    ckpt = shipped / "checkpoints" / (shipped / "last").read_text().strip()
    assert (ckpt / "model.safetensors").exists() and not (ckpt / "optim.safetensors").exists()
    assert (shipped / "demo_starts.json.gz").exists()
    for episodes in (work / "seed0" / "grid" / "runs" / "A6").glob("eval/*/episodes.jsonl"):  # and its episodes
        assert (shipped / episodes.relative_to(work / "seed0" / "grid" / "runs" / "A6")).read_bytes() == \
            episodes.read_bytes()
    (shipped / "eval" / "chains" / "episodes.jsonl").unlink()  # the chains run again on the restored weights
    import shutil

    shutil.rmtree(work / "demos")
    work2 = tmp_path / "work2"
    libero.run_libero(scale, out, work2, stages=["chains"])
    def chain_runs(w, v):
        return [json.loads(x) for x in open(w / "seed0" / "grid" / "runs" / v / "eval" / "chains" / "episodes.jsonl")]

    for v in ("A0", "A6"):
        assert chain_runs(work2, v) == chain_runs(work, v), v
    held = json.loads((work2 / "seed0" / "grid" / "runs" / "A6" / "eval" / "chains" / "heldout.json").read_text())
    assert held["source"] == "demo_starts.json.gz" and held["demos_checked"] == 1 and held["overlaps"] == 0
    after = json.loads((out / "manifest.json").read_text())  # the other work folder's episodes stay shipped
    assert set(after["policies"]) == set(manifest["policies"])
    assert "demos (libero_goal, 1 per task)" in json.loads((out / "timings.json").read_text())
