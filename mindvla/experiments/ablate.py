"""The ablation grid (the seed's Table III): train every variant the same way, evaluate all on one plan.

    mindvla ablate --suite libero_object --variants A0,A1,A2,A3,A4,A5,A6,TC --preset tiny \\
        --demos demos/libero_object --supervision supervision/libero_object --out results/ablation

Layout of ``OUT``::

    grid.json                     what the grid is (suites, preset, --set overrides, init, eval plan);
                                  a resumed call must agree (variants may be added)
    plan_<suite>.jsonl            the evaluation plan every variant runs (identical episodes)
    runs/<variant>/               one run dir per variant (one suite); runs/<suite>/<variant>/ (several)
        eval/<suite>/episodes.jsonl
    ablation.csv, ablation.md     the table: ID, configuration, L_tri, VGGT target, per suite, Avg
    ablation_paired.csv           exact McNemar tests of every variant vs A0, and A3 vs A2, A5 vs A4, A6 vs A5
                                  (the seed's pairs), on identical episodes

Every variant is ``make_config(preset, variant, overrides)``: same backbone, object queries, seed,
base objective (L_act, L_pred, L_dyn) and optimiser; only the switches in ``config.VARIANTS`` differ.
Every variant, A0 included, reads the same demos and supervision dir (L_dyn's dynamic-region masks
come from it), so the base objective sees identical targets everywhere.
With the same ``train.seed`` and one architecture the variants also start from identical weights;
``--init CKPT`` starts every one from a given checkpoint instead. Resuming skips trained variants
(last checkpoint at ``train.steps``) and finished episodes (``episodes.jsonl``); an interrupted run
continues from its last checkpoint. ``--jobs N`` trains/evaluates N variants at once in spawned
processes, fewer where the free memory does not hold N.

Success rates carry 95% Wilson intervals; ``Avg`` pools the episodes of the success-rate suites (the
mean of the suite rates when every suite has the same n). CALVIN-style chains report the average
number of completed subtasks (95% normal interval) and stay out of ``Avg``; their paired test uses
"completed the whole chain".
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from concurrent.futures import as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import psutil
import torch

from mindvla import config as C
from mindvla.errors import UsageError, UserError
from mindvla.evaluation.protocols import build_plan, check_suite, entry_key, entry_signature
from mindvla.evaluation.rollout import read_episodes
from mindvla.evaluation.runner import evaluate
from mindvla.evaluation.tables import Table, mcnemar_exact, render, wilson
from mindvla.policies import make_policy
from mindvla.runs import atomic_write_json, atomic_write_text, latest_checkpoint, read_json, spawn_pool
from mindvla.sims.suites import SUITES
from mindvla.train import train

# The paired comparisons of the seed's §IV-C: (variant, reference).
PAIRS: tuple[tuple[str, str], ...] = (("A3", "A2"), ("A5", "A4"), ("A6", "A5"))
BASE = "A0"  # every other variant is also tested against the base


def grid_pairs(variants: Sequence[str]) -> list[tuple[str, str]]:
    """Every variant vs A0 (when A0 is in the grid), then the seed's pairs, each pair once."""
    pairs = [(v, BASE) for v in variants if v != BASE] if BASE in variants else []
    return pairs + [p for p in PAIRS if p not in pairs]


GEO_TARGET_LABELS = {"canonical": "canonical views", "scene": "scene frame", "crop": "target crop"}
GRID_FILE = "grid.json"


class AblateError(UserError):
    """A grid directory or request that cannot be used; one line for the user."""


@dataclass
class GridSpec:
    """Everything that decides a grid's runs and plans (saved as ``grid.json``)."""

    suites: list[str]
    variants: list[str]
    preset: str = "tiny"
    overrides: list[str] = field(default_factory=list)  # --set key=value, applied to every variant
    # checkpoint every variant starts from (None: identical seeded init); "{variant}" in it is replaced by
    # the variant's name, so that each variant starts from its own pretraining
    init: str | None = None
    tasks: list[str] | None = None  # evaluate only these tasks (None: the suite's tasks)
    protocol: str = "dreamvla"
    rollouts_per_task: int | None = None
    chains: int | None = None
    max_steps: int | None = None  # step cap of every episode (None: the protocol's)
    seed: int = 0  # evaluation plan seed
    image_size: int | None = None  # rendered camera size in evaluation (None: the training demos' size)
    init_stream: str = "benchmark"  # where episodes start: the benchmark's init states, or "validation" placements

    def same_grid(self) -> dict[str, Any]:
        """The fields a resumed grid must share (everything but the variant list)."""
        d = asdict(self)
        d.pop("variants")
        return d


# ---------------------------------------------------------------- variants


def variant_config(variant: str, preset: str = "tiny", overrides: Sequence[str] = ()) -> C.Config:
    """The config of one grid cell: ``make_config(preset, variant, overrides)``."""
    if variant not in C.VARIANTS:
        raise UsageError(f"unknown variant {variant!r}; valid: {', '.join(C.VARIANTS)}")
    return C.make_config(preset, variant, list(overrides))


def parse_variants(text: str) -> list[str]:
    """``"A0,A6"`` -> ``["A0", "A6"]`` (order kept, duplicates an error, unknown names an error)."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise UsageError("--variants is empty")
    unknown = [v for v in names if v not in C.VARIANTS]
    if unknown:
        raise UsageError(f"unknown variant(s) {', '.join(unknown)}; valid: {', '.join(C.VARIANTS)}")
    if len(set(names)) != len(names):
        raise UsageError(f"--variants lists a variant twice: {text}")
    return names


def vggt_target_label(cfg: C.Config) -> str:
    """The table's "VGGT target" cell: what L_geo aligns to ("—" without L_geo)."""
    o = cfg.objective
    if not o.use_geo:
        return "—"
    label = GEO_TARGET_LABELS[o.geo_target]
    return label if o.temporal_assignment else f"{label}, first target"


def run_dir_for(out: str | Path, suite: str, variant: str, n_suites: int) -> Path:
    """``OUT/runs/<variant>`` for a one-suite grid, ``OUT/runs/<suite>/<variant>`` for several."""
    base = Path(out) / "runs"
    return base / variant if n_suites == 1 else base / suite / variant


def eval_dir_for(run_dir: Path, suite: str, init_stream: str = "benchmark", occluded: bool = False) -> Path:
    """``RUN/eval/<suite>``, ``-validation`` for the validation stream, ``-occluded`` for episodes with the occluder."""
    return run_dir / "eval" / (suite + ("-validation" if init_stream == "validation" else "")
                               + ("-occluded" if occluded else ""))


def _suite_dir(root: str | Path, suite: str, n_suites: int, what: str) -> Path:
    """``root/<suite>`` when it exists, else ``root`` itself (one-suite grids only)."""
    root = Path(root)
    if (root / suite).is_dir():
        return root / suite
    if n_suites == 1:
        if not root.is_dir():
            raise AblateError(f"{root}: no such {what} directory")
        return root
    raise AblateError(f"{root}: no {suite}/ {what} directory (a grid over several suites reads "
                      f"{what} from <dir>/<suite>/)")


# ---------------------------------------------------------------- grid.json


def _load_or_write_grid(out: Path, spec: GridSpec) -> GridSpec:
    path = out / GRID_FILE
    if path.exists():
        old = read_json(path, "grid file")
        try:
            prev = GridSpec(**old)
        except TypeError as e:
            raise AblateError(f"{path}: not a grid file ({e})") from None
        a, b = prev.same_grid(), spec.same_grid()
        bad = [k for k in a if a[k] != b[k]]
        if bad:
            items = "; ".join(f"{k}: grid has {a[k]!r}, given {b[k]!r}" for k in bad)
            raise AblateError(f"{path}: this --out holds another grid ({items}); use another --out")
        spec.variants = prev.variants + [v for v in spec.variants if v not in prev.variants]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, asdict(spec))
    return spec


# ---------------------------------------------------------------- one cell: train + evaluate


def init_for(init: str, variant: str) -> str:
    """The checkpoint ``variant`` starts from: ``init`` with "{variant}" replaced by its name."""
    return init.replace("{variant}", variant)


def _trained(run_dir: Path, steps: int) -> bool:
    ckpt = latest_checkpoint(run_dir) if (run_dir / "last").exists() else None
    if ckpt is None:
        return False
    state = read_json(ckpt / "state.json", "checkpoint state")
    return int(state.get("step", 0)) >= steps


def train_cell(cfg: C.Config, demos: Path, supervision: Path | None, run_dir: Path, init: str | None = None) -> Path:
    """Train one variant into ``run_dir`` unless it is already trained; resumes an interrupted run."""

    if _trained(run_dir, cfg.train.steps):
        saved = C.load_config(run_dir / "config.json")
        d = C.diff(saved, cfg)
        if d:
            raise AblateError(f"{run_dir / 'config.json'}: trained with another config ({', '.join(d)}); "
                              "use another --out")
        return latest_checkpoint(run_dir)
    resume = (run_dir / "config.json").exists()
    return train(cfg, demos, run_dir, supervision=supervision, resume=resume, init=init)


def plan_for(spec: GridSpec, suite: str) -> list[dict[str, Any]]:

    return build_plan(suite, tasks=spec.tasks, protocol=spec.protocol, rollouts_per_task=spec.rollouts_per_task,
                      chains=spec.chains if _chained(suite) else None, seed=spec.seed, max_steps=spec.max_steps,
                      init_stream=spec.init_stream)


def evaluate_cell(run_dir: Path, suite: str, plan: list[dict[str, Any]], workers: int = 1,
                  device: str | None = None, image_size: int | None = None, protocol: str = "dreamvla") -> Path:
    """Run ``plan`` for the run's last checkpoint into ``run_dir/eval/<suite>`` (finished episodes kept)."""

    first = plan[0] if plan else {}
    out_dir = eval_dir_for(run_dir, suite, first.get("init_stream", "benchmark"), first.get("occlusion") is not None)
    policy = make_policy(run=str(run_dir), device=device or ("cuda" if _cuda() else "cpu"))
    evaluate(policy, suite, plan, out_dir, protocol=protocol, workers=workers, image_size=image_size)
    return out_dir


def _cuda() -> bool:

    return torch.cuda.is_available()


def run_cell(spec_d: dict[str, Any], suite: str, variant: str, demos: str, supervision: str | None, out: str,
             workers: int, threads: int = 0) -> dict[str, Any]:
    """Train and evaluate one (suite, variant); the unit a ``--jobs`` process runs."""

    if threads:
        torch.set_num_threads(threads)
    spec = GridSpec(**spec_d)
    cfg = variant_config(variant, spec.preset, spec.overrides)
    run_dir = run_dir_for(out, suite, variant, len(spec.suites))
    train_cell(cfg, Path(demos), Path(supervision) if supervision else None, run_dir,
               None if spec.init is None else init_for(spec.init, variant))
    plan = plan_for(spec, suite)
    eval_dir = evaluate_cell(run_dir, suite, plan, workers=workers, image_size=spec.image_size,
                             protocol=spec.protocol)
    return {"suite": suite, "variant": variant, "run_dir": str(run_dir), "eval_dir": str(eval_dir)}


# ---------------------------------------------------------------- memory and parallel jobs


def _available_memory() -> int | None:
    """Bytes of memory free for new jobs (GPU when training on one, else MemAvailable), or None."""
    try:
        import torch

        if torch.cuda.is_available():
            return int(torch.cuda.mem_get_info()[0])
    except Exception:  # noqa: BLE001 - no usable GPU: fall back to host memory
        pass
    return int(psutil.virtual_memory().available)


def job_memory(cfg: C.Config, demos: Path) -> int:
    """A rough per-job memory need in bytes: AdamW training state, activations and the demo images."""
    m = cfg.model
    E, L = m.n_embd, m.n_layer
    params = 12 * L * E * E + 4 * m.dit_layers * m.dit_width ** 2 * 3 + 2_000_000
    tokens = cfg.train.batch_size * m.history * (2 + len(m.cameras) * (m.n_resampler_latents + 1) +
                                                 m.n_dream_queries + m.n_object_queries + m.n_action_queries)
    activations = tokens * E * L * 16 * 4
    images = 0
    try:
        import h5py

        from mindvla.formats.hdf5 import list_demo_files

        for p in list_demo_files(demos):
            with h5py.File(p, "r") as f:
                for g in f["data"].values():
                    images += int(g["actions"].shape[0]) * len(m.cameras) * m.image_size ** 2 * 3
    except (UserError, OSError, KeyError):
        pass
    return int(16 * params + activations + 2 * images + (1 << 30))


def plan_jobs(requested: int, n_cells: int, per_job: int, available: int | None) -> int:
    """How many cells run at once: ``requested``, capped by the cells left and by free memory."""
    n = max(1, min(requested, n_cells))
    if available is not None and per_job > 0:
        n = max(1, min(n, available // per_job))
    return n


# ---------------------------------------------------------------- the grid


def run_ablation(suites: Sequence[str], variants: Sequence[str], demos: str | Path, out: str | Path, *,
                 supervision: str | Path | None = None, preset: str = "tiny", overrides: Sequence[str] = (),
                 init: str | Path | None = None, tasks: Sequence[str] | None = None, protocol: str = "dreamvla",
                 rollouts_per_task: int | None = None, chains: int | None = None, seed: int = 0,
                 jobs: int = 1, workers: int = 1, image_size: int | None = None,
                 max_steps: int | None = None, init_stream: str = "benchmark") -> dict[str, Path]:
    """Train and evaluate every (suite, variant) not yet done, then write the ablation tables.

    Returns ``{"csv": ..., "md": ..., "paired": ...}``.
    """

    out = Path(out)
    suites = list(suites)
    if not suites:
        raise UsageError("--suite is empty")
    for s in suites:
        check_suite(s)
    for v in variants if init is not None else ():
        if not Path(init_for(str(init), v)).exists():
            raise AblateError(f"{init_for(str(init), v)}: no such checkpoint (--init)")
    spec = GridSpec(suites=suites, variants=list(variants), preset=preset, overrides=list(overrides),
                    init=None if init is None else str(Path(init).resolve()),
                    tasks=list(tasks) if tasks else None, protocol=protocol,
                    rollouts_per_task=rollouts_per_task, chains=chains, max_steps=max_steps, seed=seed,
                    image_size=image_size, init_stream=init_stream)
    for v in spec.variants:  # every config must build before anything runs
        variant_config(v, spec.preset, spec.overrides)
    spec = _load_or_write_grid(out, spec)

    cells = []
    for s in suites:
        d = _suite_dir(demos, s, len(suites), "demo")
        sup = _suite_dir(supervision, s, len(suites), "supervision") if supervision is not None else None
        plan = plan_for(spec, s)
        _write_plan(out / f"plan_{s}.jsonl", plan)
        for v in variants:
            cells.append((s, v, str(d), None if sup is None else str(sup)))

    if jobs > 1 and len(cells) > 1:
        cfg0 = variant_config(cells[0][1], spec.preset, spec.overrides)
        n = plan_jobs(jobs, len(cells), job_memory(cfg0, Path(cells[0][2])), _available_memory())
    else:
        n = 1
    if n == 1:
        for s, v, d, sup in cells:
            run_cell(asdict(spec), s, v, d, sup, str(out), workers)
    else:
        threads = max(1, (os.cpu_count() or 1) // n)
        run_parallel(run_cell, [(asdict(spec), s, v, d, sup, str(out), workers, threads) for s, v, d, sup in cells],
                     [f"{v} on {s}" for s, v, _, _ in cells], n)
    return write_tables(out, spec)


def run_parallel(fn: Any, calls: Sequence[tuple[Any, ...]], labels: Sequence[str], n: int) -> list[Any]:
    """``fn(*call)`` for every call in ``n`` spawned processes; the results in call order.

    Every call runs even when one fails; user errors are then reported together as one AblateError
    (``label: message``), other exceptions are re-raised.
    """
    results: list[Any] = [None] * len(calls)
    errors = []
    with spawn_pool(n) as pool:
        futs = {pool.submit(fn, *call): i for i, call in enumerate(calls)}
        for fut in as_completed(futs):
            i = futs[fut]
            try:
                results[i] = fut.result()
            except UserError as e:
                errors.append((i, f"{labels[i]}: {e}"))
    if errors:
        raise AblateError("; ".join(msg for _, msg in sorted(errors)))
    return results


def tables_only(out: str | Path) -> dict[str, Path]:
    """Rebuild the ablation tables of an existing grid from its finished episodes (no training, no sim)."""
    out = Path(out)
    if not (out / GRID_FILE).exists():
        raise AblateError(f"{out / GRID_FILE}: missing (not an ablation grid; nothing to tabulate)")
    try:
        spec = GridSpec(**read_json(out / GRID_FILE, "grid file"))
    except TypeError as e:
        raise AblateError(f"{out / GRID_FILE}: not a grid file ({e})") from None
    return write_tables(out, spec)


def _write_plan(path: Path, plan: list[dict[str, Any]]) -> None:
    text = "".join(json.dumps(e, sort_keys=True) + "\n" for e in plan)
    if path.exists() and path.read_text() != text:
        raise AblateError(f"{path}: the evaluation plan changed since this grid started; use another --out")
    atomic_write_text(path, text)


def _chained(suite: str) -> bool:
    """Whether ``suite`` is a registered chained suite (cells may also be "pooled" / "avg")."""
    return suite in SUITES and SUITES[suite].chained


def _episode_success(rec: dict[str, Any]) -> bool:
    if _chained(rec.get("suite", "")):
        n = len(rec.get("subtasks") or []) or 5
        return int(rec.get("completed", 0)) >= n
    return bool(rec["success"])


def _episode_key(rec: dict[str, Any]) -> str:

    return rec.get("key") or entry_key(rec)


def load_cell_episodes(out: Path, spec: GridSpec, suite: str, variant: str) -> dict[str, dict[str, Any]]:
    """The finished episodes of one cell that belong to the grid's plan, by episode key."""

    d = eval_dir_for(run_dir_for(out, suite, variant, len(spec.suites)), suite, spec.init_stream)
    if not d.exists():
        return {}
    plan_path = out / f"plan_{suite}.jsonl"
    plan = {}
    if plan_path.exists():
        for line in plan_path.read_text().splitlines():
            if line.strip():
                e = json.loads(line)
                plan[entry_key(e)] = entry_signature(e)
    out_recs = {}
    for rec in read_episodes(d):
        key = _episode_key(rec)
        if plan and (key not in plan or entry_signature(rec) != plan[key]):
            continue
        out_recs[key] = rec
    return out_recs


@dataclass
class Cell:
    n: int
    k: int  # successes (chains: whole chains)
    rate: float  # success rate (chains: average completed subtasks)
    lo: float
    hi: float


def cell_stats(recs: Sequence[dict[str, Any]], suite: str) -> Cell | None:
    """Success rate + 95% Wilson interval (chains: mean completed subtasks + 95% normal interval)."""
    n = len(recs)
    if not n:
        return None
    k = sum(_episode_success(r) for r in recs)
    if _chained(suite):
        comp = [int(r.get("completed", 0)) for r in recs]
        mean = sum(comp) / n
        sd = math.sqrt(sum((c - mean) ** 2 for c in comp) / (n - 1)) if n > 1 else 0.0
        h = 1.96 * sd / math.sqrt(n)
        return Cell(n, k, mean, mean - h, mean + h)
    lo, hi = wilson(k, n)
    return Cell(n, k, k / n, lo, hi)


def ablation_rows(out: Path, spec: GridSpec) -> list[dict[str, Any]]:
    """One dict per variant: id, configuration, l_tri, vggt_target, per-suite cells, avg cell."""
    return _rows({v: {s: list(load_cell_episodes(out, spec, s, v).values()) for s in spec.suites}
                  for v in spec.variants}, spec.preset, spec.overrides)


def _rows(recs: dict[str, dict[str, list[dict[str, Any]]]], preset: str,
          overrides: Sequence[str]) -> list[dict[str, Any]]:
    """``ablation_rows`` from variant -> suite -> episode records."""
    rows = []
    for v, by_suite in recs.items():
        cfg = variant_config(v, preset, overrides)
        row: dict[str, Any] = {"id": v, "configuration": C.VARIANT_DESCRIPTIONS.get(v, v),
                               "l_tri": cfg.objective.use_tri, "vggt_target": vggt_target_label(cfg),
                               "suites": {}}
        pooled: list[dict[str, Any]] = []
        for s, rs in by_suite.items():
            row["suites"][s] = cell_stats(rs, s)
            if not _chained(s):
                pooled.extend(rs)
        row["avg"] = cell_stats(pooled, "pooled")
        rows.append(row)
    return rows


def grid_table_from_records(recs: dict[str, list[dict[str, Any]]], suite: str, preset: str,
                            overrides: Sequence[str] = ()) -> Table:
    """The ablation table (Table III layout) of one suite from variant -> its episode records."""
    return _grid_table(_rows({v: {suite: rs} for v, rs in recs.items()}, preset, overrides), [suite])


def paired_tests(out: Path, spec: GridSpec, pairs: Sequence[tuple[str, str]] | None = None) -> list[dict[str, Any]]:
    """Exact McNemar per pair (both variants in the grid; default ``grid_pairs``) and suite, plus all suites
    pooled."""
    results = []
    for a, b in grid_pairs(spec.variants) if pairs is None else pairs:
        if a not in spec.variants or b not in spec.variants:
            continue
        pooled = [0, 0, 0, 0]
        for s in [*spec.suites, "all"]:
            if s == "all":
                if len(spec.suites) == 1:
                    continue
                both, only_a, only_b, neither = pooled
            else:
                ea, eb = load_cell_episodes(out, spec, s, a), load_cell_episodes(out, spec, s, b)
                keys = sorted(set(ea) & set(eb))
                sa = [_episode_success(ea[k]) for k in keys]
                sb = [_episode_success(eb[k]) for k in keys]
                both = sum(x and y for x, y in zip(sa, sb))
                only_a = sum(x and not y for x, y in zip(sa, sb))
                only_b = sum(y and not x for x, y in zip(sa, sb))
                neither = len(keys) - both - only_a - only_b
                for i, val in enumerate((both, only_a, only_b, neither)):
                    pooled[i] += val
            n = both + only_a + only_b + neither
            results.append({
                "variant": a, "reference": b, "suite": s, "n_paired": n, "both": both, "only_a": only_a,
                "only_b": only_b, "neither": neither,
                "rate_a": (both + only_a) / n if n else float("nan"),
                "rate_b": (both + only_b) / n if n else float("nan"),
                "p_mcnemar": mcnemar_exact(only_a, only_b) if n else float("nan"),
            })
    return results


def _fmt_cell(c: Cell | None, suite: str, show_n: bool) -> str:
    if c is None:
        return "—"
    if _chained(suite):
        text = f"{c.rate:.2f} [{c.lo:.2f}, {c.hi:.2f}]"
    else:
        text = f"{100 * c.rate:.1f} [{100 * c.lo:.1f}, {100 * c.hi:.1f}]"
    return f"{text} (n={c.n})" if show_n else text


def _label(suite: str) -> str:
    return SUITES[suite].label if suite in SUITES else suite


def write_tables(out: Path, spec: GridSpec) -> dict[str, Path]:
    """``ablation.csv``, ``ablation.md`` and ``ablation_paired.csv`` from the cells' episodes."""
    rows = ablation_rows(out, spec)
    tests = paired_tests(out, spec)
    cols = [*spec.suites, "avg"]
    grid_csv, grid_md = render(_grid_table(rows, cols))
    paired_csv, paired_md = render(_paired_table(tests))
    paired_csv = paired_csv or ",".join(PAIRED_FIELDS) + "\n"  # no pair: the header alone
    atomic_write_text(out / "ablation.csv", grid_csv)
    atomic_write_text(out / "ablation_paired.csv", paired_csv)
    atomic_write_text(out / "ablation.md", _markdown(grid_md, paired_md if tests else None, spec))
    return {"csv": out / "ablation.csv", "md": out / "ablation.md", "paired": out / "ablation_paired.csv"}


def _grid_table(rows: list[dict[str, Any]], cols: list[str]) -> Table:
    """One row per variant: its switches and, per suite and pooled, rate [95% interval] (n when it varies)."""
    ns: dict[str, set[int]] = {s: set() for s in cols}
    for r in rows:
        for s in cols:
            c = r["avg"] if s == "avg" else r["suites"][s]
            if c is not None:
                ns[s].add(c.n)
    header = ["ID", "Configuration", "L_tri", "VGGT target"]
    for s in cols:
        name = "Avg" if s == "avg" else _label(s)
        header.append(f"{name} (n={next(iter(ns[s]))})" if len(ns[s]) == 1 else name)
    csv_rows, md = [], []
    for r in rows:
        line: dict[str, Any] = {"id": r["id"], "configuration": r["configuration"], "l_tri": int(r["l_tri"]),
                                "vggt_target": r["vggt_target"]}
        for s in cols:
            c = r["avg"] if s == "avg" else r["suites"][s]
            vals = ["", "", "", "", 0] if c is None else [f"{c.rate:.4f}", f"{c.lo:.4f}", f"{c.hi:.4f}", c.k, c.n]
            line.update(zip((f"{s}_rate", f"{s}_lo", f"{s}_hi", f"{s}_k", f"{s}_n"), vals))
        csv_rows.append(line)
        md.append([r["id"], r["configuration"], "✓" if r["l_tri"] else "✗", r["vggt_target"],
                   *(_fmt_cell(r["avg"] if s == "avg" else r["suites"][s], s, len(ns[s]) > 1) for s in cols)])
    return csv_rows, md, header


PAIRED_FIELDS = ("variant", "reference", "suite", "n_paired", "both", "only_variant", "only_reference", "neither",
                 "rate_variant", "rate_reference", "p_mcnemar_exact")


def _paired_table(tests: list[dict[str, Any]]) -> Table:
    """One row per (pair, suite): the discordant counts and the exact McNemar p-value."""
    header = ["Pair", "Suite", "n", "both", "only variant", "only reference", "neither", "Δ (pp)", "p"]
    csv_rows, md = [], []
    for t in tests:
        csv_rows.append({"variant": t["variant"], "reference": t["reference"], "suite": t["suite"],
                         "n_paired": t["n_paired"], "both": t["both"], "only_variant": t["only_a"],
                         "only_reference": t["only_b"], "neither": t["neither"], "rate_variant": f"{t['rate_a']:.4f}",
                         "rate_reference": f"{t['rate_b']:.4f}", "p_mcnemar_exact": f"{t['p_mcnemar']:.4g}"})
        delta = 100 * (t["rate_a"] - t["rate_b"]) if t["n_paired"] else float("nan")
        suite = "all" if t["suite"] == "all" else _label(t["suite"])
        md.append([f"{t['variant']} vs {t['reference']}", suite, str(t["n_paired"]), str(t["both"]), str(t["only_a"]),
                   str(t["only_b"]), str(t["neither"]), f"{delta:+.1f}", f"{t['p_mcnemar']:.3g}"])
    return csv_rows, md, header


def _markdown(grid_md: str, paired_md: str | None, spec: GridSpec) -> str:
    lines = ["# Ablation grid", "", f"Preset `{spec.preset}`" + (f", overrides `{' '.join(spec.overrides)}`"
                                                                if spec.overrides else "") + ".",
             "", "Success rate % [95% Wilson interval]" + (" (chains: mean completed subtasks [95% CI])"
                                                       if any(map(_chained, spec.suites)) else "") + ".", "",
             grid_md.rstrip("\n"), "", "## Paired tests (identical episodes, exact McNemar)", ""]
    if paired_md is None:
        lines.append("No pair of the grid's variants is one of " + ", ".join(f"{a} vs {b}" for a, b in PAIRS)
                     + f" or has {BASE} as reference.")
    else:
        lines.append(paired_md.rstrip("\n"))
    return "\n".join(lines) + "\n"
