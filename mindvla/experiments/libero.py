"""The seed's experiment on one LIBERO suite at CPU scale (``mindvla bench --scale libero-goal``).

    mindvla bench --scale libero-goal --out results/libero_goal_60k                    # demos, supervision, seed 0
    mindvla bench --scale libero-goal --out results/libero_goal_60k --only main --seeds 1,2
    mindvla bench --scale libero-goal --out results/libero_goal_60k --only grid        # A1-A5, TC at seed 0
    mindvla bench --scale libero-goal --out results/libero_goal_60k --only grid --grid-variants A1,A3  # a share
    mindvla bench --scale libero-goal --out results/libero_goal_60k --only occlusion,probe

Stages (``--only``; each resumable, each meant as one uninterrupted invocation on two cores):

- ``demos``: scripted demos of every task from the demo stream of fresh placements (never an official init
  state, which stay the evaluation set), with depth, segmentation and the robot's body mask;
- ``supervision``: built from the demonstration alone (``Scale.candidates`` / ``Scale.reconstruct``);
- ``main``: per seed, A0 and A6 at equal budget, each on the protocol's 20 rollouts per task (official init
  states 0-19, 5 no-op steps, the protocol's step cap; one plan for every variant and seed); at the first seed
  also the scripted expert (ceiling), blind replay (floor) and the first ``Scale.chains`` CALVIN-style chains
  (A0, A6 and the scripted expert on the same chains, Table II's ceiling);
- ``chains``: the chains alone, for trained runs of the first seed (a run that stopped before them);
- ``validation``: A0, A6 (first seed) and blind replay on ``Scale.validation_rollouts`` fresh validation
  placements per task (disjoint from the demos and the official init states), and A0, A6 on the first
  ``Scale.chains`` validation chains (other subtask sequences, each from a fresh validation placement): where a
  scale's demo count and steps are chosen, never on the benchmark plan or chains;
- ``grid``: the other variants at the first seed, on the same plan (``--grid-variants``: only those, in that
  order; a later invocation adds the rest to the same grid);
- ``occlusion``: A0 and A6 (first seed) on the same episodes with the occluder (``sims.occlusion``: seen, never
  felt);
- ``probe``: ``probe layerwise`` on A0, A5 and A6 (first seed).

Every stage ends by re-tabulating ``<out>`` from the episodes shipped there (``libero_tables``).
Heavy artefacts (demos, supervision, run dirs) go to ``--work`` (default ``<out>/work``). Each finished
training run is shipped too, as a run dir without optimizer state (``<out>/runs/<V>_seed<k>``, ~6 MB at the
quick preset; ``mindvla eval --run`` reads it) with its evaluations' episodes so far: a later invocation with
an empty ``--work`` restores it instead of training again and resumes its evaluations, so the chains,
occlusion and evaluation stages need no demos.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from mindvla import config as C
from mindvla.errors import UsageError
from mindvla.evaluation import protocols
from mindvla.evaluation.runner import evaluate
from mindvla.evaluation.tables import (
    TableError,
    compare,
    layout_chains,
    layout_occlusion,
    mcnemar_exact,
    render,
    summarize,
    wilson,
)
from mindvla.experiments import bench as B
from mindvla.experiments.ablate import (
    _trained,
    evaluate_cell,
    grid_table_from_records,
    run_ablation,
    run_dir_for,
    run_parallel,
    train_cell,
    variant_config,
)
from mindvla.policies import ExpertPolicy
from mindvla.runs import atomic_path, atomic_write_bytes, atomic_write_text, git_sha, latest_checkpoint

STAGES = ("demos", "supervision", "main", "chains", "validation", "grid", "occlusion", "probe")
DEFAULT_STAGES = ("demos", "supervision", "main")


def parse_stages(text: str | None) -> list[str]:
    """``"main,grid"`` -> the stages in run order; None -> the default (demos, supervision, main)."""
    if not text:
        return list(DEFAULT_STAGES)
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in STAGES]
    if bad or not names:
        raise UsageError(f"--only {text!r}: unknown stage(s) {', '.join(bad) or '(none)'}; valid: {', '.join(STAGES)}")
    return [s for s in STAGES if s in names]


class Layout:
    """Where one LIBERO scale keeps its work: shared demos and supervision, one grid per training seed."""

    def __init__(self, scale: B.Scale, work: Path):
        self.scale, self.work = scale, work
        self.suite = scale.libero_suite or ""
        self.demos = work / "demos" / self.suite
        self.supervision = work / "supervision" / self.suite

    def grid(self, seed: int) -> Path:
        return self.work / f"seed{seed}" / "grid"

    def run(self, seed: int, variant: str) -> Path:
        return run_dir_for(self.grid(seed), self.suite, variant, 1)

    def baseline(self, name: str, init_stream: str = "benchmark") -> Path:
        return self.work / "baselines" / name / "eval" / (self.suite + ("-validation" if init_stream == "validation"
                                                                        else ""))

    def baseline_chains(self, name: str) -> Path:
        return self.work / "baselines" / name / "eval" / "chains"


def plan(scale: B.Scale, occlusion: float | None = None) -> list[dict[str, Any]]:
    """The one evaluation plan of every variant and seed (plan seed 0: identical episodes across training seeds)."""
    return protocols.build_plan(scale.libero_suite or "", tasks=_tasks(scale), rollouts_per_task=scale.libero_rollouts,
                                max_steps=scale.libero_max_steps, occlusion=occlusion, seed=0)


def validation_plan(scale: B.Scale) -> list[dict[str, Any]]:
    """``Scale.validation_rollouts`` fresh validation placements per task (plan seed 0)."""
    return protocols.build_plan(scale.libero_suite or "", tasks=_tasks(scale),
                                rollouts_per_task=scale.validation_rollouts, max_steps=scale.libero_max_steps, seed=0,
                                init_stream="validation")


def chain_plan(scale: B.Scale, init_stream: str = "benchmark") -> list[dict[str, Any]]:
    """The first ``Scale.chains`` chains (``init_stream="validation"``: of the validation chains)."""
    return protocols.build_plan("chains", chains=scale.chains, max_steps=scale.chain_max_steps, seed=0,
                                init_stream=init_stream)


def _tasks(scale: B.Scale) -> list[str] | None:
    if not scale.libero_tasks:
        return None
    from mindvla.sims import resolve_tasks

    return resolve_tasks(scale.libero_suite or "", scale.libero_tasks)


def _overrides(scale: B.Scale, seed: int) -> list[str]:
    return scale.overrides + [f"train.steps={scale.libero_train_steps}", f"train.batch_size={scale.batch_size}",
                              f"train.seed={seed}"]


# ---------------------------------------------------------------- stages


def _demos(scale: B.Scale, lay: Layout) -> None:
    B._demos(lay.suite, _tasks(scale) or "all", scale.libero_demos, lay.demos, scale.image_size, 0,
             scale.record_workers or scale.workers, command=f"mindvla bench --scale {scale.name} (demos)",
             continuations=scale.libero_continuations)


def _supervision(scale: B.Scale, lay: Layout) -> None:
    B._supervise(lay.demos, lay.supervision, scale.record_workers or scale.workers, scale.candidates,
                 scale.reconstruct)


def _grid(scale: B.Scale, lay: Layout, seed: int, variants: list[str]) -> None:
    run_ablation([lay.suite], variants, lay.demos, lay.grid(seed), supervision=lay.supervision, preset=scale.preset,
                 overrides=_overrides(scale, seed), tasks=_tasks(scale), rollouts_per_task=scale.libero_rollouts,
                 max_steps=scale.libero_max_steps, seed=0, image_size=scale.image_size, jobs=scale.jobs,
                 workers=max(1, scale.workers // scale.jobs))


def _eval_one(policy_kind: str, arg: str, suite: str, plan_: list[dict[str, Any]], out: str, workers: int,
              image_size: int, parallel: int = 1) -> str:
    """One evaluation in its own process: a trained run (``run``), the expert or blind replay of ``arg``'s demos.
    ``parallel``: how many run beside it; the policy takes its share of the cores (as ``ablate.run_cell`` does:
    two evaluations of two torch threads each on two cores spend their time waiting for each other)."""
    import torch

    torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, parallel)))
    if policy_kind == "run":
        evaluate_cell(Path(arg), suite, plan_, workers=workers, image_size=image_size)
    elif policy_kind == "replay":
        B._replay(Path(arg), suite, plan_, Path(out), workers, image_size)
    else:
        evaluate(ExpertPolicy(), suite, plan_, out, label="expert", workers=workers, image_size=image_size)
    return out


def _train_eval(scale: B.Scale, lay: Layout, seed: int, variants: list[str], out: Path) -> None:
    """Train ``variants`` (shipped to ``out`` as soon as trained), then evaluate them on the plan."""
    _train(scale, lay, seed, variants)
    ship_runs(scale, lay, out)
    _grid(scale, lay, seed, variants)


def _main(scale: B.Scale, lay: Layout, seed: int, clock: B.Stopwatch, out: Path) -> None:
    clock.resume(f"train + eval A0, A6 (seed {seed})", _train_eval, scale, lay, seed, list(scale.variants), out)
    if seed != scale.seeds[0]:
        return
    p = plan(scale)
    calls = [("expert", "", lay.suite, p, str(lay.baseline("expert")), 1, scale.image_size, 2),
             ("replay", str(lay.demos), lay.suite, p, str(lay.baseline("replay")), 1, scale.image_size, 2)]
    clock.run("expert (ceiling) and blind replay (floor)", run_parallel, _eval_one, calls, ["expert", "replay"], 2)
    _chains(scale, lay, clock)


def _chains(scale: B.Scale, lay: Layout, clock: B.Stopwatch) -> None:
    if not scale.chains:
        return
    runs = _trained_runs(scale, lay, list(scale.variants), "chains")
    cp = chain_plan(scale)
    calls = [("run", str(r), "chains", cp, "", 1, scale.image_size, min(scale.jobs, len(runs))) for r in runs]
    clock.resume(f"chains A0, A6 (first {scale.chains})", run_parallel, _eval_one, calls, list(scale.variants),
              min(scale.jobs, len(calls)))
    # Table II's ceiling: the scripted expert on the same chains (what the states a chain leaves allow)
    expert = [("expert", "", "chains", cp, str(lay.baseline_chains("expert")), scale.workers, scale.image_size, 1)]
    clock.run(f"chains expert (first {scale.chains})", run_parallel, _eval_one, expert, ["expert"], 1)


def _need_supervision(lay: Layout) -> None:
    if not (lay.supervision / "audit.json").exists():
        raise UsageError(f"{lay.supervision}: no supervision yet; run --only demos,supervision first")


def _trained_runs(scale: B.Scale, lay: Layout, variants: list[str], stage: str) -> list[Path]:
    runs = [lay.run(scale.seeds[0], v) for v in variants]
    missing = [str(r) for r in runs if not (r / "last").exists()]
    if missing:
        raise UsageError(f"--only {stage} needs the first seed's trained runs (--only main,grid, or shipped in "
                         f"<out>/{RUNS}): missing {', '.join(missing)}")
    return runs


# ---------------------------------------------------------------- shipped runs

RUNS = "runs"  # under <out>: one finished training run per <variant>_seed<k>, without optimizer state
_RUN_FILES = ("config.json", "meta.json", "stats.json", "tokenizer.json", "demo_starts.json.gz", "metrics.csv")


def ship_runs(scale: B.Scale, lay: Layout, out: Path) -> list[str]:
    """Copy each finished training run of ``lay`` into ``out/runs/<V>_seed<k>`` (last checkpoint's weights and
    state, config, stats, metadata, metrics; no optimizer state) with the episodes its evaluations have so far
    (``eval/<name>/episodes.jsonl``, finished or not: a restored run resumes them): the names of the runs
    whose weights were shipped now."""
    shipped = []
    for seed_dir in sorted(lay.work.glob("seed*")):
        if not seed_dir.name[4:].isdigit():
            continue
        seed = int(seed_dir.name[4:])
        for v in [*scale.variants, *scale.grid_variants]:
            run = lay.run(seed, v)
            if not _trained(run, scale.libero_train_steps):
                continue
            ckpt, dst = latest_checkpoint(run), out / RUNS / f"{v}_seed{seed}"
            if ckpt is None:
                continue
            if not (dst / "checkpoints" / ckpt.name / "model.safetensors").exists():
                with atomic_path(dst) as tmp:
                    (tmp / "checkpoints" / ckpt.name).mkdir(parents=True)
                    for name in _RUN_FILES:
                        if (run / name).exists():
                            shutil.copy2(run / name, tmp / name)
                    for name in ("model.safetensors", "state.json"):
                        shutil.copy2(ckpt / name, tmp / "checkpoints" / ckpt.name / name)
                    (tmp / "last").write_text(ckpt.name + "\n")
                shipped.append(dst.name)
            for episodes in sorted(run.glob("eval/*/episodes.jsonl")):
                target = dst / episodes.relative_to(run)
                if not target.exists() or target.read_bytes() != episodes.read_bytes():
                    target.parent.mkdir(parents=True, exist_ok=True)
                    atomic_write_bytes(target, episodes.read_bytes())
    return shipped


def restore_runs(scale: B.Scale, lay: Layout, out: Path) -> list[str]:
    """Copy each run shipped in ``out/runs`` whose run dir in ``lay`` is missing back into place: the names."""
    restored = []
    for src in sorted((out / RUNS).glob("*_seed*")):
        v, _, seed = src.name.rpartition("_seed")
        if not seed.isdigit() or not (src / "last").exists():
            continue
        dst = lay.run(int(seed), v)
        if (dst / "last").exists():
            continue
        if dst.exists():  # an interrupted training run: the shipped one is finished
            shutil.rmtree(dst)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(src, dst)
        restored.append(src.name)
    return restored


def _train_one(variant: str, preset: str, overrides: list[str], demos: str, supervision: str, run_dir: str,
               threads: int) -> str:
    """Train one variant (no evaluation) in its own process, with the grid's exact config."""
    import torch

    torch.set_num_threads(threads)
    train_cell(variant_config(variant, preset, overrides), Path(demos), Path(supervision), Path(run_dir))
    return run_dir


def _train(scale: B.Scale, lay: Layout, seed: int, variants: list[str]) -> None:
    """Train the variants not trained yet (a restored shipped run is trained: it needs no demos, no supervision)."""
    variants = [v for v in variants if not _trained(lay.run(seed, v), scale.libero_train_steps)]
    if not variants:
        return
    _need_supervision(lay)
    n = min(scale.jobs, len(variants))
    calls = [(v, scale.preset, _overrides(scale, seed), str(lay.demos), str(lay.supervision), str(lay.run(seed, v)),
              max(1, (os.cpu_count() or 1) // n)) for v in variants]
    run_parallel(_train_one, calls, variants, n)


def _validation(scale: B.Scale, lay: Layout, clock: B.Stopwatch) -> None:
    """A0 and A6 of the first seed (trained here if missing: no benchmark episode is run) and blind replay on
    the validation placements."""
    if not scale.validation_rollouts:
        raise UsageError(f"scale {scale.name} has no validation stage (validation_rollouts = 0)")
    seed = scale.seeds[0]
    if not all((lay.run(seed, v) / "last").exists() for v in scale.variants):
        clock.resume(f"train A0, A6 (seed {seed})", _train, scale, lay, seed, list(scale.variants))
    vp = validation_plan(scale)
    n = min(scale.jobs, len(scale.variants) + 1)
    calls = [("run", str(lay.run(seed, v)), lay.suite, vp, "", 1, scale.image_size, n) for v in scale.variants]
    calls.append(("replay", str(lay.demos), lay.suite, vp, str(lay.baseline("replay", "validation")), 1,
                  scale.image_size, n))
    clock.resume(f"validation ({scale.validation_rollouts} placements per task) A0, A6, replay", run_parallel,
              _eval_one, calls, [*scale.variants, "replay"], n)
    if scale.chains:
        cp = chain_plan(scale, "validation")
        n = min(scale.jobs, len(scale.variants))
        calls = [("run", str(lay.run(seed, v)), "chains", cp, "", 1, scale.image_size, n) for v in scale.variants]
        clock.resume(f"validation chains A0, A6 (first {scale.chains})", run_parallel, _eval_one, calls,
                     list(scale.variants), n)


def _occlusion(scale: B.Scale, lay: Layout, clock: B.Stopwatch) -> None:
    _trained_runs(scale, lay, list(scale.variants), "occlusion")
    seed = scale.seeds[0]
    p = plan(scale, occlusion=scale.occlusion)
    n = min(scale.jobs, len(scale.variants))
    calls = [("run", str(lay.run(seed, v)), lay.suite, p, "", 1, scale.image_size, n) for v in scale.variants]
    clock.resume(f"occlusion {scale.occlusion} A0, A6", run_parallel, _eval_one, calls, list(scale.variants), n)


def _probe(scale: B.Scale, lay: Layout, out: Path) -> None:
    from mindvla.experiments.probe import probe_layerwise

    _need_supervision(lay)
    # the variants trained so far (A5 comes with the grid); A0 and A6 at least, the pair the probe compares
    trained = [v for v in scale.probe_variants if (lay.run(scale.seeds[0], v) / "last").exists()]
    runs = _trained_runs(scale, lay, sorted({*trained, *scale.variants}, key=scale.probe_variants.index), "probe")
    probe_layerwise(runs, lay.suite, lay.demos, lay.supervision, out / "probe")


def _same_scale_as_out(scale: B.Scale, out: Path) -> None:
    """Refuse a results folder written at another scale (its tables and shipped runs are of that scale)."""
    manifest = out / B.MANIFEST
    if not manifest.exists():
        return
    try:
        recorded = json.loads(manifest.read_text()).get("scale")
    except json.JSONDecodeError as e:
        raise UsageError(f"{manifest}: not JSON ({e})") from None
    if recorded is None or B.same_scale(recorded, scale):
        return
    try:
        was = f"`{B.scale_command(B.Scale(**recorded))}`"
    except TypeError:  # a field this version no longer has
        was = "an older version's scale"
    raise UsageError(f"{manifest}: written at another scale ({was}); run that or give another --out")


def run_libero(scale: B.Scale, out: Path, work: Path, seeds: list[int] | None = None,
               stages: list[str] | None = None, grid_variants: list[str] | None = None) -> dict[str, Any]:
    """The stages asked for (default: demos, supervision, main at the scale's first seed), then the tables.
    ``grid_variants``: the grid stage runs only these of ``scale.grid_variants`` (a budget's share of one grid)."""
    stages = stages or list(DEFAULT_STAGES)
    grid = list(scale.grid_variants)
    if grid_variants is not None:
        grid = [v.strip() for v in grid_variants if v.strip()]
        if not grid or len(set(grid)) != len(grid) or any(v not in scale.grid_variants for v in grid):
            raise UsageError(f"--grid-variants {','.join(grid_variants)}: want distinct names among "
                             f"{','.join(scale.grid_variants) or '(this scale has no grid)'}")
        if "grid" not in stages:
            raise UsageError("--grid-variants applies to --only grid")
    _same_scale_as_out(scale, out)
    lay = Layout(scale, work)
    out.mkdir(parents=True, exist_ok=True)
    clock = B.Stopwatch(work / "timings.json", out / "timings.json", keep=True)
    sha = git_sha()
    if "demos" in stages:
        clock.run(f"demos ({lay.suite}, {scale.libero_demos} per task)", _demos, scale, lay)
    if "supervision" in stages:
        clock.run(f"supervision ({scale.candidates} candidates, {scale.reconstruct})", _supervision, scale, lay)
    restored = restore_runs(scale, lay, out)
    if restored:
        print(f"[bench] restored shipped runs {', '.join(restored)} from {out / RUNS}", flush=True)
    if "main" in stages:
        for k in seeds or scale.seeds[:1]:
            _main(scale, lay, k, clock, out)
    if "chains" in stages and "main" not in stages:
        _chains(scale, lay, clock)
    if "validation" in stages:
        _validation(scale, lay, clock)
    if "grid" in stages:
        clock.resume("grid (first seed)", _train_eval, scale, lay, scale.seeds[0], list(scale.variants) + grid, out)
    if "occlusion" in stages:
        _occlusion(scale, lay, clock)
    if "probe" in stages:
        clock.run("probe layerwise", _probe, scale, lay, out)
    ship_runs(scale, lay, out)
    ship(scale, lay, out, sha)
    return {"out": str(out), "stages": clock.stages}


# ---------------------------------------------------------------- shipped episodes and tables


def _sources(scale: B.Scale, lay: Layout) -> dict[str, tuple[Path, str]]:
    """Shipped key -> (eval dir, label) of every finished evaluation."""
    src: dict[str, tuple[Path, str]] = {}
    s0 = scale.seeds[0]
    for name, label in (("expert", "scripted expert (ceiling)"), ("replay", "open-loop replay (blind, floor)")):
        src[name] = (lay.baseline(name), label)
    src["replay_validation"] = (lay.baseline("replay", "validation"), "open-loop replay (blind, floor)")
    src["expert_chains"] = (lay.baseline_chains("expert"), "scripted expert (ceiling)")
    trained = {int(d.name[4:]) for d in lay.work.glob("seed*") if d.name[4:].isdigit()}
    for seed in sorted(set(scale.seeds) | trained):
        for v in [*scale.variants, *scale.grid_variants]:
            run = lay.run(seed, v)
            tag = f"{v} (seed {seed}, {scale.preset}, {scale.libero_train_steps} steps)"
            src[f"{v}_seed{seed}"] = (run / "eval" / lay.suite, tag)
            if seed == s0:
                src[f"{v}_seed{seed}_chains"] = (run / "eval" / "chains", tag)
                src[f"{v}_seed{seed}_occluded"] = (run / "eval" / f"{lay.suite}-occluded", tag + ", occluded")
                src[f"{v}_seed{seed}_validation"] = (run / "eval" / f"{lay.suite}-validation", tag)
                src[f"{v}_seed{seed}_chains_validation"] = (run / "eval" / "chains-validation", tag)
    return src


def ship(scale: B.Scale, lay: Layout, out: Path, sha: str) -> dict[str, str]:
    """Copy every finished evaluation's episodes into ``out`` (manifest.json) and rewrite every table."""
    done = {k: v for k, v in _sources(scale, lay).items() if _finished(v[0])}
    if done:
        command = f"{B.scale_command(scale)} --out {out} --work {lay.work}"
        B.ship_episodes(out, {k: d for k, (d, _) in done.items()}, command=command, bench_sha=sha,
                        labels={k: lab for k, (_, lab) in done.items()}, scale=scale, keep=True)
    for src, name in ((lay.demos / "experts.md", "demos.md"), (lay.supervision / "audit.md", "supervision.md")):
        if src.exists():  # what the policies trained on: the expert's demo table, the supervision audit
            atomic_write_text(out / name, src.read_text())
    probe_md = _probe_table(out / "probe")
    tables = libero_tables(out, scale) if (out / B.MANIFEST).exists() else {}
    for name, text in tables.items():
        atomic_write_text(out / name, text)
    stages = json.loads((out / "timings.json").read_text()) if (out / "timings.json").exists() else {}
    atomic_write_text(out / "README.md", _readme(scale, out, tables, probe_md, stages, sha))
    return tables


def _finished(eval_dir: Path) -> bool:
    """Whether an evaluation ran its whole plan (an evaluation still running is not shipped)."""
    episodes, summary = eval_dir / "episodes.jsonl", eval_dir / "summary.json"
    if not episodes.exists() or not summary.exists():
        return False
    n = sum(1 for line in episodes.open() if line.strip())
    return json.loads(summary.read_text()).get("episodes") == n


def _split(recs: dict[str, list[dict[str, Any]]]) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """Shipped records by kind: "plan" (the suite, normal), "chains", "occluded", "validation",
    "chains_validation"."""
    kinds: dict[str, dict[str, list[dict[str, Any]]]] = {"plan": {}, "chains": {}, "occluded": {}, "validation": {},
                                                         "chains_validation": {}}
    for key, rs in recs.items():
        kind = next((k for k in ("chains_validation", "chains", "occluded", "validation") if key.endswith(f"_{k}")),
                    "plan")
        kinds[kind][key] = rs
    return kinds


def _grid_order(scale: B.Scale) -> list[str]:
    """The scale's variants in the ablation grid's order (A0, A1, ..., A6, TC), whatever order they ran in."""
    ran = [*scale.variants, *scale.grid_variants]
    return sorted(ran, key=lambda v: list(C.VARIANTS).index(v) if v in C.VARIANTS else len(C.VARIANTS))


def libero_tables(out: Path, scale: B.Scale) -> dict[str, str]:
    """Every table of a LIBERO results folder, computed from its shipped episodes alone."""
    manifest, recs = B.read_shipped(out)
    labels = {k: p["label"] for k, p in manifest["policies"].items()}
    kinds = _split(recs)
    s0 = scale.seeds[0]
    tables: dict[str, str] = {}
    plan_recs = kinds["plan"]
    first = [k for k in [*(f"{v}_seed{s0}" for v in _grid_order(scale)), "expert", "replay"] if k in plan_recs]
    if first:
        csv_text, md = B.learning_table([(labels[k], summarize(plan_recs[k])) for k in first])
        tables["table1.csv"], tables["table1.md"] = csv_text, md
        paired = {k.removesuffix(f"_seed{s0}"): plan_recs[k] for k in first if k.endswith(f"_seed{s0}")}
        against = dict(paired, **({"replay": plan_recs["replay"]} if "replay" in plan_recs else {}))
        tables["paired.csv"], tables["paired.md"] = B.paired_table(against, {k: k for k in against}, floor="replay")
        tables["table3.csv"], tables["table3.md"] = render(grid_table_from_records(
            paired, scale.libero_suite or "", scale.preset, _overrides(scale, s0)))
    shipped = {int(k.rsplit("_seed", 1)[1]) for k in plan_recs if "_seed" in k}
    seeds = [k for k in sorted(shipped) if all(f"{v}_seed{k}" in plan_recs for v in scale.variants)]
    if seeds:
        per_seed = [{v: plan_recs[f"{v}_seed{k}"] for v in scale.variants} for k in seeds]
        tables["seeds.csv"], tables["seeds.md"] = B.seeds_table_from(per_seed, [f"seed{k}" for k in seeds],
                                                                     tuple(scale.variants))
    val = kinds["validation"]
    if val:
        order = [k for k in [*(f"{v}_seed{s0}_validation" for v in scale.variants), "replay_validation"] if k in val]
        tables["validation.csv"], tables["validation.md"] = B.learning_table([(labels[k], summarize(val[k]))
                                                                              for k in order])
        named = {k.removesuffix("_validation").removesuffix(f"_seed{s0}"): val[k] for k in order}
        tables["validation_paired.csv"], tables["validation_paired.md"] = B.paired_table(
            named, {k: k for k in named}, floor="replay")
    if kinds["chains"]:
        chains = dict(sorted(kinds["chains"].items(), key=lambda kv: kv[0] == "expert_chains"))  # the ceiling last
        tables["table2.csv"], tables["table2.md"] = render(layout_chains(
            [(labels[k], summarize(rs)) for k, rs in chains.items()]))
        ref = f"A0_seed{s0}_chains"
        others = [(k, rs) for k, rs in chains.items() if k != ref]
        if ref in chains and others:
            tables["table2_paired.csv"], tables["table2_paired.md"] = chains_paired_table(
                [(labels[k], rs) for k, rs in others], labels[ref], chains[ref])
        tables["table2_tasks.csv"], tables["table2_tasks.md"] = chain_task_table(
            [(labels[k], rs) for k, rs in chains.items()])
    vch = kinds["chains_validation"]
    if vch:
        order = [k for k in (f"{v}_seed{s0}_chains_validation" for v in scale.variants) if k in vch]
        tables["validation_chains.csv"], tables["validation_chains.md"] = render(layout_chains(
            [(labels[k], summarize(vch[k])) for k in order]))
        ref = f"A0_seed{s0}_chains_validation"
        if ref in vch and len(order) > 1:
            tables["validation_chains_paired.csv"], tables["validation_chains_paired.md"] = chains_paired_table(
                [(labels[k], vch[k]) for k in order if k != ref], labels[ref], vch[ref])
    if kinds["occluded"]:
        rows = []
        for k, rs in kinds["occluded"].items():
            base = k.removesuffix("_occluded")
            rows.append((labels[base], summarize(plan_recs.get(base, []) + rs)))
        tables["table4_tasks.csv"], tables["table4_tasks.md"] = render(layout_occlusion(rows))
        tables["table4.csv"], tables["table4.md"] = occlusion_table(
            [(k.removesuffix("_occluded"), plan_recs.get(k.removesuffix("_occluded"), []), rs)
             for k, rs in kinds["occluded"].items()], ref=f"A0_seed{s0}")
    return tables


def chains_paired_table(rows: list[tuple[str, list[dict[str, Any]]]], ref_label: str,
                        ref: list[dict[str, Any]]) -> tuple[str, str]:
    """Table II's paired test: per policy against ``ref`` on the same chains (paired by chain key), the average
    length of each with ± 1 s.e.m., the mean per-chain difference, the Wilcoxon signed-rank p on the per-chain
    completed counts (scipy, zero differences dropped), and per k the exact McNemar p of "≥ k subtasks done"."""
    from scipy import stats

    by = {r["key"]: int(r.get("completed", 0)) for r in ref}
    csv_rows, md = [], []
    for label, recs in rows:
        pairs = [(int(r.get("completed", 0)), by[r["key"]]) for r in recs if r["key"] in by]
        n = len(pairs)
        if not n:
            continue
        a, b = np.array([x for x, _ in pairs]), np.array([y for _, y in pairs])
        d = a - b

        def sem(x: np.ndarray) -> float:
            return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")

        p_w = float(stats.wilcoxon(a, b).pvalue) if np.any(d != 0) else 1.0
        ks = []
        for k in range(1, 6):
            only_p, only_r = int(((a >= k) & (b < k)).sum()), int(((b >= k) & (a < k)).sum())
            ks.append((only_p, only_r, mcnemar_exact(only_p, only_r)))
        csv_rows.append({"policy": label, "reference": ref_label, "n": n, "avg_len": f"{a.mean():.4f}",
                         "avg_len_sem": f"{sem(a):.4f}", "ref_avg_len": f"{b.mean():.4f}",
                         "ref_avg_len_sem": f"{sem(b):.4f}", "mean_diff": f"{d.mean():.4f}",
                         "mean_diff_sem": f"{sem(d):.4f}", "p_wilcoxon": f"{p_w:.4g}",
                         **{f"only_policy_ge{k}": o for k, (o, _, _) in enumerate(ks, 1)},
                         **{f"only_ref_ge{k}": o for k, (_, o, _) in enumerate(ks, 1)},
                         **{f"p_mcnemar_ge{k}": f"{q:.4g}" for k, (_, _, q) in enumerate(ks, 1)}})
        md.append([f"{label} vs {ref_label}", str(n),
                   f"{a.mean():.2f} ± {sem(a):.2f} vs {b.mean():.2f} ± {sem(b):.2f}",
                   f"{d.mean():+.2f} ± {sem(d):.2f}", f"{p_w:.3g}",
                   *(f"{o} vs {r}, p = {q:.3g}" for o, r, q in ks)])
    header = ["pair", "chains", "avg. length ± s.e.m.", "difference per chain", "Wilcoxon p",
              *(f"≥ {k} done: only policy vs only reference, exact p" for k in range(1, 6))]
    buf = io.StringIO()
    if csv_rows:
        w = csv.DictWriter(buf, list(csv_rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(csv_rows)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in md]
    return buf.getvalue(), "\n".join(lines) + "\n"


def chain_task_table(rows: list[tuple[str, list[dict[str, Any]]]]) -> tuple[str, str]:
    """Where chains stop, per policy and subtask task: the task's successes as a chain's first subtask and as a
    later one (reached only after every earlier subtask of the chain succeeded, from the state they left)."""
    csv_rows, per = [], []
    tasks: list[str] = []
    for label, recs in rows:
        counts: dict[str, list[int]] = {}  # task -> [first k, first n, later k, later n]
        for r in recs:
            done = int(r.get("completed", 0))
            for i, task in enumerate(r["subtasks"][:done + 1]):
                c = counts.setdefault(task, [0, 0, 0, 0])
                c[2 * (i > 0) + 1] += 1
                c[2 * (i > 0)] += i < done
        tasks += [t for t in counts if t not in tasks]
        per.append((label, counts))
        for task, (fk, fn, lk, ln) in sorted(counts.items()):
            csv_rows.append({"policy": label, "task": task, "first_k": fk, "first_n": fn, "later_k": lk,
                             "later_n": ln})
    tasks.sort()

    def frac(k: int, n: int) -> str:
        return f"{k}/{n}" if n else "–"

    header = ["subtask", *(f"{label}: {when}" for label, _ in per for when in ("first", "after a success"))]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for task in [*tasks, None]:
        cells = []
        for _, counts in per:
            c = counts.get(task, [0, 0, 0, 0]) if task else [sum(v[i] for v in counts.values()) for i in range(4)]
            cells += [frac(c[0], c[1]), frac(c[2], c[3])]
        lines.append("| " + " | ".join([task or "**all**", *cells]) + " |")
    buf = io.StringIO()
    w = csv.DictWriter(buf, ["policy", "task", "first_k", "first_n", "later_k", "later_n"], lineterminator="\n")
    w.writeheader()
    w.writerows(csv_rows)
    return buf.getvalue(), "\n".join(lines) + "\n"


def occlusion_table(rows: list[tuple[str, list[dict[str, Any]], list[dict[str, Any]]]],
                    ref: str | None = None) -> tuple[str, str]:
    """Table IV: per policy, success on the normal and the occluded episodes (the same plan entries but for the
    occluder, paired by task and episode), the drop, the measured occluded fraction and the exact McNemar test;
    with ``ref`` (a row's label, A0) also each policy's occluded episodes against ``ref``'s (``tables.compare``)."""
    ref_occ = next((occ for label, _, occ in rows if label == ref), [])
    csv_rows, md = [], []
    for label, normal, occluded in rows:
        by = {(r["task"], r["episode"]): r for r in normal}
        pairs = [(by[(r["task"], r["episode"])], r) for r in occluded if (r["task"], r["episode"]) in by]
        n = len(pairs)
        kn = sum(bool(a["success"]) for a, _ in pairs)
        ko = sum(bool(b["success"]) for _, b in pairs)
        only_n = sum(bool(a["success"]) and not bool(b["success"]) for a, b in pairs)
        only_o = sum(bool(b["success"]) and not bool(a["success"]) for a, b in pairs)
        fr = [r["occluded_fraction"] for r in occluded if r.get("occluded_fraction") is not None]
        frac = sum(fr) / len(fr) if fr else None
        p = mcnemar_exact(only_n, only_o) if n else float("nan")
        (nlo, nhi), (olo, ohi) = wilson(kn, n), wilson(ko, n)
        level = occluded[0].get("occlusion") if occluded else None
        passes = sum(bool(b.get("contact")) for _, b in pairs)
        row = {"policy": label, "n": n, "occlusion": level, "normal_k": kn, "normal_lo": f"{nlo:.4f}",
               "normal_hi": f"{nhi:.4f}", "occluded_k": ko, "occluded_lo": f"{olo:.4f}",
               "occluded_hi": f"{ohi:.4f}", "measured_occluded_fraction": "" if frac is None else
               f"{frac:.4f}", "only_normal": only_n, "only_occluded": only_o, "p_mcnemar_exact": f"{p:.4g}",
               "arm_through_occluder": passes}
        cells = [label, str(n), _cell(kn, n, nlo, nhi), _cell(ko, n, olo, ohi), f"{100 * (kn - ko) / max(n, 1):.1f}",
                 f"{level} (measured {frac:.3f})" if frac is not None else str(level),
                 f"{only_n} vs {only_o}, p = {p:.3g}", f"{passes}/{n}"]
        if ref_occ and label == ref:
            row.update({"occluded_only_this_vs_ref": "", "occluded_only_ref": "", "occluded_p_vs_ref": ""})
            cells.append("(reference)")
        elif ref_occ:
            try:
                c = compare(occluded, ref_occ)
            except TableError:  # no entry in common yet (a stage stopped early): nothing to pair
                c = {"a_only": 0, "b_only": 0, "p_value": float("nan")}
            row.update({"occluded_only_this_vs_ref": c["a_only"], "occluded_only_ref": c["b_only"],
                        "occluded_p_vs_ref": f"{c['p_value']:.4g}"})
            cells.append(f"{c['a_only']} vs {c['b_only']}, p = {c['p_value']:.3g}")
        csv_rows.append(row)
        md.append(cells)
    header = ["policy", "n", "normal (Wilson 95%)", "occluded (Wilson 95%)", "drop (pts)",
              "occluder: asked (measured fraction)", "only normal vs only occluded, exact p",
              "arm through the (visual-only) occluder"]
    if ref_occ:
        header.append(f"occluded vs {ref} occluded: only this vs only {ref}, exact p")
    return render((csv_rows, md, header))


def _cell(k: int, n: int, lo: float, hi: float) -> str:
    return f"{k}/{n} ({100 * k / max(n, 1):.1f}%, {100 * lo:.0f}–{100 * hi:.0f})"


def _probe_table(d: Path) -> str:
    """The probe's per-layer table (Markdown) from ``layerwise.csv``, or "" before the probe ran."""
    path = d / "layerwise.csv"
    if not path.exists():
        return ""
    rows = list(csv.DictReader(path.open()))
    if not rows:
        return ""
    cols = list(rows[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(r[c] for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def probe_summary(d: Path, run: str = "A6", reference: str = "A0") -> str:
    """One paragraph from ``layerwise_folds.csv``: ``run``'s centred cosine on the layers L_geo aligns, against
    ``reference`` on the same layers, paired per held-out object (mean over those layers per fold, then the
    difference, mean ± s.e.m. over folds); the same for the target-masked control. "" before the probe ran."""
    rows_path, folds_path = d / "layerwise.csv", d / "layerwise_folds.csv"
    if not rows_path.exists() or not folds_path.exists():
        return ""
    aligned = sorted({int(r["layer"]) for r in csv.DictReader(rows_path.open())
                      if r["run"] == run and r["aligned"] == "1"})
    folds = list(csv.DictReader(folds_path.open()))
    if not aligned or not {run, reference} <= {f["run"] for f in folds}:
        return ""
    out, first = [], (0.0, float("nan"))
    for condition in ("instruction", "control"):
        per: dict[str, dict[str, list[float]]] = {run: {}, reference: {}}
        for f in folds:
            if f["condition"] == condition and f["run"] in per and int(f["layer"]) in aligned:
                per[f["run"]].setdefault(f["held_out"], []).append(float(f["decodability"]))
        objects = sorted(set(per[run]) & set(per[reference]))
        a = np.array([np.mean(per[run][o]) for o in objects])
        b = np.array([np.mean(per[reference][o]) for o in objects])
        diff = a - b
        sem = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
        won = int((diff > 0).sum())
        first = first if out else (float(diff.mean()), sem)
        name = "instruction" if condition == "instruction" else "target phrase masked (control)"
        out.append(f"{name}: {run} {a.mean():.3f} vs {reference} {b.mean():.3f}, difference {diff.mean():+.3f} "
                   f"± {sem:.3f} s.e.m. over {len(objects)} held-out objects ({run} higher on {won})")
    mean, err = first
    if mean > 2 * err:  # NaN (one object) is neither
        direction = "the seed's direction (the aligned layers carry more target geometry with L_geo)"
    elif mean < -2 * err:
        direction = "the opposite of the seed's direction (the aligned layers carry less target geometry with L_geo)"
    else:
        direction = "no clear direction (the difference is within two s.e.m. of zero)"
    return (f"Aligned layers {', '.join(map(str, aligned))}, centred cosine of the held-out object's geometry "
            f"descriptor, paired per held-out object: " + "; ".join(out) + f". That is {direction}.")


def _readme(scale: B.Scale, out: Path, tables: dict[str, str], probe_md: str, stages: dict[str, float],
            sha: str) -> str:
    hw = B.hardware()
    n_tasks = len(_tasks(scale) or protocols.task_names(scale.libero_suite or ""))
    p0 = plan(scale)[0]
    lines = [f"# mindvla bench — scale `{scale.name}` ({scale.libero_suite})", "",
             f"Produced by `{B.scale_command(scale)} --out {out}` and its `--only` stages (module "
             "docstring of `mindvla/experiments/libero.py`). Every figure below is computed from the episodes in "
             "`episodes/` (listed in `manifest.json` with checkpoint hashes and training SHAs).", "",
             f"- git SHA of the last tabulation: `{sha}`", *B._trained_at(out),
             f"- hardware: {hw['cpu']}, {hw['cores']} cores" + (f", GPU {hw['gpu']}" if hw["gpu"] else ", no GPU"),
             f"- scale: {scale.libero_demos} scripted demos per task from fresh placements, {scale.image_size}² "
             f"images, preset `{scale.preset}`, {scale.libero_train_steps} training steps × batch {scale.batch_size} "
             "per variant; "
             f"supervision from the demonstration alone (candidates `{scale.candidates}`, reconstruction "
             f"`{scale.reconstruct}`); evaluation {scale.libero_rollouts or 20} rollouts per task × {n_tasks} "
             f"tasks on the official init states, {p0['wait_steps']} no-op steps, {p0['max_steps']}-step cap",
             "- stage times: " + (", ".join(f"{k} {v / 60:.1f} min" for k, v in stages.items()) or "none yet"), ""]
    sections = [("Table I row: success per task (n per cell, Wilson 95% over all tasks)", "table1.md"),
                ("Paired tests against A0, the seed's pairs and blind replay (identical episodes, exact McNemar)",
                 "paired.md"),
                ("Table II: CALVIN-style chains (first N of the fixed 1000; SR of 1..5 consecutive subtasks; the "
                 "scripted expert on the same chains is the ceiling)",
                 "table2.md"),
                ("Table II, paired: the same chains against A0", "table2_paired.md"),
                ("Where the chains stop: each subtask's successes as a chain's first subtask and after the chain's "
                 "earlier subtasks succeeded (from the state they left)", "table2_tasks.md"),
                ("Table III: ablation (first seed)", "table3.md"),
                ("Table IV: normal vs occluded (the same episodes with a visual-only occluder hiding the asked "
                 "share of the target's agentview pixels; the arm passes through it)", "table4.md"),
                ("A0 vs A6 over training seeds (rates, mean, pooled exact McNemar on the summed discordant pairs, "
                 "which counts episodes and so ignores how much a training seed moves a variant; the last two "
                 "columns take the seed as the unit: mean ± s.e.m. of the per-seed differences, one-sample t)",
                 "seeds.md"),
                (f"Validation placements (not the benchmark: {scale.validation_rollouts} fresh placements per task, "
                 "disjoint from the demos and the official init states; where the scale is chosen)", "validation.md"),
                ("Validation placements: paired tests (A6 vs A0, each against blind replay)", "validation_paired.md"),
                ("Validation chains (not the benchmark's: the first n of 1000 other chains, each from a fresh "
                 "validation placement; where chain settings are chosen)", "validation_chains.md"),
                ("Validation chains, paired: A6 against A0", "validation_chains_paired.md")]
    for title, name in sections:
        if name in tables:
            lines += [f"## {title}", "", tables[name], ""]
    lines += ["What the policies trained on: `demos.md` (the scripted expert's attempts and successes per task) and "
              "`supervision.md` (the supervision audit: targets chosen per task, the oracle IoU check).", ""]
    if probe_md:
        probed = list(dict.fromkeys(r["run"] for r in csv.DictReader((out / "probe" / "layerwise.csv").open())))
        absent = [v for v in scale.probe_variants if v not in probed]
        lines += [f"## Layer-wise linear probe ({', '.join(probed)}; `probe/layerwise.png`)", "",
                  probe_summary(out / "probe"), "",
                  "Read it with its construction in mind: the descriptor is the geometric teacher feature that "
                  "L_geo regresses A6's layers to (here the embedded geometric stand-in, not VGGT weights), and A6 "
                  "trained on every object's; the probe holds an object out of its own fit only. So a higher A6 "
                  "curve says the alignment took hold in the layers and transfers across objects under a linear "
                  "read-out, not that the geometry emerged unprompted; the masked-phrase control says how much "
                  "of it the instruction carries. Retrieval's null sits at or below chance by construction "
                  "(`mindvla/experiments/probe.py`).", "", probe_md, ""]
        if absent:
            lines += [f"Not probed yet: {', '.join(absent)} (trained by `--only grid`; then `--only probe` again).", ""]
    missing = [t for t, n in sections if n not in tables]
    if missing:
        lines += ["## Not run yet", "", *(f"- {t}" for t in missing), ""]
    return "\n".join(lines)
