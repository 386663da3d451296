"""Ablation grid: variant configs, identical initialisation, tables and paired tests, a tiny grid end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mindvla.config import VARIANTS, diff, make_config
from mindvla.evaluation.tables import mcnemar_exact, wilson
from mindvla.experiments import ablate

SWITCHES = ("objective.use_tri", "objective.use_geo", "objective.geo_target", "objective.temporal_assignment")

# What the seed's Table III says each variant changes relative to the full model (A6) ...
VS_A6 = {
    "A0": {"objective.use_tri": (False, True), "objective.use_geo": (False, True)},
    "A1": {"objective.use_geo": (False, True)},
    "A2": {"objective.use_tri": (False, True), "objective.geo_target": ("scene", "canonical")},
    "A3": {"objective.use_tri": (False, True)},
    "A4": {"objective.geo_target": ("scene", "canonical")},
    "A5": {"objective.temporal_assignment": (False, True)},
    "A6": {},
    "TC": {"objective.geo_target": ("crop", "canonical")},
}
# ... and relative to the base (A0).
VS_A0 = {
    "A0": {},
    "A1": {"objective.use_tri": (True, False)},
    "A2": {"objective.use_geo": (True, False), "objective.geo_target": ("scene", "canonical")},
    "A3": {"objective.use_geo": (True, False)},
    "A4": {"objective.use_tri": (True, False), "objective.use_geo": (True, False),
           "objective.geo_target": ("scene", "canonical")},
    "A5": {"objective.use_tri": (True, False), "objective.use_geo": (True, False),
           "objective.temporal_assignment": (False, True)},
    "A6": {"objective.use_tri": (True, False), "objective.use_geo": (True, False)},
    "TC": {"objective.use_tri": (True, False), "objective.use_geo": (True, False),
           "objective.geo_target": ("crop", "canonical")},
}


@pytest.mark.parametrize("preset", ["tiny", "paper"])
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_configs_differ_only_where_the_seed_says(preset, variant):
    cfg = make_config(preset, variant)
    for ref, expected in (("A6", VS_A6), ("A0", VS_A0)):
        d = diff(cfg, make_config(preset, ref))
        d.pop("variant", None)
        assert d == expected[variant], f"{variant} vs {ref}"
    assert cfg.model.object_queries  # one architecture for the whole grid
    assert set(VARIANTS[variant]) == set(SWITCHES)


def test_overrides_apply_to_every_variant_alike():
    a = make_config("tiny", "A2", ["train.steps=7", "model.n_layer=12"])
    b = make_config("tiny", "A3", ["train.steps=7", "model.n_layer=12"])
    assert set(diff(a, b)) == {"variant", "objective.geo_target"}


def test_every_variant_starts_from_identical_weights():
    from mindvla.train import build_model

    states = {}
    for v in ("A0", "A2", "A6", "TC"):
        cfg = make_config("test", v)
        torch.manual_seed(cfg.train.seed)
        states[v] = build_model(cfg, 7, 8, 20).state_dict()
    ref = states["A6"]
    for v, s in states.items():
        assert s.keys() == ref.keys(), v
        assert all(torch.equal(s[k], ref[k]) for k in ref), v


def test_vggt_target_labels():
    labels = {v: ablate.vggt_target_label(make_config("tiny", v)) for v in VARIANTS}
    assert labels["A0"] == labels["A1"] == "—"
    assert labels["A2"] == labels["A4"] == "scene frame"
    assert labels["A3"] == labels["A6"] == "canonical views"
    assert labels["A5"] == "canonical views, first target"
    assert labels["TC"] == "target crop"


def test_parse_variants():
    assert ablate.parse_variants("A6, A0") == ["A6", "A0"]
    with pytest.raises(ablate.UsageError):
        ablate.parse_variants("A0,A9")
    with pytest.raises(ablate.UsageError):
        ablate.parse_variants("A0,A0")


def test_parallel_cells_run_in_processes_and_report_every_error():
    out = ablate.run_parallel(ablate.parse_variants, [("A0,A6",), ("TC",)], ["a", "b"], 2)
    assert out == [["A0", "A6"], ["TC"]]
    with pytest.raises(ablate.AblateError) as e:
        ablate.run_parallel(ablate.parse_variants, [("A9",), ("A0",), ("B1",)], ["x", "y", "z"], 2)
    assert str(e.value).startswith("x: unknown variant(s) A9") and "; z: unknown variant(s) B1" in str(e.value)


def test_jobs_are_capped_by_cells_and_memory():
    gib = 1 << 30
    assert ablate.plan_jobs(4, 8, 2 * gib, 100 * gib) == 4
    assert ablate.plan_jobs(4, 2, 2 * gib, 100 * gib) == 2
    assert ablate.plan_jobs(4, 8, 3 * gib, 7 * gib) == 2
    assert ablate.plan_jobs(4, 8, 30 * gib, 7 * gib) == 1
    assert ablate.plan_jobs(3, 8, 2 * gib, None) == 3


# ---------------------------------------------------------------- tables from hand-made episodes


def _plan(tasks=("reach-v3", "push-v3"), n=10):
    from mindvla.evaluation.protocols import build_plan

    return build_plan("metaworld_mt10", tasks=list(tasks), rollouts_per_task=n)


def _write_cell(out: Path, variant: str, plan, success):
    d = ablate.eval_dir_for(ablate.run_dir_for(out, "metaworld_mt10", variant, 1), "metaworld_mt10")
    d.mkdir(parents=True)
    from mindvla.evaluation.protocols import entry_key

    with open(d / "episodes.jsonl", "w") as f:
        for e, s in zip(plan, success):
            f.write(json.dumps({**e, "key": entry_key(e), "success": bool(s), "checkpoint_hash": variant}) + "\n")


def test_tables_wilson_and_exact_mcnemar_on_identical_episodes(tmp_path):
    plan = _plan()
    rng = np.random.default_rng(0)
    succ = {"A2": rng.random(20) < 0.4, "A3": rng.random(20) < 0.7, "A0": rng.random(20) < 0.5}
    spec = ablate.GridSpec(suites=["metaworld_mt10"], variants=["A0", "A2", "A3"], tasks=["reach-v3", "push-v3"],
                           rollouts_per_task=10)
    ablate._load_or_write_grid(tmp_path, spec)
    ablate._write_plan(tmp_path / "plan_metaworld_mt10.jsonl", plan)
    for v, s in succ.items():
        _write_cell(tmp_path, v, plan, s)
    # an episode that is not in the grid's plan is ignored
    extra = {**plan[0], "episode": 99, "key": "metaworld_mt10/reach-v3/99", "success": True}
    with open(ablate.eval_dir_for(tmp_path / "runs" / "A3", "metaworld_mt10") / "episodes.jsonl", "a") as f:
        f.write(json.dumps(extra) + "\n")

    paths = ablate.tables_only(tmp_path)
    rows = {r["id"]: r for r in csv.DictReader(open(paths["csv"]))}
    assert list(rows) == ["A0", "A2", "A3"]
    for v, s in succ.items():
        k = int(s.sum())
        lo, hi = wilson(k, 20)
        r = rows[v]
        assert int(r["metaworld_mt10_n"]) == 20 and int(r["metaworld_mt10_k"]) == k
        assert float(r["metaworld_mt10_rate"]) == pytest.approx(k / 20, abs=1e-4)
        assert float(r["metaworld_mt10_lo"]) == pytest.approx(lo, abs=1e-4)
        assert float(r["metaworld_mt10_hi"]) == pytest.approx(hi, abs=1e-4)
        assert float(r["avg_rate"]) == pytest.approx(k / 20, abs=1e-4)
    assert rows["A2"]["l_tri"] == "0" and rows["A2"]["vggt_target"] == "scene frame"

    tests = list(csv.DictReader(open(paths["paired"])))
    # every variant against A0, then A3 vs A2 (the only one of the seed's pairs in this grid)
    assert [(t["variant"], t["reference"]) for t in tests] == [("A2", "A0"), ("A3", "A0"), ("A3", "A2")]
    for t in tests:
        a, b = succ[t["variant"]], succ[t["reference"]]
        assert int(t["n_paired"]) == 20
        assert int(t["only_variant"]) == int((a & ~b).sum()) and int(t["only_reference"]) == int((b & ~a).sum())
        assert float(t["p_mcnemar_exact"]) == pytest.approx(
            mcnemar_exact(int((a & ~b).sum()), int((b & ~a).sum())), rel=1e-3)
    md = paths["md"].read_text()
    assert "| ID | Configuration | L_tri | VGGT target | MT10 (n=20) | Avg (n=20) |" in md
    assert "A3 vs A2" in md and "A2 vs A0" in md and "A3 vs A0" in md


def test_paired_test_uses_only_shared_episodes(tmp_path):
    plan = _plan(n=5)
    spec = ablate.GridSpec(suites=["metaworld_mt10"], variants=["A5", "A6"], tasks=["reach-v3", "push-v3"],
                           rollouts_per_task=5)
    ablate._load_or_write_grid(tmp_path, spec)
    ablate._write_plan(tmp_path / "plan_metaworld_mt10.jsonl", plan)
    _write_cell(tmp_path, "A5", plan, [False] * 10)
    _write_cell(tmp_path, "A6", plan[:6], [True] * 6)  # A6 only finished six episodes
    t = ablate.paired_tests(tmp_path, spec)
    assert len(t) == 1 and t[0]["n_paired"] == 6 and t[0]["only_a"] == 6 and t[0]["only_b"] == 0
    assert t[0]["p_mcnemar"] == pytest.approx(mcnemar_exact(6, 0))


def test_a_resumed_grid_must_be_the_same_grid(tmp_path):
    ablate._load_or_write_grid(tmp_path, ablate.GridSpec(suites=["metaworld_mt10"], variants=["A0"]))
    spec = ablate._load_or_write_grid(tmp_path, ablate.GridSpec(suites=["metaworld_mt10"], variants=["A6", "A0"]))
    assert spec.variants == ["A0", "A6"]  # variants may be added
    with pytest.raises(ablate.AblateError, match="grid.json"):
        ablate._load_or_write_grid(tmp_path, ablate.GridSpec(suites=["metaworld_mt10"], variants=["A0"],
                                                             overrides=["train.steps=5"]))
    with pytest.raises(ablate.AblateError, match="plan"):
        ablate._write_plan(tmp_path / "p.jsonl", _plan(n=2))
        ablate._write_plan(tmp_path / "p.jsonl", _plan(n=3))


def test_cli_usage_errors(tmp_path, capsys):
    from mindvla_cli.__main__ import main

    rc = main(["ablate", "--suite", "metaworld_mt10", "--variants", "A0,B7", "--demos", str(tmp_path),
               "--out", str(tmp_path / "g")])
    assert rc == 2 and "unknown variant" in capsys.readouterr().err
    rc = main(["ablate", "--out", str(tmp_path / "nothing"), "--table-only"])
    assert rc == 1 and "grid.json" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


# ---------------------------------------------------------------- a tiny grid end to end (metaworld)

TASK = "drawer-close-v3"


@pytest.fixture(scope="module")
def mw_data(tmp_path_factory):
    """One scripted drawer-close demo (32 px, with depth and segmentation) and its supervision, built by
    ``build_supervision`` with the default teachers."""
    from mindvla.demos import record_demos
    from mindvla.supervision.build import build_supervision

    root = tmp_path_factory.mktemp("mw")
    record_demos("metaworld_mt10", [TASK], 1, root / "demos", image_size=32, with_depth_seg=True, progress=False)
    build_supervision(root / "demos", root / "sup", progress=False, rrd=False,
                      candidates="recorded", reconstruct="sim-mesh")
    return root


def _fit_supervision(sup: Path, overrides: list[str]) -> list[str]:
    """The test model's overrides, with the teacher shapes of the supervision dir (latent pooled 4x)."""
    from mindvla.supervision.store import SupervisionStore

    store = SupervisionStore(sup)
    v, c, h, w = store.latent_shape
    J = len(store.teacher_layers)
    D = store.geo_canonical(store.targets(TASK)[0]).shape[-1]
    return overrides + [f"model.latent_shape={v},{c},{h // 4},{w // 4}",
                        "model.teacher_layers=" + ",".join(map(str, store.teacher_layers)),
                        f"model.teacher_dim={D}", "model.align_layers=" + ",".join(map(str, range(J)))]


@pytest.mark.sim
def test_tiny_grid_end_to_end_and_resume(mw_data, tmp_path):
    out = tmp_path / "grid"
    overrides = _fit_supervision(mw_data / "sup", ["train.steps=2"])
    kw = dict(supervision=mw_data / "sup", preset="test", overrides=overrides, tasks=[TASK], rollouts_per_task=1,
              workers=0, image_size=32, max_steps=20)
    paths = ablate.run_ablation(["metaworld_mt10"], ["A0", "A6"], mw_data / "demos", out, **kw)
    rows = {r["id"]: r for r in csv.DictReader(open(paths["csv"]))}
    assert set(rows) == {"A0", "A6"}
    assert all(int(r["metaworld_mt10_n"]) == 1 for r in rows.values())
    a0, a6 = (ablate.run_dir_for(out, "metaworld_mt10", v, 1) for v in ("A0", "A6"))
    from mindvla.config import load_config

    d = diff(load_config(a6 / "config.json"), load_config(a0 / "config.json"))
    assert d == {"variant": ("A6", "A0"), **VS_A0["A6"]}
    ep = {v: [json.loads(x) for x in open(r / "eval" / "metaworld_mt10" / "episodes.jsonl")] for v, r in
          (("A0", a0), ("A6", a6))}
    assert [e["key"] for e in ep["A0"]] == [e["key"] for e in ep["A6"]] == [f"metaworld_mt10/{TASK}/0"]
    assert ep["A0"][0]["seed"] == ep["A6"][0]["seed"]  # identical plan
    assert all(e["max_steps"] == 20 and e["steps"] <= 20 for e in ep["A0"] + ep["A6"])  # the grid's cap
    # resumed: nothing is retrained or re-run
    stamp = {p: p.stat().st_mtime_ns for p in (a0 / "last", a6 / "last")}
    ablate.run_ablation(["metaworld_mt10"], ["A0", "A6"], mw_data / "demos", out, **kw)
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    assert [json.loads(x) for x in open(a6 / "eval" / "metaworld_mt10" / "episodes.jsonl")] == ep["A6"]


def test_init_checkpoint_is_where_every_variant_starts(demo_dir, sup_dir, tmp_path):
    from mindvla.runs import latest_checkpoint, load_checkpoint

    base = ablate.variant_config("A0", "test", ["train.steps=2"])
    ablate.train_cell(base, demo_dir, None, tmp_path / "init_run")
    # lr = 0: the run keeps the weights it started from, so they must be the init checkpoint's
    cfg = ablate.variant_config("A6", "test", ["train.steps=1", "train.lr=0"])
    ablate.train_cell(cfg, demo_dir, sup_dir, tmp_path / "A6", init=str(tmp_path / "init_run"))
    a, _, _ = load_checkpoint(latest_checkpoint(tmp_path / "init_run"))
    b, _, _ = load_checkpoint(latest_checkpoint(tmp_path / "A6"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_init_with_a_variant_placeholder_is_each_variants_own_checkpoint(tmp_path):
    assert ablate.init_for("/p/{variant}/last", "A0") == "/p/A0/last"
    (tmp_path / "pre" / "A0").mkdir(parents=True)
    with pytest.raises(ablate.AblateError, match="pre/A6: no such checkpoint"):  # checked before anything runs
        ablate.run_ablation(["metaworld_mt10"], ["A0", "A6"], tmp_path, tmp_path / "out",
                            init=str(tmp_path / "pre" / "{variant}"))
    assert not (tmp_path / "out").exists()


def test_a_validation_grid_plans_and_files_apart_from_the_benchmark(tmp_path):
    spec = ablate.GridSpec(suites=["metaworld_mt10"], variants=["A0"], tasks=["reach-v3"], rollouts_per_task=3,
                           init_stream="validation")
    plan = ablate.plan_for(spec, "metaworld_mt10")
    assert [e["init_stream"] for e in plan] == ["validation"] * 3
    run = tmp_path / "runs" / "A0"
    assert ablate.eval_dir_for(run, "metaworld_mt10", "validation") == run / "eval" / "metaworld_mt10-validation"
    assert ablate.eval_dir_for(run, "metaworld_mt10") == run / "eval" / "metaworld_mt10"
    assert ablate.eval_dir_for(run, "libero_goal", occluded=True) == run / "eval" / "libero_goal-occluded"
